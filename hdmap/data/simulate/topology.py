"""The simulated city's lane graph, as Argoverse 2 stores it.

`with_lane_graph` takes the lane segments the layouts build along their roads and adds
what an Argoverse 2 map archive holds besides:

- pieces: a lane bounded by unpainted lines only (an unmarked street) is cut into pieces
  about as long as Argoverse 2's segments (`PIECE_M`); painted lanes stay whole (a road
  between two junctions, or between a detailed road's tapers), since a cut would restart
  a dashed line's dashes and cap a solid one, and the images and ground truth would change;
- successors (the writer derives predecessors): a lane continues into the lane whose
  start is its end, both boundaries within `MATCH_M`; a lane that ends (or begins) with
  no width, the taper of a lane drop or the start of a turn pocket, continues into (or
  from) the lane beside it whose boundary ends there, as Argoverse 2 links a merge;
- left and right neighbours: the lanes sharing a boundary, in either direction, as in
  Argoverse 2 (the shared Pittsburgh log: 54 of its neighbours run the same way, 18 against);
- junction lanes (`is_intersection`, marks "NONE", so they paint nothing) from each lane
  arriving at a junction to lanes leaving it on the other arms. Straight on is the arm
  turning least when it turns less than `STRAIGHT_DEG` (and any turning less than
  `TURN_DEG`), or when all arms turn the same way (a bend, a fork): lane by lane from the
  inner lane out, the outer lanes of the wider side sharing or spreading from its outermost
  lane. Then left from the innermost lane (a turn pocket, which turns only, where there is
  one) into the innermost, right from the outermost into the outermost; with no way
  straight on (the stem of a T) the inner half of the lanes turns left and the outer half
  right. No U-turns, nor turns sharper than `MAX_TURN_DEG`. Their boundaries are cubic
  curves tangent to the lanes they join (`_curve`), drawn in towards the junction where the
  first try leaves the drivable area (a kerb's radius tighter than the lanes' corner).

Slip lanes stay unlinked: they leave and join their arms beside a lane mid-segment, and
cutting that lane would restart the dashes of its painted lines. Painting reads only mark
types, so nothing this module adds or moves is painted.
"""

from __future__ import annotations

from dataclasses import replace
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.ops import unary_union

from hdmap.data.records import LaneSegment
from hdmap.geometry.curves import bernstein, corner_handles

if TYPE_CHECKING:
    from hdmap.data.simulate.world import World

MATCH_M = 0.05        # boundary ends this close are one point
ZERO_WIDTH_M = 0.05   # a lane end narrower than this has no width
TURN_DEG = 30.0       # arms turning less are straight on (lanelet2_convert's turn_direction)
STRAIGHT_DEG = 60.0   # the arm turning least is straight on when it turns less than this
MAX_TURN_DEG = 150.0  # sharper turns (nearly back) get no junction lane
HANDLES = (2 / 3, 0.5, 0.35, 0.85)   # junction lane handles tried (`_curve`), the first that keeps it on the road
PIECE_M = 15.0        # unpainted lanes are cut about this long (Argoverse 2's median segment: 14.6 m)
MOUTH_M = 1.0         # a lane end this close (along the road) to where the road meets a junction is at it


def with_lane_graph(world: World) -> None:
    """Give `world.lanes` pieces, successors, neighbours and junction lanes (module
    docstring), in place; the lanes already there keep their ids (a cut lane's first piece),
    order, marks and painted boundaries."""
    slips = {s.lane_id for s in world.features.slip_lanes} if world.features is not None else set()
    pockets = {i for p in world.features.pockets for i in p.lane_ids} if world.features is not None else set()
    lanes = _pieces(world.lanes, slips)
    junction = _junction_lanes(world, lanes, slips, pockets)
    lanes = _neighbours(_successors(lanes + junction))
    world.lanes[:] = lanes


def _pieces(lanes: list[LaneSegment], skip: set[int]) -> list[LaneSegment]:
    """`lanes` with each lane bounded by unpainted ("NONE") lines only cut into pieces of
    about `PIECE_M`, as long as Argoverse 2's segments, at vertices (the lanes of a road side
    share their vertices, so neighbours are cut at the same cross-sections). Painted lanes
    stay whole: a cut restarts a dashed line's dashes and adds a cap to a solid one."""
    out: list[LaneSegment] = []
    next_id = max((la.id for la in lanes), default=0) + 1
    for la in lanes:
        n = len(la.left_boundary_m)
        length = float(np.linalg.norm(np.diff(_xy(la.left_boundary_m), axis=0), axis=1).sum())
        count = int(round(length / PIECE_M))
        if la.id in skip or la.is_intersection or {la.left_mark_type, la.right_mark_type} != {"NONE"} \
                or len(la.right_boundary_m) != n or count < 2 or n < 2 * count + 1:
            out.append(la)
            continue
        cuts = np.round(np.linspace(0, n - 1, count + 1)).astype(int)
        for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            out.append(replace(la, id=la.id if k == 0 else next_id, left_boundary_m=la.left_boundary_m[a:b + 1],
                               right_boundary_m=la.right_boundary_m[a:b + 1]))
            next_id += k > 0
    return out


def _xy(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, np.float64)[:, :2]


def _direction(a: np.ndarray, at_end: bool) -> np.ndarray:
    """Unit direction of a polyline at its end (or start)."""
    d = a[-1] - a[-2] if at_end else a[1] - a[0]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _lane_direction(lane: LaneSegment, at_end: bool) -> np.ndarray:
    d = _direction(_xy(lane.left_boundary_m), at_end) + _direction(_xy(lane.right_boundary_m), at_end)
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _successors(lanes: list[LaneSegment]) -> list[LaneSegment]:
    ends = np.array([[*_xy(la.left_boundary_m)[-1], *_xy(la.right_boundary_m)[-1]] for la in lanes])
    starts = np.array([[*_xy(la.left_boundary_m)[0], *_xy(la.right_boundary_m)[0]] for la in lanes])
    heading_end = np.array([_lane_direction(la, True) for la in lanes])
    heading_start = np.array([_lane_direction(la, False) for la in lanes])
    # Candidates: starts with a bound's start point near one of the end's bound end points.
    tree = cKDTree(np.vstack([starts[:, :2], starts[:, 2:]]))
    near = [set(tree.query_ball_point(ends[i, :2], MATCH_M)) | set(tree.query_ball_point(ends[i, 2:], MATCH_M))
            for i in range(len(lanes))]
    zero_end = np.linalg.norm(ends[:, :2] - ends[:, 2:], axis=1) < ZERO_WIDTH_M
    zero_start = np.linalg.norm(starts[:, :2] - starts[:, 2:], axis=1) < ZERO_WIDTH_M
    out = []
    for i, la in enumerate(lanes):
        e, found = ends[i], set()
        for j in {k % len(lanes) for k in near[i]} - {i}:
            if heading_start[j] @ heading_end[i] <= np.cos(np.radians(TURN_DEG)):
                continue
            both = np.linalg.norm(starts[j, :2] - e[:2]) < MATCH_M and np.linalg.norm(starts[j, 2:] - e[2:]) < MATCH_M
            # A lane ending without width merges into the lane whose bound ends there; a lane
            # beginning without width splits from the lane whose bound ends there.
            if both or zero_end[i] or zero_start[j]:
                found.add(j)
        out.append(replace(la, successors=tuple(sorted(lanes[j].id for j in found))))
    return out


def _neighbours(lanes: list[LaneSegment]) -> list[LaneSegment]:
    """Lanes beside each other: one's right boundary the other's left (same direction), or
    both left boundaries the same line reversed (opposite directions)."""

    def key(a: np.ndarray) -> tuple:
        return tuple(np.round(_xy(a)[[0, -1]].ravel() / MATCH_M).astype(int))

    lefts: dict[tuple, list[int]] = {}
    rights: dict[tuple, list[int]] = {}
    for i, la in enumerate(lanes):
        if not la.is_intersection:
            lefts.setdefault(key(la.left_boundary_m), []).append(i)
            rights.setdefault(key(la.right_boundary_m), []).append(i)

    def beside(index: dict, line: np.ndarray, own: int, side: str) -> int | None:
        found = [lanes[j].id for j in index.get(key(line), [])
                 if j != own and _same(getattr(lanes[j], f"{side}_boundary_m"), line)]
        return found[0] if found else None

    out = []
    for i, la in enumerate(lanes):
        left = right = None
        if not la.is_intersection:
            right = beside(lefts, la.right_boundary_m, i, "left")
            left = beside(rights, la.left_boundary_m, i, "right")
            if left is None:   # the lane the other way, sharing the line between them
                left = beside(lefts, la.left_boundary_m[::-1], i, "left")
        out.append(replace(la, left_neighbor_id=left, right_neighbor_id=right))
    return out


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = _xy(a), _xy(b)
    return a.shape == b.shape and bool(np.abs(a - b).max() < MATCH_M)


def _mouths(world: World, lanes: list[LaneSegment], skip: set[int]) -> dict[tuple[int, int], tuple[list, list]]:
    """Per (junction, road): the lanes arriving there and those leaving, each (index, lateral
    offset from the road's centreline), inner lanes first."""
    keep = np.array([la.id not in skip and not la.is_intersection for la in lanes])
    mids = {end: np.array([(_xy(la.left_boundary_m)[-1 if end else 0] + _xy(la.right_boundary_m)[-1 if end else 0]) / 2
                           for la in lanes]) for end in (True, False)}
    dirs = {end: np.array([_lane_direction(la, end) for la in lanes]) for end in (True, False)}
    out: dict[tuple[int, int], tuple[list, list]] = {}
    for ri, road in enumerate(world.roads):
        if road.start == road.end:
            continue
        path = road.path
        for node in (road.start, road.end):
            s_mouth = world.node_reach_m(node) if node == road.start else path.length_m - world.node_reach_m(node)
            p, h = path.point_at(s_mouth), float(path.heading_at(s_mouth))
            t, n = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
            groups = []
            for end in (True, False):   # lanes ending here (arriving), then those starting here
                rel = mids[end] - p
                lateral = np.abs(rel @ n)
                towards = dirs[end] @ t
                inwards = towards > 0.5 if node == road.end else towards < -0.5
                at = keep & (np.abs(rel @ t) < MOUTH_M) & (lateral < road.half_width_m + road.lane_width_m + 1.0) \
                    & (inwards == end) & (np.abs(towards) > 0.5)
                groups.append(sorted(((int(i), float(lateral[i])) for i in np.flatnonzero(at)), key=lambda x: x[1]))
            out[(node, ri)] = (groups[0], groups[1])
    return out


def _junction_lanes(world: World, lanes: list[LaneSegment], slips: set[int], pockets: set[int]) -> list[LaneSegment]:
    mouths = _mouths(world, lanes, slips)
    area = unary_union(world.drivable).buffer(0.5)
    shapely.prepare(area)
    next_id = max((la.id for la in lanes), default=0) + 1
    out: list[LaneSegment] = []
    for node in range(len(world.nodes)):
        arms = [(ri, mouths[(node, ri)]) for ri in world.incident_roads(node) if (node, ri) in mouths]
        for ri, (arriving, _) in arms:
            if not arriving:
                continue
            entry = [i for i, _ in arriving]
            h_in = _lane_direction(lanes[entry[-1]], True)
            turns = []
            for rj, (_, leaving) in arms:
                if rj != ri and leaving:
                    h_out = _lane_direction(lanes[leaving[0][0]], False)
                    turn = float(np.degrees(np.arctan2(h_in[0] * h_out[1] - h_in[1] * h_out[0], h_in @ h_out)))
                    if abs(turn) <= MAX_TURN_DEG:
                        turns.append((turn, [i for i, _ in leaving]))
            for a, b in _pairs(entry, [i for i in entry if lanes[i].id in pockets], turns):
                out.append(_connector(next_id, lanes[a], lanes[b], area))
                next_id += 1
    return out


def _pairs(entry: list[int], pocket: list[int], turns: list[tuple[float, list[int]]]) -> list[tuple[int, int]]:
    """(arriving lane, leaving lane) pairs of one approach (module docstring): `entry` its
    lanes inner first, `pocket` those of them that are turn pockets, `turns` (turn in degrees,
    left positive; the leaving lanes inner first) per other arm."""
    ahead = min((abs(t) for t, _ in turns), default=180.0)
    one_side = len({t > 0 for t, _ in turns}) == 1
    straight = {t for t, _ in turns if abs(t) < TURN_DEG or (abs(t) == ahead and (ahead < STRAIGHT_DEG or one_side))}
    through = [i for i in entry if i not in pocket] or entry
    if pocket and not any(t > 0 and t not in straight for t, _ in turns):
        pocket, through = [], entry   # no left turn here: the pocket goes straight on
    half = (len(through) + 1) // 2
    left_from = pocket + (through[:half] if not straight else [] if pocket else entry[:1])
    right_from = through[-1:] if straight else through[half:] or through[-1:]
    pairs = []
    for turn, exits in turns:
        if turn in straight:
            pairs += [(a, exits[min(k, len(exits) - 1)]) for k, a in enumerate(through)]
            pairs += [(through[-1], b) for b in exits[len(through):]]   # a wider road: the outer lane spreads
        elif turn > 0:
            pairs += [(a, exits[min(k, len(exits) - 1)]) for k, a in enumerate(left_from)]
        else:
            pairs += [(a, exits[max(len(exits) - len(right_from) + k, 0)]) for k, a in enumerate(right_from)]
    return pairs


def _connector(lane_id: int, a: LaneSegment, b: LaneSegment, area) -> LaneSegment:
    """A junction lane from the end of `a` to the start of `b`, its bounds as far inside the
    drivable `area` (a prepared shapely geometry) as the handles of `HANDLES` take them."""
    ends = [(_xy(fa), _xy(fb)) for fa, fb in ((a.left_boundary_m, b.left_boundary_m),
                                            (a.right_boundary_m, b.right_boundary_m))]
    chord = max(float(np.linalg.norm(fb[0] - fa[-1])) for fa, fb in ends)
    turn = float(np.degrees(np.arccos(np.clip(_lane_direction(a, True) @ _lane_direction(b, False), -1.0, 1.0))))
    n = int(np.clip(np.ceil(max(chord, turn / 3)), 4, 80)) + 1   # a point every metre, or 3 degrees of turn
    best, best_inside = None, -1.0
    for k in HANDLES:
        left, right = (_curve(fa[-1], _direction(fa, True), fb[0], _direction(fb, False), n, k) for fa, fb in ends)
        mid = (left + right) / 2
        inside = float(shapely.contains_xy(area, mid[:, 0], mid[:, 1]).mean())
        if inside > best_inside + 1e-9:
            best, best_inside = (left, right), inside
        if inside == 1.0:
            break
    z = np.zeros((n, 1))
    return LaneSegment(lane_id, np.hstack([best[0], z]), np.hstack([best[1], z]), "NONE", "NONE",
                       is_intersection=True)


def _curve(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray, n: int, k: float = 2 / 3) -> np.ndarray:
    """(n, 2) points (n >= 4) of a cubic Bezier from `p0` leaving along `d0` to `p1` arriving
    along `d1` (its ends exactly `p0` and `p1`).

    Where the two lines meet ahead of `p0` and behind `p1`, at `q`, the handles reach `k`
    of the way to `q` (2/3: the quadratic curve with control point `q`, which stays in the
    triangle of the three points; less: nearer the chord); else (nearly parallel lines, a
    lane shifted sideways) they are `k / 2` of the chord.
    """
    handles = corner_handles(p0, d0, p1, d1, k)
    h0, h1 = handles if handles is not None else (k / 2 * float(np.linalg.norm(p1 - p0)),) * 2
    out = _bernstein(n) @ np.stack([p0, p0 + h0 * d0, p1 - h1 * d1, p1])
    out[0], out[-1] = p0, p1
    return out


@lru_cache(maxsize=128)
def _bernstein(n: int) -> np.ndarray:
    """(n, 4) cubic Bernstein weights at n parameters from 0 to 1, two of them close to the
    ends as well: the first and last pieces run along the lanes joined."""
    out = bernstein(np.unique(np.concatenate([np.linspace(0.0, 1.0, n - 2), [0.01, 0.99]])))
    out.setflags(write=False)
    return out
