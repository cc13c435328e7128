"""A procedural city, deterministic by seed, as vector data.

The road network is a jittered grid of intersections joined by straight and curved
roads of varying width. Everything the renderer draws and the log stores derives from it:
drivable polygons (one simple polygon per road and per intersection, so that the map
archive needs no holes), lane segments with their markings, sidewalks, crossings,
buildings, and parked or moving vehicles. Traffic drives on the right.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from hdmap.data.records import LaneSegment, VectorMap
from hdmap.data.simulate.paths import Path2D

LANE_WIDTH_M = 3.5
PARKING_WIDTH_M = 2.4
SIDEWALK_WIDTH_M = 2.8
KERB_WIDTH_M = 0.25
# Vehicles drive in the innermost lane of their direction: valid on every road.
DRIVING_OFFSET_M = LANE_WIDTH_M / 2


@dataclass(frozen=True)
class Road:
    """A road between two intersections.

    Attributes:
        start, end: node indices.
        path: centreline from the start node to the end node.
        lanes_per_direction: 1 or 2.
        parking: a parking strip on each side.
    """

    start: int
    end: int
    path: Path2D
    lanes_per_direction: int
    parking: bool

    @property
    def half_width_m(self) -> float:
        return self.lanes_per_direction * LANE_WIDTH_M + (PARKING_WIDTH_M if self.parking else 0.0)


@dataclass(frozen=True)
class Box:
    """A coloured box standing on the ground, in the city frame.

    Attributes:
        center_xy: (2,) footprint centre.
        yaw_rad: heading of the box's length axis.
        size_m: (length, width, height).
        z0_m: height of the box's bottom above the ground.
        color: RGB in 0..255.
    """

    center_xy: np.ndarray
    yaw_rad: float
    size_m: tuple[float, float, float]
    z0_m: float
    color: tuple[int, int, int]


@dataclass(frozen=True, eq=False)
class Actor:
    """A vehicle of the world, moving along `path` by a timetable (parked: one entry).

    Attributes:
        track_id: stable id, written as the annotation's track_uuid.
        category: Argoverse 2 category.
        size_m: (length, width, height).
        color: body colour, RGB.
        path: where it drives; its box centre follows the path.
        times_s, s_m: arc length along `path` as a piecewise-linear function of time
            (held constant outside the table).
    """

    track_id: str
    category: str
    size_m: tuple[float, float, float]
    color: tuple[int, int, int]
    path: Path2D
    times_s: np.ndarray
    s_m: np.ndarray

    @classmethod
    def parked(cls, track_id: str, category: str, size_m, color, xy: np.ndarray, yaw: float) -> Actor:
        return cls(track_id, category, size_m, color, Path2D.static(xy, yaw), np.zeros(1), np.zeros(1))

    @classmethod
    def cruising(cls, track_id: str, category: str, size_m, color, path: Path2D, s0_m: float,
                 speed_mps: float, duration_s: float) -> Actor:
        return cls(track_id, category, size_m, color, path, np.array([0.0, duration_s]),
                   np.array([s0_m, s0_m + speed_mps * duration_s]))

    def pose_at(self, t_s: float) -> tuple[np.ndarray, float]:
        """(xy (2,), yaw) of the box centre at time `t_s` after the log starts."""
        s = float(np.interp(t_s, self.times_s, self.s_m))
        return self.path.point_at(s), float(self.path.heading_at(s))


@dataclass(frozen=True)
class Building:
    footprint: np.ndarray  # (4, 2) corners, counter-clockwise
    height_m: float
    color: tuple[int, int, int]


@dataclass(eq=False)
class World:
    """Everything static or moving in a simulated city (city frame, metres, z = 0 ground).

    Attributes:
        nodes: (K, 2) intersection centres.
        roads: the network's edges.
        drivable: simple polygons whose union is the drivable area.
        sidewalk: polygons drawn under the roads (their union minus the road is the sidewalk).
        kerbs: polygons drawn between sidewalk and road.
        lanes: lane segments with their boundaries and marking types.
        crossings: pedestrian crossings as (edge1, edge2) (N, 2) polylines.
        buildings: roadside structures.
        city: city code written into the log, `SIM-<seed>` (see `simulated_city`).
        actors: vehicles.
    """

    nodes: np.ndarray
    roads: list[Road]
    drivable: list[Polygon]
    sidewalk: list[Polygon]
    kerbs: list[Polygon]
    lanes: list[LaneSegment]
    crossings: list[tuple[np.ndarray, np.ndarray]]
    buildings: list[Building]
    city: str
    actors: list[Actor] = field(default_factory=list)

    def vector_map(self) -> VectorMap:
        """The world's map in Argoverse 2 map-archive terms."""
        areas = [_ring_xyz(p) for p in self.drivable]
        crossings = [(_xyz(a), _xyz(b)) for a, b in self.crossings]
        return VectorMap(areas, self.lanes, crossings, source="simulated")

    def incident_roads(self, node: int) -> list[int]:
        return [i for i, r in enumerate(self.roads) if node in (r.start, r.end)]


@dataclass(frozen=True)
class WorldConfig:
    """Size and density of a generated city."""

    grid_nodes: tuple[int, int] = (5, 5)
    spacing_m: tuple[float, float] = (70.0, 120.0)
    jitter_m: float = 10.0
    drop_fraction: float = 0.2
    curved_fraction: float = 0.4
    two_lane_fraction: float = 0.35
    parking_fraction: float = 0.7
    parked_per_100m: float = 5.0
    buildings_per_hectare: float = 12.0


def _xyz(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.zeros(len(xy))])


def _ring_xyz(polygon: Polygon) -> np.ndarray:
    return _xyz(np.asarray(polygon.exterior.coords)[:-1])


def node_radius_m(world_roads: list[Road], node: int) -> float:
    """Radius of the intersection polygon at `node`: covers the corners of the widest
    crossing roads, which also rounds the kerbs."""
    widths = [r.half_width_m for r in world_roads if node in (r.start, r.end)]
    return 1.45 * max(widths) if widths else 0.0


def simulated_city(seed: int) -> str:
    """The city code of the world simulated from `seed`, e.g. "SIM-42".

    Each world gets its own code so that maps of different worlds refuse to merge (they
    share no ground); no code is a known Argoverse city, so simulated logs are
    georeferenced only with an explicit origin.
    """
    return f"SIM-{seed}"


def generate_world(seed: int, config: WorldConfig | None = None, city: str | None = None) -> World:
    """Build a city from `seed`; the same seed and config give the same world.

    Args:
        seed: seeds every random choice of the world.
        config: size and density (defaults: `WorldConfig()`).
        city: the world's city code; default `simulated_city(seed)`.
    """
    cfg = config or WorldConfig()
    rng = np.random.default_rng(seed)
    nodes, edges = _road_graph(rng, cfg)
    roads = []
    for a, b in edges:
        pa, pb = nodes[a], nodes[b]
        if rng.random() < cfg.curved_fraction:
            normal = np.array([-(pb - pa)[1], (pb - pa)[0]]) / np.linalg.norm(pb - pa)
            bend = rng.uniform(-0.22, 0.22) * np.linalg.norm(pb - pa)
            control = (pa + pb) / 2 + bend * normal
            tt = np.linspace(0, 1, 41)[:, None]
            pts = (1 - tt) ** 2 * pa + 2 * (1 - tt) * tt * control + tt**2 * pb
        else:
            pts = np.stack([pa, pb])
        roads.append(Road(a, b, Path2D(pts).resampled(2.0), 1 + int(rng.random() < cfg.two_lane_fraction),
                          bool(rng.random() < cfg.parking_fraction)))
    radii = np.array([node_radius_m(roads, k) for k in range(len(nodes))])
    drivable, sidewalk, kerbs = [], [], []
    for r in roads:
        line = LineString(r.path.points)
        drivable.append(line.buffer(r.half_width_m, cap_style="flat"))
        kerbs.append(line.buffer(r.half_width_m + KERB_WIDTH_M, cap_style="flat"))
        sidewalk.append(line.buffer(r.half_width_m + SIDEWALK_WIDTH_M, cap_style="flat"))
    for k, p in enumerate(nodes):
        if radii[k] > 0:
            drivable.append(Point(p).buffer(radii[k], quad_segs=8))
            kerbs.append(Point(p).buffer(radii[k] + KERB_WIDTH_M, quad_segs=8))
            sidewalk.append(Point(p).buffer(radii[k] + SIDEWALK_WIDTH_M, quad_segs=8))
    lanes, crossings = _lanes_and_crossings(roads, radii)
    buildings = _buildings(rng, cfg, nodes, unary_union(sidewalk))
    world = World(nodes, roads, drivable, sidewalk, kerbs, lanes, crossings, buildings,
                  simulated_city(seed) if city is None else city)
    world.actors.extend(_parked_vehicles(rng, cfg, roads, radii))
    return world


def _road_graph(rng: np.random.Generator, cfg: WorldConfig) -> tuple[np.ndarray, list[tuple[int, int]]]:
    nx, ny = cfg.grid_nodes
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.spacing_m, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*cfg.spacing_m, ny - 1))])
    xs -= xs.mean()
    ys -= ys.mean()
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-cfg.jitter_m, cfg.jitter_m, (nx * ny, 2))
    index = np.arange(nx * ny).reshape(nx, ny)
    edges = [(int(index[i, j]), int(index[i + 1, j])) for i in range(nx - 1) for j in range(ny)]
    edges += [(int(index[i, j]), int(index[i, j + 1])) for i in range(nx) for j in range(ny - 1)]
    # Drop edges at random while the graph stays connected and no node is left a dead end.
    for edge in [edges[i] for i in rng.permutation(len(edges))]:
        if rng.random() > cfg.drop_fraction:
            continue
        candidate = [x for x in edges if x != edge]
        if _connected(len(nodes), candidate) and min(_degrees(len(nodes), candidate)) >= 2:
            edges = candidate
    return nodes, edges


def _degrees(n: int, edges: list[tuple[int, int]]) -> list[int]:
    deg = [0] * n
    for a, b in edges:
        deg[a] += 1
        deg[b] += 1
    return deg


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adj: dict[int, list[int]] = {k: [] for k in range(n)}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, todo = {0}, [0]
    while todo:
        for m in adj[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(seen) == n


def _trimmed(road: Road, radii: np.ndarray, extra_m: float = 0.0) -> Path2D | None:
    """The part of a road's centreline outside both intersections."""
    s0 = radii[road.start] + extra_m
    s1 = road.path.length_m - radii[road.end] - extra_m
    return road.path.sub(s0, s1) if s1 - s0 > 2.0 else None


def _lanes_and_crossings(roads: list[Road], radii: np.ndarray):
    lanes: list[LaneSegment] = []
    crossings: list[tuple[np.ndarray, np.ndarray]] = []
    next_id = 1
    for road in roads:
        centre = _trimmed(road, radii)
        if centre is None:
            continue
        n = road.lanes_per_direction
        centre_mark = "DOUBLE_SOLID_YELLOW" if n == 2 else "DASHED_YELLOW"
        for side in (+1, -1):  # +1: lanes right of the centreline (forward direction)
            for k in range(n):
                inner, outer = k * LANE_WIDTH_M, (k + 1) * LANE_WIDTH_M
                inner_mark = centre_mark if k == 0 else "DASHED_WHITE"
                outer_mark = "SOLID_WHITE" if k == n - 1 else "DASHED_WHITE"
                inner_line = centre.offset(-side * inner)
                outer_line = centre.offset(-side * outer)
                if side < 0:  # the lane runs backwards: its left is the centreline side
                    inner_line, outer_line = inner_line.reversed(), outer_line.reversed()
                lanes.append(LaneSegment(next_id, _xyz(inner_line.points), _xyz(outer_line.points),
                                         inner_mark, outer_mark))
                next_id += 1
        # A zebra crossing at each end, just outside the intersection; its edges run
        # across the road (as Argoverse 2 stores them), 3 m apart.
        hw = road.half_width_m
        left, right = centre.offset(hw), centre.offset(-hw)
        for s in (1.5, centre.length_m - 4.5):
            crossings.append((np.stack([left.point_at(s), right.point_at(s)]),
                              np.stack([left.point_at(s + 3.0), right.point_at(s + 3.0)])))
    return lanes, crossings


def place_buildings(rng: np.random.Generator, keep_out, sample_pose, count: int) -> list[Building]:
    """Up to `count` non-overlapping buildings outside the `keep_out` geometry, at
    footprint centres and headings drawn by `sample_pose() -> (xy, yaw)`."""
    blocked = prep(keep_out)
    placed: list[Polygon] = []
    out: list[Building] = []
    for _ in range(count * 3):
        if len(out) >= count:
            break
        centre, yaw = sample_pose()
        corners = _rect(centre, yaw, rng.uniform(8, 30), rng.uniform(8, 22))
        poly = Polygon(corners)
        if blocked.intersects(poly) or any(poly.distance(p) < 1.5 for p in placed):
            continue
        placed.append(poly)
        tone = rng.uniform(0.35, 0.85)
        color = tuple(int(np.clip(255 * tone * t, 0, 255)) for t in rng.uniform(0.85, 1.15, 3))
        out.append(Building(corners, float(rng.uniform(4, 28)), color))
    return out


def _buildings(rng: np.random.Generator, cfg: WorldConfig, nodes: np.ndarray, streets) -> list[Building]:
    """City blocks: buildings anywhere off the streets, roughly aligned with the grid."""
    lo, hi = nodes.min(0) - 40, nodes.max(0) + 40
    count = int(np.prod(hi - lo) / 1e4 * cfg.buildings_per_hectare)
    return place_buildings(
        rng, streets.buffer(2.0),
        lambda: (rng.uniform(lo, hi), rng.normal(0, 0.05) + rng.integers(0, 2) * np.pi / 2), count)


def _rect(center: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return local @ np.array([[c, s], [-s, c]]) + center


# Body colours of real cars: mostly greys, whites, blacks, a few strong colours.
CAR_COLORS = [(235, 235, 235), (20, 20, 22), (128, 130, 135), (190, 192, 196), (40, 50, 90),
               (150, 20, 25), (25, 70, 40), (200, 170, 120), (90, 60, 40), (30, 90, 160)]
VEHICLE_TYPES = {  # category: (length, width, height) ranges
    "REGULAR_VEHICLE": ((3.9, 5.2), (1.7, 2.0), (1.4, 1.9)),
    "LARGE_VEHICLE": ((5.0, 6.5), (1.9, 2.2), (2.0, 2.8)),
    "BOX_TRUCK": ((6.5, 9.0), (2.3, 2.6), (3.0, 3.6)),
    "BUS": ((10.0, 12.5), (2.5, 2.6), (3.0, 3.3)),
}


def random_vehicle(rng: np.random.Generator, weights: tuple[float, ...] = (0.8, 0.1, 0.06, 0.04)):
    """(category, size (l, w, h), colour) of a random vehicle."""
    category = str(rng.choice(list(VEHICLE_TYPES), p=np.array(weights) / sum(weights)))
    size = tuple(float(rng.uniform(*r)) for r in VEHICLE_TYPES[category])
    base = np.array(CAR_COLORS[rng.integers(len(CAR_COLORS))], dtype=float)
    color = tuple(int(v) for v in np.clip(base * rng.uniform(0.85, 1.15), 0, 255))
    if category == "BUS":
        color = tuple(int(v) for v in rng.choice([(230, 180, 30), (210, 210, 215), (40, 90, 170)]))
    return category, size, color


def _parked_vehicles(rng: np.random.Generator, cfg: WorldConfig, roads: list[Road],
                     radii: np.ndarray) -> list[Actor]:
    actors = []
    for ri, road in enumerate(roads):
        if not road.parking:
            continue
        centre = _trimmed(road, radii, extra_m=6.0)
        if centre is None:
            continue
        for side in (+1, -1):
            lane_edge = road.lanes_per_direction * LANE_WIDTH_M
            s = rng.uniform(0, 8)
            while s < centre.length_m:
                category, size, color = random_vehicle(rng, (0.85, 0.1, 0.05, 0.0))
                if s + size[0] > centre.length_m:
                    break
                if rng.random() < cfg.parked_per_100m / 100 * 8:
                    offset = -side * (lane_edge + PARKING_WIDTH_M / 2)
                    mid = s + size[0] / 2
                    xy = centre.offset(offset).point_at(mid)
                    yaw = centre.heading_at(mid) + (0 if side > 0 else np.pi) + rng.normal(0, 0.03)
                    track = f"parked-{ri}-{side}-{len(actors)}"
                    actors.append(Actor.parked(track, category, size, color, xy, yaw))
                s += size[0] + rng.uniform(0.8, 6.0)
    return actors
