"""The simulated city's lane graph (`hdmap.data.simulate.topology`): successors that join end
to start, junction lanes with their turns, neighbours, kerb lanes out to the kerb where no
edge line is painted; the log's map converts to a routable Lanelet2 map; and nothing painted
changed (images and ground truth are those the simulator made before it had a lane graph)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner

from hdmap.data.groundtruth import GroundTruthRasterizer, class_set, painted_strokes
from hdmap.data.simulate.features import generate_detailed_world
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, SimulationConfig, simulate_log
from hdmap.data.simulate.world import PARKING_WIDTH_M, World, generate_varied_world, generate_world
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.vectorize.lanegraph import segment_centerline, turn_direction


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    return {"varied0": generate_varied_world(0), "detailed1": generate_detailed_world(1), "grid3": generate_world(3)}


def _poses(world: World) -> list[SE3]:
    """In the lane of three roads with parking and no edge line (mid-road), and looking
    into two junctions from 15 m out."""
    out = []
    for r in [r for r in world.roads if r.parking and r.markings != "full"][:3]:
        s = r.path.length_m / 2
        p, h = r.path.point_at(s), float(r.path.heading_at(s))
        xy = p - r.driving_offset_m * np.array([-np.sin(h), np.cos(h)])
        out.append(SE3.from_yaw(h, [xy[0], xy[1], 0.0]))
    for k in range(2):
        r = world.roads[world.incident_roads(k)[0]]
        path = r.path if r.start == k else r.path.reversed()
        d = world.node_reach_m(k) + 15.0
        p, h = path.point_at(d), float(path.heading_at(d)) + np.pi
        out.append(SE3.from_yaw(h, [p[0], p[1], 0.0]))
    return out


# Digests of every painted stroke and of the ground-truth BEVs (hdmap classes) at `_poses`,
# computed before the simulator had a lane graph (junction lanes, successors, kerb lanes
# out to the kerb): painting reads mark types only, so none of that may change them.
PAINTED = {"varied0": ("0f3ea157905a05a6", "1ab8e17d446dba7d"),
           "detailed1": ("7d954e6020c8cf10", "375173e06b66d0bd")}


@pytest.mark.parametrize("name", sorted(PAINTED))
def test_paint_and_ground_truth_are_what_they_were(worlds, name):
    world = worlds[name]
    strokes, rasters = hashlib.sha256(), hashlib.sha256()
    for lane in world.lanes:
        for xy, color, width in painted_strokes(lane):
            strokes.update(np.round(np.asarray(xy, np.float64), 6).tobytes() + color.encode() + repr(width).encode())
    rasterizer = GroundTruthRasterizer(BevGrid(), AV2_RING_FRONT_CENTER.scaled(0.25), class_set("hdmap"))
    vector_map = world.vector_map()
    lane_cells = 0
    for pose in _poses(world):
        labels = rasterizer(pose, vector_map, None)
        lane_cells += int(labels.masks[labels.classes.index("lane_white")].sum())
        rasters.update(np.packbits(labels.masks).tobytes() + np.packbits(labels.visible).tobytes())
    assert lane_cells > 100   # the views see paint
    assert (strokes.hexdigest()[:16], rasters.hexdigest()[:16]) == PAINTED[name]


def _ends(lane, at_end: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """(left point, right point, heading of the boundaries' last or first pieces) of a lane's end."""
    k = -1 if at_end else 0
    left, right = lane.left_boundary_m[:, :2], lane.right_boundary_m[:, :2]
    d = sum((b[-1] - b[-2] if at_end else b[1] - b[0]) / np.linalg.norm(b[-1] - b[-2] if at_end else b[1] - b[0])
            for b in (left, right))
    return left[k], right[k], float(np.arctan2(d[1], d[0]))


@pytest.mark.parametrize("name", ["varied0", "detailed1", "grid3"])
def test_successors_join_end_to_start(worlds, name):
    world = worlds[name]
    lanes = {la.id: la for la in world.lanes}
    slips = {s.lane_id for s in world.features.slip_lanes} if world.features else set()
    links = merges = 0
    for a in world.lanes:
        if a.id not in slips:
            assert a.successors, f"lane {a.id} leads nowhere"
        for j in a.successors:
            b = lanes[j]
            la, ra, ha = _ends(a, True)
            lb, rb, hb = _ends(b, False)
            bend = abs((hb - ha + np.pi) % (2 * np.pi) - np.pi)
            if np.linalg.norm(la - ra) < 0.05 or np.linalg.norm(lb - rb) < 0.05:
                # a lane without width at its end (a merge) or start (a split) shares a bound's
                # end, its taper at an angle
                assert min(np.linalg.norm(p - q) for p in (la, ra) for q in (lb, rb)) < 0.05
                assert bend < np.radians(20), (a.id, b.id)
                merges += 1
            else:
                assert np.linalg.norm(la - lb) < 0.05 and np.linalg.norm(ra - rb) < 0.05
                # junction lanes leave and join tangent to their lanes; the lanes of a road kink
                # only where the road's own lines do (a through lane shifting over a taper)
                assert bend < np.radians(3 if a.is_intersection or b.is_intersection else 30), (a.id, b.id)
                links += 1
    assert links >= len(world.lanes) - 10
    if name == "detailed1":
        assert merges >= 1   # turn pockets begin beside a through lane
    # Neighbours share their boundary: the same line one way, reversed the other.
    pairs = 0
    for a in world.lanes:
        if a.right_neighbor_id is not None:
            b = lanes[a.right_neighbor_id]
            assert np.allclose(a.right_boundary_m, b.left_boundary_m) and b.left_neighbor_id == a.id
            pairs += 1
        if a.left_neighbor_id is not None:
            b = lanes[a.left_neighbor_id]
            assert np.allclose(a.left_boundary_m, b.right_boundary_m) or \
                np.allclose(a.left_boundary_m, b.left_boundary_m[::-1])
    assert pairs >= 20


def _leaving(world: World, node: int, road: int) -> tuple[np.ndarray, float]:
    r = world.roads[road]
    path = r.path if r.start == node else r.path.reversed()
    d = path.point_at(8.0) - path.points[0]
    return path, float(np.arctan2(d[1], d[0]))


def test_t_junctions_have_their_turns(worlds):
    world = worlds["grid3"]   # a grid's T junctions are square: their turns are plain
    lanes = {la.id: la for la in world.lanes}
    junction = [la for la in world.lanes if la.is_intersection]
    assert junction and all(la.left_mark_type == la.right_mark_type == "NONE" for la in junction)
    entering = {j: la for la in world.lanes if not la.is_intersection for j in la.successors}
    tees = 0
    for k in range(len(world.nodes)):
        arms = world.incident_roads(k)
        if len(arms) != 3:
            continue
        heading = {r: _leaving(world, k, r)[1] for r in arms}
        gap = {(a, b): abs((heading[a] - heading[b] + np.pi) % (2 * np.pi) - np.pi) for a in arms for b in arms}
        stems = [s for s in arms if all(np.radians(60) < gap[s, o] < np.radians(120) for o in arms if o != s)]
        if len(stems) != 1:
            continue
        (stem,) = stems
        moves: dict[int, dict[str, list[float]]] = {r: {} for r in arms}
        for la in junction:
            entry = entering[la.id]
            end = entry.left_boundary_m[-1, :2]
            if np.linalg.norm(end - world.nodes[k]) > world.node_reach_m(k) + 25:
                continue
            road = min(arms, key=lambda r: np.min(np.linalg.norm(_leaving(world, k, r)[0].points - end, axis=1)))
            path = _leaving(world, k, road)[0]
            lateral = float(np.min(np.linalg.norm(path.points - (end + entry.right_boundary_m[-1, :2]) / 2, axis=1)))
            moves[road].setdefault(turn_direction(segment_centerline(la, 41)), []).append(lateral)
            assert not lanes[la.successors[0]].is_intersection
        assert set(moves[stem]) == {"left", "right"}          # the stem of the T turns both ways
        assert max(moves[stem]["left"]) <= min(moves[stem]["right"]) + 1e-6   # left from the inner lanes
        for bar in (r for r in arms if r != stem):             # along the bar: straight on, and one turn
            assert "straight" in moves[bar] and len(set(moves[bar]) - {"straight"}) == 1
        tees += 1
    assert tees >= 4


def test_kerb_lanes_take_in_the_parking_strip_where_no_edge_line_is_painted(worlds):
    world = worlds["varied0"]
    checked = set()
    for road in world.roads:
        if not road.parking or road.markings == "none":
            continue
        mid = road.path.point_at(road.path.length_m / 2)
        outer = min((la for la in world.lanes if not la.is_intersection),
                    key=lambda la: abs(np.min(np.linalg.norm(la.right_boundary_m[:, :2] - mid, axis=1))
                                       - road.half_width_m))
        width = np.median(np.linalg.norm(outer.left_boundary_m[:, :2] - outer.right_boundary_m[:, :2], axis=1))
        if road.markings == "full":   # the white edge line bounds it: the strip stays out
            assert outer.right_mark_type == "SOLID_WHITE"
            assert width == pytest.approx(road.lane_width_m, abs=0.05)
        else:
            assert outer.right_mark_type == "NONE"
            assert width == pytest.approx(road.lane_width_m + PARKING_WIDTH_M, abs=0.05)
        checked.add(road.markings)
    assert checked == {"full", "no_edge"}


def test_a_simulated_log_converts_to_a_routable_lanelet2_map(tmp_path):
    pytest.importorskip("lanelet2")
    from hdmap.cli.main import cli

    log = tmp_path / "sim"
    simulate_log(log, SimulationConfig(seed=0, layout="varied", frames=3, camera_scale=0.05, traffic=2),
                 preview=False)
    result = CliRunner().invoke(cli, ["convert", str(log), "--to", "lanelet2", "--origin", "40.44,-79.99",
                                      "--out", str(tmp_path / "map.osm"), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["successor_links"] > 300
    assert report["following"] == report["successor_links"]   # every link a routing-graph relation
    assert report["errors"] == {} and report["drive_route"]
