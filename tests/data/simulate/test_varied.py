"""The "varied" layout: junctions at any angle, medians, 1-4 lanes, flared corners, camera
jitter; its map archive and its render agree; the default "grid" layout is unchanged."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.feather as feather
import pytest
import shapely
from scipy.spatial.transform import Rotation
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from hdmap.config import from_dict, read_toml
from hdmap.data import open_sequence
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import LaneMark
from hdmap.data.simulate.log import (
    AV2_RING_FRONT_CENTER,
    CAMERA_FOCAL_SCALE,
    CAMERA_HEIGHT_M,
    CAMERA_PITCH_DEG,
    CAMERA_ROLL_DEG,
    SimulationConfig,
    jittered_camera,
    simulate_log,
)
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import PARKING_WIDTH_M, VariedConfig, World, generate_varied_world
from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

SEEDS = (0, 1, 2)
CAMERA = AV2_RING_FRONT_CENTER.scaled(0.25)
ASPHALT, TERRAIN = (70, 70, 70), (40, 120, 40)
NOT_ROAD = (TERRAIN, (150, 150, 150), (200, 200, 200))  # terrain, sidewalk, kerb


@pytest.fixture(scope="module")
def worlds() -> dict[int, World]:
    return {s: generate_varied_world(s) for s in SEEDS}


def _arm_headings(world: World, node: int) -> np.ndarray:
    out = []
    for r in world.roads:
        if node in (r.start, r.end):
            p = r.path if r.start == node else r.path.reversed()
            d = p.point_at(8.0) - p.points[0]
            out.append(np.arctan2(d[1], d[0]))
    return np.sort(out)


def test_drivable_areas_are_valid_simple_polygons_forming_one_network(worlds):
    for world in worlds.values():
        assert all(p.is_valid and not p.interiors and p.area > 1.0 for p in world.drivable)
        union = unary_union(world.drivable)
        assert union.is_valid and union.geom_type == "Polygon"  # one connected network
        # The map archive stores each area as its plain boundary ring.
        areas = world.vector_map().drivable_areas
        assert len(areas) == len(world.drivable) and all(a.shape[1] == 3 for a in areas)


def test_raised_medians_are_gaps_enclosed_by_the_drivable_area(worlds):
    enclosed = 0
    for world in worlds.values():
        union = unary_union(world.drivable)
        holes = [Polygon(r) for r in union.interiors]
        assert world.medians
        for median in world.medians:
            inner = median.buffer(-0.2)
            assert not inner.is_empty and not union.intersects(inner)
            enclosed += any(h.contains(inner) for h in holes)
    assert enclosed >= 3


def test_junctions_have_3_to_5_arms_at_angles_off_the_grid(worlds):
    degrees, off_grid, angles = set(), 0, 0
    for world in worlds.values():
        for k in range(len(world.nodes)):
            h = _arm_headings(world, k)
            degrees.add(len(h))
            if len(h) < 3:
                continue
            gaps = np.degrees(np.diff(np.concatenate([h, h[:1] + 2 * np.pi])))
            assert gaps.min() > 0.8 * VariedConfig().min_arm_angle_deg
            off = np.abs((gaps + 45) % 90 - 45)  # distance to the nearest multiple of 90
            off_grid += int((off > 10).sum())
            angles += len(gaps)
    assert {3, 4, 5} <= degrees and min(degrees) >= 2
    assert off_grid > 0.4 * angles


def test_roads_span_1_to_4_lanes_of_varied_widths_and_corners_their_kerb_radii(worlds):
    roads = [r for w in worlds.values() for r in w.roads]
    assert {r.lanes_per_direction for r in roads} == {1, 2, 3, 4}
    widths = np.array([r.lane_width_m for r in roads])
    assert widths.min() >= 2.7 and widths.max() <= 3.9 and np.ptp(widths) > 0.8
    assert {r.median for r in roads} == {"none", "raised", "painted"}
    assert all(r.lanes_per_direction >= 2 for r in roads if r.median != "none")
    radii = np.concatenate([w.kerb_radius_m for w in worlds.values()])
    assert radii.min() >= 3.0 - 1e-9 and radii.max() <= 15.0 and np.ptp(radii) > 6.0


def test_lane_segments_match_the_roads_and_their_marks_paint(worlds):
    world = worlds[0]
    for lane in world.lanes:
        for mark in (lane.left_mark_type, lane.right_mark_type):
            assert LaneMark.parse(mark) is not None or mark == "NONE"   # unmarked streets
        width = np.linalg.norm(lane.left_boundary_m[:, :2] - lane.right_boundary_m[:, :2], axis=1)
        # (a kerb lane without an edge line takes in the parking strip, as in Argoverse 2)
        assert 2.6 < np.median(width) < (4.0 if lane.right_mark_type != "NONE" else 4.0 + PARKING_WIDTH_M)
    # A divided road: yellow lines along both edges of the median, `median_m` apart.
    road = next(r for r in world.roads if r.median != "none")
    centre = Point(road.path.point_at(road.path.length_m / 2))
    near = [la for la in world.lanes if la.left_mark_type == "SOLID_YELLOW"
            and LineString(la.left_boundary_m[:, :2]).distance(centre) < road.median_m / 2 + 0.3]
    assert len(near) == 2
    for la in near:
        assert LineString(la.left_boundary_m[:, :2]).distance(centre) == pytest.approx(road.median_m / 2, abs=0.1)


def test_varied_worlds_are_deterministic_per_seed(worlds):
    again = generate_varied_world(1)
    assert np.array_equal(again.nodes, worlds[1].nodes)
    assert all(a.equals(b) for a, b in zip(again.drivable, worlds[1].drivable, strict=True))
    assert not np.array_equal(worlds[0].nodes[:3], worlds[1].nodes[:3])


def _test_palette() -> Palette:
    return Palette(asphalt=ASPHALT, sidewalk=(150, 150, 150), kerb=(200, 200, 200), terrain=TERRAIN,
                   white_paint=(240, 240, 240), yellow_paint=(220, 180, 50), sky_zenith=(70, 120, 200),
                   sky_horizon=(180, 190, 200), sun_direction=(0.0, 0.0, 1.0), ambient=0.5,
                   haze_m=1e9, noise_sigma=0.0)


def _pose_in_lane(world: World, road_index: int, s_m: float, forward: bool = True) -> SE3:
    road = world.roads[road_index]
    path = road.path if forward else road.path.reversed()
    lane = path.offset(-road.driving_offset_m)
    xy = lane.point_at(s_m)
    return SE3.from_yaw(float(lane.heading_at(s_m)), [xy[0], xy[1], 0.0])


def _agreement(world: World, pose: SE3) -> tuple[dict[bool, float], int]:
    """Share of road (True) and not-road (False) pixels whose ground point lands on a
    ground-truth cell of the same kind, and the count of pixels on raised medians. Pixels
    within 0.4 m of a drivable edge are left out: far away one pixel covers several cells."""
    scene = Scene.from_world(world, np.random.default_rng(0))
    scene.buildings.clear()
    scene.__post_init__()
    renderer = Renderer(CAMERA, scene, _test_palette(), seed=0)
    renderer._texture[:] = 1.0  # flat asphalt: colours stay exact
    image = renderer.render(pose, None).astype(int)
    grid = BevGrid()
    gt = GroundTruthRasterizer(grid, CAMERA, class_set("default"))(pose, world.vector_map(), None)
    road = np.abs(image - ASPHALT).max(axis=2) < 8
    other = np.any([np.abs(image - c).max(axis=2) < 8 for c in NOT_ROAD], axis=0)
    # One pixel in from each colour's edge: antialiased paint edges can take any grey.
    road, other = (cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) for m in (road, other))
    medians = unary_union(world.medians)
    edges = unary_union(world.drivable).boundary
    shares, on_median = {}, 0
    for mask, expected in ((road, True), (other, False)):
        v, u = np.nonzero(mask)
        ego = CAMERA.unproject_to_ground(np.column_stack([u, v]).astype(float))
        bev = grid.ego_SE3_bev(CAMERA).inverse().transform_points(ego)[:, :2]
        rc = np.round(grid.bev_to_cell(bev)).astype(int)
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < grid.rows) & (rc[:, 1] >= 0) & (rc[:, 1] < grid.cols)
        city_all = pose.transform_points(np.nan_to_num(ego))[:, :2]
        inside &= shapely.distance(shapely.points(city_all), edges) > 0.4
        assert inside.sum() > 300
        shares[expected] = float((gt.masks[0][rc[inside, 0], rc[inside, 1]] == expected).mean())
        city = city_all[inside]
        hits = sum(medians.contains(Point(p)) for p in city[::7])
        if expected:
            assert hits == 0  # no asphalt drawn on a raised median
        else:
            on_median = hits
    return shares, on_median


def test_render_agrees_with_the_map_beside_a_raised_median(worlds):
    world = worlds[0]
    i = max((k for k, r in enumerate(world.roads) if r.median == "raised"),
            key=lambda k: world.roads[k].path.length_m)
    s = world.node_reach_m(world.roads[i].start) + 5.0
    shares, on_median = _agreement(world, _pose_in_lane(world, i, s))
    assert shares[True] > 0.99 and shares[False] > 0.99
    assert on_median > 20  # the median is in view, drawn as kerb and sidewalk


def test_render_agrees_with_the_map_entering_a_flared_junction(worlds):
    world = worlds[1]
    node = next(k for k in range(len(world.nodes)) if len(world.incident_roads(k)) >= 4)
    i = world.incident_roads(node)[0]
    road = world.roads[i]
    forward = road.end == node
    s = road.path.length_m - world.node_reach_m(node) - 8.0
    shares, _ = _agreement(world, _pose_in_lane(world, i, s, forward))
    assert shares[True] > 0.99 and shares[False] > 0.99


def _pitch_roll_deg(camera) -> tuple[float, float, float]:
    r = camera.ego_SE3_cam.rotation
    body = np.column_stack([r[:, 2], -r[:, 0], -r[:, 1]])  # forward, left, up of the camera
    yaw, pitch, roll = Rotation.from_matrix(body).as_euler("ZYX", degrees=True)
    return yaw, pitch, roll


def test_camera_jitter_stays_in_range_and_is_deterministic():
    base_yaw, base_pitch, base_roll = _pitch_roll_deg(AV2_RING_FRONT_CENTER)
    heights, pitches = [], []
    for seed in range(30):
        cam = jittered_camera(AV2_RING_FRONT_CENTER, np.random.default_rng([seed, 0, 1]))
        again = jittered_camera(AV2_RING_FRONT_CENTER, np.random.default_rng([seed, 0, 1]))
        assert np.array_equal(cam.ego_SE3_cam.as_matrix(), again.ego_SE3_cam.as_matrix())
        assert cam.fx_px == again.fx_px
        h = cam.ego_SE3_cam.translation[2]
        _, pitch, roll = _pitch_roll_deg(cam)
        assert CAMERA_HEIGHT_M[0] <= h <= CAMERA_HEIGHT_M[1]
        assert abs(pitch - base_pitch) <= CAMERA_PITCH_DEG + 0.1
        assert abs(roll - base_roll) <= CAMERA_ROLL_DEG + 0.1
        ratio = cam.fx_px / AV2_RING_FRONT_CENTER.fx_px
        assert CAMERA_FOCAL_SCALE[0] <= ratio <= CAMERA_FOCAL_SCALE[1] and cam.fy_px == pytest.approx(cam.fx_px)
        heights.append(h)
        pitches.append(pitch)
    assert np.ptp(heights) > 0.1 and np.ptp(pitches) > 2.0


SMALL = dict(frames=3, camera_scale=0.05, traffic=2)


def test_a_varied_log_reads_back_with_its_camera_and_road_under_the_ego(tmp_path):
    out = tmp_path / "varied"
    simulate_log(out, SimulationConfig(seed=5, layout="varied", **SMALL), preview=False)
    seq = open_sequence(out)
    expected = jittered_camera(AV2_RING_FRONT_CENTER, np.random.default_rng([5, 0, 1])).scaled(0.05)
    assert seq.camera.fx_px == pytest.approx(expected.fx_px)
    assert np.allclose(seq.camera.ego_SE3_cam.as_matrix(), expected.ego_SE3_cam.as_matrix(), atol=1e-6)
    frame = seq.frame(0)
    labels = GroundTruthRasterizer(BevGrid(), seq.camera, class_set("default"))(
        frame.city_SE3_ego, seq.vector_map, None)
    assert labels.masks[0][-20:, 124:132].all()  # the ego drives in its lane
    assert json.loads((out / "simulation.json").read_text())["simulator"]["layout"] == "varied"


def _without_lane_graph(document: dict) -> dict:
    """A map archive as the simulator wrote it before its lanes had a graph
    (`hdmap.data.simulate.topology`): no junction lanes, successors or neighbours. Other
    documents as they are."""
    if "lane_segments" not in document:
        return document
    lanes = {k: {**s, "successors": [], "predecessors": [], "left_neighbor_id": None, "right_neighbor_id": None}
             for k, s in document["lane_segments"].items() if not s["is_intersection"]}
    return {**document, "lane_segments": lanes}


def _content(root: Path) -> tuple[str, dict[str, np.ndarray]]:
    """What a log holds, apart from how the installed libraries encode it: a digest of the
    file names, every table's values (feather), every JSON document and any other file's
    bytes; and the camera images, decoded. OpenCV's JPEG codec and drawing change pixels by
    a few levels between its versions (4.14 -> 5.1 on these logs: mean 0.27, at most 9), and
    pyarrow may lay out a table's bytes anew, so the bytes are no fingerprint across them."""
    h = hashlib.sha256()
    images = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        name = str(p.relative_to(root))
        h.update(name.encode())
        if p.suffix == ".feather":
            table = feather.read_table(p)
            for column in table.column_names:
                h.update(column.encode() + repr(table[column].to_pylist()).encode())
        elif p.suffix == ".json":
            h.update(json.dumps(_without_lane_graph(json.loads(p.read_text())), sort_keys=True).encode())
        elif p.suffix == ".jpg":
            images[name] = cv2.imread(str(p), cv2.IMREAD_COLOR)
        else:
            h.update(p.read_bytes())
    return h.hexdigest(), images


# These small grid logs as the simulator wrote them before the varied layout (the tables,
# map and settings; and their images, `GRID_IMAGES`, decoded, as OpenCV 5.1 wrote them).
# The lane graph added since is left out of the map (`_without_lane_graph`): its lanes are
# the same, their paint too.
GRID_CONTENT = {0: "f2040011e4b4569572f42bd4de2f052ef4ef471c599e25969525a58afb2b25ad",
                1: "e3cd1fc77bfa45c37b73d1c866036238ece5a53e1d8a7971b1475575cfb0f2f9"}
GRID_IMAGES = Path(__file__).parent / "grid_log3_images.npz"


@pytest.mark.parametrize("drive", [0, 1])
def test_the_default_grid_layout_writes_what_it_always_wrote(tmp_path, drive):
    out = tmp_path / f"log3_{drive}"
    simulate_log(out, SimulationConfig(seed=3, drive=drive, **SMALL), preview=False)
    digest, images = _content(out)
    assert digest == GRID_CONTENT[drive]
    with np.load(GRID_IMAGES) as reference:
        names = sorted(images)
        expected = reference[f"drive{drive}"]
        assert len(names) == len(expected) == 3
        for name, want in zip(names, expected, strict=True):
            off = np.abs(images[name].astype(np.int16) - want.astype(np.int16))
            # A codec's rounding moves a few levels here and there; a moved car, kerb or
            # line moves tens of levels over a patch of the image.
            assert off.mean() < 1.0 and (off > 16).mean() < 1e-3, name


def test_an_unknown_layout_or_bad_varied_setting_is_refused():
    with pytest.raises(ConfigError, match="layout"):
        SimulationConfig(layout="radial")
    with pytest.raises(ConfigError, match="lane_width_m"):
        VariedConfig(lane_width_m=(3.9, 2.7))
    with pytest.raises(ConfigError, match="lanes_weights"):
        VariedConfig(lanes_weights=(1.0, 1.0))


def test_road_markings_follow_their_fractions_and_leave_the_geometry_alone(worlds):
    roads = [r for w in worlds.values() for r in w.roads]
    assert {r.markings for r in roads} == {"full", "no_edge", "none"}
    assert all(r.markings != "none" for r in roads if r.median != "none")   # medians keep their yellow lines
    bare = generate_varied_world(0, VariedConfig(unmarked_fraction=1.0, edge_line_fraction=0.0,
                                                 solid_lane_line_fraction=0.0))
    painted = generate_varied_world(0, VariedConfig(unmarked_fraction=0.0, edge_line_fraction=1.0))
    for other in (bare, painted):                                   # markings have a stream of their own
        assert all(a.equals(b) for a, b in zip(other.drivable, worlds[0].drivable, strict=True))
    assert {r.markings for r in bare.roads} == {"none", "no_edge"} and {r.markings for r in painted.roads} == {"full"}
    bare_marks = {m for la in bare.lanes for m in (la.left_mark_type, la.right_mark_type)}
    assert "SOLID_WHITE" not in bare_marks and "DASHED_YELLOW" not in bare_marks   # no edge line, no undivided centre
    assert "SOLID_YELLOW" in bare_marks                                # divided roads keep their median lines
    painted_marks = {m for la in painted.lanes if not la.is_intersection
                     for m in (la.left_mark_type, la.right_mark_type)}
    assert "NONE" not in painted_marks   # (junction lanes are unpainted, as Argoverse 2's)
    with pytest.raises(ConfigError, match="unmarked_fraction"):
        VariedConfig(unmarked_fraction=1.5)


def test_solid_lane_lines_follow_their_fraction_on_multi_lane_roads_alone(worlds):
    dashed = generate_varied_world(0, VariedConfig(solid_lane_line_fraction=0.0))
    solid = generate_varied_world(0, VariedConfig(solid_lane_line_fraction=1.0))
    default = worlds[0]
    for other in (dashed, solid):      # a stream of its own: geometry and the other markings stay
        assert all(a.equals(b) for a, b in zip(other.drivable, default.drivable, strict=True))
        assert [r.markings for r in other.roads] == [r.markings for r in default.roads]
    multi = [k for k, r in enumerate(default.roads) if r.lanes_per_direction >= 2]
    assert multi and all(r.lane_lines == "dashed" for r in dashed.roads)
    assert [k for k, r in enumerate(solid.roads) if r.lane_lines == "solid"] == multi
    assert {default.roads[k].lane_lines for k in multi} == {"dashed", "solid"}        # 0.5 by default
    marks = lambda w: {m for la in w.lanes for m in (la.left_mark_type, la.right_mark_type)}  # noqa: E731
    assert "DASHED_WHITE" in marks(dashed) and "DASHED_WHITE" not in marks(solid)   # varied worlds have no pockets
    # The map archive carries them: a boundary two lanes of one direction share is solid white.
    shared = [(a, b) for a in solid.lanes for b in solid.lanes
              if a.right_boundary_m.shape == b.left_boundary_m.shape
              and np.allclose(a.right_boundary_m, b.left_boundary_m)]
    assert shared and all(a.right_mark_type in ("SOLID_WHITE", "NONE") for a, _ in shared)
    assert any(a.right_mark_type == "SOLID_WHITE" for a, _ in shared)
    with pytest.raises(ConfigError, match="solid_lane_line_fraction"):
        VariedConfig(solid_lane_line_fraction=-0.1)


def _simulation_config(name: str) -> SimulationConfig:
    """The `SimulationConfig` of configs/NAME.toml."""
    path = Path(__file__).resolve().parents[3] / "configs" / f"{name}.toml"
    return from_dict(SimulationConfig, read_toml(path), str(path))


def _opposing_marks(world: World) -> list[str]:
    """The mark type of each boundary two opposing lanes share (one lane's left boundary is
    the other's, reversed)."""
    return [a.left_mark_type for a in world.lanes for b in world.lanes if a is not b
            and a.left_boundary_m.shape == b.left_boundary_m.shape
            and np.allclose(a.left_boundary_m, b.left_boundary_m[::-1])]


def test_the_stage9_config_makes_the_worlds_of_before_solid_lane_lines(worlds):
    """configs/training/simulation_stage9.toml (docs/training.md's stage 9) keeps every lane line dashed and
    the rest of today's markings."""
    config = _simulation_config("training/simulation_stage9")
    world = generate_varied_world(0, config.varied)
    assert {r.lane_lines for r in world.roads} == {"dashed"}
    assert [r.markings for r in world.roads] == [r.markings for r in worlds[0].roads]
    assert config.varied == VariedConfig(solid_lane_line_fraction=0.0, solid_centre_line_fraction=0.0)


def test_solid_centre_lines_follow_their_fraction_on_undivided_one_lane_roads_alone(worlds):
    dashed = generate_varied_world(0, VariedConfig(solid_centre_line_fraction=0.0))
    solid = generate_varied_world(0, VariedConfig(solid_centre_line_fraction=1.0))
    default = worlds[0]
    for other in (dashed, solid):      # a stream of its own: geometry and the other markings stay
        assert all(a.equals(b) for a, b in zip(other.drivable, default.drivable, strict=True))
        assert [(r.markings, r.lane_lines) for r in other.roads] == [(r.markings, r.lane_lines) for r in default.roads]
    one_lane = [k for k, r in enumerate(default.roads) if r.lanes_per_direction == 1 and r.median == "none"]
    assert one_lane and all(r.centre_line == "dashed" for r in dashed.roads)
    assert [k for k, r in enumerate(solid.roads) if r.centre_line == "solid"] == one_lane
    assert {default.roads[k].centre_line for k in one_lane} == {"dashed", "solid"}        # 0.5 by default
    # The map archive carries them: the boundary two opposing lanes of a one-lane road share
    # is one solid yellow line (or none on an unmarked street), never a double one.
    shared, dashed_shared = _opposing_marks(solid), _opposing_marks(dashed)
    assert "SOLID_YELLOW" in shared and "DASHED_YELLOW" not in shared
    assert "DASHED_YELLOW" in dashed_shared and set(shared) - set(dashed_shared) == {"SOLID_YELLOW"}
    with pytest.raises(ConfigError, match="solid_centre_line_fraction"):
        VariedConfig(solid_centre_line_fraction=1.5)


def test_the_stage12_config_makes_the_worlds_of_before_solid_centre_lines(worlds):
    """configs/training/simulation_stage12.toml (docs/training.md's stage 12 worlds) keeps every single
    yellow centre line dashed and the rest of today's markings."""
    config = _simulation_config("training/simulation_stage12")
    world = generate_varied_world(0, config.varied)
    assert {r.centre_line for r in world.roads} == {"dashed"}
    assert [(r.markings, r.lane_lines) for r in world.roads] == [(r.markings, r.lane_lines) for r in worlds[0].roads]
    assert config.varied == VariedConfig(solid_centre_line_fraction=0.0)


def test_the_painted_config_makes_the_worlds_of_before_unmarked_streets():
    """configs/training/simulation_painted.toml (docs/training.md's schedule of stages 1-8) paints every
    road, so its worlds are the ones the simulator made before `Road.markings`."""
    config = _simulation_config("training/simulation_painted")
    world = generate_varied_world(0, config.varied)
    assert {r.markings for r in world.roads} == {"full"} and {r.lane_lines for r in world.roads} == {"dashed"}
    assert all(m != "NONE" for la in world.lanes if not la.is_intersection
               for m in (la.left_mark_type, la.right_mark_type))
