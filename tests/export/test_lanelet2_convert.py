"""`hdmap convert LOG --to lanelet2`: the log's vector map as a routable Lanelet2 map, read
back with lanelet2 itself (loader, routing graph, geometry predicates)."""

from __future__ import annotations

import json

import numpy as np
import pytest

lanelet2 = pytest.importorskip("lanelet2")

from click.testing import CliRunner  # noqa: E402

from hdmap.cli.main import cli  # noqa: E402
from hdmap.data import argoverse2  # noqa: E402
from hdmap.data.records import LaneSegment, VectorMap  # noqa: E402
from hdmap.errors import ConfigError, MissingFileError  # noqa: E402
from hdmap.export import lanelet2_check  # noqa: E402
from hdmap.export.lanelet2_convert import (  # noqa: E402
    convert_log,
    convert_vector_map,
    crosswalk_bounds,
    write_converted,
)
from hdmap.geometry.geo import GeoReference  # noqa: E402
from hdmap.vectorize.lanegraph import turn_direction  # noqa: E402

PIT = GeoReference.for_city("PIT")


@pytest.fixture(scope="module")
def converted(av2_log, tmp_path_factory):
    """The shared log converted, its report, and the file read back with its vehicle graph."""
    out = tmp_path_factory.mktemp("convert") / "map.osm"
    report = convert_log(av2_log, out)
    llmap, errors = lanelet2_check.load(out, PIT)
    assert errors == []
    rules = lanelet2_check.vehicle_rules()
    return report, llmap, rules, lanelet2_check.routing_graph(llmap, rules)


def test_every_vehicle_lane_is_a_road_lanelet_with_its_tags(converted, av2_vector_map):
    _, llmap, rules, _ = converted
    vehicle = [s for s in av2_vector_map.lane_segments if s.lane_type == "VEHICLE"]
    assert len(vehicle) == 163
    for lane in vehicle:
        ll = llmap.laneletLayer[lane.id]
        tags = {k: ll.attributes[k] for k in ll.attributes.keys()}
        assert {tags["type"], tags["subtype"], tags["location"], tags["one_way"]} == {"lanelet", "road", "urban", "yes"}
        assert tags["participant:vehicle"] == "yes" and rules.canPass(ll)
        assert ("turn_direction" in tags) == lane.is_intersection
        # The bounds are the segment's own boundaries, in its driving direction.
        left = np.array([[p.x, p.y] for p in ll.leftBound])
        assert np.abs(left[[0, -1]] - lane.left_boundary_m[[0, -1], :2]).max() < 0.06
    bikes = [llmap.laneletLayer[s.id] for s in av2_vector_map.lane_segments if s.lane_type == "BIKE"]
    assert {ll.attributes["subtype"] for ll in bikes} == {"bicycle_lane"}
    assert not any(rules.canPass(ll) for ll in bikes)


def test_every_successor_link_is_a_following_relation(converted, av2_vector_map):
    report, llmap, _, graph = converted
    vehicle = {s.id for s in av2_vector_map.lane_segments if s.lane_type == "VEHICLE"}
    links = [(s.id, j) for s in av2_vector_map.lane_segments if s.id in vehicle for j in s.successors if j in vehicle]
    assert len(links) == report["successor_links"] == report["following"] == 181
    for i, j in links:
        a, b = llmap.laneletLayer[i], llmap.laneletLayer[j]
        assert j in {ll.id for ll in graph.following(a)}
        # Lanelet2's `follows` holds: the end points are the same point objects.
        assert lanelet2.geometry.follows(a, b)
        assert a.leftBound[len(a.leftBound) - 1].id == b.leftBound[0].id


def test_neighbours_share_one_line_string(converted, av2_vector_map):
    _, llmap, _, _ = converted
    lanes = {s.id: s for s in av2_vector_map.lane_segments}
    same = opposite = 0
    for lane in av2_vector_map.lane_segments:
        if lane.right_neighbor_id in lanes:   # always the same direction in Argoverse 2
            a, b = llmap.laneletLayer[lane.id], llmap.laneletLayer[lane.right_neighbor_id]
            assert lanelet2.geometry.leftOf(a, b) and lanelet2.geometry.rightOf(b, a)
            assert a.rightBound.id == b.leftBound.id
            same += 1
        if lane.left_neighbor_id in lanes and lanes[lane.left_neighbor_id].left_neighbor_id == lane.id:
            a, b = llmap.laneletLayer[lane.id], llmap.laneletLayer[lane.left_neighbor_id]
            assert a.leftBound.id == b.leftBound.id and a.leftBound.inverted() != b.leftBound.inverted()
            opposite += 1
    assert same > 20 and opposite > 10


def test_the_drive_has_a_route_and_the_map_no_validation_error(converted, av2_log):
    report, llmap, rules, graph = converted
    assert report["errors"] == {}
    issues = lanelet2_check.validate(llmap, graph)
    assert [i for i in issues if i.severity == "error"] == []
    # Warnings: Autoware's turn_direction tag, and Argoverse 2's tight kerb curves.
    assert {i.check for i in issues} <= {"mapping.unknown_tags", "mapping.curvature_too_big"}
    route = lanelet2_check.drive_route(llmap, graph, rules, argoverse2.read_trajectory(av2_log))
    assert route == report["drive_route"] and len(route) >= 2
    trajectory = argoverse2.read_trajectory(av2_log)
    for k, lanelet_id in ((0, route[0]), (-1, route[-1])):
        xy = trajectory.translations_m[k, :2]
        assert lanelet2.geometry.inside(llmap.laneletLayer[lanelet_id], lanelet2.core.BasicPoint2d(*xy))
    # Each step of the route is a lanelet2 relation: following, or a lane change.
    for a, b in zip(route, route[1:], strict=False):
        ll = llmap.laneletLayer[a]
        near = {x.id for x in graph.following(ll)} | {x.id for x in graph.lefts(ll)} | {x.id for x in graph.rights(ll)}
        assert b in near


def _lane(lane_id, y_left, y_right, x0=0.0, x1=30.0, left="NONE", right="NONE", **kw):
    x = np.array([x0, (x0 + x1) / 2, x1])
    return LaneSegment(lane_id, np.column_stack([x, np.full(3, y_left), np.zeros(3)]),
                       np.column_stack([x, np.full(3, y_right), np.zeros(3)]), left, right, **kw)


@pytest.mark.parametrize(("mark", "to_right", "to_left"), [
    ("DASHED_WHITE", True, True), ("SOLID_WHITE", False, False), ("DOUBLE_SOLID_WHITE", False, False),
    # Seen along the boundary: dashed on the left (the lane left of it may cross), solid on the right.
    ("DASH_SOLID_WHITE", True, False), ("SOLID_DASH_WHITE", False, True), ("NONE", False, False)])
def test_lane_changes_follow_the_mark_as_lanelet2_reads_it(tmp_path, mark, to_right, to_left):
    vector_map = VectorMap([], [_lane(1, 3.5, 0.0, right=mark), _lane(2, 0.0, -3.5, left=mark)])
    write_converted(vector_map, tmp_path / "m.osm", PIT)
    llmap, _ = lanelet2_check.load(tmp_path / "m.osm", PIT)
    graph = lanelet2_check.routing_graph(llmap)
    a, b = llmap.laneletLayer[1], llmap.laneletLayer[2]
    assert lanelet2.geometry.leftOf(a, b)
    assert (graph.right(a) is not None and graph.right(a).id == 2) == to_right
    assert (graph.left(b) is not None and graph.left(b).id == 1) == to_left
    line = a.rightBound
    assert line.attributes["type"] == ("virtual" if mark == "NONE" else "line_thin")


def test_successors_share_points_and_a_route_runs_through_them(tmp_path):
    # Two lanes, each continued by a successor; the right one's end is 2 cm off (one point).
    lanes = [_lane(1, 3.5, 0.0, right="DASHED_WHITE"), _lane(2, 0.0, -3.5, left="DASHED_WHITE"),
             _lane(3, 3.5, 0.0, 30.0, 60.0, right="SOLID_WHITE"), _lane(4, 0.0, -3.5, 30.02, 60.0, left="SOLID_WHITE")]
    lanes[0] = LaneSegment(**{**lanes[0].__dict__, "successors": (3,)})
    lanes[1] = LaneSegment(**{**lanes[1].__dict__, "successors": (4,)})
    converted = convert_vector_map(VectorMap([], lanes))
    assert converted.counts()["shared_boundaries"] == 2
    write_converted(VectorMap([], lanes), tmp_path / "m.osm", PIT)
    llmap, _ = lanelet2_check.load(tmp_path / "m.osm", PIT)
    graph = lanelet2_check.routing_graph(llmap)
    assert {x.id for x in graph.following(llmap.laneletLayer[2])} == {4}
    # From lane 2 to lane 3: change left while the line is dashed, then follow.
    route = graph.getRoute(llmap.laneletLayer[2], llmap.laneletLayer[3], 0, True)
    assert [ll.id for ll in route.shortestPath()] == [2, 1, 3]
    assert graph.getRoute(llmap.laneletLayer[4], llmap.laneletLayer[3], 0, True) is None
    issues = lanelet2_check.validate(llmap, graph)
    assert [i for i in issues if i.severity == "error"] == []


def test_turn_directions_of_intersection_lanes():
    t = np.linspace(0.0, np.pi / 2, 20)
    left_turn = np.column_stack([10 * np.sin(t), 10 - 10 * np.cos(t)])   # heading east, then north
    assert turn_direction(left_turn) == "left"
    assert turn_direction(left_turn * [1, -1]) == "right"
    assert turn_direction(np.column_stack([np.linspace(0, 20, 5), np.linspace(0, 2, 5)])) == "straight"


def test_crosswalk_bounds_run_the_same_way_left_first():
    e1 = np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
    e2 = np.array([[3.0, 10.0, 0.0], [3.0, 0.0, 0.0]])
    left, right = crosswalk_bounds(e1, e2)
    # Walking north along e1 (x = 0), e2 reversed (x = 3) lies to the right.
    assert np.array_equal(left, e1) and np.array_equal(right, e2[::-1])
    # Walking south along e2 (x = 3), e1 reversed (x = 0) lies to the right.
    left, right = crosswalk_bounds(e2, e1)
    assert np.array_equal(left, e2) and np.array_equal(right, e1[::-1])


def test_a_log_without_map_or_known_city_is_refused(tmp_path, av2_vector_map):
    with pytest.raises(MissingFileError, match="log_map_archive"):
        convert_log(tmp_path, tmp_path / "m.osm")
    argoverse2.write_vector_map(tmp_path, "log", "SIM-7", VectorMap([], [_lane(1, 3.5, 0.0)]))
    with pytest.raises(ConfigError, match="--origin"):
        convert_log(tmp_path, tmp_path / "m.osm")
    report = convert_log(tmp_path, tmp_path / "m.osm", origin=(40.44, -79.99))
    assert report["counts"]["road"] == 1 and report["drive_route"] is None


def test_convert_command(av2_log, tmp_path):
    out = tmp_path / "map.osm"
    result = CliRunner().invoke(cli, ["convert", str(av2_log), "--to", "lanelet2", "--out", str(out), "--json"],
                                obj={})
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["following"] == report["successor_links"] and report["errors"] == {} and out.is_file()
    result = CliRunner().invoke(cli, ["convert", str(tmp_path), "--to", "lanelet2", "--out", str(out)], obj={})
    assert result.exit_code == 1 and "log_map_archive" in result.output and "Traceback" not in result.output


def test_validate_finds_what_lanelet2_validation_finds():
    from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d

    p = [Point3d(i + 1, float(x), float(y), 0.0) for i, (x, y) in enumerate([(0, 0), (10, 0), (0, 3), (10, 3)])]
    twice = LineString3d(10, [p[0], p[1], p[1]], AttributeMap({"type": "line_thin", "subtype": "wavy"}))
    left = LineString3d(11, [p[2], p[3]], AttributeMap({"type": "line_thin", "subtype": "dashed"}))
    llmap = LaneletMap()
    llmap.add(Lanelet(20, left, twice, AttributeMap({"type": "lanelet", "subtype": "road", "one_way": "maybe"})))
    found = {(i.severity, i.check, i.id) for i in lanelet2_check.validate(llmap)}
    assert ("error", "mapping.duplicated_points", 10) in found
    assert {("warning", "mapping.unknown_tag_value", 10), ("warning", "mapping.mandatory_tags", 20),
            ("warning", "mapping.bool_tags", 20)} <= found
    assert not any(i == 11 for _, _, i in found)
