"""A procedural city, deterministic by seed, as vector data.

Three layouts. "grid" (`generate_world`): a jittered grid of intersections joined by
straight and curved roads of one or two lanes per direction. "varied"
(`generate_varied_world`): junctions of 2 to 5 arms at any angle (T, Y, skewed, offset)
from a thinned Delaunay graph of scattered nodes, roads of 1 to 4 lanes per direction
and 2.7-3.9 m lanes, divided roads with raised or painted medians, and flared corners
with kerb radii of 3-15 m. Everything the renderer draws and the log stores derives from
the world: drivable polygons (each one simple, as the Argoverse 2 map archive stores
them; a raised median is the gap between two of them, a hole in their union), lane
segments with their markings (and, as Argoverse 2's, their successors, neighbours and
junction lanes: `hdmap.data.simulate.topology`), sidewalks, crossings, buildings, and
parked or moving vehicles. Traffic drives on the right. "detailed"
(`hdmap.data.simulate.features.generate_detailed_world`): the varied city plus turn
pockets, lane drops, bus bays, parking lots and driveways.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import Delaunay
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from hdmap.data.records import LaneSegment, VectorMap
from hdmap.data.simulate.paths import Path2D
from hdmap.data.simulate.topology import with_lane_graph
from hdmap.errors import ConfigError

if TYPE_CHECKING:
    from hdmap.data.simulate.features import DetailedFeatures

LAYOUTS = ("grid", "varied", "detailed")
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
        lanes_per_direction: 1 or 2 (grid), 1 to 4 (varied).
        parking: a parking strip on each side.
        lane_width_m: width of every lane of the road.
        median_m: width of the median between the two directions (0: none).
        median: "none", "painted" (drivable, yellow lines each side) or "raised" (a kerbed
            island: not drivable, a gap between the two carriageways).
        markings: which of its lane boundaries are painted (`MARKINGS`): "full" (centre
            line, lane lines and the white edge lines), "no_edge" (no edge line beside the
            kerb or parking strip) or "none" (an unmarked street: every boundary NONE).
        lane_lines: how the white lines between two lanes of one direction are painted,
            "dashed" or "solid" (lane changes discouraged; where `markings` paints them).
        centre_line: how the yellow centre line of an undivided road of one lane per
            direction is painted: "dashed" (passing allowed) or "solid" (one solid yellow
            line, no passing); wider roads part their directions by a double line or a median.
    """

    start: int
    end: int
    path: Path2D
    lanes_per_direction: int
    parking: bool
    lane_width_m: float = LANE_WIDTH_M
    median_m: float = 0.0
    median: str = "none"
    markings: str = "full"
    lane_lines: str = "dashed"
    centre_line: str = "dashed"

    @property
    def lane_edge_m(self) -> float:
        """Distance from the centreline to the outer edge of the outermost lane."""
        return self.median_m / 2 + self.lanes_per_direction * self.lane_width_m

    @property
    def half_width_m(self) -> float:
        return self.lane_edge_m + (PARKING_WIDTH_M if self.parking else 0.0)

    @property
    def driving_offset_m(self) -> float:
        """Distance from the centreline to the middle of the innermost lane."""
        return self.median_m / 2 + self.lane_width_m / 2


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
        layout: "grid", "varied" or "detailed" (see the module docstring).
        junction_reach_m: (K,) distance from each node to where its roads begin (varied
            layout; the grid derives it from the road widths, `node_radius_m`).
        kerb_radius_m: (K,) corner radius of each junction (varied layout).
        medians: raised median islands (varied layout).
        features: the turn pockets, lane drops, bus stops, parking lots and driveways of
            a detailed city (`hdmap.data.simulate.features.DetailedFeatures`), else None.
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
    layout: str = "grid"
    junction_reach_m: np.ndarray | None = None
    kerb_radius_m: np.ndarray | None = None
    medians: list[Polygon] = field(default_factory=list)
    features: DetailedFeatures | None = None

    def node_reach_m(self, node: int) -> float:
        """Distance from node `node` to where its roads leave the junction."""
        if self.junction_reach_m is None:
            return node_radius_m(self.roads, node)
        return float(self.junction_reach_m[node])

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
    with_lane_graph(world)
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


@dataclass(frozen=True)
class VariedConfig:
    """Size, road mix and density of a "varied" city (see the module docstring).

    Attributes:
        extent_m: (width, height) of the area the junctions are scattered over.
        min_spacing_m: least distance between two junctions.
        max_road_m: longest road taken from the Delaunay graph.
        min_arm_angle_deg: least angle between two arms of a junction.
        max_arms: most arms of a junction.
        drop_fraction: share of roads removed at random (the network stays connected,
            without dead ends).
        curved_fraction: share of roads bent into a curve.
        lanes_weights: relative frequency of 1, 2, 3 and 4 lanes per direction.
        lane_width_m: (min, max) lane width; one width per road.
        divided_fraction: share of roads of two or more lanes per direction with a median.
        raised_median_fraction: share of medians that are kerbed islands (others painted).
        median_m: (min, max) median width.
        kerb_radius_m: (min, max) corner radius of a junction (one per junction).
        parking_fraction: share of roads of one or two lanes with parking strips.
        parked_per_100m, buildings_per_hectare: as in `WorldConfig`.
        unmarked_fraction: share of roads without a median that carry no paint at all
            (`Road.markings` "none"; a real Argoverse 2 map leaves most lane boundaries
            unpainted: 65 % of those of the shared Pittsburgh log's non-junction vehicle
            lanes, `benchmarks/world_stats.py`).
        edge_line_fraction: share of the other roads with white edge lines (else "no_edge").
        solid_lane_line_fraction: share of roads of two or more lanes per direction whose
            lines between those lanes are solid white (`Road.lane_lines`), not dashed: of
            the white boundaries between two vehicle lanes of the shared Argoverse 2 log,
            68 % of the length is solid (`benchmarks/world_stats.py`, "solid_lane_lines").
        solid_centre_line_fraction: share of undivided roads of one lane per direction whose
            yellow centre line is one solid line (`Road.centre_line`), not dashed. The shared
            Argoverse 2 log's yellow lines between two opposing lanes are all single solid
            (`benchmarks/world_stats.py`, "solid_centre_lines"); dashed ones are common on
            other streets, so both are drawn.
    """

    extent_m: tuple[float, float] = (520.0, 520.0)
    min_spacing_m: float = 95.0
    max_road_m: float = 200.0
    min_arm_angle_deg: float = 40.0
    max_arms: int = 5
    drop_fraction: float = 0.3
    curved_fraction: float = 0.4
    lanes_weights: tuple[float, ...] = (0.4, 0.35, 0.17, 0.08)
    lane_width_m: tuple[float, float] = (2.7, 3.9)
    divided_fraction: float = 0.45
    raised_median_fraction: float = 0.6
    median_m: tuple[float, float] = (1.0, 8.0)
    kerb_radius_m: tuple[float, float] = (3.0, 15.0)
    parking_fraction: float = 0.5
    parked_per_100m: float = 5.0
    buildings_per_hectare: float = 10.0
    unmarked_fraction: float = 0.3
    edge_line_fraction: float = 0.5
    solid_lane_line_fraction: float = 0.5
    solid_centre_line_fraction: float = 0.5

    def __post_init__(self) -> None:
        for name in ("unmarked_fraction", "edge_line_fraction", "solid_lane_line_fraction",
                     "solid_centre_line_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if len(self.lanes_weights) != 4 or min(self.lanes_weights) < 0 or sum(self.lanes_weights) <= 0:
            raise ConfigError(f"lanes_weights must be 4 weights >= 0 for 1..4 lanes, got {self.lanes_weights}")
        for name in ("lane_width_m", "median_m", "kerb_radius_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"{name} must be (min, max) with 0 < min <= max, got {(lo, hi)}")
        if not 3 <= self.max_arms <= 8:
            raise ConfigError(f"max_arms must be in 3..8, got {self.max_arms}")
        if not 10.0 <= self.min_arm_angle_deg <= 90.0:
            raise ConfigError(f"min_arm_angle_deg must be in [10, 90], got {self.min_arm_angle_deg}")


def generate_varied_world(seed: int, config: VariedConfig | None = None, city: str | None = None) -> World:
    """Build a "varied" city from `seed` (see the module docstring); deterministic.

    Args:
        seed: seeds every random choice of the world.
        config: road mix and density (defaults: `VariedConfig()`).
        city: the world's city code; default `simulated_city(seed)`.
    """
    cfg = config or VariedConfig()
    rng = np.random.default_rng(seed)
    nodes, edges = _varied_graph(rng, cfg)
    roads = [_varied_road(rng, cfg, nodes[a], nodes[b], a, b) for a, b in edges]
    roads = _straighten_crowded_arms(nodes, roads, np.radians(cfg.min_arm_angle_deg))
    roads = with_markings(seed, roads, cfg)
    reach, kerb_r = _junction_reach(nodes, roads, rng.uniform(*cfg.kerb_radius_m, len(nodes)))
    drivable, sidewalk, kerbs, medians = [], [], [], []
    for r in roads:
        # A little into the junctions, so that road and junction polygons overlap.
        centre = _trimmed(r, reach, extra_m=-0.3)
        if centre is None:
            continue
        hw, m = r.half_width_m, r.median_m / 2
        carriageways = [_band(centre, m, hw), _band(centre, -hw, -m)] if r.median == "raised" \
            else [_band(centre, -hw, hw)]
        drivable.extend(carriageways)
        kerbs.extend(c.buffer(KERB_WIDTH_M, join_style="mitre") for c in carriageways)
        sidewalk.append(_band(centre, -hw - SIDEWALK_WIDTH_M, hw + SIDEWALK_WIDTH_M))
        island = _trimmed(r, reach, extra_m=0.5)  # clear of the junctions' stubs
        if r.median == "raised" and island is not None:
            medians.append(_band(island, -m, m))
    for k in range(len(nodes)):
        junction = _junction_polygon(nodes[k], [(_path_from(r, k), r.half_width_m, r.half_width_m)
                                                for r in roads if k in (r.start, r.end)],
                                     reach[k], kerb_r[k])
        drivable.append(junction)
        kerbs.append(junction.buffer(KERB_WIDTH_M, join_style="mitre"))
        sidewalk.append(junction.buffer(SIDEWALK_WIDTH_M, join_style="round", quad_segs=4))
    lanes, crossings = _lanes_and_crossings(roads, reach)
    lo, hi = nodes.min(0) - 40, nodes.max(0) + 40
    count = int(np.prod(hi - lo) / 1e4 * cfg.buildings_per_hectare)
    buildings = place_buildings(rng, unary_union(sidewalk).buffer(2.0),
                                lambda: (rng.uniform(lo, hi), rng.uniform(0, np.pi)), count)
    world = World(nodes, roads, drivable, sidewalk, kerbs, lanes, crossings, buildings,
                  simulated_city(seed) if city is None else city, layout="varied",
                  junction_reach_m=reach, kerb_radius_m=kerb_r, medians=medians)
    world.actors.extend(_parked_vehicles(rng, cfg, roads, reach))
    with_lane_graph(world)
    return world


def _varied_graph(rng: np.random.Generator, cfg: VariedConfig) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Junctions scattered at least `min_spacing_m` apart (dart throwing), joined by the
    edges of their Delaunay triangulation, thinned to arms at least `min_arm_angle_deg`
    apart and at most `max_arms` per junction, without dead ends."""
    half = np.asarray(cfg.extent_m) / 2
    pts: list[np.ndarray] = []
    for p in rng.uniform(-half, half, (3000, 2)):
        if not pts or np.min(np.linalg.norm(np.asarray(pts) - p, axis=1)) >= cfg.min_spacing_m:
            pts.append(p)
    nodes = np.asarray(pts)
    if len(nodes) < 4:
        raise ConfigError(f"extent_m {cfg.extent_m} holds fewer than 4 junctions {cfg.min_spacing_m} m apart")
    tri = Delaunay(nodes)
    sides = [(t[i], t[(i + 1) % 3]) for t in tri.simplices for i in range(3)]
    edges = sorted({(int(min(a, b)), int(max(a, b))) for a, b in sides})
    length = {e: float(np.linalg.norm(nodes[e[0]] - nodes[e[1]])) for e in edges}
    edges = [e for e in edges if length[e] <= cfg.max_road_m]
    min_angle = np.radians(cfg.min_arm_angle_deg)
    while True:
        worst = _crowded_edge(nodes, edges, length, min_angle, cfg.max_arms)
        if worst is None:
            break
        edges.remove(worst)
    nodes, edges = _without_dead_ends(nodes, edges)
    # Drop roads at random, but rarely where a junction would become a mere bend.
    for edge in [edges[i] for i in rng.permutation(len(edges))]:
        if rng.random() > cfg.drop_fraction:
            continue
        candidate = [x for x in edges if x != edge]
        deg = _degrees(len(nodes), candidate)
        bend = min(deg[edge[0]], deg[edge[1]]) < 3
        if min(deg) >= 2 and (not bend or rng.random() < 0.15) and _connected(len(nodes), candidate):
            edges = candidate
    return nodes, edges


def _crowded_edge(nodes: np.ndarray, edges: list[tuple[int, int]], length: dict, min_angle: float,
                  max_arms: int) -> tuple[int, int] | None:
    """The longer edge of the first pair of arms closer than `min_angle`, or the longest
    arm of a junction with too many; None when every junction is fine."""
    for k in range(len(nodes)):
        inc = [e for e in edges if k in e]
        if len(inc) < 2:
            continue
        if len(inc) > max_arms:
            return max(inc, key=lambda e: length[e])
        heading = [np.arctan2(*(nodes[e[0] + e[1] - k] - nodes[k])[::-1]) for e in inc]
        order = np.argsort(heading)
        for i, j in zip(order, np.roll(order, -1), strict=True):
            if (heading[j] - heading[i]) % (2 * np.pi) < min_angle:
                return max(inc[i], inc[j], key=lambda e: length[e])
    return None


def _without_dead_ends(nodes: np.ndarray, edges: list[tuple[int, int]]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Drop nodes of degree < 2 until none is left, keep the largest connected part, and
    number the remaining nodes from 0 (routes turn at every junction, never back)."""
    edges = list(edges)
    while True:
        deg = _degrees(len(nodes), edges)
        bad = {k for k in range(len(nodes)) if 0 < deg[k] < 2}
        if not bad:
            break
        edges = [e for e in edges if e[0] not in bad and e[1] not in bad]
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    parts, seen = [], set()
    for k in sorted(adj):
        if k in seen:
            continue
        part, todo = {k}, [k]
        while todo:
            for m in adj[todo.pop()]:
                if m not in part:
                    part.add(m)
                    todo.append(m)
        seen |= part
        parts.append(part)
    if not parts:
        raise ConfigError("the varied road graph has no junctions left; widen extent_m or lower min_arm_angle_deg")
    keep = sorted(max(parts, key=len))
    index = {k: i for i, k in enumerate(keep)}
    return nodes[keep], [(index[a], index[b]) for a, b in edges if a in index]


def _varied_road(rng: np.random.Generator, cfg: VariedConfig, pa: np.ndarray, pb: np.ndarray,
                 a: int, b: int) -> Road:
    if rng.random() < cfg.curved_fraction:
        normal = np.array([-(pb - pa)[1], (pb - pa)[0]]) / np.linalg.norm(pb - pa)
        control = (pa + pb) / 2 + rng.uniform(-0.15, 0.15) * np.linalg.norm(pb - pa) * normal
        tt = np.linspace(0, 1, 41)[:, None]
        pts = (1 - tt) ** 2 * pa + 2 * (1 - tt) * tt * control + tt**2 * pb
    else:
        pts = np.stack([pa, pb])
    weights = np.asarray(cfg.lanes_weights, dtype=float)
    lanes = 1 + int(rng.choice(4, p=weights / weights.sum()))
    width = float(rng.uniform(*cfg.lane_width_m))
    median, median_m = "none", 0.0
    if lanes >= 2 and rng.random() < cfg.divided_fraction:
        median = "raised" if rng.random() < cfg.raised_median_fraction else "painted"
        median_m = float(rng.uniform(*cfg.median_m))
    parking = lanes <= 2 and bool(rng.random() < cfg.parking_fraction)
    return Road(a, b, Path2D(pts).resampled(2.0), lanes, parking, width, median_m, median)


def _path_from(road: Road, node: int) -> Path2D:
    """The road's centreline, starting at `node`."""
    return road.path if road.start == node else road.path.reversed()


def _arm_headings(node: int, roads: list[Road]) -> list[tuple[float, int]]:
    """(heading leaving the junction, road index) of each arm of `node`."""
    out = []
    for i, r in enumerate(roads):
        if node in (r.start, r.end):
            p = _path_from(r, node)
            d = p.point_at(min(8.0, p.length_m)) - p.points[0]
            out.append((float(np.arctan2(d[1], d[0])), i))
    return sorted(out)


def _straighten_crowded_arms(nodes: np.ndarray, roads: list[Road], min_angle: float) -> list[Road]:
    """Curved roads whose bend brings them closer than 80 % of `min_angle` to a
    neighbouring arm become straight again."""
    roads = list(roads)
    for k in range(len(nodes)):
        arms = _arm_headings(k, roads)
        for (h0, i), (h1, j) in zip(arms, arms[1:] + arms[:1], strict=True):
            if len(arms) > 1 and (h1 - h0) % (2 * np.pi) < 0.8 * min_angle:
                for idx in (i, j):
                    r = roads[idx]
                    if len(r.path.points) > 2:
                        straight = Path2D(np.stack([nodes[r.start], nodes[r.end]])).resampled(2.0)
                        roads[idx] = Road(r.start, r.end, straight, r.lanes_per_direction, r.parking,
                                          r.lane_width_m, r.median_m, r.median)
    return roads


def _band(centre: Path2D, left_m: float, right_m: float) -> Polygon:
    """The strip between two offsets of a centreline (left positive), ends square to it."""
    ring = np.vstack([centre.offset(left_m).points, centre.offset(right_m).points[::-1]])
    poly = Polygon(ring)
    return poly if poly.is_valid else _largest(poly.buffer(0))


def _largest(geom) -> Polygon:
    polys = [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, Polygon) and not g.is_empty]
    return Polygon(max(polys, key=lambda g: g.area).exterior)


def _junction_reach(nodes: np.ndarray, roads: list[Road], kerb_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per junction: how far from the node its roads begin, and the kerb radius it gets.

    The reach covers where neighbouring arms overlap (their kerbs cross at the corner),
    plus the length of the corner's fillet along the kerb, `r / tan(angle / 2)`. The kerb
    radius is reduced at sharp corners, where its fillet would run far down the arms.
    """
    reach, radius = np.zeros(len(nodes)), np.array(kerb_r, dtype=float)
    for k in range(len(nodes)):
        arms = _arm_headings(k, roads)
        if not arms:
            continue
        paths = {i: _path_from(roads[i], k) for _, i in arms}
        bands = {i: _band(p.sub(0.0, min(60.0, 0.45 * p.length_m)), -roads[i].half_width_m, roads[i].half_width_m)
                 for i, p in paths.items()}
        overlap = max(roads[i].half_width_m for _, i in arms)
        ids = [i for _, i in arms]
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                inter = bands[ids[a]].intersection(bands[ids[b]])
                if not inter.is_empty:
                    pts = np.concatenate([np.asarray(g.exterior.coords) for g in getattr(inter, "geoms", [inter])
                                          if isinstance(g, Polygon)] or [np.zeros((0, 2))])
                    if len(pts):
                        overlap = max(overlap, float(np.linalg.norm(pts - nodes[k], axis=1).max()))
        angles = [(h1 - h0) % (2 * np.pi) for (h0, _), (h1, _) in zip(arms, arms[1:] + arms[:1], strict=True)]
        corners = [a for a in angles if 1e-3 < a < np.pi - 1e-3] if len(arms) > 1 else []
        if corners:
            radius[k] = min(radius[k], 18.0 * np.tan(min(corners) / 2))
        fillet = max((radius[k] / np.tan(a / 2) for a in corners), default=0.0)
        reach[k] = overlap + fillet + 1.0
    return reach, radius


def _junction_polygon(node_xy: np.ndarray, arms: list[tuple[Path2D, float, float]], reach_m: float,
                      kerb_radius_m: float) -> Polygon:
    """A junction: the full-width stubs of its arms out to `reach_m`, closed by the kerb
    radius (a dilation then an erosion fills each corner between two arms with an arc of
    that radius and leaves convex corners as they are); one simple polygon. Each arm is
    (path leaving the junction, left kerb distance, right kerb distance) where it meets
    the junction."""
    stubs = [_band(p.sub(0.0, min(reach_m + 0.3, p.length_m)), -right, left) for p, left, right in arms]
    union = unary_union(stubs + [Point(node_xy).buffer(1.0)])
    closed = union.buffer(kerb_radius_m, quad_segs=8).buffer(-kerb_radius_m, quad_segs=8)
    return _largest(closed if not closed.is_empty else union).simplify(0.02)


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


MARKINGS = ("full", "no_edge", "none")


def with_markings(seed: int, roads: list[Road], cfg: VariedConfig) -> list[Road]:
    """`roads` with their `markings`, `lane_lines` and `centre_line` drawn
    (`VariedConfig.unmarked_fraction`, `edge_line_fraction`, `solid_lane_line_fraction`,
    `solid_centre_line_fraction`), each from a stream of its own: the world's geometry for a
    seed, and the markings drawn before solid lane lines and solid centre lines, stay what
    they were without them."""
    rng = np.random.default_rng([seed, 2])
    solid_rng = np.random.default_rng([seed, 3])
    centre_rng = np.random.default_rng([seed, 4])
    out = []
    for road in roads:
        unmarked, edge = rng.random(2)
        solid, solid_centre = solid_rng.random(), centre_rng.random()
        if road.median == "none" and unmarked < cfg.unmarked_fraction:
            markings = "none"
        else:
            markings = "full" if edge < cfg.edge_line_fraction else "no_edge"
        lane_lines = "solid" if road.lanes_per_direction >= 2 and solid < cfg.solid_lane_line_fraction else "dashed"
        one_lane = road.lanes_per_direction == 1 and road.median == "none"
        centre_line = "solid" if one_lane and solid_centre < cfg.solid_centre_line_fraction else "dashed"
        out.append(replace(road, markings=markings, lane_lines=lane_lines, centre_line=centre_line))
    return out


def painted(road: Road, role: str, mark: str) -> str:
    """The mark type a lane boundary of `road` gets: `mark` where its `markings` paint
    that `role` ("centre", "lane" between two lanes of one direction, "pocket" between a
    turn pocket and the through lane beside it, or "edge"), else "NONE"; a dashed lane line
    is solid on a road whose `lane_lines` are (a pocket's line stays as drawn)."""
    if road.markings == "none" or (role == "edge" and road.markings == "no_edge"):
        return "NONE"
    if role == "lane" and mark == "DASHED_WHITE" and road.lane_lines == "solid":
        return "SOLID_WHITE"
    return mark


def _lanes_and_crossings(roads: list[Road], radii: np.ndarray):
    lanes: list[LaneSegment] = []
    crossings: list[tuple[np.ndarray, np.ndarray]] = []
    next_id = 1
    for road in roads:
        centre = _trimmed(road, radii)
        if centre is None:
            continue
        n, width = road.lanes_per_direction, road.lane_width_m
        centre_mark = _centre_mark(road)
        for side in (+1, -1):  # +1: lanes right of the centreline (forward direction)
            for k in range(n):
                inner = road.median_m / 2 + k * width
                outer = road.median_m / 2 + (k + 1) * width
                inner_mark = painted(road, "centre", centre_mark) if k == 0 else painted(road, "lane", "DASHED_WHITE")
                outer_mark = painted(road, "edge", "SOLID_WHITE") if k == n - 1 else painted(road, "lane",
                                                                                             "DASHED_WHITE")
                if k == n - 1 and outer_mark == "NONE":
                    outer = kerb_lane_edge_m(road, outer)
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


def kerb_lane_edge_m(road: Road, lane_edge_m: float | np.ndarray) -> float | np.ndarray:
    """Where the outermost lane of `road` ends when no edge line bounds it: at the kerb, its
    parking strip taken in, as Argoverse 2 draws it (the shared Pittsburgh log: 63 of its 71
    lanes with an unmarked right boundary end within 0.5 m of the road edge, some 8.8 m wide;
    those with a white edge line end 0.8-9 m inside it); `lane_edge_m`, the lane's painted
    width, where the road has no parking."""
    return lane_edge_m + (PARKING_WIDTH_M if road.parking else 0.0)


def _centre_mark(road: Road) -> str:
    """Mark type of each direction's innermost lane boundary: a single yellow line along
    either edge of a median (the two are `median_m` apart), otherwise the centreline's: double
    solid on wider roads, one line as `Road.centre_line` says on roads of one lane each way."""
    if road.median != "none":
        return "SOLID_YELLOW"
    if road.lanes_per_direction >= 2:
        return "DOUBLE_SOLID_YELLOW"
    return "SOLID_YELLOW" if road.centre_line == "solid" else "DASHED_YELLOW"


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
            lane_edge = road.lane_edge_m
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
