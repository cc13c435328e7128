"""The "detailed" layout: turn pockets, lane drops, bus bays, parking lots, driveways and
slip lanes are in the map archive and in the render, at the same places (known world points of
each feature, projected into a rendered frame, show the colour of what the map holds)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from hdmap.data import open_sequence
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import LaneMark
from hdmap.data.simulate.features import DetailedConfig, generate_detailed_world
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, SimulationConfig, _actor_cuboids, simulate_log
from hdmap.data.simulate.paths import Path2D
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import SIDEWALK_WIDTH_M, VariedConfig, World, generate_varied_world
from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

SEEDS = (0, 1, 2)
CAMERA = AV2_RING_FRONT_CENTER.scaled(0.25)
COLOURS = {"asphalt": (70, 70, 70), "sidewalk": (150, 150, 150), "kerb": (200, 200, 200),
           "terrain": (40, 120, 40), "white": (240, 240, 240), "yellow": (220, 180, 50)}


@pytest.fixture(scope="module")
def worlds() -> dict[int, World]:
    return {s: generate_detailed_world(s) for s in SEEDS}


def _palette() -> Palette:
    c = COLOURS
    return Palette(asphalt=c["asphalt"], sidewalk=c["sidewalk"], kerb=c["kerb"], terrain=c["terrain"],
                   white_paint=c["white"], yellow_paint=c["yellow"], sky_zenith=(70, 120, 200),
                   sky_horizon=(180, 190, 200), sun_direction=(0.0, 0.0, 1.0), ambient=0.5,
                   haze_m=1e9, noise_sigma=0.0)


class _View:
    """A noise-free, building-free render of a world from one pose, with its ground truth."""

    def __init__(self, world: World, pose: SE3, with_actors: bool = False) -> None:
        scene = Scene.from_world(world, np.random.default_rng(0))
        scene.buildings = []  # (a new list: the scene shares the world's)
        scene.__post_init__()
        renderer = Renderer(CAMERA, scene, _palette(), seed=0)
        renderer._texture[:] = 1.0  # flat asphalt: colours stay exact
        cuboids = _actor_cuboids(world, 0.0, pose, 160.0) if with_actors else None
        self.pose, self.image = pose, renderer.render(pose, cuboids).astype(int)
        self.grid = BevGrid()
        self.gt = GroundTruthRasterizer(self.grid, CAMERA, class_set("hdmap"))(pose, world.vector_map(), None)

    def pixel(self, xy: np.ndarray, z_m: float = 0.0) -> np.ndarray:
        ego = self.pose.inverse().transform_points(np.array([[xy[0], xy[1], z_m]]))
        uv, depth = CAMERA.project_ego(ego)
        assert depth[0] > 3.0 and CAMERA.in_image(uv)[0], f"{xy} is not in view"
        u, v = np.round(uv[0]).astype(int)
        return self.image[v, u]

    def colour(self, xy: np.ndarray) -> str | None:
        """The palette colour of the ground pixel showing `xy`, None if none is close."""
        rgb = self.pixel(xy)
        name, dist = min(((n, np.abs(rgb - c).max()) for n, c in COLOURS.items()), key=lambda t: t[1])
        return name if dist < (25 if name == "white" else 8) else None

    def label(self, xy: np.ndarray, layer: str) -> bool:
        """The ground truth at the BEV cell holding `xy`."""
        ego = self.pose.ground_projection().inverse().transform_points(np.array([[xy[0], xy[1], 0.0]]))
        bev = self.grid.ego_SE3_bev(CAMERA).inverse().transform_points(ego)[:, :2]
        r, c = np.round(self.grid.bev_to_cell(bev)[0]).astype(int)
        assert 0 <= r < self.grid.rows and 0 <= c < self.grid.cols, f"{xy} is off the BEV grid"
        return bool(self.gt.masks[self.gt.classes.index(layer)][r, c])


def _point(world: World, road: int, s_m: float, side: int, out_m: float) -> np.ndarray:
    """The point `out_m` from a road's centreline towards `side` (+1: right of its path)."""
    path = world.roads[road].path
    p = path.point_at(s_m)
    h = float(path.heading_at(s_m))
    return p - side * out_m * np.array([-np.sin(h), np.cos(h)])


def _looking_at(world: World, road: int, s_m: float, side: int, target: np.ndarray, back_m: float = 16.0,
                out_m: float | None = None) -> SE3:
    """An ego pose in a lane of `side`, `back_m` before `s_m` (against that side's travel),
    facing `target`."""
    r = world.roads[road]
    out = r.median_m / 2 + r.lane_width_m / 2 if out_m is None else out_m
    xy = _point(world, road, s_m - side * back_m, side, out)
    d = target - xy
    return SE3.from_yaw(float(np.arctan2(d[1], d[0])), [xy[0], xy[1], 0.0])


def _lanes_across(world: World, road: int, s_m: float, side: int) -> int:
    """Lane segments a cut across one side of a road at `s_m` passes through."""
    r = world.roads[road]
    reach = r.half_width_m + r.lane_width_m + 0.5  # one side's lanes, a pocket included
    cut = LineString([_point(world, road, s_m, side, 0.3), _point(world, road, s_m, side, reach)])
    polys = [Polygon(np.vstack([la.left_boundary_m[:, :2], la.right_boundary_m[::-1, :2]])) for la in world.lanes]
    return sum(p.is_valid and p.area > 0.5 and cut.intersects(p) and cut.intersection(p).length > 1.0 for p in polys)


def test_drivable_areas_are_simple_polygons_of_one_network(worlds):
    for world in worlds.values():
        assert all(p.is_valid and not p.interiors and p.area > 1.0 for p in world.drivable)
        assert unary_union(world.drivable).geom_type == "Polygon"
        for la in world.lanes:
            for mark in (la.left_mark_type, la.right_mark_type):
                assert LaneMark.parse(mark) is not None or mark == "NONE"  # slip lanes: kerbs, no paint
            assert la.left_boundary_m.shape == la.right_boundary_m.shape


def test_the_detailed_city_is_the_varied_city_with_features(worlds):
    varied = generate_varied_world(0)
    world = worlds[0]
    assert np.array_equal(world.nodes, varied.nodes)
    assert [(r.start, r.end, r.lanes_per_direction) for r in world.roads] == \
           [(r.start, r.end, r.lanes_per_direction) for r in varied.roads]
    assert len(world.lanes) > len(varied.lanes)


def test_turn_pockets_are_lane_segments_widening_the_road_into_a_junction(worlds):
    pockets = [(w, p) for w in worlds.values() for p in w.features.pockets]
    assert len(pockets) >= 10
    for world, p in pockets:
        road = world.roads[p.road]
        assert road.lanes_per_direction <= 3
        assert 25.0 - 1e-6 <= abs(p.end_s - p.taper_s) <= 50.0 + 1e-6
        taper, full = (next(la for la in world.lanes if la.id == i) for i in p.lane_ids)
        assert taper.right_mark_type == "DASHED_WHITE"
        assert full.right_mark_type == "SOLID_WHITE" and full.left_mark_type == taper.left_mark_type
        width = np.linalg.norm(full.left_boundary_m - full.right_boundary_m, axis=1)
        assert np.allclose(width, p.width_m, atol=0.05)
        assert np.linalg.norm(taper.left_boundary_m[0] - taper.right_boundary_m[0]) < 0.05  # the taper opens
        # The full-width lane ends where the junction begins, a lane more than upstream.
        end = (full.left_boundary_m[-1, :2] + full.right_boundary_m[-1, :2]) / 2
        reach, out = world.node_reach_m(p.node), road.median_m / 2 + p.width_m / 2
        assert abs(np.linalg.norm(end - world.nodes[p.node]) - np.hypot(reach, out)) < 1.0
        mid = (p.full_s + p.end_s) / 2
        before = p.taper_s - p.side * 5.0
        assert _lanes_across(world, p.road, mid, p.side) == _lanes_across(world, p.road, before, p.side) + 1


def test_a_turn_pocket_renders_as_asphalt_beside_its_solid_white_line(worlds):
    world = worlds[1]
    p = max(world.features.pockets, key=lambda q: abs(q.end_s - q.full_s))
    road = world.roads[p.road]
    s = (p.full_s + p.end_s) / 2
    m = road.median_m / 2
    in_pocket = _point(world, p.road, s, p.side, m + p.width_m / 2)
    line = _point(world, p.road, s, p.side, m + p.width_m)
    through = _point(world, p.road, s, p.side, m + 1.5 * p.width_m)
    view = _View(world, _looking_at(world, p.road, s, p.side, in_pocket, out_m=m + 1.5 * p.width_m))
    assert view.colour(in_pocket) == "asphalt" and view.label(in_pocket, "drivable")
    assert view.colour(through) == "asphalt"
    assert view.colour(line) == "white" and view.label(line, "lane_white")


def test_lane_drops_change_the_lanes_per_direction_mid_road(worlds):
    world = generate_detailed_world(3, features=DetailedConfig(lane_drop_fraction=1.0))
    drops = world.features.lane_drops
    assert drops and {d.lanes_after - d.lanes_before for d in drops} <= {-1, 1}
    for d in drops:
        s_wide, s_narrow = (d.s_m[0] - 5.0, d.s_m[1] + 5.0) if d.width[0] == 1.0 else (d.s_m[1] + 5.0, d.s_m[0] - 5.0)
        assert _lanes_across(world, d.road, s_wide, d.side) == _lanes_across(world, d.road, s_narrow, d.side) + 1
    # Render: where the outer lane has ended the kerb has moved in; where it runs, asphalt.
    d = max(drops, key=lambda d: world.roads[d.road].lanes_per_direction)
    road = world.roads[d.road]
    outer = road.median_m / 2 + (road.lanes_per_direction - 0.5) * road.lane_width_m
    # 2 m past the taper: nearer than any driveway or bay may come.
    s_wide, s_narrow = (d.s_m[0] - 2.0, d.s_m[1] + 2.0) if d.width[0] == 1.0 else (d.s_m[1] + 2.0, d.s_m[0] - 2.0)
    for s, expected in ((s_wide, {"asphalt"}), (s_narrow, {"kerb", "sidewalk"})):
        target = _point(world, d.road, s, d.side, outer)
        view = _View(world, _looking_at(world, d.road, s, d.side, target))
        assert view.colour(target) in expected
        assert view.label(target, "drivable") == (expected == {"asphalt"})
    marks = [la.right_mark_type for la in world.lanes]
    assert "SOLID_WHITE" in marks and "DASHED_WHITE" in marks


def test_driveways_cross_the_sidewalk_as_drivable_ground_without_a_kerb(worlds):
    ways = [(w, d) for w in worlds.values() for d in w.features.driveways]
    assert len(ways) >= 20
    assert all(3.0 <= d.width_m <= 6.0 for _, d in ways)
    world = worlds[0]
    union = unary_union(world.drivable)
    walks = unary_union(world.sidewalk)
    dropped = {(d.road, d.side) for d in world.features.lane_drops}
    plain = []  # driveways from a kerb at the road's full half width, plain sidewalk beside them
    for way in world.features.driveways:
        assert union.contains(way.polygon.buffer(-0.05))
        kerb = world.roads[way.road].half_width_m
        on_walk = _point(world, way.road, way.s_m, way.side, kerb + SIDEWALK_WIDTH_M / 2)
        beside = _point(world, way.road, way.s_m + way.width_m / 2 + 1.5, way.side, kerb + SIDEWALK_WIDTH_M / 2)
        if (way.road, way.side) in dropped:
            continue
        # It runs from the carriageway across the sidewalk and on.
        for out in (kerb - 0.3, kerb + SIDEWALK_WIDTH_M / 2, kerb + SIDEWALK_WIDTH_M + 0.5):
            assert way.polygon.contains(Point(_point(world, way.road, way.s_m, way.side, out)))
        assert walks.contains(Point(on_walk))
        if walks.contains(Point(beside)) and not union.contains(Point(beside)):
            plain.append((way, kerb, on_walk, beside))
    assert len(plain) >= 5
    way, kerb, on_walk, beside = plain[0]
    at_kerb = _point(world, way.road, way.s_m, way.side, kerb + 0.1)
    view = _View(world, _looking_at(world, way.road, way.s_m, way.side, on_walk, back_m=18.0))
    assert view.colour(on_walk) == "asphalt" and view.label(on_walk, "drivable")
    assert view.colour(at_kerb) == "asphalt"  # a kerb cut
    assert view.colour(beside) == "sidewalk" and not view.label(beside, "drivable")


def test_parking_lots_are_drivable_rectangles_with_cars_in_rows(worlds):
    lots = [(w, lot) for w in worlds.values() for lot in w.features.parking_lots]
    assert len(lots) >= 3
    for world, lot in lots:
        union = unary_union(world.drivable)
        box = lot.polygon.minimum_rotated_rectangle
        sides = np.linalg.norm(np.diff(np.asarray(box.exterior.coords)[:3], axis=0), axis=1)
        assert 20.0 - 1e-6 <= sides.min() and sides.max() <= 60.0 + 1e-6
        assert union.contains(lot.polygon.buffer(-0.05)) and lot.driveway.polygon.intersects(lot.polygon)
        cars = [a for a in world.actors if a.track_id in lot.actors]
        assert cars and len(cars) == len(lot.actors)
        assert all(lot.polygon.contains(Point(a.pose_at(0.0)[0])) for a in cars)
    # Render, from the road looking up the driveway: the lot's entrance aisle is asphalt,
    # and a parked car stands in the lot.
    world, lot = max(lots, key=lambda t: len(t[1].actors))
    assert len(lot.actors) >= 5
    way = lot.driveway
    road = world.roads[way.road]
    entrance = np.asarray(lot.polygon.intersection(way.polygon).centroid.coords[0])
    aisle = _point(world, way.road, way.s_m, way.side, np.linalg.norm(entrance - road.path.point_at(way.s_m)) + 3.0)
    start = _point(world, way.road, way.s_m, way.side, road.median_m / 2 + road.lane_width_m / 2)
    d = aisle - start
    pose = SE3.from_yaw(float(np.arctan2(d[1], d[0])), [start[0], start[1], 0.0])
    bare, full = _View(world, pose), _View(world, pose, with_actors=True)
    assert bare.colour(aisle) == "asphalt" and bare.label(aisle, "drivable")

    def off_axis(a) -> float:
        v = a.pose_at(0.0)[0] - start
        return abs(float(np.angle(np.exp(1j * (np.arctan2(v[1], v[0]) - pose.yaw_rad)))))

    car = min((a for a in world.actors if a.track_id in lot.actors), key=off_axis)
    assert off_axis(car) < np.radians(15)
    xy = car.pose_at(0.0)[0]
    assert bare.colour(xy) == "asphalt"
    assert np.abs(full.pixel(xy, car.size_m[2] * 0.45) - bare.pixel(xy, car.size_m[2] * 0.45)).max() > 20


def test_bus_stops_set_the_kerb_back_into_a_bay(worlds):
    stops = [(w, b) for w in worlds.values() for b in w.features.bus_stops]
    assert len(stops) >= 2 and any(b.bus for _, b in stops)
    for world, stop in stops:
        road = world.roads[stop.road]
        union = unary_union(world.drivable)
        edge = road.median_m / 2 + road.lanes_per_direction * road.lane_width_m
        mid = (stop.s_m[1] + stop.s_m[2]) / 2
        assert 20.0 <= stop.s_m[2] - stop.s_m[1] <= 30.0 and stop.depth_m == pytest.approx(3.0)
        bay = _point(world, stop.road, mid, stop.side, edge + stop.depth_m / 2)
        assert union.contains(Point(bay))
        if stop.bus:
            bus = next(a for a in world.actors if a.track_id == stop.bus)
            assert bus.category == "BUS" and np.linalg.norm(bus.pose_at(0.0)[0] - bay) < 0.5
    # Render: the middle of the bay is asphalt; 3 m before its taper (nearer than any
    # driveway may come) the same offset from the centreline is kerb or sidewalk.
    world, stop = stops[0]
    road = world.roads[stop.road]
    edge = road.median_m / 2 + road.lanes_per_direction * road.lane_width_m
    mid = (stop.s_m[1] + stop.s_m[2]) / 2
    bay = _point(world, stop.road, mid, stop.side, edge + stop.depth_m / 2)
    before = (stop.s_m[0] if stop.side == 1 else stop.s_m[3]) - stop.side * 3.0
    outside = _point(world, stop.road, before, stop.side, edge + stop.depth_m / 2)
    for s, target, expected in ((mid, bay, {"asphalt"}), (before, outside, {"kerb", "sidewalk"})):
        view = _View(world, _looking_at(world, stop.road, s, stop.side, target, back_m=20.0))
        assert view.colour(target) in expected
        assert view.label(target, "drivable") == (expected == {"asphalt"})


def test_slip_lanes_bypass_a_junction_corner_around_a_kerbed_island(worlds):
    slips = [(w, sl) for w in worlds.values() for sl in w.features.slip_lanes]
    assert len(slips) >= 2
    for world, slip in slips:
        union = unary_union(world.drivable)
        lane = next(la for la in world.lanes if la.id == slip.lane_id)
        half = len(lane.left_boundary_m) // 2
        assert slip.polygon.contains(Point((lane.left_boundary_m[half, :2] + lane.right_boundary_m[half, :2]) / 2))
        a, b = (world.roads[i] for i in slip.roads)
        assert slip.node in (a.start, a.end) and slip.node in (b.start, b.end)
        # The island is a hole of the drivable area, drawn as sidewalk.
        inside = slip.island.representative_point()
        assert not union.contains(inside) and any(Polygon(r).contains(inside) for r in union.interiors)
        assert any(p is slip.island for p in world.sidewalk)
    # Render from the slip lane's first third: its middle is asphalt, the island is not.
    world, slip = slips[0]
    centre = Path2D(slip.centre)
    start, lane_mid = centre.point_at(0.3 * centre.length_m), centre.point_at(0.6 * centre.length_m)
    island = np.asarray(slip.island.representative_point().coords[0])
    for target, expected in ((lane_mid, {"asphalt"}), (island, {"kerb", "sidewalk"})):
        v = target - start
        view = _View(world, SE3.from_yaw(float(np.arctan2(v[1], v[0])), [start[0], start[1], 0.0]))
        assert view.colour(target) in expected
        assert view.label(target, "drivable") == (expected == {"asphalt"})


def test_detailed_worlds_are_deterministic_per_seed(worlds):
    again = generate_detailed_world(1)
    first = worlds[1]
    assert all(a.equals(b) for a, b in zip(again.drivable, first.drivable, strict=True))
    assert len(again.lanes) == len(first.lanes)
    assert all(np.array_equal(a.left_boundary_m, b.left_boundary_m)
               for a, b in zip(again.lanes, first.lanes, strict=True))
    assert [a.track_id for a in again.actors] == [a.track_id for a in first.actors]
    assert all(np.array_equal(a.pose_at(0.0)[0], b.pose_at(0.0)[0])
               for a, b in zip(again.actors, first.actors, strict=True))
    assert len(again.buildings) == len(first.buildings)


def test_a_detailed_log_reads_back_with_its_features_in_the_map(tmp_path):
    out = tmp_path / "detailed"
    simulate_log(out, SimulationConfig(seed=5, layout="detailed", frames=2, camera_scale=0.05, traffic=2),
                 preview=False)
    seq = open_sequence(out)
    settings = json.loads((out / "simulation.json").read_text())["simulator"]
    assert settings["layout"] == "detailed" and "detailed" in settings
    world_seed = int(np.random.default_rng(5).integers(2**31))
    world = generate_detailed_world(world_seed, city="SIM-5")
    assert len(seq.vector_map.drivable_areas) == len(world.drivable)
    assert len(seq.vector_map.lane_segments) == len(world.lanes)


def test_bad_detailed_settings_are_refused():
    with pytest.raises(ConfigError, match="pocket_m"):
        DetailedConfig(pocket_m=(50.0, 25.0))
    with pytest.raises(ConfigError, match="pocket_fraction"):
        DetailedConfig(pocket_fraction=1.5)
    with pytest.raises(ConfigError, match="layout"):
        SimulationConfig(layout="detailled")


def test_an_unmarked_street_has_no_paint_in_the_map_nor_in_the_render():
    """The same road of one seed, painted ("full") and unmarked ("none"): its centre line,
    the line between its lanes and its edge line are paint in the render and in the
    ground truth in the one, asphalt and no line in the other."""
    painted = generate_detailed_world(1, VariedConfig(unmarked_fraction=0.0, edge_line_fraction=1.0))
    bare = generate_detailed_world(1, VariedConfig(unmarked_fraction=1.0, edge_line_fraction=0.0))
    taken = {q.road for q in bare.features.pockets} | {d.road for d in bare.features.lane_drops} | \
        {b.road for b in bare.features.bus_stops}
    i = max((k for k, r in enumerate(bare.roads) if r.markings == "none" and r.lanes_per_direction >= 2
             and not r.parking and k not in taken), key=lambda k: bare.roads[k].path.length_m)
    road = bare.roads[i]
    assert painted.roads[i].markings == "full"
    s = road.path.length_m / 2
    # The centre line (a double yellow here), the line between the lanes (dashed) and the
    # edge line; points across and along each, as a double line has asphalt between its
    # stripes and a dashed one between its dashes.
    lines = {"yellow": 0.0, "white": road.lane_width_m, "edge": road.lanes_per_direction * road.lane_width_m}
    target = _point(bare, i, s + 6.0, 1, lines["edge"] / 2)
    for world, marked in ((painted, True), (bare, False)):
        view = _View(world, _looking_at(world, i, s, 1, target, back_m=20.0, out_m=lines["edge"] / 2))
        for name, out in lines.items():
            colour = "white" if name == "edge" else name
            across = [_point(world, i, s + ds, 1, out + d) for ds in range(12) for d in (-0.15, -0.08, 0.0, 0.08, 0.15)]
            colours = {view.colour(xy) for xy in across}
            labels = {view.label(xy, f"lane_{colour}") for xy in across}
            if marked:
                assert colour in colours and True in labels, (name, colours)
            else:   # (the edge line's outer points are on the kerb)
                assert colour not in colours and labels == {False}, (name, colours)
                assert name == "edge" or colours == {"asphalt"}, (name, colours)


def test_a_solid_lane_line_is_unbroken_paint_in_the_map_and_in_the_render():
    """The same road of one seed with its lane lines dashed and solid (`Road.lane_lines`):
    along 12 m of the line between its two lanes, the dashed one shows asphalt in its gaps,
    in the render and in the ground truth, the solid one paint all along."""
    cfg = dict(unmarked_fraction=0.0, edge_line_fraction=1.0)
    dashed = generate_detailed_world(1, VariedConfig(**cfg, solid_lane_line_fraction=0.0))
    solid = generate_detailed_world(1, VariedConfig(**cfg, solid_lane_line_fraction=1.0))
    taken = {q.road for q in solid.features.pockets} | {d.road for d in solid.features.lane_drops} | \
        {b.road for b in solid.features.bus_stops}
    i = max((k for k, r in enumerate(solid.roads) if r.lanes_per_direction >= 2 and r.median == "none"
             and not r.parking and k not in taken), key=lambda k: solid.roads[k].path.length_m)
    road = solid.roads[i]
    assert (solid.roads[i].lane_lines, dashed.roads[i].lane_lines) == ("solid", "dashed")
    s, line = road.path.length_m / 2, road.lane_width_m
    target = _point(solid, i, s + 6.0, 1, line)
    for world, unbroken in ((solid, True), (dashed, False)):
        view = _View(world, _looking_at(world, i, s, 1, target, back_m=20.0, out_m=line))
        along = [_point(world, i, s + ds, 1, line) for ds in np.arange(0.0, 12.0, 0.5)]
        colours = [view.colour(xy) for xy in along]
        labels = [view.label(xy, "lane_white") for xy in along]
        if unbroken:
            assert set(colours) == {"white"} and all(labels), colours
        else:
            assert "asphalt" in colours and "white" in colours and not all(labels), colours


def test_a_solid_centre_line_is_one_unbroken_yellow_line_in_the_map_and_in_the_render():
    """The same one-lane road of one seed with its yellow centre line dashed and solid
    (`Road.centre_line`): along 12 m of the centreline the dashed one shows asphalt in its
    gaps, in the render and in the ground truth, the solid one yellow paint all along; and
    the map archive holds it as one SOLID_YELLOW line, not a double one."""
    cfg = dict(unmarked_fraction=0.0, edge_line_fraction=1.0)
    dashed = generate_detailed_world(1, VariedConfig(**cfg, solid_centre_line_fraction=0.0))
    solid = generate_detailed_world(1, VariedConfig(**cfg, solid_centre_line_fraction=1.0))
    taken = {b.road for b in solid.features.bus_stops} | {d.road for d in solid.features.lane_drops}
    i = max((k for k, r in enumerate(solid.roads) if r.lanes_per_direction == 1 and r.median == "none"
             and not r.parking and k not in taken), key=lambda k: solid.roads[k].path.length_m)
    road = solid.roads[i]
    assert (solid.roads[i].centre_line, dashed.roads[i].centre_line) == ("solid", "dashed")
    marks = lambda w: {m for la in w.lanes for m in (la.left_mark_type, la.right_mark_type)}  # noqa: E731
    assert "DASHED_YELLOW" in marks(dashed) and "DASHED_YELLOW" not in marks(solid)
    s = road.path.length_m / 2
    target = _point(solid, i, s + 6.0, 1, 0.0)
    for world, unbroken in ((solid, True), (dashed, False)):
        view = _View(world, _looking_at(world, i, s, 1, target, back_m=20.0, out_m=road.lane_width_m / 2))
        along = [_point(world, i, s + ds, 1, 0.0) for ds in np.arange(0.0, 12.0, 0.5)]
        colours = [view.colour(xy) for xy in along]
        labels = [view.label(xy, "lane_yellow") for xy in along]
        if unbroken:
            assert set(colours) == {"yellow"} and all(labels), colours
            beside = [_point(world, i, s + ds, 1, 0.3) for ds in np.arange(0.0, 12.0, 0.5)]
            assert "yellow" not in {view.colour(xy) for xy in beside}          # one stripe, not two
        else:
            assert "asphalt" in colours and "yellow" in colours and not all(labels), colours
