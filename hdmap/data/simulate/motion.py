"""Driving through a simulated world: routes along the roads and timed ego poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.strtree import STRtree

from hdmap.data.simulate.paths import Path2D
from hdmap.data.simulate.world import DRIVING_OFFSET_M, Actor, World, random_vehicle
from hdmap.geometry.se3 import matrix_to_quat_wxyz, yaw_to_matrix
from hdmap.geometry.trajectory import Trajectory

LATERAL_ACCEL_MPS2 = 2.0
LONGITUDINAL_ACCEL_MPS2 = 1.5


def random_route(world: World, rng: np.random.Generator, min_length_m: float) -> Path2D:
    """A drive along the roads of at least `min_length_m`, in the right-hand lane, turning
    at intersections on smooth curves and preferring roads it has not driven yet."""
    road = int(rng.integers(len(world.roads)))
    forward = bool(rng.integers(2))
    legs: list[tuple[int, bool]] = [(road, forward)]
    visited = {road}
    total = world.roads[road].path.length_m
    while total < min_length_m + 60.0:
        r = world.roads[legs[-1][0]]
        node = r.end if legs[-1][1] else r.start
        options = [i for i in world.incident_roads(node) if i != legs[-1][0]]
        weights = np.array([3.0 if i not in visited else 1.0 for i in options])
        nxt = int(rng.choice(options, p=weights / weights.sum()))
        legs.append((nxt, world.roads[nxt].start == node))
        visited.add(nxt)
        total += world.roads[nxt].path.length_m
    if world.layout == "grid":
        return _join_legs(world, legs).offset(-DRIVING_OFFSET_M).resampled(0.5)
    return _join_lanes(world, legs).resampled(0.5)


def _join_legs(world: World, legs: list[tuple[int, bool]]) -> Path2D:
    pieces = []
    for k, (ri, fwd) in enumerate(legs):
        road = world.roads[ri]
        path = road.path if fwd else road.path.reversed()
        start_node, end_node = (road.start, road.end) if fwd else (road.end, road.start)
        cut0 = min(world.node_reach_m(start_node), 0.4 * path.length_m) if k > 0 else 0.0
        last = k == len(legs) - 1
        cut1 = min(world.node_reach_m(end_node), 0.4 * path.length_m) if not last else 0.0
        part = path.sub(cut0, path.length_m - cut1).points
        if pieces:
            # A quadratic Bezier through the corner at the intersection centre.
            a, c, b = pieces[-1][-1], world.nodes[start_node], part[0]
            tt = np.linspace(0, 1, 12)[1:-1, None]
            pieces.append((1 - tt) ** 2 * a + 2 * (1 - tt) * tt * c + tt**2 * b)
        pieces.append(part)
    return Path2D(np.vstack(pieces))


def _join_lanes(world: World, legs: list[tuple[int, bool]]) -> Path2D:
    """The route in each road's own innermost right-hand lane (roads differ in lane width
    and median), joined across junctions by quadratic Beziers whose control point is
    where the two lanes' lines meet."""
    pieces: list[np.ndarray] = []
    for k, (ri, fwd) in enumerate(legs):
        road = world.roads[ri]
        path = road.path if fwd else road.path.reversed()
        start_node, end_node = (road.start, road.end) if fwd else (road.end, road.start)
        cut0 = min(world.node_reach_m(start_node), 0.4 * path.length_m) if k > 0 else 0.0
        cut1 = min(world.node_reach_m(end_node), 0.4 * path.length_m) if k < len(legs) - 1 else 0.0
        part = path.sub(cut0, path.length_m - cut1).offset(-road.driving_offset_m).points
        if pieces:
            a, b = pieces[-1][-1], part[0]
            da, db = a - pieces[-1][-2], part[1] - b
            c = _meeting_point(a, da / np.linalg.norm(da), b, db / np.linalg.norm(db))
            tt = np.linspace(0, 1, 16)[1:-1, None]
            pieces.append((1 - tt) ** 2 * a + 2 * (1 - tt) * tt * c + tt**2 * b)
        pieces.append(part)
    return Path2D(np.vstack(pieces))


def _meeting_point(a: np.ndarray, da: np.ndarray, b: np.ndarray, db: np.ndarray) -> np.ndarray:
    """Where the line leaving `a` along `da` meets the line reaching `b` along `db`; the
    midpoint when they are near parallel or meet behind either end."""
    m = np.column_stack([da, -db])
    if abs(np.linalg.det(m)) > 0.05:
        t, u = np.linalg.solve(m, b - a)
        if 0 < t < 2 * np.linalg.norm(b - a) and u > 0:
            return a + t * da
    return (a + b) / 2


def opposite_lane(world: World, path: Path2D) -> Path2D:
    """The lane beside `path` that runs the other way, reversed: its mirror image across
    the nearest road centreline (grid roads: the fixed lane offset)."""
    if world.layout == "grid":
        return path.offset(2 * DRIVING_OFFSET_M).reversed()
    lines = [LineString(r.path.points) for r in world.roads]
    tree = STRtree(lines)
    pts = shapely.points(path.points)
    nearest = tree.query_nearest(pts, all_matches=False)[1]
    distance = shapely.distance(pts, np.asarray(lines, dtype=object)[nearest])
    # Smoothed over ~10 m: the nearest road switches at junctions.
    window = max(1, int(10.0 / max(path.length_m / len(path.points), 1e-3)))
    distance = np.convolve(np.pad(distance, window // 2, mode="edge"), np.ones(window) / window, mode="valid")
    return path.offset(2 * distance[:len(path.points)]).reversed()


@dataclass(frozen=True)
class Drive:
    """A route driven with a speed profile: arc length as a function of time."""

    path: Path2D
    times_s: np.ndarray  # (N,) time at each vertex of `path`

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def s_at(self, t_s: np.ndarray | float) -> np.ndarray:
        return np.interp(t_s, self.times_s, self.path.arc_length_m)


def drive(path: Path2D, cruise_mps: float) -> Drive:
    """Speed limited by lateral acceleration in curves, with bounded acceleration."""
    # Curvature over ~5 m: a polyline's kinks would otherwise read as sharp turns.
    window = max(1, int(5.0 / max(path.length_m / len(path.points), 1e-3)))
    k = np.convolve(path.curvature(), np.ones(window) / window, mode="same")
    v = np.minimum(cruise_mps, np.sqrt(LATERAL_ACCEL_MPS2 / np.maximum(k, 1e-6)))
    ds = np.diff(path.arc_length_m)
    for i in range(len(v) - 1):
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * LONGITUDINAL_ACCEL_MPS2 * ds[i]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * LONGITUDINAL_ACCEL_MPS2 * ds[i]))
    v = np.maximum(v, 1.0)
    dt = ds / ((v[:-1] + v[1:]) / 2)
    return Drive(path, np.concatenate([[0.0], np.cumsum(dt)]))


def ego_trajectory(d: Drive, start_ns: int, duration_s: float, rate_hz: float = 100.0) -> Trajectory:
    """Poses `city_SE3_ego` at `rate_hz` along a drive (flat ground: z = 0, no roll/pitch).
    The ego origin is the rear axle, on the route."""
    n = int(np.floor(duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    s = d.s_at(t)
    xy = d.path.point_at(s)
    # Heading from a centred difference of the route, smooth across vertices.
    yaw = np.unwrap(np.arctan2(*(d.path.point_at(s + 0.5) - d.path.point_at(s - 0.5)).T[::-1]))
    quats = matrix_to_quat_wxyz(np.stack([yaw_to_matrix(a) for a in yaw]))
    stamps = start_ns + np.round(t * 1e9).astype(np.int64)
    return Trajectory(stamps, quats, np.column_stack([xy, np.zeros(n)]), source="simulated drive")


def add_traffic(world: World, rng: np.random.Generator, ego: Drive, duration_s: float,
                count: int) -> None:
    """Add `count` moving vehicles: a third lead the ego in its lane, a third come towards
    it in the opposite lane, the rest drive their own routes (kept clear of the ego)."""
    t = np.arange(0.0, duration_s + 0.1, 0.1)
    ego_s = ego.s_at(t)
    ego_xy = ego.path.point_at(ego_s)
    oncoming_path = opposite_lane(world, ego.path)
    made = 0
    for attempt in range(count * 4):
        if made >= count:
            break
        category, size, color = random_vehicle(rng)
        kind = made % 3
        track = f"moving-{attempt}"
        if kind == 0:  # a leader, keeping a gap ahead of the ego
            gap = rng.uniform(size[0] / 2 + 10.0, 60.0) + 25.0 * (made // 3)
            actor = Actor(track, category, size, color, ego.path, ego.times_s, ego.path.arc_length_m + gap)
        elif kind == 1:  # oncoming
            speed = float(rng.uniform(5.0, 11.0))
            s0 = oncoming_path.length_m - float(ego.s_at(0.0)) - rng.uniform(30.0, 30.0 + speed * duration_s * 2)
            actor = Actor.cruising(track, category, size, color, oncoming_path, max(s0, 0.0), speed, duration_s)
        else:
            speed = float(rng.uniform(4.0, 11.0))
            actor = Actor.cruising(track, category, size, color,
                                   random_route(world, rng, speed * duration_s + 40.0),
                                   float(rng.uniform(0, 20)), speed, duration_s)
        xy = np.array([actor.pose_at(ti)[0] for ti in t])
        clearance = np.linalg.norm(xy - ego_xy, axis=1).min()
        if clearance < (2.5 if kind == 1 else 6.0):
            continue  # it would drive through the ego
        world.actors.append(actor)
        made += 1
