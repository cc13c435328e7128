"""The "detailed" layout: the varied city plus road features of real Argoverse 2 maps.

`generate_detailed_world` builds the varied city of a seed (the same junctions and roads,
the same random draws) and adds, from a second generator seeded `[seed, 1]`:

- turn pockets: a road of 1-3 lanes per direction widens by one lane on its inner
  (median) side over the last 25-50 m before a junction, a taper then a full-width lane;
  the through lanes shift outward with the kerb (`TurnPocket`);
- lane drops: one direction gains or loses its outer lane mid-road over a taper
  (`LaneDrop`; a merge seen one way is a split seen the other);
- bus bays: the kerb steps back ~3 m over 20-30 m with tapers, sometimes with a bus (`BusStop`);
- parking lots: a drivable rectangle behind the sidewalk, reached by a driveway, with
  cars in rows of stalls (`ParkingLot`);
- driveways: 3-6 m drivable stubs across the sidewalk (a kerb cut) towards a building (`Driveway`);
- slip lanes: a right-turn bypass across a junction corner, a kerbed island between it
  and the junction (a hole in the drivable union, like a raised median) (`SlipLane`).

Every feature is part of the map archive the readers parse: simple drivable polygons,
lane segments with mark types (a pocket gets its own segments: dashed white along its
taper, solid white along its full width), crossings spanning the widened road.

Positions along a road are arc lengths `s` on `Road.path`; a road's side is +1 for the
lanes right of the path (travelling along it) and -1 for the lanes left of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union
from shapely.prepared import prep

from hdmap.data.records import LaneSegment
from hdmap.data.simulate.paths import Path2D
from hdmap.data.simulate.topology import with_lane_graph
from hdmap.data.simulate.world import (
    KERB_WIDTH_M,
    PARKING_WIDTH_M,
    SIDEWALK_WIDTH_M,
    Actor,
    Building,
    Road,
    VariedConfig,
    World,
    _band,
    _centre_mark,
    _junction_polygon,
    _junction_reach,
    _largest,
    _parked_vehicles,
    _path_from,
    _rect,
    _straighten_crowded_arms,
    _trimmed,
    _varied_graph,
    _varied_road,
    _xyz,
    kerb_lane_edge_m,
    painted,
    place_buildings,
    random_vehicle,
    simulated_city,
    with_markings,
)
from hdmap.errors import ConfigError

STALL_WIDTH_M = 2.6
STALL_DEPTH_M = 5.5
AISLE_M = 6.5
BAY_DEPTH_M = 3.0


@dataclass(frozen=True)
class DetailedConfig:
    """How often and how large the features of a "detailed" city are (module docstring).

    Attributes:
        pocket_fraction: share of junction approaches of 1-3 lane roads without parking
            that get a turn pocket.
        pocket_m: (min, max) pocket length, taper included, ending at the junction.
        pocket_taper_m: (min, max) length of the pocket's taper.
        lane_drop_fraction: share of roads of 2+ lanes per direction without parking
            where one direction gains or loses its outer lane mid-road.
        lane_drop_taper_m: (min, max) length of that taper.
        bus_stop_fraction: share of roads without parking with a bus bay on one side.
        bus_stop_m: (min, max) length of a bay's full-depth part.
        bus_fraction: share of bus bays with a bus standing in them.
        parking_lots: parking lots tried per city (those that fit are kept).
        parking_lot_m: (min, max) length of a lot's sides.
        lot_occupancy: share of stalls with a car.
        driveways_per_100m: driveways tried per 100 m of each road side.
        driveway_width_m: (min, max) width of a driveway.
        slip_lane_fraction: share of junction corners of 60-120 degrees between roads
            without parking that get a slip lane.
    """

    pocket_fraction: float = 0.5
    pocket_m: tuple[float, float] = (25.0, 50.0)
    pocket_taper_m: tuple[float, float] = (8.0, 15.0)
    lane_drop_fraction: float = 0.4
    lane_drop_taper_m: tuple[float, float] = (15.0, 35.0)
    bus_stop_fraction: float = 0.3
    bus_stop_m: tuple[float, float] = (20.0, 30.0)
    bus_fraction: float = 0.6
    parking_lots: int = 12
    parking_lot_m: tuple[float, float] = (20.0, 60.0)
    lot_occupancy: float = 0.6
    driveways_per_100m: float = 2.0
    driveway_width_m: tuple[float, float] = (3.0, 6.0)
    slip_lane_fraction: float = 0.3

    def __post_init__(self) -> None:
        for name in ("pocket_fraction", "lane_drop_fraction", "bus_stop_fraction", "bus_fraction", "lot_occupancy",
                     "slip_lane_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("pocket_m", "pocket_taper_m", "lane_drop_taper_m", "bus_stop_m", "parking_lot_m",
                     "driveway_width_m"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"{name} must be (min, max) with 0 < min <= max, got {(lo, hi)}")
        if self.pocket_taper_m[1] >= self.pocket_m[0]:
            raise ConfigError(f"pocket_taper_m {self.pocket_taper_m} must be shorter than pocket_m {self.pocket_m}")
        if self.parking_lots < 0 or self.driveways_per_100m < 0:
            raise ConfigError("parking_lots and driveways_per_100m must be >= 0")


@dataclass(frozen=True)
class TurnPocket:
    """A lane added on the inner side of one direction before a junction.

    Attributes:
        road, side, node: the road, its side (module docstring) and the junction ahead.
        taper_s, full_s, end_s: arc lengths on the road's path where the taper begins,
            where the pocket reaches `width_m`, and where it meets the junction.
        width_m: the pocket lane's full width (the road's lane width).
        lane_ids: its lane segments (taper, then full width).
    """

    road: int
    side: int
    node: int
    taper_s: float
    full_s: float
    end_s: float
    width_m: float
    lane_ids: tuple[int, ...] = ()


@dataclass(frozen=True)
class LaneDrop:
    """The outer lane of one direction ends or begins between two arc lengths.

    Attributes:
        road, side: where (module docstring).
        s_m: (2,) arc lengths of the taper, increasing along the path.
        width: (2,) the outer lane's width at those arc lengths as a share of the lane
            width: (1, 0) or (0, 1).
        lanes_before, lanes_after: lanes of that direction before and after the taper,
            in its direction of travel (fewer after: a merge; more: a split).
    """

    road: int
    side: int
    s_m: tuple[float, float]
    width: tuple[float, float]
    lanes_before: int
    lanes_after: int


@dataclass(frozen=True)
class BusStop:
    """A bay: the kerb of one side set back `depth_m` from `s_m[1]` to `s_m[2]`, with
    tapers from `s_m[0]` and to `s_m[3]`; `bus` is the track id of a bus in it, or None."""

    road: int
    side: int
    s_m: tuple[float, float, float, float]
    depth_m: float
    bus: str | None


@dataclass(frozen=True)
class Driveway:
    """A drivable stub from the carriageway across the sidewalk.

    Attributes:
        road, side, s_m: where it leaves the road.
        width_m: its width along the road.
        polygon: its drivable area (overlapping the carriageway a little).
        building: index in `World.buildings` of the building it leads to, or None.
    """

    road: int
    side: int
    s_m: float
    width_m: float
    polygon: Polygon
    building: int | None = None


@dataclass(frozen=True)
class ParkingLot:
    """A drivable rectangle off a road, joined to it by `driveway`, with parked cars
    (`actors`, track ids) in rows of stalls."""

    polygon: Polygon
    driveway: Driveway
    actors: tuple[str, ...]


@dataclass(frozen=True)
class SlipLane:
    """A right-turn bypass at junction `node`, from road `roads[0]` (arriving) to road
    `roads[1]` (leaving).

    Attributes:
        node, roads: where.
        polygon: its drivable area, tapers included.
        island: the kerbed island between it and the junction (not drivable).
        centre: (N, 2) its centreline in the direction of travel.
        width_m: its width.
        lane_id: its lane segment.
    """

    node: int
    roads: tuple[int, int]
    polygon: Polygon
    island: Polygon
    centre: np.ndarray
    width_m: float
    lane_id: int = 0


@dataclass
class DetailedFeatures:
    """The features added to a detailed city (`World.features`)."""

    pockets: list[TurnPocket] = field(default_factory=list)
    lane_drops: list[LaneDrop] = field(default_factory=list)
    bus_stops: list[BusStop] = field(default_factory=list)
    parking_lots: list[ParkingLot] = field(default_factory=list)
    driveways: list[Driveway] = field(default_factory=list)
    slip_lanes: list[SlipLane] = field(default_factory=list)


@dataclass
class _Side:
    """Cross-section of one direction along a road, as piecewise-linear knots in s."""

    lanes: int
    pocket: tuple[np.ndarray, np.ndarray] | None = None   # (s, width_m)
    drop: tuple[np.ndarray, np.ndarray] | None = None     # (s, share of the outer lane's width)
    bay: tuple[np.ndarray, np.ndarray] | None = None      # (s, kerb set-back m)
    busy: list[tuple[float, float]] = field(default_factory=list)

    def knots(self) -> list[float]:
        return [float(s) for k in (self.pocket, self.drop, self.bay) if k is not None for s in k[0]]

    def free(self, s0: float, s1: float, margin_m: float = 3.0) -> bool:
        return all(s1 + margin_m <= a or s0 - margin_m >= b for a, b in self.busy)


@dataclass
class RoadPlan:
    """The cross-section of a road of a detailed city along its path.

    Attributes:
        road: the varied road it widens or narrows.
        lo_s, hi_s: arc lengths where the road leaves its two junctions.
        sides: cross-section per side (+1, -1).
    """

    road: Road
    lo_s: float
    hi_s: float
    sides: dict[int, _Side]

    def _interp(self, s: np.ndarray, knots) -> np.ndarray:
        return np.zeros_like(s) if knots is None else np.interp(s, *knots)

    def pocket_m(self, side: int, s: np.ndarray) -> np.ndarray:
        return self._interp(s, self.sides[side].pocket)

    def lane_edge_m(self, side: int, s: np.ndarray) -> np.ndarray:
        """Distance from the centreline to the outer edge of the outermost lane."""
        sd, w = self.sides[side], self.road.lane_width_m
        outer = w * (self._interp(s, sd.drop) if sd.drop is not None else np.ones_like(s))
        return self.road.median_m / 2 + self.pocket_m(side, s) + (sd.lanes - 1) * w + outer

    def kerb_m(self, side: int, s: np.ndarray) -> np.ndarray:
        """Distance from the centreline to the kerb."""
        parking = PARKING_WIDTH_M if self.road.parking else 0.0
        return self.lane_edge_m(side, s) + parking + self._interp(s, self.sides[side].bay)

    def lanes_at(self, side: int, s: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(kind "pocket"/"through", inner, outer) offsets of the lanes of a side at `s`
        (lanes of zero width everywhere on `s` left out), from the centreline out."""
        sd, w, m = self.sides[side], self.road.lane_width_m, self.road.median_m / 2
        p = self.pocket_m(side, s)
        out = []
        if p.max() > 1e-6:
            out.append(("pocket", m + 0 * s, m + p))
        for k in range(sd.lanes):
            inner = m + p + k * w
            width = w * (self._interp(s, sd.drop) if k == sd.lanes - 1 and sd.drop is not None else np.ones_like(s))
            if width.max() > 1e-6:
                out.append(("through", inner, inner + width))
        return out

    def samples(self, s0: float, s1: float, side: int | None = None, step_m: float = 1.0) -> np.ndarray:
        """Arc lengths from `s0` to `s1` about `step_m` apart, with the knots in between."""
        n = max(2, int(np.ceil((s1 - s0) / step_m)) + 1)
        sides = [side] if side is not None else [1, -1]
        knots = [k for sd in sides for k in self.sides[sd].knots() if s0 < k < s1]
        return np.unique(np.concatenate([np.linspace(s0, s1, n), knots]))

    @cached_property
    def _normals(self) -> np.ndarray:
        return self.road.path.normals()

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points (N, 2) and unit left normals (N, 2) at arc lengths `s`,
        the normals interpolated between the path's vertices (smooth along curves)."""
        path = self.road.path
        pts = path.point_at(s)
        nv = self._normals
        n = np.column_stack([np.interp(s, path.arc_length_m, nv[:, 0]), np.interp(s, path.arc_length_m, nv[:, 1])])
        return pts, n / np.linalg.norm(n, axis=1, keepdims=True)

    def line(self, s: np.ndarray, side: int, offset_m: np.ndarray | float) -> np.ndarray:
        """(N, 2) points `offset_m` out from the centreline towards `side`."""
        pts, n = self.frame(s)
        return pts - side * np.asarray(offset_m, dtype=float).reshape(-1, 1) * n

    def band(self, s: np.ndarray, side: int, inner_m, outer_m) -> Polygon:
        """The strip of one side between two offsets (arrays over `s` or scalars)."""
        ring = np.vstack([self.line(s, side, np.broadcast_to(inner_m, s.shape)),
                          self.line(s, side, np.broadcast_to(outer_m, s.shape))[::-1]])
        poly = Polygon(ring)
        return poly if poly.is_valid else _largest(poly.buffer(0))

    def full_band(self, s: np.ndarray, extra_m: float = 0.0) -> Polygon:
        """The strip from kerb to kerb (plus `extra_m` each side)."""
        ring = np.vstack([self.line(s, -1, self.kerb_m(-1, s) + extra_m),
                          self.line(s, 1, self.kerb_m(1, s) + extra_m)[::-1]])
        poly = Polygon(ring)
        return poly if poly.is_valid else _largest(poly.buffer(0))

    def end_widths(self, node: int) -> tuple[float, float]:
        """(left, right) kerb distances of the road where it meets `node`, seen leaving
        the junction."""
        at_start = node == self.road.start
        s = np.array([self.lo_s if at_start else self.hi_s])
        left_side, right_side = (-1, 1) if at_start else (1, -1)
        return float(self.kerb_m(left_side, s)[0]), float(self.kerb_m(right_side, s)[0])


def generate_detailed_world(seed: int, config: VariedConfig | None = None, features: DetailedConfig | None = None,
                            city: str | None = None) -> World:
    """Build a "detailed" city from `seed` (see the module docstring); deterministic.

    Args:
        seed: seeds every random choice; the city's junctions and roads are those of
            `generate_varied_world(seed, config)`.
        config: road mix and density (defaults: `VariedConfig()`).
        features: frequency and size of the added features (defaults: `DetailedConfig()`).
        city: the world's city code; default `simulated_city(seed)`.
    """
    cfg, fcfg = config or VariedConfig(), features or DetailedConfig()
    rng = np.random.default_rng(seed)            # the varied city's draws, in their order
    frng = np.random.default_rng([seed, 1])      # the features' own
    nodes, edges = _varied_graph(rng, cfg)
    roads = [_varied_road(rng, cfg, nodes[a], nodes[b], a, b) for a, b in edges]
    roads = _straighten_crowded_arms(nodes, roads, np.radians(cfg.min_arm_angle_deg))
    roads = with_markings(seed, roads, cfg)
    kerb_draw = rng.uniform(*cfg.kerb_radius_m, len(nodes))
    wants = {(i, side): bool(frng.random() < fcfg.pocket_fraction)
             for i, r in enumerate(roads) for side in (1, -1) if r.lanes_per_direction <= 3 and not r.parking}
    # A turn pocket is a painted lane: its road is never an unmarked street.
    roads = [replace(r, markings="no_edge") if r.markings == "none" and (wants.get((i, 1)) or wants.get((i, -1)))
             else r for i, r in enumerate(roads)]
    # Junctions reach out far enough for their arms' widest end (a pocket adds a lane).
    widened = [replace(r, lanes_per_direction=r.lanes_per_direction + 1) if wants.get((i, 1)) or wants.get((i, -1))
               else r for i, r in enumerate(roads)]
    reach, kerb_r = _junction_reach(nodes, widened, kerb_draw)
    plans = [RoadPlan(r, float(reach[r.start]), float(r.path.length_m - reach[r.end]),
                      {1: _Side(r.lanes_per_direction), -1: _Side(r.lanes_per_direction)}) for r in roads]
    found = DetailedFeatures()
    for i, plan in enumerate(plans):
        for side in (1, -1):
            if wants.get((i, side)):
                pocket = add_turn_pocket(frng, fcfg, plan, i, side)
                if pocket is not None:
                    found.pockets.append(pocket)
        drop = add_lane_drop(frng, fcfg, plan, i)
        if drop is not None:
            found.lane_drops.append(drop)
        stop = add_bus_stop(frng, fcfg, plan, i)
        if stop is not None:
            found.bus_stops.append(stop)

    drivable, sidewalk, kerbs, medians, road_sidewalk = [], [], [], [], []
    owners: list[tuple[str, int]] = []  # ("road", i), ("junction", k) or ("slip", k) per drivable polygon
    for i, plan in enumerate(plans):
        r = plan.road
        if plan.hi_s - plan.lo_s <= 2.0:
            road_sidewalk.append(Polygon())
            continue
        s = plan.samples(plan.lo_s - 0.3, plan.hi_s + 0.3)
        m = r.median_m / 2
        carriageways = [plan.band(s, -1, m, plan.kerb_m(-1, s)), plan.band(s, 1, m, plan.kerb_m(1, s))] \
            if r.median == "raised" else [plan.full_band(s)]
        drivable.extend(carriageways)
        owners.extend([("road", i)] * len(carriageways))
        kerbs.extend(c.buffer(KERB_WIDTH_M, join_style="mitre") for c in carriageways)
        walk = plan.full_band(s, SIDEWALK_WIDTH_M)
        sidewalk.append(walk)
        road_sidewalk.append(walk)
        island = _trimmed(r, reach, extra_m=0.5)
        if r.median == "raised" and island is not None:
            medians.append(_band(island, -m, m))
    for k in range(len(nodes)):
        arms = [(plan, _path_from(plan.road, k)) for plan in plans if k in (plan.road.start, plan.road.end)]
        junction = _junction_polygon(nodes[k], [(p, *plan.end_widths(k)) for plan, p in arms], reach[k], kerb_r[k])
        drivable.append(junction)
        owners.append(("junction", k))
        kerbs.append(junction.buffer(KERB_WIDTH_M, join_style="mitre"))
        sidewalk.append(junction.buffer(SIDEWALK_WIDTH_M, join_style="round", quad_segs=4))
    lanes, crossings = detailed_lanes_and_crossings(plans, found.pockets)
    taken: list[Polygon] = []  # slip lanes, lots and driveways with their surroundings, houses
    for k in range(len(nodes)):
        for slip in add_slip_lanes(frng, fcfg, k, nodes[k], float(reach[k]), plans, drivable, owners, sidewalk):
            slip = replace(slip, lane_id=len(lanes) + 1)
            found.slip_lanes.append(slip)
            left, right = Path2D(slip.centre).offset(slip.width_m / 2), Path2D(slip.centre).offset(-slip.width_m / 2)
            lanes.append(LaneSegment(slip.lane_id, _xyz(left.points), _xyz(right.points), "NONE", "NONE"))
            drivable.append(slip.polygon)
            owners.append(("slip", k))
            kerbs.append(slip.polygon.buffer(KERB_WIDTH_M, join_style="mitre"))
            walk = slip.polygon.buffer(SIDEWALK_WIDTH_M, join_style="round", quad_segs=4)
            sidewalk.extend([walk, slip.island])
            taken.append(walk)

    actors: list[Actor] = []
    buildings: list[Building] = []
    streets = prep(unary_union(sidewalk).buffer(1.0))  # what lots and houses keep clear of
    for _ in range(fcfg.parking_lots):
        lot = add_parking_lot(frng, fcfg, plans, streets, taken)
        if lot is None:
            continue
        found.parking_lots.append(lot)
        drivable.extend([lot.polygon, lot.driveway.polygon])
        kerbs.append(lot.polygon.buffer(KERB_WIDTH_M, join_style="mitre"))
        sidewalk.append(lot.polygon.buffer(1.5, join_style="mitre"))
        taken.extend([lot.polygon.buffer(3.0), lot.driveway.polygon])
        actors.extend(_lot_cars(frng, fcfg, lot, plans[lot.driveway.road], len(found.parking_lots) - 1))
    found.parking_lots = [replace(lot, actors=tuple(a.track_id for a in actors if a.track_id.startswith(f"lot-{j}-")))
                          for j, lot in enumerate(found.parking_lots)]
    for i, plan in enumerate(plans):
        for side in (1, -1):
            for way in add_driveways(frng, fcfg, plan, i, side, road_sidewalk, taken):
                house = _building_behind(frng, plan, way, streets, taken)
                if house is not None:
                    way = replace(way, building=len(buildings))
                    buildings.append(house)
                    taken.append(Polygon(house.footprint))
                found.driveways.append(way)
                drivable.append(way.polygon)
                taken.append(way.polygon)
    lo, hi = nodes.min(0) - 40, nodes.max(0) + 40
    count = int(np.prod(hi - lo) / 1e4 * cfg.buildings_per_hectare)
    keep_out = unary_union([*sidewalk, *taken]).buffer(2.0)
    buildings += place_buildings(rng, keep_out, lambda: (rng.uniform(lo, hi), rng.uniform(0, np.pi)), count)
    world = World(nodes, roads, drivable, sidewalk, kerbs, lanes, crossings, buildings,
                  simulated_city(seed) if city is None else city, layout="detailed",
                  junction_reach_m=reach, kerb_radius_m=kerb_r, medians=medians, features=found)
    # Parked cars of the parking strips, except where a driveway cuts through the strip.
    ways = [w.polygon for w in found.driveways] + [lot.driveway.polygon for lot in found.parking_lots]
    cuts = prep(unary_union(ways)) if ways else None
    for a in _parked_vehicles(rng, cfg, roads, reach):
        xy, yaw = a.pose_at(0.0)
        if cuts is None or not cuts.intersects(Polygon(_rect(xy, yaw, a.size_m[0] + 1.0, a.size_m[1]))):
            world.actors.append(a)
    world.actors.extend(actors)
    for stop in found.bus_stops:
        if stop.bus is not None:
            world.actors.append(_bus(frng, plans[stop.road], stop))
    with_lane_graph(world)
    return world


def add_turn_pocket(rng: np.random.Generator, cfg: DetailedConfig, plan: RoadPlan, road: int,
                    side: int) -> TurnPocket | None:
    """A turn pocket on the inner side of `side` before the junction it drives to; None
    when the road is too short for it (it may take at most 40 % of the road)."""
    total = float(rng.uniform(*cfg.pocket_m))
    taper = float(rng.uniform(*cfg.pocket_taper_m))
    total = min(total, 0.4 * (plan.hi_s - plan.lo_s))
    if total < cfg.pocket_m[0]:
        return None
    width = plan.road.lane_width_m
    if side == 1:  # drives along the path, to the end node
        end, node = plan.hi_s, plan.road.end
        taper_s, full_s = end - total, end - total + taper
        knots = (np.array([taper_s, full_s]), np.array([0.0, width]))
        plan.sides[side].busy.append((taper_s, end + 1.0))
    else:
        end, node = plan.lo_s, plan.road.start
        taper_s, full_s = end + total, end + total - taper
        knots = (np.array([full_s, taper_s]), np.array([width, 0.0]))
        plan.sides[side].busy.append((end - 1.0, taper_s))
    plan.sides[side].pocket = knots
    return TurnPocket(road, side, node, taper_s, full_s, end, width)


def add_lane_drop(rng: np.random.Generator, cfg: DetailedConfig, plan: RoadPlan, road: int) -> LaneDrop | None:
    """Maybe one direction of a road of 2+ lanes (no parking) loses or gains its outer
    lane over a taper in the middle part of the road."""
    r = plan.road
    if r.lanes_per_direction < 2 or r.parking or rng.random() >= cfg.lane_drop_fraction:
        return None
    side = int(rng.choice([1, -1]))
    taper = float(rng.uniform(*cfg.lane_drop_taper_m))
    width = (1.0, 0.0) if rng.random() < 0.5 else (0.0, 1.0)
    mid = plan.lo_s + (plan.hi_s - plan.lo_s) * float(rng.uniform(0.35, 0.65))
    s0, s1 = mid - taper / 2, mid + taper / 2
    if s0 < plan.lo_s + 15.0 or s1 > plan.hi_s - 15.0 or not plan.sides[side].free(s0, s1, 10.0):
        return None
    plan.sides[side].drop = (np.array([s0, s1]), np.array(width))
    plan.sides[side].busy.append((s0, s1))
    n = r.lanes_per_direction
    along = width if side == 1 else width[::-1]  # in the direction of travel
    return LaneDrop(road, side, (s0, s1), width, n - 1 + int(along[0]), n - 1 + int(along[1]))


def add_bus_stop(rng: np.random.Generator, cfg: DetailedConfig, plan: RoadPlan, road: int) -> BusStop | None:
    """Maybe a bus bay on one side of a road without parking strips, clear of its other
    features, 15 m or more from the junctions."""
    if plan.road.parking or rng.random() >= cfg.bus_stop_fraction:
        return None
    side = int(rng.choice([1, -1]))
    full = float(rng.uniform(*cfg.bus_stop_m))
    taper = float(rng.uniform(8.0, 12.0))
    length = full + 2 * taper
    room = plan.hi_s - plan.lo_s - 30.0 - length
    if room <= 0:
        return None
    s0 = plan.lo_s + 15.0 + float(rng.uniform(0, room))
    knots = np.array([s0, s0 + taper, s0 + taper + full, s0 + length])
    bus = rng.random() < cfg.bus_fraction
    if not plan.sides[side].free(knots[0], knots[-1], 5.0):
        return None
    plan.sides[side].bay = (knots, np.array([0.0, BAY_DEPTH_M, BAY_DEPTH_M, 0.0]))
    plan.sides[side].busy.append((knots[0], knots[-1]))
    return BusStop(road, side, tuple(float(k) for k in knots), BAY_DEPTH_M, f"bus-{road}-{side}" if bus else None)


def _bus(rng: np.random.Generator, plan: RoadPlan, stop: BusStop) -> Actor:
    """A bus standing in the middle of a bay, facing the side's way."""
    category, size, color = random_vehicle(rng, (0.0, 0.0, 0.0, 1.0))
    s = np.array([(stop.s_m[1] + stop.s_m[2]) / 2])
    offset = plan.lane_edge_m(stop.side, s) + stop.depth_m / 2
    xy = plan.line(s, stop.side, offset)[0]
    heading = float(plan.road.path.heading_at(s[0])) + (0.0 if stop.side == 1 else np.pi)
    return Actor.parked(stop.bus, category, size, color, xy, heading)


def _side_towards(road: Road, node: int, arriving: bool) -> int:
    """The side of `road` whose lanes arrive at (or leave) junction `node`."""
    return (1 if node == road.end else -1) if arriving else (1 if node == road.start else -1)


def _s_from(road: Road, node: int, d_m: float) -> float:
    """The arc length on the road's path `d_m` from its end at `node`."""
    return d_m if node == road.start else road.path.length_m - d_m


def add_slip_lanes(rng: np.random.Generator, cfg: DetailedConfig, node: int, node_xy: np.ndarray, reach_m: float,
                   plans: list[RoadPlan], drivable: list[Polygon], owners: list[tuple[str, int]],
                   sidewalk: list[Polygon]) -> list[SlipLane]:
    """Slip lanes at the corners of junction `node`: traffic arriving on one arm turns
    right into the next arm counter-clockwise without entering the junction.

    The slip lane's centreline is a quadratic Bezier from a point beside the arriving
    arm's kerb, `reach_m` + 12-25 m out, to one beside the leaving arm's kerb, with its
    control point where the two kerb-parallel lines meet; a taper joins it to each arm.
    A corner is kept only where the region between slip lane and junction closes into an
    island at least 1.5 m wide and the slip lane touches no other road or slip lane.
    """
    roads = [p.road for p in plans]
    arms = []
    for i, r in enumerate(roads):
        if node in (r.start, r.end) and r.start != r.end:
            p = _path_from(r, node)
            d = p.point_at(min(8.0, p.length_m)) - p.points[0]
            arms.append((float(np.arctan2(d[1], d[0])), i))
    arms.sort()
    out: list[SlipLane] = []
    if len(arms) < 3:
        return out
    local = [j for j, poly in enumerate(drivable) if poly.distance(Point(node_xy)) < reach_m + 60.0]
    for (ha, a), (hb, b) in zip(arms, arms[1:] + arms[:1], strict=True):
        angle = (hb - ha) % (2 * np.pi)
        if a == b or not np.radians(60) <= angle <= np.radians(120) or roads[a].parking or roads[b].parking:
            continue
        if rng.random() >= cfg.slip_lane_fraction:
            continue
        width = float(rng.uniform(4.0, 5.0))
        ends = (float(rng.uniform(12.0, 25.0)), float(rng.uniform(12.0, 25.0)))
        taper = 10.0
        sides = (_side_towards(roads[a], node, True), _side_towards(roads[b], node, False))
        pts, kerbs, tapers = [], [], []
        ok = True
        for i, side, d in ((a, sides[0], ends[0]), (b, sides[1], ends[1])):
            plan = plans[i]
            s_join, s_far = _s_from(plan.road, node, reach_m + d), _s_from(plan.road, node, reach_m + d + taper)
            span = sorted((_s_from(plan.road, node, reach_m - 1.0), s_far))
            if not (plan.lo_s + 1.0 < min(s_join, s_far) and max(s_join, s_far) < plan.hi_s - 1.0) \
                    or not plan.sides[side].free(*span, 3.0) or (s_far > s_join) != (node == plan.road.start):
                ok = False
                break
            kerb = float(plan.kerb_m(side, np.array([s_join]))[0])
            pts.append(plan.line(np.array([s_join]), side, kerb + width / 2 - 0.3)[0])
            kerbs.append(kerb)
            tapers.append(Polygon([plan.line(np.array([s_far]), side, kerb - 0.3)[0],
                                   plan.line(np.array([s_join]), side, kerb + width - 0.3)[0],
                                   plan.line(np.array([s_join]), side, kerb - 0.3)[0]]))
        if not ok:
            continue
        # Control point: where the lines through both ends, parallel to their roads, meet.
        dirs = []
        for i, d in ((a, ends[0]), (b, ends[1])):
            p = _path_from(roads[i], node)
            h = float(p.heading_at(reach_m + d))
            dirs.append(-np.array([np.cos(h), np.sin(h)]))  # towards the junction
        m = np.column_stack([dirs[0], -dirs[1]])
        if abs(np.linalg.det(m)) < 0.3:
            continue
        t, u = np.linalg.solve(m, pts[1] - pts[0])
        if t <= 0 or u <= 0:
            continue
        control = pts[0] + t * dirs[0]
        tt = np.linspace(0.0, 1.0, 41)[:, None]
        centre = (1 - tt) ** 2 * pts[0] + 2 * (1 - tt) * tt * control + tt**2 * pts[1]
        path = Path2D(centre)
        band = _band(path, -width / 2, width / 2)
        slip = _largest(unary_union([band, *tapers]))
        near_other = [drivable[j] for j in local
                      if owners[j] not in (("road", a), ("road", b), ("junction", node))]
        if not slip.is_valid or any(slip.intersects(q) for q in near_other) \
                or any(slip.intersects(q.polygon) for q in out):
            continue
        union = unary_union([drivable[j] for j in local] + [slip])
        probe = Point(path.point_at(path.length_m / 2) + (node_xy - path.point_at(path.length_m / 2))
                      / max(np.linalg.norm(node_xy - path.point_at(path.length_m / 2)), 1e-9) * (width / 2 + 1.0))
        islands = [Polygon(r) for g in getattr(union, "geoms", [union]) for r in g.interiors]
        island = next((h for h in islands if h.contains(probe)), None)
        if island is None or island.buffer(-0.75).is_empty or island.area > 2000.0:
            continue
        for i, side, d in ((a, sides[0], ends[0]), (b, sides[1], ends[1])):
            plan = plans[i]
            plan.sides[side].busy.append(tuple(sorted((_s_from(plan.road, node, reach_m - 1.0),
                                                       _s_from(plan.road, node, reach_m + d + taper)))))
        out.append(SlipLane(node, (a, b), slip, island, centre, width))
    return out


def _local_rect(plan: RoadPlan, s_m: float, side: int, along: tuple[float, float],
                out: tuple[float, float]) -> Polygon:
    """A rectangle square to the road at `s_m`: `along` (from, to) metres along the road,
    `out` (from, to) metres from the centreline towards `side`."""
    pts, n = plan.frame(np.array([s_m]))
    t = np.array([n[0, 1], -n[0, 0]])  # tangent (the left normal turned clockwise)
    o = -side * n[0]
    corners = [pts[0] + a * t + d * o for a, d in ((along[0], out[0]), (along[1], out[0]),
                                                   (along[1], out[1]), (along[0], out[1]))]
    poly = Polygon(corners)
    return poly if poly.exterior.is_ccw else Polygon(corners[::-1])


def add_parking_lot(rng: np.random.Generator, cfg: DetailedConfig, plans: list[RoadPlan], streets,
                    taken: list[Polygon]) -> ParkingLot | None:
    """A parking lot behind the sidewalk of a random road side, joined to the road by a
    6 m driveway, shrunk (to no less than the least size) until it fits; None when
    nothing fits (other streets, lots, features)."""
    i = int(rng.integers(len(plans)))
    plan = plans[i]
    side = int(rng.choice([1, -1]))
    along, depth = (float(v) for v in rng.uniform(*cfg.parking_lot_m, 2))
    gap = float(rng.uniform(2.0, 5.0))
    s = float(plan.lo_s + rng.uniform(0.3, 0.7) * (plan.hi_s - plan.lo_s))
    shift = float(rng.uniform(-0.25, 0.25)) * along
    width = 6.0
    if plan.hi_s - plan.lo_s < 60.0 or not plan.sides[side].free(s - width / 2, s + width / 2, 6.0):
        return None
    kerb = float(plan.kerb_m(side, np.array([s]))[0])
    near = kerb + SIDEWALK_WIDTH_M + gap
    lo = cfg.parking_lot_m[0]
    for scale in (1.0, 0.75, 0.5):  # smaller where the first size does not fit
        a, d = max(lo, scale * along), max(lo, scale * depth)
        lot = _local_rect(plan, s, side, (scale * shift - a / 2, scale * shift + a / 2), (near, near + d))
        if not streets.intersects(lot) and not any(lot.intersects(t) for t in taken):
            break
    else:
        return None
    way = Driveway(i, side, s, width, _local_rect(plan, s, side, (-width / 2, width / 2), (kerb - 0.6, near + 0.5)))
    if any(way.polygon.intersects(t) for t in taken):
        return None
    plan.sides[side].busy.append((s - width / 2, s + width / 2))
    return ParkingLot(lot, way, ())


def _lot_cars(rng: np.random.Generator, cfg: DetailedConfig, lot: ParkingLot, plan: RoadPlan,
              index: int) -> list[Actor]:
    """Cars nose-in in rows of stalls parallel to the road: an aisle by the entrance,
    then pairs of rows back to back, each pair followed by an aisle when it fits."""
    way = lot.driveway
    ring = np.asarray(lot.polygon.exterior.coords)[:-1]
    pts, n = plan.frame(np.array([way.s_m]))
    t, o = np.array([n[0, 1], -n[0, 0]]), -way.side * n[0]
    rel = ring - pts[0]
    a0, a1 = (rel @ t).min(), (rel @ t).max()
    d0, d1 = (rel @ o).min(), (rel @ o).max()
    rows, d = [], d0 + AISLE_M
    while d + STALL_DEPTH_M <= d1 - 0.5:
        rows.append((d, +1.0))  # noses away from the road
        d += STALL_DEPTH_M
        if d + STALL_DEPTH_M + AISLE_M <= d1 - 0.5:
            rows.append((d, -1.0))
            d += STALL_DEPTH_M + AISLE_M
        else:
            break
    heading = float(np.arctan2(o[1], o[0]))
    cars = []
    stalls = np.arange(a0 + 1.0 + STALL_WIDTH_M / 2, a1 - 1.0 - STALL_WIDTH_M / 2 + 1e-6, STALL_WIDTH_M)
    for row, facing in rows:
        for a in stalls:
            if rng.random() >= cfg.lot_occupancy:
                continue
            category, size, color = random_vehicle(rng, (1.0, 0.0, 0.0, 0.0))
            xy = pts[0] + a * t + (row + STALL_DEPTH_M / 2) * o
            yaw = heading + (0.0 if facing > 0 else np.pi) + rng.normal(0, 0.04)
            cars.append(Actor.parked(f"lot-{index}-{len(cars)}", category, size, color, xy, yaw))
    return cars


def add_driveways(rng: np.random.Generator, cfg: DetailedConfig, plan: RoadPlan, road: int, side: int,
                  road_sidewalk: list[Polygon], taken: list[Polygon]) -> list[Driveway]:
    """Driveways of one road side: 3-6 m wide stubs from the kerb across the sidewalk and
    2-5 m on, where the kerb runs straight (no taper or bay) and nothing else is."""
    length = plan.hi_s - plan.lo_s - 24.0
    if length <= 0:
        return []
    others = [p for j, p in enumerate(road_sidewalk) if j != road and not p.is_empty]
    ways: list[Driveway] = []
    for _ in range(int(rng.poisson(cfg.driveways_per_100m * length / 100.0))):
        s = float(plan.lo_s + 12.0 + rng.uniform(0, length))
        width = float(rng.uniform(*cfg.driveway_width_m))
        beyond = float(rng.uniform(2.0, 5.0))
        if not plan.sides[side].free(s - width / 2, s + width / 2, 4.0):
            continue
        kerb = float(plan.kerb_m(side, np.array([s]))[0])
        poly = _local_rect(plan, s, side, (-width / 2, width / 2), (kerb - 0.6, kerb + SIDEWALK_WIDTH_M + beyond))
        if any(poly.intersects(p) for p in others) or any(poly.intersects(t) for t in taken) \
                or any(poly.distance(w.polygon) < 4.0 for w in ways):
            continue
        plan.sides[side].busy.append((s - width / 2, s + width / 2))
        ways.append(Driveway(road, side, s, width, poly))
    return ways


def _building_behind(rng: np.random.Generator, plan: RoadPlan, way: Driveway, streets,
                     taken: list[Polygon]) -> Building | None:
    """A house or garage at the far end of a driveway, square to the road, when it fits."""
    ring = np.asarray(way.polygon.exterior.coords)[:-1]
    pts, n = plan.frame(np.array([way.s_m]))
    o = -way.side * n[0]
    far = float(((ring - pts[0]) @ o).max())
    front = max(way.width_m + 2.0, float(rng.uniform(8.0, 16.0)))
    depth = float(rng.uniform(8.0, 14.0))
    poly = _local_rect(plan, way.s_m, way.side, (-front / 2, front / 2), (far + 0.5, far + 0.5 + depth))
    if streets.intersects(poly) or any(poly.intersects(t) for t in taken):
        return None
    tone = rng.uniform(0.35, 0.85)
    color = tuple(int(np.clip(255 * tone * c, 0, 255)) for c in rng.uniform(0.85, 1.15, 3))
    return Building(np.asarray(poly.exterior.coords)[:-1], float(rng.uniform(3.5, 9.0)), color)


def detailed_lanes_and_crossings(plans: list[RoadPlan], pockets: list[TurnPocket]):
    """Lane segments of every road, split wherever a side's cross-section changes (pocket
    and drop knots), and a zebra crossing across the kerb-to-kerb width at each end.

    Marks: the centre (or median) line on the innermost lane's left; solid white on the
    outermost lane's right; dashed white between lanes (solid on roads whose `lane_lines`
    are), except between a pocket and the through lane beside it: dashed along the taper,
    solid along the full-width part; each where the road's `markings` paint it (`painted`).
    Returns (lanes, crossings); each pocket's lane ids are filled in `pockets` in place.
    """
    lanes: list[LaneSegment] = []
    crossings: list[tuple[np.ndarray, np.ndarray]] = []
    pocket_ids: dict[tuple[int, int], list[int]] = {}
    for ri, plan in enumerate(plans):
        if plan.hi_s - plan.lo_s <= 2.0:
            continue
        centre_mark = _centre_mark(plan.road)
        for side in (1, -1):
            cuts = sorted({plan.lo_s, plan.hi_s, *(k for k in plan.sides[side].knots() if plan.lo_s < k < plan.hi_s)})
            for u, v in zip(cuts[:-1], cuts[1:], strict=True):
                if v - u < 0.5:
                    continue
                s = plan.samples(u, v, side)
                bounds = plan.lanes_at(side, s)
                full_pocket = bounds[0][0] == "pocket" and bool((bounds[0][2] - bounds[0][1]).min() > 0.5)
                # (role, mark) of the line between lane k and k + 1 (`painted`).
                between = [("pocket", "SOLID_WHITE" if full_pocket else "DASHED_WHITE") if bounds[k][0] == "pocket"
                           else ("lane", "DASHED_WHITE") for k in range(len(bounds) - 1)]
                for k, (kind, inner, outer) in enumerate(bounds):
                    road = plan.road
                    right_mark = painted(road, "edge", "SOLID_WHITE") if k == len(bounds) - 1 \
                        else painted(road, *between[k])
                    if k == len(bounds) - 1 and right_mark == "NONE":
                        outer = kerb_lane_edge_m(road, outer)
                    left = plan.line(s, side, inner)
                    right = plan.line(s, side, outer)
                    if side < 0:  # the lane runs against the path
                        left, right = left[::-1], right[::-1]
                    lane_id = len(lanes) + 1
                    lanes.append(LaneSegment(lane_id, _xyz(left), _xyz(right),
                                             painted(road, "centre", centre_mark) if k == 0
                                             else painted(road, *between[k - 1]), right_mark))
                    if kind == "pocket":
                        pocket_ids.setdefault((ri, side), []).append(lane_id)
        for s0 in (plan.lo_s + 1.5, plan.hi_s - 4.5):
            edges = []
            for s in (s0, s0 + 3.0):
                ss = np.array([s])
                edges.append(np.vstack([plan.line(ss, -1, plan.kerb_m(-1, ss)), plan.line(ss, 1, plan.kerb_m(1, ss))]))
            crossings.append((edges[0], edges[1]))
    for k, p in enumerate(pockets):
        ids = pocket_ids.get((p.road, p.side), [])
        pockets[k] = replace(p, lane_ids=tuple(ids if p.side == 1 else ids[::-1]))
    return lanes, crossings

