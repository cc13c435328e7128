"""The lane graph of a map's vectors: lanes between its lines, their driving directions,
successors, neighbours and the junction lanes that join them (city metres).

- Boundaries: the lane lines and road edges. Each is sampled every `STEP_M`; from each
  sample a ray goes out on either side, and the nearest other boundary it meets, running
  within `PARALLEL_DEG` of it, is the neighbour there when it lies `MIN_WIDTH_M` to
  `MAX_WIDTH_M` away (two lines), up to `MAX_EDGE_WIDTH_M` (one of them a road edge: as
  in Argoverse 2's maps, a lane beside the kerb takes in its parking strip or shoulder), or
  up to `MAX_UNMARKED_WIDTH_M` (two road edges: wider unmarked streets hold two lanes). A
  run of samples with one neighbour is a strip: a lane between two boundaries, as wide as
  the rays measured. Two boundaries with nothing between, wider apart than one lane and at
  most two (two road edges: at most `2 * MAX_EDGE_WIDTH_M`) for `WIDE_RUN_M`, hold two
  unmarked lanes: a virtual line down their middle parts them. Between two yellow lines
  lies a painted median, no lane. With the map's drivable
  area, a strip whose middle is off the road where observed (`_on_road`: across a raised
  median, between its kerbs or from a line along it to the far kerb) is no lane.
- Observed area: where one boundary of a lane leaves it (ends within `BORDER_M` of its
  edge) and the other goes on, a virtual line carries the lane on beside the other, as
  wide as it was, for up to `EXTEND_M` (a camera map's lines begin and end where it looked);
  a road edge with nothing across it before the observed area ends has a lane beside it on
  its drivable side, as wide as the map's lanes are (their median).
- The ego's own lane: where the ego drove beside a boundary with nothing across it within a
  lane (the camera saw one side of its lane, or nothing yet at the start of the drive), a
  virtual line one lane (the median width) off that boundary closes the lane it drove in.
- Lanelets: strips are cut into cross-sections where any strip of the road begins or ends
  (a cut on one boundary of a strip is carried over to its other boundary, until every
  strip's cuts match), so every lanelet's bounds are whole pieces of the map's lines,
  shared by the lanelets on either side (the same piece, in the same direction when they
  drive the same way), and successive lanelets of a strip share the cut's points.
- Driving direction, strip by strip, the first rule that applies: (1) the ego drove along
  it (poses inside it, heading within `PARALLEL_DEG`); (2) keep right of a yellow line:
  the nearest yellow line across the road (within `ACROSS_M`, no road edge between but
  within `KERB_SLACK_M` of the line: a median's yellow edge line) lies on the lane's left;
  (3) a street without lines, parted down its middle (two unmarked lanes between road
  edges), is two-way: the road edge on the lane's right; (4) the nearest pass of the ego
  along the road (within `ACROSS_M`) drives it: with the ego driving both ways a road
  without a yellow line is two-way, the lanes on each side of its middle taking the pass
  nearer to them, driven one way its lanes (parted by white lines) run alike; (5) a road
  edge is on the lane's right; (6) none: the lanelet is two-way (`one_way=no`). In (3) and
  (5) a median's kerb (`_median`: across it, past the off-road ground, observed road again
  within `MEDIAN_M`) is on the lane's left instead. Then lanes parted by a white line run
  alike: a strip of (5) or (6) bounded by painted lines or edges takes the direction of a
  strip beside it across a white line decided otherwise ("beside"), until none changes.
- Connections: a lanelet end without successor (an entry) is joined to a lanelet start
  without predecessor (an exit) ahead of it, within `JUNCTION_M`, turning less than
  `MAX_TURN_DEG`, on a path no road edge crosses and, for joins longer than `SEEN_JOIN_M`,
  at most `UNSEEN_SHARE` of which lies outside the observed area (a long join over ground
  never seen is a guess): per pair of arms, straight lanes each to
  the laterally nearest, `MAX_WIDTH_M` off at most (so lanes may merge or split across a
  gap), left turns from the leftmost lane to the leftmost, right turns rightmost to
  rightmost; and where the ego drove from an entry's end to the first exit it reached
  (`_ego_crossings`: within `EGO_NEAR_M` of both, at most `EGO_JUNCTION_M` of driving, so
  junctions wider than `JUNCTION_M` too), that pair; a junction lanelet (virtual bounds,
  cubic curves tangent to both lanes, their handles `TURN_HANDLE` of the way to the corner
  where the lanes' headings meet) carries `turn_direction`. Where a lane ends beside
  one that goes on (a merge: the exit shares a point with the entry's end), the exit's
  first lanelet is replaced by one lanelet per lane merging into it, all ending at its
  end; a lane that begins beside one (a split) likewise.
- The drive's ends: where a drive begins (ends) `WIDE_RUN_M` or more outside every
  lanelet and then enters one at its start (leaves one at its end, within
  `MAX_EDGE_WIDTH_M`), a lanelet along its path, as wide as that one, leads into it (out
  of it), rule "ego" (`_ego_ends`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import shapely
from shapely.geometry import LineString

from hdmap.data.records import LaneSegment
from hdmap.geometry.curves import bernstein, corner_handles
from hdmap.vectorize.elements import MapVectors

LANE_CENTERLINE = "lane_centerline"   # the GeoJSON class of a lane's centerline
STEP_M = 1.0
MIN_WIDTH_M = 2.6        # narrower strips are parking or bike lanes (Argoverse 2 lanes: 2.7 m and up)
MAX_WIDTH_M = 5.0        # between two lines
MAX_EDGE_WIDTH_M = 8.5   # beside a road edge: Argoverse 2's lanes take in the parking strip
MAX_UNMARKED_WIDTH_M = 6.0   # between two road edges: wider is two lanes (unmarked two-way streets)
PARALLEL_DEG = 30.0
MIN_LANE_M = 4.0         # shorter strips are not lanes
SNAP_M = 1.5             # cuts closer than this on one line are one cut
JOIN_M = 2.0             # a line ending this close to another's start continues it
ACROSS_M = 15.0
JUNCTION_M = 80.0        # the longest junction lanelet (simulated junctions: lanes meet them 11-50 m out)
MAX_TURN_DEG = 150.0
TURN_DEG = 30.0
TURN_HANDLE = 2 / 3      # a junction curve's handles: this share of the way to its corner
ARM_M = 15.0             # ends of one arm of a junction lie this close
WIDE_RUN_M = 10.0        # a gap of two lanes this long gets a virtual line
BORDER_M = 3.0           # a boundary ending this close to the observed area's edge left it
EGO_NEAR_M = 2.5         # an ego pose this close to a lane's end passed it
EGO_JUNCTION_M = 150.0   # the longest drive through a junction joined by the ego's pass
SEEN_JOIN_M = 45.0        # joins longer than this need the camera to have seen their path ...
UNSEEN_SHARE = 0.5       # ... but for at most this share of it
EXTEND_M = 30.0          # how far a lane is carried on beyond its boundary's end
ROAD_SAMPLES = 9         # points along a strip's middle tested for road
KERB_SLACK_M = 0.5       # a line this close beyond a road edge is still on its near side
MEDIAN_M = 12.0          # road again this close across a road edge: the edge is a median's
ROAD_SHARE = 0.5         # of them (where observed) drivable, or the strip is no lane
DOUBLE_SHARE = 0.8       # two strips sharing a bound and this much of their area are one lane


@dataclass(frozen=True, eq=False)
class Boundary:
    """A piece of a line between two cuts: the shared bound of the lanelets beside it.

    Attributes:
        start, end: node ids (`LaneGraph.nodes`) of its end points.
        inner_m: (M, 2) points between them.
        kind: "line_thin" (a lane line), "road_border" or "virtual".
        style, color: the lane line's (empty for the others).
    """

    start: int
    end: int
    inner_m: np.ndarray
    kind: str
    style: str = ""
    color: str = ""


@dataclass(frozen=True, eq=False)
class Lane:
    """A lanelet of the graph.

    Attributes:
        id: its id (1, 2, ...).
        left, right: (boundary index, reversed) of its bounds, each oriented in the driving
            direction.
        one_way: False where no rule gave a direction (drivable both ways).
        successors: ids of the lanelets that continue it.
        turn_direction: "straight", "left" or "right" for junction lanelets, else None.
        rule: which direction rule decided it ("ego", "yellow", "ego_pass", "road_edge",
            "beside", "none", or "connection").
    """

    id: int
    left: tuple[int, bool]
    right: tuple[int, bool]
    one_way: bool = True
    successors: tuple[int, ...] = ()
    turn_direction: str | None = None
    rule: str = ""


@dataclass(frozen=True, eq=False)
class LaneGraph:
    """Lanelets with shared bounds and points.

    Attributes:
        nodes_m: (K, 2) the boundaries' end points.
        boundaries: the pieces of every line (lanes' bounds among them).
        lanes: the lanelets.
    """

    nodes_m: np.ndarray
    boundaries: list[Boundary]
    lanes: list[Lane]
    _by_id: dict[int, Lane] = field(default_factory=dict, repr=False)
    _on_boundary: dict[int, list] = field(default_factory=dict, repr=False)   # boundary -> (lane, 0 left/1 right, ref)

    def __post_init__(self) -> None:
        self._by_id.update({lane.id: lane for lane in self.lanes})
        for lane in self.lanes:
            for side, ref in enumerate((lane.left, lane.right)):
                self._on_boundary.setdefault(ref[0], []).append((lane, side, ref))

    def lane(self, lane_id: int) -> Lane:
        return self._by_id[lane_id]

    def bound_m(self, ref: tuple[int, bool]) -> np.ndarray:
        """(N, 2) points of a bound (boundary index, reversed), in its lane's direction."""
        return _bound_points(self.nodes_m, self.boundaries, ref)

    def centerline_m(self, lane: Lane, count: int = 11) -> np.ndarray:
        """(count, 2) midpoints of the lane's bounds resampled evenly, in driving order."""
        return (_resampled(self.bound_m(lane.left), count) + _resampled(self.bound_m(lane.right), count)) / 2

    def width_m(self, lane: Lane) -> float:
        """Mean distance between the lane's bounds."""
        left, right = _resampled(self.bound_m(lane.left), 11), _resampled(self.bound_m(lane.right), 11)
        return float(np.linalg.norm(left - right, axis=1).mean())

    def neighbours(self, lane: Lane) -> tuple[int | None, int | None]:
        """(left, right) lanelet ids beside `lane`: those sharing its bound (in either
        direction, as Argoverse 2's neighbour ids; one driving alike first), None where
        there is none."""
        out = []
        for ref, other_side in ((lane.left, 1), (lane.right, 0)):
            alike = opposite = None
            for cand, side, cref in self._on_boundary.get(ref[0], ()):
                if cand is lane:
                    continue
                if side == other_side and cref[1] == ref[1]:
                    alike = alike or cand.id
                elif side != other_side and cref[1] != ref[1]:
                    opposite = opposite or cand.id
            out.append(alike or opposite)
        return out[0], out[1]


def _resampled(xy: np.ndarray, count: int) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], count)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])


def turn_of(heading_change_rad: float) -> str:
    """"left", "right" or "straight" of a heading change (counter-clockwise positive)."""
    deg = np.degrees(heading_change_rad)
    return "left" if deg > TURN_DEG else "right" if deg < -TURN_DEG else "straight"


def turn_direction(centerline_xy: np.ndarray) -> str:
    """`turn_of` the heading change of a centerline ((N, 2), in driving order) from its first
    quarter to its last."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centerline_xy, axis=0), axis=1))])
    if s[-1] <= 0:
        return "straight"
    at = [np.array([np.interp(t * s[-1], s, centerline_xy[:, k]) for k in range(2)]) for t in (0.0, 0.25, 0.75, 1.0)]
    a, b = at[1] - at[0], at[3] - at[2]
    return turn_of(float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))


def segment_centerline(lane: LaneSegment, count: int = 11) -> np.ndarray:
    """(count, 2) centerline of a map's lane segment: the midpoints of its two boundaries,
    each resampled at `count` points evenly along its length."""
    return (_resampled(lane.left_boundary_m[:, :2], count) + _resampled(lane.right_boundary_m[:, :2], count)) / 2


def _wrap(a: float | np.ndarray) -> float | np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


# --- boundaries and strips --------------------------------------------------------------


@dataclass
class _Line:
    xy: np.ndarray          # (N, 2) resampled every STEP_M
    s: np.ndarray           # (N,) arc length
    kind: str
    style: str = ""
    color: str = ""
    kerb: bool = False      # a virtual line standing for a road edge (a lane beside it may be as wide)

    @cached_property
    def geom(self) -> LineString:
        return LineString(self.xy)

    def tangent(self) -> np.ndarray:
        d = np.gradient(self.xy, axis=0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)

    def at(self, s: float) -> np.ndarray:
        return np.array([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])

    def heading(self, s: float) -> float:
        k = int(np.clip(np.searchsorted(self.s, s), 1, len(self.s) - 1))
        d = self.xy[k] - self.xy[k - 1]
        return float(np.arctan2(d[1], d[0]))


def _sampled(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, np.float64)[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / STEP_M)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])]), t


def _lines(vectors: MapVectors) -> list[_Line]:
    out = []
    for ln in vectors.lane_lines:
        out.append(_Line(*_sampled(ln.points_m), "line_thin", ln.style, ln.color))
    for e in vectors.road_edges:
        out.append(_Line(*_sampled(e.points_m), "road_border"))
    return [ln for ln in out if ln.s[-1] >= STEP_M]


def _rays(lines: list[_Line], tree: shapely.STRtree, i: int, reach_m: float) -> np.ndarray:
    """(N, 2, 4) per sample of line i and side (left, right): (neighbour index, distance,
    its arc length there, parallel 1/0), neighbour -1 where none within `reach_m`.
    `tree`: the STRtree of the lines' geometries."""
    line = lines[i]
    normals = line.tangent() @ np.array([[0.0, 1.0], [-1.0, 0.0]])   # rotate +90 degrees: left
    out = np.full((len(line.xy), 2, 4), -1.0)
    for side, sign in enumerate((1.0, -1.0)):
        a = line.xy + sign * normals * 0.2
        b = line.xy + sign * normals * reach_m
        rays = shapely.linestrings(np.stack([a, b], axis=1))
        hits_r, hits_l = tree.query(rays, predicate="intersects")
        for r, j in zip(hits_r, hits_l, strict=True):
            if j == i:
                continue
            hit = shapely.intersection(rays[r], lines[j].geom)
            if hit.is_empty:
                continue
            d = float(shapely.distance(shapely.points(line.xy[r]), hit))
            if out[r, side, 0] >= 0 and out[r, side, 1] <= d:
                continue
            sj = float(lines[j].geom.project(shapely.points(line.xy[r] + sign * normals[r] * d)))
            hj = lines[j].heading(sj)
            hi = np.arctan2(normals[r, 0], -normals[r, 1])
            parallel = abs(np.cos(hj - hi)) >= np.cos(np.radians(PARALLEL_DEG))
            out[r, side] = (j, d, sj, float(parallel))
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) index pairs (end exclusive) of the True runs of `mask`."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _max_width(a: _Line, b: _Line) -> float:
    """The widest one lane between `a` and `b` may be."""
    edges = sum(x.kind == "road_border" or x.kerb for x in (a, b))
    return (MAX_WIDTH_M, MAX_EDGE_WIDTH_M, MAX_UNMARKED_WIDTH_M)[edges]


def _virtual_lines(lines: list[_Line]) -> list[_Line]:
    """Virtual lines down the middle of unmarked pairs of lanes: two boundaries (lines or
    road edges) more than one lane (`_max_width`) and at most two apart, with nothing
    between, for `WIDE_RUN_M`."""
    tree = shapely.STRtree([ln.geom for ln in lines])
    out = []
    for i, line in enumerate(lines):
        rays = _rays(lines, tree, i, 2 * MAX_EDGE_WIDTH_M)
        for side, sign in ((0, 1.0), (1, -1.0)):
            j, d, par = rays[:, side, 0].astype(int), rays[:, side, 1], rays[:, side, 3] > 0
            limit = np.array([_max_width(line, lines[k]) if k >= 0 else np.inf for k in j])
            # Each pair once: from the road edge, or from the line of lower index.
            first = np.array([k >= 0 and (line.kind, -i) > (lines[k].kind, -k) for k in j])
            # Two lanes at most; between two road edges, two lanes with their parking strips.
            upper = np.where(limit == MAX_UNMARKED_WIDTH_M, 2 * MAX_EDGE_WIDTH_M, 2 * limit)
            wide = first & par & (d > limit) & (d <= upper)
            for a, b in _runs(wide):
                if (b - a) * STEP_M < WIDE_RUN_M:
                    continue
                normals = line.tangent()[a:b] @ np.array([[0.0, 1.0], [-1.0, 0.0]])
                out.append(_Line(*_sampled(line.xy[a:b] + sign * normals * d[a:b, None] / 2), "virtual"))
    return out


def _border_extensions(lines: list[_Line], region: shapely.Geometry) -> list[_Line]:
    """Virtual lines that carry a lane on where one of its boundaries leaves the observed
    `region` (ends within `BORDER_M` of its edge) and the other goes on: parallel to the
    one that goes on, as far from it as the lane was wide where the other ended, for at
    most `EXTEND_M`."""
    tree = shapely.STRtree([ln.geom for ln in lines])
    border = region.boundary
    out = []
    for i, line in enumerate(lines):
        rays = _rays(lines, tree, i, MAX_EDGE_WIDTH_M)
        normals = line.tangent() @ np.array([[0.0, 1.0], [-1.0, 0.0]])
        for side, sign in ((0, 1.0), (1, -1.0)):
            j, d, par = rays[:, side, 0].astype(int), rays[:, side, 1], rays[:, side, 3] > 0
            limit = np.array([_max_width(line, lines[k]) if k >= 0 else 0.0 for k in j])
            ok = (j >= 0) & par & (d >= MIN_WIDTH_M) & (d <= limit)
            for a, b in _runs(ok):
                for end, step in ((a, -1), (b - 1, 1)):
                    other = lines[int(j[end])]
                    hit = line.xy[end] + sign * normals[end] * d[end]
                    tip = min((other.xy[0], other.xy[-1]), key=lambda q: float(np.linalg.norm(q - hit)))
                    # A virtual line (two unmarked lanes parted) ends half a lane from where its edges did.
                    reach = BORDER_M + (MAX_EDGE_WIDTH_M / 2 if other.kind == "virtual" else 0.0)
                    near_border = shapely.distance(shapely.Point(tip), border) <= reach
                    if np.linalg.norm(tip - hit) > 2 * STEP_M or not near_border:
                        continue
                    rest = np.arange(end, len(line.xy)) if step > 0 else np.arange(end, -1, -1)
                    rest = rest[: int(EXTEND_M / STEP_M) + 1]
                    rest = rest[~ok[rest] | (rest == end)]     # up to where the lane has its boundary again
                    cut = np.flatnonzero(np.diff(rest) != step)
                    rest = rest[: cut[0] + 1] if len(cut) else rest
                    if len(rest) * STEP_M < MIN_LANE_M:
                        continue
                    xy = line.xy[rest] + sign * normals[rest] * d[end]
                    out.append(_Line(*_sampled(xy if step > 0 else xy[::-1]), "virtual",
                                     kerb=other.kind == "road_border" or other.kerb))
    return out


def _lone_edge_lines(lines: list[_Line], region: shapely.Geometry, drivable: Callable[[np.ndarray], np.ndarray]
                     ) -> list[_Line]:
    """Virtual lines one lane (the median width measured) off road edges, on their
    `drivable` side, that have no boundary across them and whose ray across leaves the
    observed `region` within `MAX_EDGE_WIDTH_M`: a lane seen along its kerb only, for runs
    of `WIDE_RUN_M` turning less than `PARALLEL_DEG`."""
    tree = shapely.STRtree([ln.geom for ln in lines])
    all_rays = [_rays(lines, tree, i, MAX_EDGE_WIDTH_M) for i in range(len(lines))]
    width = _median_width(all_rays)
    out = []
    if width is None:
        return out
    for i, rays in enumerate(all_rays):
        line = lines[i]
        if line.kind != "road_border":
            continue
        normals = line.tangent() @ np.array([[0.0, 1.0], [-1.0, 0.0]])
        for side, sign in ((0, 1.0), (1, -1.0)):
            far = line.xy + sign * normals * MAX_EDGE_WIDTH_M
            near = line.xy + sign * normals * 0.5
            leaves = ~shapely.contains_xy(region, far[:, 0], far[:, 1]) & shapely.contains_xy(region, near[:, 0],
                                                                                               near[:, 1])
            free = (rays[:, side, 0] < 0) & leaves & drivable(line.xy + sign * normals * 1.0)
            headings = np.unwrap(np.arctan2(normals[:, 0], -normals[:, 1]))
            for a, b in _runs(free):
                # A kerb that turns (a junction's corner) bounds no lane of its own.
                straight = np.ptp(headings[a:b]) <= np.radians(PARALLEL_DEG)
                if (b - a) * STEP_M >= WIDE_RUN_M and straight:
                    out.append(_Line(*_sampled(line.xy[a:b] + sign * normals[a:b] * width), "virtual"))
    return out


def _median_width(all_rays: list[np.ndarray]) -> float | None:
    """The median width the rays of every line measured to a parallel neighbour one lane
    off (`_rays`, reach `MAX_EDGE_WIDTH_M`), None where none did."""
    widths = [rays[:, :, 1][(rays[:, :, 0] >= 0) & (rays[:, :, 3] > 0) & (rays[:, :, 1] >= MIN_WIDTH_M)]
              for rays in all_rays]
    widths = np.concatenate(widths) if widths else np.zeros(0)
    return float(np.median(widths)) if len(widths) else None


def _ego_lane_lines(lines: list[_Line], ego_xy: np.ndarray, ego_h: np.ndarray) -> list[_Line]:
    """Virtual lines that close the lanes the ego drove in where the map has one of their
    boundaries only (the other unseen, or not yet seen at the start of a drive): one lane
    (the median width) off a boundary with nothing across it within `_max_width`, on the
    side where the ego drove beside it (its positions within half a lane of that lane's
    middle, heading within `PARALLEL_DEG` of the boundary either way), for runs of at
    least `MIN_LANE_M`. Where the lane has both boundaries this adds nothing."""
    if len(ego_xy) == 0 or not lines:
        return []
    from scipy.spatial import cKDTree

    tree = shapely.STRtree([ln.geom for ln in lines])
    all_rays = [_rays(lines, tree, i, MAX_EDGE_WIDTH_M) for i in range(len(lines))]
    width = _median_width(all_rays)
    if width is None:
        return []
    ego = cKDTree(ego_xy)
    cos_par = np.cos(np.radians(PARALLEL_DEG))
    out = []
    for line, rays in zip(lines, all_rays, strict=True):
        if line.kind == "virtual":
            continue
        tangent = line.tangent()
        normals = tangent @ np.array([[0.0, 1.0], [-1.0, 0.0]])
        heading = np.arctan2(tangent[:, 1], tangent[:, 0])
        for side, sign in ((0, 1.0), (1, -1.0)):
            j, d = rays[:, side, 0].astype(int), rays[:, side, 1]
            limit = np.array([_max_width(line, lines[k]) if k >= 0 else 0.0 for k in j])
            open_side = (j < 0) | (d > limit)
            middle = line.xy + sign * normals * (width / 2)
            near = ego.query_ball_point(middle, width / 2)
            drove = np.array([any(abs(np.cos(ego_h[k] - heading[n])) >= cos_par for k in ks)
                              for n, ks in enumerate(near)])
            for a, b in _runs(open_side & drove):
                if (b - a) * STEP_M >= MIN_LANE_M:
                    out.append(_Line(*_sampled(line.xy[a:b] + sign * normals[a:b] * width), "virtual"))
    return out


@dataclass
class _Strip:
    a: int                  # line index
    b: int
    side: int               # +1: b lies left of a's direction
    s0: float               # extent on a
    s1: float
    t0: float               # extent on b (at s0, s1)
    t1: float
    cuts: list[tuple[float, float]] = field(default_factory=list)   # (s on a, t on b), increasing s
    direction: int = 0      # +1 along a, -1 against, 0 unknown (two-way)
    rule: str = "none"


def _strips(lines: list[_Line]) -> list[_Strip]:
    found: dict[tuple[int, int], list[tuple[float, float, float]]] = {}   # (a, b) -> (s on a, t on b, side)
    tree = shapely.STRtree([ln.geom for ln in lines])
    for i in range(len(lines)):
        rays = _rays(lines, tree, i, MAX_EDGE_WIDTH_M)
        for side, sign in ((0, 1), (1, -1)):
            j, d, t, par = rays[:, side, 0], rays[:, side, 1], rays[:, side, 2], rays[:, side, 3] > 0
            limit = np.array([_max_width(lines[i], lines[int(k)]) if k >= 0 else 0.0 for k in j])
            ok = (j >= 0) & par & (d >= MIN_WIDTH_M) & (d <= limit)
            for k in np.flatnonzero(ok):
                jj = int(j[k])
                if i < jj:
                    found.setdefault((i, jj), []).append((lines[i].s[k], t[k], sign))
                else:   # seen from b: put it on a by projection
                    sa = float(lines[jj].geom.project(shapely.points(lines[i].xy[k])))
                    found.setdefault((jj, i), []).append((sa, lines[i].s[k], 0))
    strips = []
    for (a, b), samples in sorted(found.items()):
        samples.sort()
        s = np.array([x[0] for x in samples])
        t = np.array([x[1] for x in samples])
        signs = [x[2] for x in samples if x[2] != 0]
        if signs:
            sign = 1 if sum(signs) > 0 else -1
        else:   # only seen from b: which side of a is b?
            k = len(s) // 2
            n = lines[a].tangent()[int(np.clip(np.searchsorted(lines[a].s, s[k]), 0, len(lines[a].s) - 1))]
            v = lines[b].at(t[k]) - lines[a].at(s[k])
            sign = 1 if n[0] * v[1] - n[1] * v[0] > 0 else -1
        breaks = np.flatnonzero(np.diff(s) > 3 * STEP_M) + 1
        for part in np.split(np.arange(len(s)), breaks):
            if s[part[-1]] - s[part[0]] < MIN_LANE_M:
                continue
            strips.append(_Strip(a, b, sign, float(s[part[0]]), float(s[part[-1]]),
                                 float(t[part[0]]), float(t[part[-1]])))
    return strips


def _on_road(lines: list[_Line], st: _Strip, region: shapely.Geometry,
             drivable: Callable[[np.ndarray], np.ndarray]) -> bool:
    """Whether the strip is road: of its middle's points (`ROAD_SAMPLES`) inside the observed
    `region`, at least `ROAD_SHARE` are `drivable` (a strip across a raised median, between
    its kerbs or from a line along it to the far kerb, is none; unobserved points count as
    road: a lane carried on past the observed area)."""
    s, t = np.linspace(st.s0, st.s1, ROAD_SAMPLES), np.linspace(st.t0, st.t1, ROAD_SAMPLES)
    mid = (np.array([lines[st.a].at(x) for x in s]) + np.array([lines[st.b].at(x) for x in t])) / 2
    seen = shapely.contains_xy(region, mid[:, 0], mid[:, 1])
    return bool(np.asarray(drivable(mid), bool)[seen].sum() >= ROAD_SHARE * seen.sum())


def _without_doubles(lines: list[_Line], strips: list[_Strip]) -> list[_Strip]:
    """`strips` without the second of two that are one lane: sharing a bound along
    `DOUBLE_SHARE` of the shorter one, their other bounds within `KERB_SLACK_M` of each
    other there (a lane line painted on a kerb, or a few decimetres off it, bounds the
    lane as the kerb does). The longer strip stays, then the one with more painted bounds
    (the lanelet's bound is the paint)."""
    def double(x: _Strip, y: _Strip) -> bool:
        for shared in {x.a, x.b} & {y.a, y.b}:
            (x0, x1), (y0, y1) = _extent(x, shared), _extent(y, shared)
            overlap = min(x1, y1) - max(x0, y0)
            if overlap < DOUBLE_SHARE * min(x1 - x0, y1 - y0):
                continue
            ox = x.b if shared == x.a else x.a
            oy = y.b if shared == y.a else y.a
            if ox == oy:
                return True
            lo, hi = _extent(x, ox)
            along = lines[ox].s
            pts = lines[ox].xy[(along >= lo) & (along <= hi)]
            if len(pts) and np.median(shapely.distance(shapely.points(pts), lines[oy].geom)) <= KERB_SLACK_M:
                return True
        return False

    def painted(st: _Strip) -> int:
        return sum(lines[i].kind == "line_thin" for i in (st.a, st.b))

    order = sorted(range(len(strips)), key=lambda k: (-(strips[k].s1 - strips[k].s0), -painted(strips[k]), k))
    kept: list[int] = []
    kept_on: dict[int, list[int]] = {}     # line -> kept strips bounded by it (only those can be doubles)
    for k in order:
        st = strips[k]
        if not any(double(st, strips[j]) for i in {st.a, st.b} for j in kept_on.get(i, [])):
            kept.append(k)
            for i in {st.a, st.b}:
                kept_on.setdefault(i, []).append(k)
    return [strips[k] for k in sorted(kept)]


def _extent(st: _Strip, i: int) -> tuple[float, float]:
    """The strip's extent (arc length, increasing) along line i, one of its bounds."""
    return (st.s0, st.s1) if i == st.a else (min(st.t0, st.t1), max(st.t0, st.t1))


# --- cuts --------------------------------------------------------------------------------


def _cut_strips(lines: list[_Line], strips: list[_Strip]) -> list[list[float]]:
    """Cut positions on every line, carried across strips until they match; each strip's
    `cuts` are its (s, t) pairs. Returns the cuts of each line, sorted."""
    cuts: list[list[float]] = [[] for _ in lines]

    def snap(i: int, s: float) -> float:
        for c in cuts[i]:
            if abs(c - s) < SNAP_M:
                return c
        cuts[i].append(s)
        return s

    for st in strips:
        st.s0, st.s1 = snap(st.a, st.s0), snap(st.a, st.s1)
        st.t0, st.t1 = snap(st.b, st.t0), snap(st.b, st.t1)
    for _ in range(6):
        changed = False
        for st in strips:
            lo_t, hi_t = min(st.t0, st.t1), max(st.t0, st.t1)
            for s in list(cuts[st.a]):
                if st.s0 < s < st.s1:
                    t = float(lines[st.b].geom.project(shapely.points(lines[st.a].at(s))))
                    if lo_t < t < hi_t and not any(abs(c - t) < SNAP_M for c in cuts[st.b]):
                        cuts[st.b].append(t)
                        changed = True
            for t in list(cuts[st.b]):
                if lo_t < t < hi_t:
                    s = float(lines[st.a].geom.project(shapely.points(lines[st.b].at(t))))
                    if st.s0 < s < st.s1 and not any(abs(c - s) < SNAP_M for c in cuts[st.a]):
                        cuts[st.a].append(s)
                        changed = True
        if not changed:
            break
    for c in cuts:
        c.sort()
    for st in strips:
        pairs = [(st.s0, st.t0)]
        for s in cuts[st.a]:
            if st.s0 < s < st.s1:
                t = float(lines[st.b].geom.project(shapely.points(lines[st.a].at(s))))
                near = min(cuts[st.b], key=lambda c: abs(c - t))
                pairs.append((s, near))
        pairs.append((st.s1, st.t1))
        # Keep the pairs whose t runs one way, without repeats (each piece is whole).
        rising = st.t1 >= st.t0
        kept = [pairs[0]]
        for p in pairs[1:]:
            if p[0] - kept[-1][0] >= SNAP_M / 2 and ((p[1] > kept[-1][1]) if rising else (p[1] < kept[-1][1])):
                kept.append(p)
        if len(kept) >= 2 and kept[-1] != pairs[-1]:
            kept[-1] = pairs[-1]
        st.cuts = kept if len(kept) >= 2 else []
    return cuts


# --- directions --------------------------------------------------------------------------


def _ego_samples(trajectories: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions every metre or so of the drives, and their (N,) headings."""
    xy_all, h_all = [], []
    for traj in trajectories:
        xy = np.asarray(traj, np.float64).reshape(-1, np.asarray(traj).shape[-1])[:, :2]
        if len(xy) < 2:
            continue
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[0], np.flatnonzero(np.cumsum(step) // 1.0 != np.roll(np.cumsum(step) // 1.0, 1)) + 1])
        keep = np.unique(np.clip(keep, 0, len(xy) - 1))
        pts = xy[keep]
        if len(pts) < 2:
            continue
        d = np.gradient(pts, axis=0)
        xy_all.append(pts)
        h_all.append(np.arctan2(d[:, 1], d[:, 0]))
    if not xy_all:
        return np.zeros((0, 2)), np.zeros(0)
    return np.concatenate(xy_all), np.concatenate(h_all)


def _strip_polygon(lines: list[_Line], st: _Strip) -> shapely.Polygon:
    a = np.array([lines[st.a].at(s) for s in np.linspace(st.s0, st.s1, 8)])
    b = np.array([lines[st.b].at(t) for t in np.linspace(st.t0, st.t1, 8)])
    return shapely.Polygon(np.vstack([a, b[::-1]])).buffer(0)


def _directions(lines: list[_Line], strips: list[_Strip], ego_xy: np.ndarray, ego_h: np.ndarray,
                region: shapely.Geometry | None = None,
                drivable: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
    cos_par = np.cos(np.radians(PARALLEL_DEG))
    edges = [ln.geom for ln in lines if ln.kind == "road_border"]
    edge_union = shapely.union_all(edges) if edges else None
    yellow = [(k, ln) for k, ln in enumerate(lines) if ln.color == "yellow"]
    ego_pts = shapely.points(ego_xy) if len(ego_xy) else None
    for st in strips:
        a = lines[st.a]
        mid_s = (st.s0 + st.s1) / 2
        ha = a.heading(mid_s)
        centre = (a.at(mid_s) + lines[st.b].at((st.t0 + st.t1) / 2)) / 2
        # (1) the ego drove in it
        if ego_pts is not None:
            inside = shapely.contains(_strip_polygon(lines, st), ego_pts)
            if inside.sum() >= 3:
                c = np.cos(ego_h[inside] - np.array([a.heading(float(a.geom.project(p)))
                                                      for p in shapely.points(ego_xy[inside])]))
                if abs(c.mean()) >= cos_par:
                    st.direction, st.rule = (1 if c.mean() > 0 else -1), "ego"
                    continue
        normal = np.array([-np.sin(ha), np.cos(ha)])    # left of a's direction
        # (2) keep right of the nearest yellow line across the road
        best = None
        for sign in (1.0, -1.0):
            ray = LineString([centre, centre + sign * normal * ACROSS_M])
            for _, ln in yellow:
                hit = ray.intersection(ln.geom)
                if hit.is_empty:
                    continue
                d = float(shapely.distance(shapely.points(centre), hit))
                # (a yellow edge line painted on a median's kerb may lie a little beyond it)
                short = max(d - KERB_SLACK_M, 0.0)
                if edge_union is not None and short > 0 and LineString(
                        [centre, centre + sign * normal * short]).crosses(edge_union):
                    continue
                if best is None or d < best[0]:
                    best = (d, sign)
        if best is not None:
            st.direction, st.rule = (1 if best[1] > 0 else -1), "yellow"
            continue
        # (3) an unmarked street parted down its middle is two-way: its road edge on the right
        kinds = {lines[st.a].kind, lines[st.b].kind}
        unmarked = kinds == {"road_border", "virtual"} and not (lines[st.a].kerb or lines[st.b].kerb)
        if unmarked:
            st.direction, st.rule = _kerb_direction(lines, st, centre, normal, region, drivable), "road_edge"
            continue
        # (4) the nearest parallel pass of the ego across the road
        if ego_pts is not None:
            rel = ego_xy - centre
            along = rel @ np.array([np.cos(ha), np.sin(ha)])
            across = rel @ normal
            near = (np.abs(along) < 5.0) & (np.abs(across) < ACROSS_M) & (np.abs(np.cos(ego_h - ha)) >= cos_par)
            if near.any():
                k = np.flatnonzero(near)[np.argmin(np.abs(across[near]))]
                st.direction, st.rule = (1 if np.cos(ego_h[k] - ha) > 0 else -1), "ego_pass"
                continue
        # (5) a road edge on the lane's right, a median's on its left
        if lines[st.a].kind == "road_border" or lines[st.b].kind == "road_border":
            st.direction, st.rule = _kerb_direction(lines, st, centre, normal, region, drivable), "road_edge"
            continue
        st.direction, st.rule = 0, "none"
    _alike_across_white_lines(lines, strips)


def _kerb_direction(lines: list[_Line], st: _Strip, centre: np.ndarray, normal: np.ndarray,
                    region: shapely.Geometry | None, drivable: Callable[[np.ndarray], np.ndarray] | None) -> int:
    """The direction of a strip bounded by a road edge (its middle at `centre`, `normal`
    pointing to line a's left): the edge on the lane's right, a median's kerb on its left."""
    edge_side = -st.side if lines[st.a].kind == "road_border" else st.side   # side of the edge, +1 left
    edge = lines[st.a] if lines[st.a].kind == "road_border" else lines[st.b]
    if _median(edge, centre, edge_side * normal, region, drivable):
        edge_side = -edge_side
    return -1 if edge_side > 0 else 1


def _median(edge: _Line, centre: np.ndarray, out: np.ndarray, region: shapely.Geometry | None,
            drivable: Callable[[np.ndarray], np.ndarray] | None) -> bool:
    """Whether the road `edge` beside a lane (its middle at `centre`, the edge lying along
    unit vector `out` from it) is a raised median's kerb: across it, off the road, the map
    has observed road again within `MEDIAN_M`."""
    if region is None or drivable is None:
        return False
    d = float(shapely.distance(shapely.points(centre), edge.geom))
    pts = centre + np.outer(d + np.arange(0.5, MEDIAN_M + 0.25, 0.5), out)
    seen = shapely.contains_xy(region, pts[:, 0], pts[:, 1])
    road = np.asarray(drivable(pts), bool) & seen
    off = np.flatnonzero(seen & ~road)
    return bool(len(off) and road[off[0]:].any())


def _alike_across_white_lines(lines: list[_Line], strips: list[_Strip]) -> None:
    """Lanes parted by a white line run alike (US markings: white parts lanes of one
    direction): a strip whose direction came from the weak rules (a road edge on its right,
    or none) takes that of a strip beside it across a white lane line, decided by a stronger
    rule, until no strip changes."""
    def along(st: _Strip, i: int) -> int:   # its direction along line i (one of its bounds)
        return st.direction if i == st.a else st.direction * (1 if st.t1 >= st.t0 else -1)

    weak = {id(st) for st in strips if st.rule in ("road_edge", "none")
            and "virtual" not in (lines[st.a].kind, lines[st.b].kind)}
    changed = True
    while changed:
        changed = False
        for st in strips:
            if id(st) not in weak:
                continue
            for i in (st.a, st.b):
                if lines[i].kind != "line_thin" or lines[i].color != "white":
                    continue
                lo, hi = _extent(st, i)
                for other in strips:
                    if other is st or id(other) in weak or other.direction == 0 or i not in (other.a, other.b):
                        continue
                    olo, ohi = _extent(other, i)
                    if min(hi, ohi) - max(lo, olo) < MIN_LANE_M:
                        continue
                    want = along(other, i)
                    st.direction = want if i == st.a else want * (1 if st.t1 >= st.t0 else -1)
                    st.rule = "beside"
                    weak.discard(id(st))
                    changed = True
                    break
                if id(st) not in weak:
                    break


# --- assembly ----------------------------------------------------------------------------


class _Assembler:
    def __init__(self, lines: list[_Line], cuts: list[list[float]]):
        self.lines = lines
        self.nodes: list[np.ndarray] = []
        self.node_of: dict[tuple[int, float], int] = {}
        self.boundaries: list[Boundary] = []
        self.piece_of: dict[tuple[int, float, float], int] = {}
        self.virtual_of: dict[tuple[int, int], int] = {}
        for i, line in enumerate(lines):
            marks = [0.0, *[c for c in cuts[i] if 0.0 < c < line.s[-1]], float(line.s[-1])]
            marks = sorted(set(marks))
            for s0, s1 in zip(marks[:-1], marks[1:], strict=True):
                if s1 - s0 <= 1e-6:
                    continue
                inner = line.xy[(line.s > s0 + 1e-6) & (line.s < s1 - 1e-6)]
                self.piece_of[(i, s0, s1)] = len(self.boundaries)
                self.boundaries.append(Boundary(self.node(i, s0), self.node(i, s1), inner, line.kind, line.style,
                                                line.color))

    def node(self, i: int, s: float) -> int:
        key = (i, float(s))
        if key not in self.node_of:
            self.node_of[key] = len(self.nodes)
            self.nodes.append(self.lines[i].at(s))
        return self.node_of[key]

    def piece(self, i: int, s0: float, s1: float) -> tuple[int, bool]:
        """(boundary, reversed) of line i from cut s0 to cut s1: its piece between them
        where they are consecutive cuts, else (a cut of another strip between them that
        has no counterpart on this strip's other line) a bound of its own along the line,
        between the same end points."""
        lo, hi = float(min(s0, s1)), float(max(s0, s1))
        if (i, lo, hi) not in self.piece_of:
            line = self.lines[i]
            inner = line.xy[(line.s > lo + 1e-6) & (line.s < hi - 1e-6)]
            self.piece_of[(i, lo, hi)] = len(self.boundaries)
            self.boundaries.append(Boundary(self.node(i, lo), self.node(i, hi), inner, line.kind, line.style,
                                            line.color))
        return self.piece_of[(i, lo, hi)], s0 > s1

    def virtual(self, start: int, end: int, inner: np.ndarray) -> tuple[int, bool]:
        """A virtual bound from node `start` to node `end`: the one between them made before
        (lanelets side by side through a junction share it), else a new one along `inner`."""
        for key, reverse in (((start, end), False), ((end, start), True)):
            if key in self.virtual_of:
                return self.virtual_of[key], reverse
        self.virtual_of[(start, end)] = len(self.boundaries)
        self.boundaries.append(Boundary(start, end, inner, "virtual"))
        return len(self.boundaries) - 1, False

    def ends(self, ref: tuple[int, bool]) -> tuple[int, int]:
        b = self.boundaries[ref[0]]
        return (b.end, b.start) if ref[1] else (b.start, b.end)


def _turn_curve(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, count: int = 8) -> np.ndarray:
    """(count - 2, 2) inner points of a junction lanelet's bound: a cubic Bezier from p0
    (heading h0) to p1 (heading h1) whose handles reach `TURN_HANDLE` of the way to where
    the two headings' lines meet (ahead of p0, behind p1: the quadratic curve through that
    corner, near a circular arc; a tenth of the chord at least), else (nearly parallel ends)
    the cubic of `_hermite`."""
    d0, d1 = np.array([np.cos(h0), np.sin(h0)]), np.array([np.cos(h1), np.sin(h1)])
    handles = corner_handles(p0, d0, p1, d1, TURN_HANDLE)
    if handles is None:
        return _hermite(p0, h0, p1, h1, count)
    return bernstein(np.linspace(0.0, 1.0, count)[1:-1]) @ np.stack([p0, p0 + handles[0] * d0,
                                                                      p1 - handles[1] * d1, p1])


def _hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, count: int = 8) -> np.ndarray:
    """(count - 2, 2) inner points of a cubic from p0 (heading h0) to p1 (heading h1)."""
    d = float(np.linalg.norm(p1 - p0))
    m0, m1 = d * np.array([np.cos(h0), np.sin(h0)]), d * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, count)[1:-1, None]
    return ((2 * t**3 - 3 * t**2 + 1) * p0 + (t**3 - 2 * t**2 + t) * m0 + (-2 * t**3 + 3 * t**2) * p1
            + (t**3 - t**2) * m1)


def build_lane_graph(vectors: MapVectors, trajectories: list[np.ndarray] | None = None,
                     region: shapely.Geometry | None = None,
                     drivable: Callable[[np.ndarray], np.ndarray] | None = None) -> LaneGraph:
    """The lane graph of `vectors` (see the module's description).

    Args:
        vectors: the map's lane lines and road edges (crossings are not used).
        trajectories: the ego's positions of each drive ((N, 2) or (N, 3), city metres, in
            time order), for the driving directions.
        region: the observed area of the map, where lanes whose boundary leaves it are
            carried on (`_border_extensions`); None: no lane is.
        drivable: (N, 2) points -> (N,) bool, whether the map has them drivable: which side
            of a road edge with nothing across it is road (`_lone_edge_lines`, with `region`).
    """
    if region is not None and region.is_empty:
        region = None
    lines = _lines(vectors)
    lines += _virtual_lines(lines)
    if region is not None:
        lines += _border_extensions(lines, region)
        if drivable is not None:
            lines += _lone_edge_lines(lines, region, drivable)
    ego_xy, ego_h = _ego_samples(trajectories or [])
    lines += _ego_lane_lines(lines, ego_xy, ego_h)
    # Between two yellow lines lies a painted median, no lane.
    strips = [st for st in _strips(lines) if not lines[st.a].color == lines[st.b].color == "yellow"]
    if region is not None and drivable is not None:
        strips = [st for st in strips if _on_road(lines, st, region, drivable)]
    strips = _without_doubles(lines, strips)
    cuts = _cut_strips(lines, strips)
    _directions(lines, strips, ego_xy, ego_h, region, drivable)
    asm = _Assembler(lines, cuts)
    lanes: list[dict] = []
    for st in strips:
        if len(st.cuts) < 2:
            continue
        pieces = list(zip(st.cuts[:-1], st.cuts[1:], strict=True))
        forward = st.direction >= 0
        if not forward:
            pieces = [((s1, t1), (s0, t0)) for (s0, t0), (s1, t1) in pieces[::-1]]
        previous = None
        for (s0, t0), (s1, t1) in pieces:
            on_a = asm.piece(st.a, s0, s1)
            on_b = asm.piece(st.b, t0, t1)
            # b on the left of the driving direction when it is on a's left and we drive along a.
            b_left = (st.side > 0) == forward
            lane = {"id": len(lanes) + 1, "left": on_b if b_left else on_a, "right": on_a if b_left else on_b,
                    "one_way": st.direction != 0, "successors": [], "turn": None, "rule": st.rule}
            if previous is not None:
                previous["successors"].append(lane["id"])
            lanes.append(lane)
            previous = lane
    _join_broken_lines(asm, lanes)
    _connect(asm, lanes, ego_xy, ego_h, region)
    for traj in trajectories or []:
        _ego_ends(asm, lanes, *_ego_samples([traj]))
    _one_lanelet_a_side(asm, [x for x in lanes if not x.get("dropped")])
    return LaneGraph(np.array(asm.nodes).reshape(-1, 2), asm.boundaries,
                     [Lane(x["id"], x["left"], x["right"], x["one_way"], tuple(x["successors"]), x["turn"], x["rule"])
                      for x in lanes if not x.get("dropped")])


def _one_lanelet_a_side(asm: _Assembler, lanes: list[dict]) -> None:
    """Lanelet2's routing graph holds one lanelet on each side of a line string (in each
    direction): a lanelet that would be the second (strips overlapping along a line, a
    merge lanelet beside the lane it joins) gets its own copy of that bound."""
    taken: set[tuple[int, bool, str]] = set()
    for lane in lanes:
        for side in ("left", "right"):
            b, reverse = lane[side]
            if (b, reverse, side) in taken:
                old = asm.boundaries[b]
                asm.boundaries.append(Boundary(old.start, old.end, old.inner_m, old.kind, old.style, old.color))
                lane[side] = (len(asm.boundaries) - 1, reverse)
            taken.add((*lane[side], side))


def _ego_ends(asm: _Assembler, lanes: list[dict], ego_xy: np.ndarray, ego_h: np.ndarray) -> None:
    """Lanelets along the ego's path where its drive begins (or ends) outside every lanelet
    (a junction, road the camera saw no line of) and it then enters a lanelet at its start
    (leaves one at its end: within `MAX_EDGE_WIDTH_M` of it): from the first pose to that start (that end to the
    last pose), as wide as the lanelet, its middle the path drawn in to the lanelet's; rule
    "ego". Only for `WIDE_RUN_M` of driving or more outside the lanelets."""
    live = [x for x in lanes if not x.get("dropped")]
    if len(ego_xy) < 2 or not live:
        return
    nodes = np.array(asm.nodes)
    cos_par = np.cos(np.radians(PARALLEL_DEG))
    polys, heads = [], []
    for lane in live:
        left, right = (_bound_points(asm.nodes, asm.boundaries, lane[side]) for side in ("left", "right"))
        polys.append(shapely.Polygon(np.vstack([left, right[::-1]])).buffer(0))
        heads.append(_heading((left[0] + right[0]) / 2, (left[-1] + right[-1]) / 2))
    tree = shapely.STRtree(polys)
    held = np.full(len(ego_xy), -1)
    for k, j in zip(*tree.query(shapely.points(ego_xy), predicate="within"), strict=True):
        if held[k] < 0 and (not live[j]["one_way"] or np.cos(ego_h[k] - heads[j]) >= cos_par):
            held[k] = j
    inside = np.flatnonzero(held >= 0)
    if not len(inside):
        return
    next_id = max(x["id"] for x in lanes) + 1
    for at_start in (True, False):
        k = int(inside[0] if at_start else inside[-1])
        lane = live[int(held[k])]
        path = ego_xy[:k] if at_start else ego_xy[k + 1:]
        pair = _lane_ends(asm, lane)[0 if at_start else 1]
        if len(path) * STEP_M < WIDE_RUN_M:   # (the few metres behind the camera's first view)
            continue
        a, b = nodes[pair[0]], nodes[pair[1]]
        if shapely.distance(shapely.points(ego_xy[k]), LineString([a, b])) > MAX_EDGE_WIDTH_M:
            continue   # it entered (left) the lanelet across its side, a lane or more from its end
        path = np.vstack([path, (a + b) / 2]) if at_start else np.vstack([(a + b) / 2, path])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        w = s / max(s[-1], 1e-9) if at_start else 1 - s / max(s[-1], 1e-9)
        mid = path + w[:, None] * ((a + b) / 2 - (path[-1] if at_start else path[0]))
        tangent = np.gradient(mid, axis=0)
        normal = tangent[:, ::-1] * np.array([-1.0, 1.0]) / np.maximum(np.linalg.norm(tangent, axis=1,
                                                                                    keepdims=True), 1e-9)
        half = float(np.linalg.norm(a - b)) / 2
        left, right = mid + normal * half, mid - normal * half
        free = 0 if at_start else -1   # the end of the new lanelet away from the lanelet it joins
        asm.nodes += [left[free], right[free]]
        new_l, new_r = len(asm.nodes) - 2, len(asm.nodes) - 1
        if at_start:
            bounds = (asm.virtual(new_l, pair[0], left[1:-1]), asm.virtual(new_r, pair[1], right[1:-1]))
        else:
            bounds = (asm.virtual(pair[0], new_l, left[1:-1]), asm.virtual(pair[1], new_r, right[1:-1]))
        new = {"id": next_id, "left": bounds[0], "right": bounds[1], "one_way": True, "successors": [],
               "turn": None, "rule": "ego"}
        next_id += 1
        if at_start:
            new["successors"].append(lane["id"])
        else:
            lane["successors"].append(new["id"])
        lanes.append(new)


def _bound_points(nodes, boundaries: list[Boundary], ref: tuple[int, bool]) -> np.ndarray:
    """(N, 2) points of the bound `ref` (boundary index, reversed), in its lane's direction:
    its end nodes (of `nodes`, indexable by node id) around its inner points."""
    b = boundaries[ref[0]]
    xy = np.vstack([nodes[b.start], b.inner_m.reshape(-1, 2), nodes[b.end]])
    return xy[::-1] if ref[1] else xy


def _lane_ends(asm: _Assembler, lane: dict) -> tuple[tuple[int, int], tuple[int, int]]:
    """((left start, right start), (left end, right end)) node ids."""
    ls, le = asm.ends(lane["left"])
    rs, re = asm.ends(lane["right"])
    return (ls, rs), (le, re)


def _join_broken_lines(asm: _Assembler, lanes: list[dict]) -> None:
    """A lanelet ending where another begins, one point shared and the other within
    `JOIN_M` (a line broken in the map), continues into it: the other point is made one."""
    has_pred = {j for lane in lanes for j in lane["successors"]}
    starting: dict[int, list[dict]] = {}   # node -> the lanelets starting at it
    for lane in lanes:
        for node in _lane_ends(asm, lane)[0]:
            starting.setdefault(node, []).append(lane)
    for lane in [x for x in lanes if not x["successors"]]:
        (le, re) = _lane_ends(asm, lane)[1]
        for other in starting.get(le, []) + starting.get(re, []):
            if other is lane or lane["one_way"] != other["one_way"] or other["id"] in has_pred:
                continue
            (ls, rs) = _lane_ends(asm, other)[0]
            for shared, a, b in ((le == ls, re, rs), (re == rs, le, ls)):
                if shared and a != b and np.linalg.norm(asm.nodes[a] - asm.nodes[b]) < JOIN_M:
                    _merge_node(asm, keep=a, drop=b)
                    lane["successors"].append(other["id"])
                    has_pred.add(other["id"])
                    break
            if lane["successors"]:
                break


def _merge_node(asm: _Assembler, keep: int, drop: int) -> None:
    for k, b in enumerate(asm.boundaries):
        if drop in (b.start, b.end):
            asm.boundaries[k] = Boundary(keep if b.start == drop else b.start, keep if b.end == drop else b.end,
                                         b.inner_m, b.kind, b.style, b.color)


def _heading(xy_from: np.ndarray, xy_to: np.ndarray) -> float:
    d = xy_to - xy_from
    return float(np.arctan2(d[1], d[0]))


def _connect(asm: _Assembler, lanes: list[dict], ego_xy: np.ndarray, ego_h: np.ndarray,
             region: shapely.Geometry | None = None) -> None:
    """Junction lanelets from entries to exits, and merge/split lanelets (see the module's
    description)."""
    has_pred = {j for lane in lanes for j in lane["successors"]}
    entries = [x for x in lanes if not x["successors"] and x["one_way"]]
    exits = [x for x in lanes if x["id"] not in has_pred and x["one_way"]]
    nodes = np.array(asm.nodes)

    def end_pose(lane: dict, at_end: bool) -> tuple[np.ndarray, float, tuple[int, int]]:
        pair = _lane_ends(asm, lane)[1 if at_end else 0]
        left = np.vstack([nodes[n] for n in _bound_nodes(asm, lane["left"])])
        right = np.vstack([nodes[n] for n in _bound_nodes(asm, lane["right"])])
        centre = (nodes[pair[0]] + nodes[pair[1]]) / 2
        if at_end:
            h = _heading((left[-2] + right[-2]) / 2, centre)
        else:
            h = _heading(centre, (left[1] + right[1]) / 2)
        return centre, h, pair

    # Merges and splits: an exit starting at a point of an entry's end.
    def beside(e: dict, x: dict) -> bool:
        # e's end and x's start are one cross-section of lanes driving alike, sharing a point.
        pe, he, pair_e = end_pose(e, True)
        px, hx, pair_x = end_pose(x, False)
        return (e is not x and bool(set(pair_e) & set(pair_x)) and np.cos(he - hx) > np.cos(np.radians(PARALLEL_DEG))
                and float(np.linalg.norm(pe - px)) < MAX_WIDTH_M)

    def by_node(group: list[dict], at_end: bool) -> dict[int, list[dict]]:
        out: dict[int, list[dict]] = {}
        for lane in group:
            for node in _lane_ends(asm, lane)[1 if at_end else 0]:
                out.setdefault(node, []).append(lane)
        return out

    next_id = iter(range(max((y["id"] for y in lanes), default=0) + 1, 2**62))
    ending = by_node(entries, True)
    for x in exits:
        near = {id(e): e for node in _lane_ends(asm, x)[0] for e in ending.get(node, [])}
        merging = [e for e in near.values() if beside(e, x)]
        if merging and len(x["successors"]) <= 1:
            (xl, xr), (el_end, er_end) = _lane_ends(asm, x)
            for e in merging:
                (ml, mr) = _lane_ends(asm, e)[1]
                left = x["left"] if ml == xl else _curve(asm, ml, el_end, x["left"])
                right = x["right"] if mr == xr else _curve(asm, mr, er_end, x["right"])
                conn = {"id": next(next_id), "left": left, "right": right, "one_way": True,
                        "successors": list(x["successors"]), "turn": None, "rule": "connection"}
                lanes.append(conn)
                e["successors"].append(conn["id"])
            x["dropped"] = True
            for y in lanes:
                y["successors"] = [j for j in y["successors"] if j != x["id"]]
    entries = [x for x in lanes if not x["successors"] and x["one_way"] and not x.get("dropped")]
    has_pred = {j for lane in lanes for j in lane["successors"]}
    exits = [x for x in lanes if x["id"] not in has_pred and x["one_way"] and not x.get("dropped")]
    splits = []
    begin = by_node(exits, False)
    for e in entries:
        near = {id(x): x for node in _lane_ends(asm, e)[1] for x in begin.get(node, [])}
        starting = [x for x in near.values() if beside(e, x)]
        if starting:
            splits.append((e, starting))
    for e, starting in splits:
        (sl, sr) = _lane_ends(asm, e)[0]
        (el, er) = _lane_ends(asm, e)[1]
        for x in starting:
            (xl, xr) = _lane_ends(asm, x)[0]
            left = e["left"] if xl == el else _curve(asm, sl, xl, e["left"])
            right = e["right"] if xr == er else _curve(asm, sr, xr, e["right"])
            conn = {"id": next(next_id), "left": left, "right": right, "one_way": True,
                    "successors": [x["id"]], "turn": None, "rule": "connection"}
            lanes.append(conn)
            for y in lanes:
                if e["id"] in y["successors"]:
                    y["successors"].append(conn["id"])
        e["dropped"] = True
        for y in lanes:
            y["successors"] = [j for j in y["successors"] if j != e["id"]]
    # Junctions.
    live = [x for x in lanes if not x.get("dropped")]
    has_pred = {j for lane in live for j in lane["successors"]}
    entries = [x for x in live if not x["successors"] and x["one_way"] and x["rule"] != "connection"]
    exits = [x for x in live if x["id"] not in has_pred and x["one_way"] and x["rule"] != "connection"]
    if not entries or not exits:
        return
    # A junction path crosses no road edge (paint it may: a model's paint strays into junctions).
    barriers = [LineString(_bound_points(nodes, asm.boundaries, (k, False)))
                for k, b in enumerate(asm.boundaries) if b.kind == "road_border"]
    barrier = shapely.union_all(barriers) if barriers else None
    e_pose = [end_pose(e, True) for e in entries]
    x_pose = [end_pose(x, False) for x in exits]
    candidates = []
    for i, (pe, he, _) in enumerate(e_pose):
        for j, (px, hx, _) in enumerate(x_pose):
            d = px - pe
            dist = float(np.linalg.norm(d))
            if not 1.0 <= dist <= JUNCTION_M:
                continue
            if d @ np.array([np.cos(he), np.sin(he)]) <= 0.5 or d @ np.array([np.cos(hx), np.sin(hx)]) <= 0.5:
                continue
            change = float(_wrap(hx - he))
            if abs(np.degrees(change)) > MAX_TURN_DEG:
                continue
            # The path between its ends (which lie on lines), from the entry's end to the exit's start.
            curve = _turn_curve(pe, he, px, hx, 16)
            path = LineString(curve)
            if barrier is not None and path.intersects(barrier):
                continue
            # A long join mostly over ground the camera never saw is a guess (arms of a large
            # junction); a short one carries a street on across a gap (two logs' seam).
            if (region is not None and dist > SEEN_JOIN_M
                    and (~shapely.contains_xy(region, curve[:, 0], curve[:, 1])).mean() > UNSEEN_SHARE):
                continue
            candidates.append((i, j, turn_of(change)))
    arm_e = _arms([(p, h) for p, h, _ in e_pose])
    arm_x = _arms([(p, h) for p, h, _ in x_pose])
    chosen = set()
    groups: dict[tuple[int, int, str], list[tuple[int, int]]] = {}
    for i, j, turn in candidates:
        groups.setdefault((arm_e[i], arm_x[j], turn), []).append((i, j))
    for (_, _, turn), pairs in sorted(groups.items()):
        ins = sorted({i for i, _ in pairs}, key=lambda i: _lateral(e_pose[i]))
        outs = sorted({j for _, j in pairs}, key=lambda j: _lateral(x_pose[j]))
        if turn == "straight":   # each lane to the laterally nearest one, a lane width off at most
            h = e_pose[ins[0]][1]

            def offset(i: int, j: int, h: float = h) -> float:
                return abs(_lateral(x_pose[j], h) - _lateral(e_pose[i], h))

            for i in ins:
                j = min(outs, key=lambda j: offset(i, j))
                if offset(i, j) <= MAX_WIDTH_M:
                    chosen.add((i, j, turn))
            for j in outs:
                i = min(ins, key=lambda i: offset(i, j))
                if offset(i, j) <= MAX_WIDTH_M:
                    chosen.add((i, j, turn))
        elif turn == "left":
            chosen.add((ins[-1], outs[-1], turn))   # leftmost: largest lateral (left positive)
        else:
            chosen.add((ins[0], outs[0], turn))
    for i, j in _ego_crossings(e_pose, x_pose, ego_xy, ego_h):
        chosen.add((i, j, turn_of(float(_wrap(x_pose[j][1] - e_pose[i][1])))))
    for i, j, turn in sorted(chosen):
        e, x = entries[i], exits[j]
        (el, er), (xl, xr) = _lane_ends(asm, e)[1], _lane_ends(asm, x)[0]
        he, hx = e_pose[i][1], x_pose[j][1]
        left = asm.virtual(el, xl, _turn_curve(nodes[el], he, nodes[xl], hx))
        right = asm.virtual(er, xr, _turn_curve(nodes[er], he, nodes[xr], hx))
        conn = {"id": next(next_id), "left": left, "right": right, "one_way": True,
                "successors": [x["id"]], "turn": turn, "rule": "connection"}
        lanes.append(conn)
        e["successors"].append(conn["id"])


def _ego_crossings(e_pose: list[tuple], x_pose: list[tuple], ego_xy: np.ndarray, ego_h: np.ndarray
                   ) -> list[tuple[int, int]]:
    """(entry, exit) pairs the ego drove through: it left the entry's end (a pose within
    `EGO_NEAR_M` of its middle, heading within `PARALLEL_DEG`) and the first exit start it
    reached next so is within `EGO_JUNCTION_M` of driving (junctions wider than `JUNCTION_M`
    among them)."""
    if len(ego_xy) < 2:
        return []
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ego_xy, axis=0), axis=1))])
    cos_par = np.cos(np.radians(PARALLEL_DEG))

    def passes(pose: tuple) -> np.ndarray:
        return np.flatnonzero((np.linalg.norm(ego_xy - pose[0], axis=1) < EGO_NEAR_M)
                              & (np.cos(ego_h - pose[1]) >= cos_par))

    at_exit = [passes(p) for p in x_pose]
    out = []
    for i, pose in enumerate(e_pose):
        left = passes(pose)
        if not len(left):
            continue
        k = int(left[-1])
        reached = [(int(ks[ks > k][0]), j) for j, ks in enumerate(at_exit) if (ks > k).any()]
        if reached:
            k2, j = min(reached)
            if travelled[k2] - travelled[k] <= EGO_JUNCTION_M:
                out.append((i, j))
    return out


def _lateral(pose: tuple, heading: float | None = None) -> float:
    """Position across a heading (left positive): orders the lanes of an arm."""
    p, h = pose[0], pose[1] if heading is None else heading
    return float(p @ np.array([-np.sin(h), np.cos(h)]))


def _arms(poses: list[tuple[np.ndarray, float]]) -> list[int]:
    """Arm number of each lane end: ends within `ARM_M` heading alike are one arm."""
    arm = list(range(len(poses)))
    for i in range(len(poses)):
        for j in range(i):
            if (np.linalg.norm(poses[i][0] - poses[j][0]) < ARM_M
                    and np.cos(poses[i][1] - poses[j][1]) > np.cos(np.radians(PARALLEL_DEG))):
                arm[i] = arm[j]
                break
    return arm


def _bound_nodes(asm: _Assembler, ref: tuple[int, bool]) -> list[int]:
    b = asm.boundaries[ref[0]]
    return [b.end, b.start] if ref[1] else [b.start, b.end]


def _curve(asm: _Assembler, start: int, end: int, along: tuple[int, bool]) -> tuple[int, bool]:
    """A virtual bound of a merge or split lanelet from node `start` to node `end`, its
    tangents those of the bound `along` (the lane that goes on)."""
    nodes = np.array(asm.nodes)
    a, b = _bound_nodes(asm, along)
    h = _heading(nodes[a], nodes[b])
    return asm.virtual(start, end, _hermite(nodes[start], h, nodes[end], h))
