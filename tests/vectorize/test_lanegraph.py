"""The lane graph of a map's vectors (`hdmap.vectorize.lanegraph`), on worlds with known
lanes, written to map.osm and read back through lanelet2: lanelet counts, successors,
lane changes and routes as a Lanelet2 user finds them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

lanelet2 = pytest.importorskip("lanelet2")

from hdmap.export import lanelet2_check  # noqa: E402
from hdmap.export.lanelet2 import write_lanelet2  # noqa: E402
from hdmap.export.vector import write_vectors_geojson  # noqa: E402
from hdmap.geometry.geo import GeoReference  # noqa: E402
from hdmap.vectorize.elements import LaneLine, MapVectors, RoadEdge  # noqa: E402
from hdmap.vectorize.lanegraph import build_lane_graph  # noqa: E402

PIT = GeoReference.for_city("PIT")


def seg(p0, p1, n=11) -> np.ndarray:
    return np.linspace(p0, p1, n)


def arc(centre, r, a0, a1, n=8) -> np.ndarray:
    t = np.linspace(a0, a1, n)
    return np.column_stack([centre[0] + r * np.cos(t), centre[1] + r * np.sin(t)])


def two_lanes_each_way() -> MapVectors:
    """100 m along +x: edges at y = -7 and 7, dashed white at -3.5 and 3.5, double yellow at 0."""
    lines = [LaneLine(seg((0, y), (100, y), 21), c, s) for y, c, s in
             ((-3.5, "white", "dashed"), (0, "yellow", "double_solid"), (3.5, "white", "dashed"))]
    return MapVectors(lines, [], [RoadEdge(seg((0, y), (100, y), 21)) for y in (-7, 7)])


def t_junction() -> MapVectors:
    """Two lanes each way along x (arms west and east of a junction at the origin), and a
    side road of two lanes each way going south; lines stop 10 m from the junction's centre."""
    lines = []
    for x0, x1 in ((-100, -10), (10, 100)):
        lines += [LaneLine(seg((x0, y), (x1, y)), c, s) for y, c, s in
                  ((-3.5, "white", "dashed"), (0, "yellow", "double_solid"), (3.5, "white", "dashed"))]
    lines += [LaneLine(seg((x, -10), (x, -100)), c, s) for x, c, s in
              ((-3.5, "white", "dashed"), (0, "yellow", "double_solid"), (3.5, "white", "dashed"))]
    edges = [RoadEdge(seg((-100, 7), (100, 7), 21)),
             RoadEdge(np.vstack([seg((-100, -7), (-10, -7)), arc((-10, -10), 3, np.pi / 2, 0)[1:],
                                 seg((-7, -10), (-7, -100))[1:]])),
             RoadEdge(np.vstack([seg((100, -7), (10, -7)), arc((10, -10), 3, np.pi / 2, np.pi)[1:],
                                 seg((7, -10), (7, -100))[1:]]))]
    return MapVectors(lines, [], edges)


def lane_drop() -> MapVectors:
    """Eastbound two lanes (solid yellow at y = 0, dashed white at -3.5 up to x = 50), the
    right one ending: the edge at -7 narrows to -3.5 between x = 50 and 60."""
    return MapVectors([LaneLine(seg((0, 0), (100, 0), 21), "yellow", "solid"),
                       LaneLine(seg((0, -3.5), (50, -3.5)), "white", "dashed")], [],
                      [RoadEdge(np.array([[0, -7], [50, -7], [60, -3.5], [100, -3.5]], float)),
                       RoadEdge(seg((0, 3.5), (100, 3.5), 21))])


def written(vectors: MapVectors, graph, tmp_path):
    path = tmp_path / "map.osm"
    write_lanelet2(vectors, path, PIT, graph)
    llmap, errors = lanelet2_check.load(path, PIT)
    assert errors == []
    rules = lanelet2_check.vehicle_rules()
    graph_ll = lanelet2_check.routing_graph(llmap, rules)
    assert [i for i in lanelet2_check.validate(llmap, graph_ll) if i.severity == "error"] == []
    return llmap, rules, graph_ll


def at(llmap, rules, x, y, heading_deg):
    """The lanelet a vehicle at (x, y) heading so drives in (None if none)."""
    found = lanelet2_check.lanelets_at(llmap, rules, np.array([x, y]), np.radians(heading_deg))
    return found[0] if found else None


def route(graph_ll, a, b):
    r = graph_ll.getRoute(a, b, 0, True)
    return None if r is None else [ll.id for ll in r.shortestPath()]


def test_two_lanes_each_way_keep_right_of_the_yellow_line(tmp_path):
    vectors = two_lanes_each_way()
    graph = build_lane_graph(vectors)
    assert len(graph.lanes) == 4
    assert {lane.rule for lane in graph.lanes} == {"yellow"}
    assert all(abs(graph.width_m(lane) - 3.5) < 0.05 for lane in graph.lanes)
    llmap, rules, g = written(vectors, graph, tmp_path)
    assert sum(ll.attributes["subtype"] == "road" for ll in llmap.laneletLayer) == 4
    east_right, east_left = at(llmap, rules, 50, -5.25, 0), at(llmap, rules, 50, -1.75, 0)
    west_left, west_right = at(llmap, rules, 50, 1.75, 180), at(llmap, rules, 50, 5.25, 180)
    assert len({east_right.id, east_left.id, west_left.id, west_right.id}) == 4
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([50, -5.25]), np.pi) == []
    # The dashed line between lanes of one direction: one line string, lane changes both ways.
    assert lanelet2.geometry.leftOf(east_left, east_right)
    assert g.left(east_right).id == east_left.id and g.right(east_left).id == east_right.id
    # The double yellow line: shared by opposite lanes (inverted), no change across it.
    assert east_left.leftBound.id == west_left.leftBound.id
    assert east_left.leftBound.inverted() != west_left.leftBound.inverted()
    assert g.left(east_left) is None
    assert route(g, east_right, east_left) == [east_right.id, east_left.id]
    assert route(g, east_right, west_left) is None


def test_t_junction_has_its_turns(tmp_path):
    vectors = t_junction()
    graph = build_lane_graph(vectors)
    roads = [lane for lane in graph.lanes if lane.turn_direction is None]
    junction = [lane for lane in graph.lanes if lane.turn_direction is not None]
    assert len(roads) == 12
    # Straight across: 2 lanes each way; right turns from the rightmost lanes, left turns from the leftmost.
    assert sorted(lane.turn_direction for lane in junction) == ["left", "left", "right", "right"] + ["straight"] * 4
    llmap, rules, g = written(vectors, graph, tmp_path)
    assert {ll.attributes["turn_direction"] for ll in llmap.laneletLayer if "turn_direction" in ll.attributes} == {
        "left", "right", "straight"}
    for lane in graph.lanes:   # every successor is a following relation of lanelet2's graph
        assert {x.id for x in g.following(llmap.laneletLayer[lane.id])} == set(lane.successors)
    west_in_right = at(llmap, rules, -50, -5.25, 0)
    south_out_right = at(llmap, rules, -5.25, -50, -90)
    south_out_left = at(llmap, rules, -1.75, -50, -90)
    north_in_left = at(llmap, rules, 1.75, -50, 90)
    west_out_left = at(llmap, rules, -50, 1.75, 180)
    east_out = at(llmap, rules, 50, -5.25, 0)
    turn = route(g, west_in_right, south_out_right)
    assert len(turn) == 3 and llmap.laneletLayer[turn[1]].attributes["turn_direction"] == "right"
    turn = route(g, north_in_left, west_out_left)
    assert len(turn) == 3 and llmap.laneletLayer[turn[1]].attributes["turn_direction"] == "left"
    assert route(g, west_in_right, east_out) is not None
    # Turning left into the side road is for the leftmost lane of the east arm only.
    east_in_left, east_in_right = at(llmap, rules, 50, 1.75, 180), at(llmap, rules, 50, 5.25, 180)
    assert [x.id for x in g.following(east_in_right)] == [graph.lane(east_in_right.id).successors[0]]
    lefts = [j for j in graph.lane(east_in_left.id).successors if graph.lane(j).turn_direction == "left"]
    assert len(lefts) == 1 and graph.lane(lefts[0]).successors == (south_out_left.id,)


def test_no_long_join_over_ground_the_camera_never_saw():
    # Eastbound lanes ending at x = 0 and beginning again at x = 70 (a large junction's arms).
    lines = [LaneLine(seg((x0, y), (x0 + 60, y)), c, s) for x0 in (-60, 70)
             for y, c, s in ((0, "yellow", "solid"), (-3.5, "white", "solid"))]
    vectors = MapVectors(lines, [], [])
    seen = shapely.box(-60, -10, 130, 5)

    def joins(region):
        return [lane for lane in build_lane_graph(vectors, region=region).lanes if lane.turn_direction]

    assert len(joins(seen)) == 1
    assert joins(seen.difference(shapely.box(10, -10, 60, 5))) == []   # 50 of its 70 m never seen
    # A short gap never seen (a street between two logs' maps) is still carried across.
    lines = [LaneLine(seg((x0, y), (x0 + 60, y)), c, s) for x0 in (-60, 30)
             for y, c, s in ((0, "yellow", "solid"), (-3.5, "white", "solid"))]
    vectors = MapVectors(lines, [], [])
    assert len(joins(shapely.box(-60, -10, 90, 5).difference(shapely.box(5, -10, 25, 5)))) == 1


def test_a_lane_ending_merges_into_the_one_beside_it(tmp_path):
    vectors = lane_drop()
    graph = build_lane_graph(vectors)
    llmap, rules, g = written(vectors, graph, tmp_path)
    left, right, after = at(llmap, rules, 25, -1.75, 0), at(llmap, rules, 25, -5.25, 0), at(llmap, rules, 90, -1.75, 0)
    assert g.right(left).id == right.id and g.left(right).id == left.id   # dashed: both ways
    assert route(g, right, after) is not None and route(g, left, after) is not None
    merged = {j for lane_id in (left.id, right.id) for j in graph.lane(lane_id).successors}
    assert len(merged) == 2   # one merge lanelet from each, ending where the lane goes on
    ends = {tuple(graph.centerline_m(graph.lane(j))[-1].round(1)) for j in merged}
    assert len(ends) == 1
    # Westbound: one lane, the yellow line on its left.
    west = at(llmap, rules, 50, 1.75, 180)
    assert west is not None and g.left(west) is None


def test_a_road_without_yellow_line_driven_both_ways_is_two_way(tmp_path):
    vectors = MapVectors([LaneLine(seg((0, 0), (100, 0), 21), "white", "dashed")], [],
                         [RoadEdge(seg((0, y), (100, y), 21)) for y in (-4, 4)])
    out = np.column_stack([np.linspace(5, 95, 60), np.full(60, -2.0)])
    back = np.column_stack([np.linspace(95, 5, 60), np.full(60, 2.0)])
    graph = build_lane_graph(vectors, [np.vstack([out, back])])
    assert sorted(lane.rule for lane in graph.lanes) == ["ego", "ego"]
    llmap, rules, g = written(vectors, graph, tmp_path)
    assert at(llmap, rules, 50, -2, 0) is not None and at(llmap, rules, 50, 2, 180) is not None
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, 2.0]), 0.0) == []
    # Driven one way only, the white line says both lanes run alike: a one-way road.
    graph = build_lane_graph(vectors, [out])
    assert sorted(lane.rule for lane in graph.lanes) == ["ego", "ego_pass"]
    llmap, rules, g = written(vectors, graph, tmp_path)
    a, b = at(llmap, rules, 50, -2, 0), at(llmap, rules, 50, 2, 0)
    assert g.left(a).id == b.id
    # Not driven at all: each lane keeps its road edge on the right.
    graph = build_lane_graph(vectors)
    assert [lane.rule for lane in graph.lanes] == ["road_edge", "road_edge"]
    llmap, rules, g = written(vectors, graph, tmp_path)
    assert at(llmap, rules, 50, -2, 0) is not None and at(llmap, rules, 50, 2, 180) is not None


def test_centerlines_in_vectors_geojson(tmp_path):
    vectors = t_junction()
    graph = build_lane_graph(vectors)
    write_vectors_geojson(vectors, tmp_path / "v.geojson", PIT, graph)
    feats = [f for f in json.loads((tmp_path / "v.geojson").read_text())["features"]
             if f["properties"]["class"] == "lane_centerline"]
    assert len(feats) == len(graph.lanes) == 20
    by_id = {f["properties"]["lanelet_id"]: f["properties"] for f in feats}
    for lane in graph.lanes:
        assert by_id[lane.id]["successors"] == list(lane.successors)
        assert by_id[lane.id]["turn_direction"] == lane.turn_direction
    inner = next(p for p in by_id.values()
                 if p["turn_direction"] is None and p["left_neighbor"] and p["right_neighbor"])
    assert by_id[inner["right_neighbor"]]["left_neighbor"] == inner["lanelet_id"]
    lon, lat = feats[0]["geometry"]["coordinates"][0]
    assert abs(lat - 40.44) < 0.01 and abs(lon + 80.01) < 0.01


def test_the_graph_is_deterministic():
    a, b = build_lane_graph(t_junction()), build_lane_graph(t_junction())
    assert [(x.id, x.left, x.right, x.successors) for x in a.lanes] == [(x.id, x.left, x.right, x.successors)
                                                                        for x in b.lanes]
    assert np.array_equal(a.nodes_m, b.nodes_m)


def test_a_lane_goes_on_where_one_of_its_boundaries_leaves_the_observed_area(tmp_path):
    # The edge at y = -7 is seen from x = 30 on only (the area below y = -2 is unobserved before).
    vectors = MapVectors([LaneLine(seg((0, 0), (100, 0), 21), "yellow", "solid")], [],
                         [RoadEdge(seg((30, -7), (100, -7), 15)), RoadEdge(seg((0, 7), (100, 7), 21))])
    region = shapely.union(shapely.box(0, -2, 100, 8), shapely.box(30, -8, 100, 8))
    llmap, rules, _ = written(vectors, build_lane_graph(vectors, region=region), tmp_path)
    assert at(llmap, rules, 10, -3.5, 0) is not None and at(llmap, rules, 90, -3.5, 0) is not None
    # Without the observed area, the lane starts where its edge does.
    llmap, rules, _ = written(vectors, build_lane_graph(vectors), tmp_path)
    assert at(llmap, rules, 10, -3.5, 0) is None and at(llmap, rules, 90, -3.5, 0) is not None


def test_a_kerb_seen_alone_has_a_lane_on_its_drivable_side(tmp_path):
    # Lanes 3.5 m wide elsewhere; a kerb at y = -3 whose far side the camera did not see.
    vectors = MapVectors([LaneLine(seg((0, y), (100, y), 21), "white", "dashed") for y in (20, 23.5, 27)], [],
                         [RoadEdge(seg((0, -3), (100, -3), 21))])
    region = shapely.union(shapely.box(0, -12, 100, 2), shapely.box(0, 18, 100, 29))

    def drivable(xy):
        return xy[:, 1] > -3

    graph = build_lane_graph(vectors, region=region, drivable=drivable)
    llmap, rules, _ = written(vectors, graph, tmp_path)
    kerb = at(llmap, rules, 50, -1.25, 0)   # the kerb on its right
    assert kerb is not None and abs(graph.width_m(graph.lane(kerb.id)) - 3.5) < 0.1
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, -4.75]), 0.0) == []
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, -4.75]), np.pi) == []
    assert len(build_lane_graph(vectors, region=region).lanes) == len(graph.lanes) - 1


def test_the_lane_the_ego_drove_with_one_boundary_seen_is_a_lane(tmp_path):
    # Lanes 3.5 m wide elsewhere (the westbound pair); eastbound the camera saw the yellow
    # line only up to x = 60, then the dashed white line too. The ego drove east at y = -1.75.
    lines = [LaneLine(seg((0, 0), (100, 0), 21), "yellow", "solid"),
             LaneLine(seg((60, -3.5), (100, -3.5)), "white", "dashed")]
    lines += [LaneLine(seg((0, y), (100, y), 21), "white", "dashed") for y in (3.5, 7.0)]
    vectors = MapVectors(lines, [], [])
    drive = np.column_stack([np.linspace(0, 100, 101), np.full(101, -1.75)])
    graph = build_lane_graph(vectors, [drive])
    llmap, rules, g = written(vectors, graph, tmp_path)
    start, end = at(llmap, rules, 1, -1.75, 0), at(llmap, rules, 99, -1.75, 0)
    assert start is not None and end is not None
    assert abs(graph.width_m(graph.lane(start.id)) - 3.5) < 0.1
    assert route(g, start, end) is not None
    # Where it drove: nothing on the far side of the yellow line going east, nor south of the lane.
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([30.0, 1.75]), 0.0) == []
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([30.0, -5.25]), 0.0) == []
    # Without the drive, the lane begins where its second boundary does.
    llmap, rules, _ = written(vectors, build_lane_graph(vectors), tmp_path)
    assert at(llmap, rules, 30, -1.75, 0) is None and at(llmap, rules, 80, -1.75, 0) is not None


def test_a_build_of_a_simulated_log_writes_its_lane_graph(sim_log, tmp_path):
    from hdmap.build import BuildOptions, build_sequence

    out = tmp_path / "out"
    build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", classes="hdmap", formats=("vectors", "osm"),
                                              every=2, origin=(40.44, -79.99)), progress=False)
    summary = json.loads((out / "summary.json").read_text())["lane_graph"]
    georef = GeoReference.from_origin(40.44, -79.99)
    llmap, errors = lanelet2_check.load(out / "map.osm", georef)
    roads = [ll for ll in llmap.laneletLayer if ll.attributes["subtype"] == "road"]
    assert errors == [] and len(roads) == summary["lanelets"] >= 4
    issues = lanelet2_check.validate(llmap)
    assert [i for i in issues if i.severity == "error"] == []
    centerlines = [f for f in json.loads((out / "vectors.geojson").read_text())["features"]
                   if f["properties"]["class"] == "lane_centerline"]
    assert {f["properties"]["lanelet_id"] for f in centerlines} == {ll.id for ll in roads}
    # Against the simulated world's own lanes (truth lanes matched in pieces of 10 m: links
    # are scored where matched lanes link, none on a few painted streets).
    score = summary["score"]
    assert score["centerline"]["f1"] >= 0.8
    assert score["links"]["truth"] == 0 or score["links"]["recall"] >= 0.5
    assert summary["route"] is not None and summary["direction_rules"].get("ego", 0) >= 1


def divided_road() -> tuple[MapVectors, shapely.Geometry, object]:
    """A divided road along x, 100 m: a raised median (kerbs at y = -4 and 4, yellow edge
    lines along them, 0.1 m onto the median as the oracle map draws them) between two
    carriageways of two lanes each (dashed white at y = -7.5 and 7.5, outer kerbs at -11 and
    11); the whole road observed, the median not drivable. Returns the vectors, the observed
    area and the drivable test."""
    lines = [LaneLine(seg((0, y), (100, y), 21), "yellow", "solid") for y in (-3.9, 3.9)]
    lines += [LaneLine(seg((0, y), (100, y), 21), "white", "dashed") for y in (-7.5, 7.5)]
    edges = [RoadEdge(seg((0, y), (100, y), 21)) for y in (-11, -4, 4, 11)]

    def drivable(xy):
        return np.abs(xy[:, 1]) > 4

    return MapVectors(lines, [], edges), shapely.box(-5, -12, 105, 12), drivable


def test_a_raised_median_holds_no_lane_and_its_kerb_is_on_the_left(tmp_path):
    vectors, region, drivable = divided_road()
    graph = build_lane_graph(vectors, region=region, drivable=drivable)
    llmap, rules, g = written(vectors, graph, tmp_path)
    for heading in (0, 180):   # nothing on the median (between its kerbs, or a yellow line and the far kerb)
        for y in (-3, 0, 3):
            assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, y]), np.radians(heading)) == []
    # Each carriageway: two lanes, the median on their left (right-hand traffic).
    for y, heading in ((-5.75, 0), (-9.25, 0), (5.75, 180), (9.25, 180)):
        lane = at(llmap, rules, 50, y, heading)
        assert lane is not None and lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, y]),
                                                               np.radians(heading + 180)) == []
    # The yellow lines say it past their kerbs (a kerb just before the line is no barrier).
    assert {lane.rule for lane in graph.lanes} <= {"yellow", "road_edge"} and sum(
        lane.rule == "yellow" for lane in graph.lanes) >= 4
    # Without the drivable area a strip from a yellow line across the median to the far kerb is a lane.
    llmap, rules, _ = written(vectors, build_lane_graph(vectors), tmp_path)
    assert any(lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, 0.0]), np.radians(h)) for h in (0, 180))


def test_a_median_kerb_without_lines_is_on_the_lanes_left(tmp_path):
    # The divided road with no paint: each carriageway (7 m) two unmarked lanes, both one way.
    _, region, drivable = divided_road()
    vectors = MapVectors([], [], [RoadEdge(seg((0, y), (100, y), 21)) for y in (-11, -4, 4, 11)])
    graph = build_lane_graph(vectors, region=region, drivable=drivable)
    llmap, rules, _ = written(vectors, graph, tmp_path)
    for y, heading in ((-5.75, 0), (-9.25, 0), (5.75, 180), (9.25, 180)):
        assert at(llmap, rules, 50, y, heading) is not None
        assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, y]), np.radians(heading + 180)) == []
    assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, 0.0]), 0.0) == []
    # Without the drivable area each kerb is taken for an outer one (an unmarked two-way
    # street each side): the lanes along the median run the wrong way.
    graph = build_lane_graph(vectors)
    llmap, rules, _ = written(vectors, graph, tmp_path)
    assert at(llmap, rules, 50, -5.75, 180) is not None and at(llmap, rules, 50, -5.75, 0) is None


def test_lanes_parted_by_white_lines_run_alike():
    # Five lanes south of a yellow line, parted by dashed white lines, no road edge, no drive:
    # the yellow line (15 m across at most) decides the inner four, the outermost (its middle
    # 15.75 m off) takes their direction across the white line.
    lines = [LaneLine(seg((0, 0), (100, 0), 21), "yellow", "solid")]
    lines += [LaneLine(seg((0, y), (100, y), 21), "white", "dashed") for y in (-3.5, -7.0, -10.5, -14.0, -17.5)]
    graph = build_lane_graph(MapVectors(lines, [], []))
    heading = {round(float(graph.centerline_m(lane)[5, 1]), 2): graph.centerline_m(lane)[-1, 0] > graph.centerline_m(
        lane)[0, 0] for lane in graph.lanes}
    assert heading == {-1.75: True, -5.25: True, -8.75: True, -12.25: True, -15.75: True}
    rules = {round(float(graph.centerline_m(lane)[5, 1]), 2): lane.rule for lane in graph.lanes}
    assert rules[-1.75] == "yellow" and rules[-15.75] == "beside"


def test_the_ego_drives_through_a_wide_junction():
    # Eastbound lanes ending at x = 0 and beginning again at x = 100 (a junction wider than
    # JUNCTION_M), the ego driving straight across; nothing joins them without the drive.
    lines = [LaneLine(seg((x0, y), (x0 + 60, y)), c, s) for x0 in (-60, 100)
             for y, c, s in ((0, "yellow", "solid"), (-3.5, "white", "solid"))]
    vectors = MapVectors(lines, [], [])
    assert not any(lane.turn_direction for lane in build_lane_graph(vectors).lanes)
    drive = np.column_stack([np.linspace(-60, 160, 221), np.full(221, -1.75)])
    graph = build_lane_graph(vectors, [drive])
    junction = [lane for lane in graph.lanes if lane.turn_direction]
    assert [lane.turn_direction for lane in junction] == ["straight"]
    before = next(lane for lane in graph.lanes if junction[0].id in lane.successors)
    assert graph.centerline_m(before)[-1, 0] == pytest.approx(0, abs=0.1)
    assert graph.centerline_m(graph.lane(junction[0].successors[0]))[0, 0] == pytest.approx(100, abs=0.1)
    # 70 m across (the simulator's junction lanes meet them up to 50 m from the centre): joined anyway.
    lines = [LaneLine(seg((x0, y), (x0 + 60, y)), c, s) for x0 in (-60, 70)
             for y, c, s in ((0, "yellow", "solid"), (-3.5, "white", "solid"))]
    assert [lane.turn_direction for lane in build_lane_graph(MapVectors(lines, [], [])).lanes
            if lane.turn_direction] == ["straight"]


def test_a_turn_keeps_inside_its_corner():
    # An eastbound lane ending at x = 0 (centre y = -1.75) and a southbound one beginning at
    # y = -8 (centre x = 23.25): the right turn between them runs inside the triangle of its
    # ends and the corner where their lines meet (23.25, -1.75), however unequal the arms.
    lines = [LaneLine(seg((-60, y), (0, y)), c, "solid") for y, c in ((0, "yellow"), (-3.5, "white"), (3.5, "white"))]
    lines += [LaneLine(seg((x, -8), (x, -60)), c, "solid")
              for x, c in ((25, "yellow"), (21.5, "white"), (28.5, "white"))]
    graph = build_lane_graph(MapVectors(lines, [], []))
    rights = [lane for lane in graph.lanes if lane.turn_direction == "right"]
    assert len(rights) == 1
    corner = shapely.Polygon([(0, -1.75), (23.25, -1.75), (23.25, -8)]).buffer(0.05)
    centre = graph.centerline_m(rights[0], 41)
    assert shapely.contains_xy(corner, centre[:, 0], centre[:, 1]).all()


def test_the_drive_begins_and_ends_where_the_map_has_no_lane(tmp_path):
    # Eastbound lanes from x = 0 to 60 only; the ego drove from x = -30 (inside a junction, say)
    # to x = 80: lanelets along its path lead into the first lanelet and out of the last.
    lines = [LaneLine(seg((0, y), (60, y)), c, "solid") for y, c in ((0, "yellow"), (-3.5, "white"))]
    vectors = MapVectors(lines, [], [])
    drive = np.column_stack([np.linspace(-30, 80, 111), np.full(111, -1.75)])
    graph = build_lane_graph(vectors, [drive])
    llmap, rules, g = written(vectors, graph, tmp_path)
    first, last = at(llmap, rules, -29, -1.75, 0), at(llmap, rules, 79, -1.75, 0)
    assert first is not None and last is not None and graph.lane(first.id).rule == "ego"
    assert len(route(g, first, last)) == 3
    assert abs(graph.width_m(graph.lane(first.id)) - 3.5) < 0.05
    # A drive that begins a few metres before the lanes (the camera's first view) gets none.
    graph = build_lane_graph(vectors, [drive[25:]])
    assert len(graph.lanes) == 2


def test_a_painted_median_between_yellow_lines_holds_no_lane(tmp_path):
    # One lane each way (edges at y = -5.7 and 5.7), a painted median 4.4 m wide between
    # yellow lines at y = -2.2 and 2.2.
    lines = [LaneLine(seg((0, y), (100, y), 21), "yellow", "solid") for y in (-2.2, 2.2)]
    vectors = MapVectors(lines, [], [RoadEdge(seg((0, y), (100, y), 21)) for y in (-5.7, 5.7)])
    graph = build_lane_graph(vectors)
    llmap, rules, _ = written(vectors, graph, tmp_path)
    assert len(graph.lanes) == 2
    assert at(llmap, rules, 50, -3.95, 0) is not None and at(llmap, rules, 50, 3.95, 180) is not None
    for heading in (0, np.pi):
        assert lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, 0.0]), heading) == []


def test_a_line_painted_on_a_kerb_bounds_one_lanelet_not_two(tmp_path):
    # One-way eastbound, 100 m: a median kerb at y = 0 with a yellow edge line 0.1 m off it,
    # a dashed white line at -3.5 and the outer kerb at -7. The yellow line and the kerb
    # bound the same lane: one lanelet there, its left bound the paint.
    lines = [LaneLine(seg((0, -0.1), (100, -0.1), 21), "yellow", "solid"),
             LaneLine(seg((0, -3.5), (100, -3.5), 21), "white", "dashed")]
    vectors = MapVectors(lines, [], [RoadEdge(seg((0, y), (100, y), 21)) for y in (0.0, -7.0)])
    graph = build_lane_graph(vectors, [np.column_stack([np.linspace(0, 100, 101), np.full(101, -1.8)])])
    llmap, rules, _ = written(vectors, graph, tmp_path)
    assert len(graph.lanes) == 2
    inner = at(llmap, rules, 50, -1.8, 0)
    assert inner is not None and graph.boundaries[graph.lane(inner.id).left[0]].color == "yellow"
    assert len(lanelet2_check.lanelets_at(llmap, rules, np.array([50.0, -1.8]), 0.0)) == 1
    assert at(llmap, rules, 50, -5.2, 0) is not None
