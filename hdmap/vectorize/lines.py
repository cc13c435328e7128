"""Lane lines from a raster layer: thin, trace, join, classify, simplify.

1. The class mask (probability above the threshold, observed) is thinned to a one-cell
   skeleton (scikit-image's `skeletonize`, Zhang's method) and its cells are traced into
   paths from their end points, in raster order. The trace reads the cells alone, so the
   result depends on nothing but the raster, and a skeleton gathered window by window
   (`hdmap.vectorize.extract`) gives the lines of the whole one.
2. Paths are joined end to end (dashes across their gaps, pieces across small breaks)
   when the next piece continues the line: a gap of at most `max_gap_m`, a chord within
   20 degrees of both pieces' directions and little sideways offset; the cheapest joins
   are made first.
3. Each joined line is classified: dashed when the paint covers less than
   `solid_coverage` of its length, or is narrower than `dashed_width_m`, or is firm along
   less than `firm_share` of it (a network tends to draw a dashed line as an unbroken but
   fainter, thinner one, its gaps painted less surely than its dashes; 0, for sharp maps
   such as ground truth, turns those two rules off: `hdmap.vectorize.fit` sets them for a
   network's weights); double when its paint is wider than
   `double_width_m` (a double line whose two stripes blur into one band), or when two
   lines of one colour run side by side closer than `double_spacing_m` (two resolved
   stripes, merged into their middle line). Where the class set has the lines' type
   (`lane_dashed`, the dashed lines whole, gaps included), a line is also dashed when that
   layer's mean along it is at least `dashed_layer`: the network's answer for a line whose
   gaps it cannot resolve. Where the map has the paint seen in the camera images
   (`image_paint`, `hdmap.mapping.paint`) along most of a line (`image_seen_share`), that
   paint decides: dashed when it covers less than `image_dashed_below` of the line in runs
   of dash length, solid when it covers more than `image_solid_above`, the rules above in
   between. Last, a line is single and solid, however it reads, when another line of its
   colour runs beside it farther than `double_spacing_m` and within `median_partner_m`:
   the two single yellow lines that edge a median (a double yellow line parts opposing
   lanes with no yellow line beside it).
4. Lines are simplified with shapely (Douglas-Peucker, half a cell).

Where the map has the image paint, the paint the camera saw far from every line and
crossing of the network becomes white lines of its own (`camera_lines`), scored below the
network's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np
import shapely
from rasterio.transform import Affine
from shapely.geometry import LineString
from skimage.morphology import skeletonize

from hdmap.errors import ConfigError
from hdmap.vectorize.areas import Sampler
from hdmap.vectorize.elements import LaneLine

# Neighbour offsets, 4-neighbours first: a walk prefers them, which keeps the staircase
# of a diagonal skeleton from skipping a pixel.
_NEIGHBOURS = ((-1, 0), (0, -1), (0, 1), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1))

# How far a line's partner (`LineSettings.median_partner_m`) is looked for: medians of
# divided roads are 1-8 m wide in the simulator's varied worlds, and rarely wider between
# two painted yellow lines on real roads.
PARTNER_REACH_M = 12.0


@dataclass(frozen=True)
class LineSettings:
    """Tuning of lane-line extraction (metres).

    Attributes:
        min_piece_m: traced paths shorter than this are dropped (skeleton spurs, specks).
        max_gap_m: longest gap bridged between two pieces of a line (US dashes are 3 m
            every 12 m, the simulator's every 9 m: gaps of 9 and 6 m).
        solid_coverage: a line whose paint covers less of its length is dashed.
        dashed_width_m: paint narrower than this (mean over the line) is dashed however
            much of the line it covers (0: no such rule).
        firm_margin, firm_share: a line is dashed when less than `firm_share` of its
            skeleton cells come within `firm_margin` (log-odds) of the line's own firmest
            paint (its 90th percentile): a network paints the gaps of a dashed line it saw
            only from afar, but less surely than the dashes it saw near, whereas a solid
            line is as firm all along (0: no such rule). Relative to the line, so the
            rule does not depend on the fusion's clamp or prior.
        dashed_layer: a line along which the `lane_dashed` layer's probability averages at
            least this is dashed (0: no such rule; a class set without the layer has none).
        double_width_m: paint wider than this (mean over the line) is a double line. The
            default sits between the ground-truth labels' single band (two cells: up to
            0.31 m as measured on an oblique line) and their double one (about 3.5 cells).
        double_spacing_m: two lines of one colour this close, side by side, are the two
            stripes of one double line.
        median_partner_m: a line with another of its colour beside it (the median of its
            points' distances to that one) farther than `double_spacing_m` and at most this
            far is single and solid, however wide: one of the two yellow lines that edge a
            median, which a network blurs as wide as a double line (0: no such rule; at most
            `PARTNER_REACH_M`).
        image_dashed_below, image_solid_above, image_seen_share: where the camera saw at least
            `image_seen_share` of a line (`TracedLine.image_seen`), the line is dashed when the
            `image_paint` layer covers less than `image_dashed_below` of it and solid when it
            covers more than `image_solid_above` (`TracedLine.image_coverage`), whatever the
            rules above read. A dashed line's paint covers a third of it (3 m dashes every
            9 m), a solid one's all of it; blur and the search across the line widen both.
            Fixed on the tuning worlds 6300..6307 (the shipped reading's styles 91.2 % ->
            94.9 %; 94.9 % for 0.5-0.6, 0.8-0.95 and 0.5-0.8 alike). 0 and 1 turn either
            side off; a map without the layer reads as before.
        image_min_dash_m: the image paint reads a line dashed only where its painted runs
            are at least this long (median): dashes, 3 m in the simulator and on US roads,
            not the specks of a faint or hidden solid line (on the tuning worlds the dashed
            lines' runs are 1.3-6.9 m, the specks of solid ones 0.4 m).
        min_line_m: joined lines shorter than this are dropped.
        simplify_m: Douglas-Peucker tolerance of the output.
    """

    min_piece_m: float = 0.6
    max_gap_m: float = 10.0
    solid_coverage: float = 0.75
    dashed_width_m: float = 0.0
    firm_margin: float = 0.0
    firm_share: float = 0.0
    dashed_layer: float = 0.0
    double_width_m: float = 0.39
    double_spacing_m: float = 0.45
    median_partner_m: float = 0.0
    image_dashed_below: float = 0.6
    image_solid_above: float = 0.9
    image_seen_share: float = 0.7
    image_min_dash_m: float = 1.0
    min_line_m: float = 1.0
    simplify_m: float = 0.08

    def __post_init__(self) -> None:
        for name in ("min_piece_m", "max_gap_m", "solid_coverage", "dashed_width_m", "firm_margin", "firm_share",
                     "dashed_layer", "double_width_m", "double_spacing_m", "median_partner_m", "image_dashed_below",
                     "image_solid_above", "image_seen_share", "image_min_dash_m", "min_line_m", "simplify_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) or value < 0:
                raise ConfigError(f"line settings: {name} = {value!r}; expected a finite number >= 0")
        for name in ("firm_share", "dashed_layer", "image_dashed_below", "image_solid_above", "image_seen_share"):
            if getattr(self, name) > 1:
                raise ConfigError(f"line settings: {name} = {getattr(self, name)!r}; expected a share in [0, 1]")
        if self.median_partner_m > PARTNER_REACH_M:
            raise ConfigError(f"line settings: median_partner_m = {self.median_partner_m!r}; expected at most "
                              f"{PARTNER_REACH_M} m (the farthest a line's partner is looked for)")
        if self.image_dashed_below > self.image_solid_above:
            raise ConfigError(f"line settings: image_dashed_below {self.image_dashed_below} is above "
                              f"image_solid_above {self.image_solid_above}; a line cannot be both")
        if self.dashed_width_m > self.double_width_m:
            raise ConfigError(f"line settings: dashed_width_m {self.dashed_width_m} is above double_width_m "
                              f"{self.double_width_m}; a line cannot be narrower than the one and wider than "
                              f"the other")


@dataclass(frozen=True)
class LaneReading:
    """How each colour's paint is read into lines: white and yellow paint blur alike in a
    network's maps but mean different things (double lines are yellow centre lines), so
    the style widths are fitted per colour (`hdmap.vectorize.fit`).

    Attributes:
        white, yellow: the `LineSettings` of that colour.
    """

    white: LineSettings = field(default_factory=LineSettings)
    yellow: LineSettings = field(default_factory=LineSettings)

    def of(self, color: str) -> LineSettings:
        return getattr(self, color)

    @classmethod
    def of_settings(cls, settings: LineSettings | LaneReading | None) -> LaneReading:
        """`settings` per colour: one `LineSettings` for both colours, or None for the defaults."""
        if isinstance(settings, LaneReading):
            return settings
        return cls() if settings is None else cls(settings, settings)


LINE_SETTINGS_KEY = "line_settings"  # where checkpoints and map states keep their LaneReading


def lane_reading(data: dict | None, source: str) -> LaneReading:
    """The `LaneReading` of a checkpoint's or map state's `LINE_SETTINGS_KEY` entry: a table
    per colour ({"white": {...}, "yellow": {...}}), or one table for both; None: the
    defaults, for sharp maps.

    Raises:
        ConfigError: unknown keys or bad values, naming `source`.
    """
    from hdmap.config import from_dict

    if data is None:
        return LaneReading()
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {LINE_SETTINGS_KEY} is {type(data).__name__}; expected a table of settings")
    where = f"{source} ({LINE_SETTINGS_KEY})"
    if set(data) & {"white", "yellow"}:
        return from_dict(LaneReading, data, where)
    return LaneReading.of_settings(from_dict(LineSettings, data, where))


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A paint mask thinned to one-cell lines, as its cells.

    Attributes:
        cells: (N, 2) int64 (row, col) of the skeleton's cells.
        prob: (N,) float32 paint probability at each.
        dist: (N,) float32 distance from each to the nearest cell without paint (cells).
        dashed: (N,) float32 the `lane_dashed` layer's probability at each, its largest
            within one cell (the type's band need not fall on the paint's skeleton to the
            cell); NaN where the class set has no such layer.
    """

    cells: np.ndarray
    prob: np.ndarray
    dist: np.ndarray
    dashed: np.ndarray

    @classmethod
    def of(cls, mask: np.ndarray, prob: np.ndarray, row0: int = 0, col0: int = 0,
           dashed: np.ndarray | None = None) -> Skeleton:
        """Thin `mask` ((H, W) bool; `prob` its (H, W) probabilities, no NaN), Zhang's
        method; cells numbered from (row0, col0) at the mask's first cell. `dashed`: the
        (H, W) `lane_dashed` probabilities (no NaN), or None."""
        skel = skeletonize(mask.astype(bool))
        dist = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        rows, cols = np.nonzero(skel)
        if dashed is None:
            type_at = np.full(len(rows), np.nan, np.float32)
        else:
            type_at = cv2.dilate(dashed.astype(np.float32), np.ones((3, 3), np.uint8))[rows, cols]
        return cls(np.column_stack([rows + row0, cols + col0]).astype(np.int64), prob[rows, cols], dist[rows, cols],
                   type_at)

    def inside(self, row0: int, col0: int, rows: int, cols: int) -> Skeleton:
        """The cells in [row0, row0 + rows) x [col0, col0 + cols)."""
        r, c = self.cells[:, 0], self.cells[:, 1]
        keep = (r >= row0) & (r < row0 + rows) & (c >= col0) & (c < col0 + cols)
        return Skeleton(self.cells[keep], self.prob[keep], self.dist[keep], self.dashed[keep])

    @classmethod
    def union(cls, parts: list[Skeleton]) -> Skeleton:
        """The cells of disjoint parts (e.g. of windows' cores) together."""
        if not parts:
            return cls(np.zeros((0, 2), np.int64), *(np.zeros(0, np.float32) for _ in range(3)))
        return cls(np.concatenate([p.cells for p in parts]), np.concatenate([p.prob for p in parts]),
                   np.concatenate([p.dist for p in parts]), np.concatenate([p.dashed for p in parts]))


def trace_cells(cells: np.ndarray) -> list[np.ndarray]:
    """Trace skeleton cells ((N, 2) int (row, col)) into paths: index arrays into `cells`,
    each walked from an end point where it has one, the end points in raster order first.
    Branches become separate paths. Only the cells matter, not how they were gathered:
    the cells of a skeleton's windows trace as the whole skeleton does."""
    if not len(cells):
        return []
    order = np.lexsort((cells[:, 1], cells[:, 0]))
    rows = cells[order, 0] - cells[:, 0].min() + 1
    cols = cells[order, 1] - cells[:, 1].min() + 1
    # Keys in raster order; the stride leaves a free column each side, so no neighbour
    # of a cell wraps onto another row.
    stride = int(cols.max()) + 2
    keys = rows * stride + cols
    offsets = [dr * stride + dc for dr, dc in _NEIGHBOURS]
    degree = np.zeros(len(keys), np.int64)
    for off in offsets:
        at = np.minimum(np.searchsorted(keys, keys + off), len(keys) - 1)
        degree += keys[at] == keys + off
    ends = degree <= 1
    starts = np.concatenate([np.flatnonzero(ends), np.flatnonzero(~ends)]).tolist()
    index = dict(zip(keys.tolist(), range(len(keys)), strict=True))
    remaining = [True] * len(keys)
    paths = []
    for start in starts:
        if not remaining[start]:
            continue
        path, key = [start], int(keys[start])
        remaining[start] = False
        while True:
            for off in offsets:
                j = index.get(key + off)
                if j is not None and remaining[j]:
                    break
            else:
                break
            remaining[j] = False
            path.append(j)
            key += off
        paths.append(order[np.asarray(path)])
    return paths


@dataclass
class _Piece:
    xy: np.ndarray          # (N, 2) metres
    paint_m: float          # painted length this piece stands for
    score_sum: float
    width_sum: float
    cells: int
    logodds: np.ndarray     # (cells,) the paint's log-odds at its skeleton cells
    dashed_sum: float       # of the lane_dashed layer over its cells (NaN: no layer)


def _pieces(skeleton: Skeleton, transform: Affine, resolution_m: float, settings: LineSettings) -> list[_Piece]:
    out = []
    for path in trace_cells(skeleton.cells):
        xy = _to_metres(skeleton.cells[path], transform)
        length = _length(xy)
        if length + resolution_m < settings.min_piece_m:
            continue
        dist, prob = skeleton.dist[path], skeleton.prob[path]
        # The skeleton stops about half the paint's width short of each end.
        half_width = float(np.median(dist)) * resolution_m
        out.append(_Piece(xy, length + 2 * half_width, float(prob.sum()),
                          float((2 * dist - 1).clip(1).sum()) * resolution_m, len(path), _logodds(prob),
                          float(skeleton.dashed[path].sum())))
    return out


def _logodds(p: np.ndarray) -> np.ndarray:
    # float32 probabilities hold log-odds up to about 16, beyond any fusion clamp in use.
    q = np.clip(p.astype(np.float64), 1e-7, 1 - 1e-7)
    return (np.log(q) - np.log1p(-q)).astype(np.float32)


def _to_metres(path_rc: np.ndarray, transform: Affine) -> np.ndarray:
    cols, rows = path_rc[:, 1] + 0.5, path_rc[:, 0] + 0.5
    a, b, c, d, e, f = transform.a, transform.b, transform.c, transform.d, transform.e, transform.f
    return np.column_stack([a * cols + b * rows + c, d * cols + e * rows + f])


def _length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def _end_direction(xy: np.ndarray, at_end: bool, reach_m: float = 1.0) -> np.ndarray:
    """Unit direction pointing out of the polyline at one end, over its last `reach_m`."""
    pts = xy[::-1] if not at_end else xy
    tip = pts[-1]
    d = np.linalg.norm(pts - tip, axis=1)
    inner = pts[np.flatnonzero(d >= reach_m)[-1]] if (d >= reach_m).any() else pts[0]
    v = tip - inner
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.zeros(2)


def _join(pieces: list[_Piece], settings: LineSettings) -> list[list[tuple[int, bool]]]:
    """Chains of (piece index, reversed) joined end to end, cheapest joins first."""
    n = len(pieces)
    ends = np.array([[p.xy[0], p.xy[-1]] for p in pieces]).reshape(-1, 2) if n else np.zeros((0, 2))
    dirs = np.array([[_end_direction(p.xy, False), _end_direction(p.xy, True)] for p in pieces]).reshape(-1, 2) \
        if n else np.zeros((0, 2))
    cos20, cos35 = np.cos(np.radians(20)), np.cos(np.radians(35))
    candidates = []
    if n > 1:
        tree = shapely.STRtree(shapely.points(ends))
        pairs = tree.query(shapely.points(ends), predicate="dwithin", distance=settings.max_gap_m)
        for a, b in zip(*pairs, strict=True):
            if a // 2 >= b // 2:
                continue
            chord = ends[b] - ends[a]
            d = float(np.linalg.norm(chord))
            if d < 0.5:  # touching ends (a break of the skeleton): join if not folding back
                ok = float(dirs[a] @ -dirs[b]) > -0.5
                cost = d
            else:
                u = chord / d
                ca, cb, cab = float(dirs[a] @ u), float(-dirs[b] @ u), float(dirs[a] @ -dirs[b])
                side = max(abs(dirs[a][0] * chord[1] - dirs[a][1] * chord[0]),
                           abs(dirs[b][0] * chord[1] - dirs[b][1] * chord[0]))
                ok = ca >= cos20 and cb >= cos20 and cab >= cos35 and side <= 0.5 + 0.1 * d
                cost = d + 5.0 * (2.0 - ca - cb)
            if ok:
                candidates.append((cost, int(a), int(b)))
    candidates.sort()
    link: dict[int, int] = {}
    root = list(range(n))

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for _, a, b in candidates:
        if a in link or b in link or find(a // 2) == find(b // 2):
            continue
        link[a], link[b] = b, a
        root[find(a // 2)] = find(b // 2)
    chains, seen = [], set()
    # Walk each chain from a free end (ends are 2 i and 2 i + 1 of piece i).
    for start_piece in range(n):
        if start_piece in seen:
            continue
        free = [e for e in (2 * start_piece, 2 * start_piece + 1) if e not in link]
        if not free:
            continue
        chain, end = [], free[0]
        while True:
            piece = end // 2
            seen.add(piece)
            chain.append((piece, end % 2 == 1))  # entering at its last point: walk it reversed
            out_end = end ^ 1
            if out_end not in link:
                break
            end = link[out_end]
        chains.append(chain)
    return chains


def _chain_line(chain: list[tuple[int, bool]], pieces: list[_Piece]) -> np.ndarray:
    parts = [pieces[i].xy[::-1] if rev else pieces[i].xy for i, rev in chain]
    return np.concatenate(parts)


@dataclass(frozen=True, eq=False)
class TracedLine:
    """A joined line of one colour's paint before it is classified: what the style rules read.

    Attributes:
        points_m: (N, 2) city metres along the skeleton.
        coverage: share of its length the paint covers (1 for an unbroken line).
        width_m: mean paint width.
        score: mean paint probability along its skeleton.
        logodds: (cells,) float32 the paint's log-odds at its skeleton cells, sorted.
        dashed: mean `lane_dashed` probability along its skeleton (NaN: no such layer).
        image_coverage: share of the stations the camera saw where the `image_paint` layer
            shows paint (NaN: no such layer, or too little seen), see `image_paint_along`.
        image_seen: share of the line's stations the camera saw.
        image_dash_m: median length of the runs of image paint along it.
    """

    points_m: np.ndarray
    coverage: float
    width_m: float
    score: float
    logodds: np.ndarray
    dashed: float = float("nan")
    image_coverage: float = float("nan")
    image_seen: float = 0.0
    image_dash_m: float = 0.0

    def firm_share(self, margin: float) -> float:
        """Share of the skeleton cells within `margin` of the line's 90th-percentile log-odds."""
        if not len(self.logodds):
            return 1.0
        top = float(np.quantile(self.logodds, 0.9))
        return 1.0 - np.searchsorted(self.logodds, top - margin, side="left") / len(self.logodds)


# How the image paint is read along a line: stations every STATION_M, each looking for
# paint within ACROSS_M either side (the network's line lies up to a few cells off the
# paint, and a double line is 0.39 m wide), at ACROSS_STEP_M.
STATION_M, ACROSS_M, ACROSS_STEP_M = 0.15, 0.45, 0.05
MIN_SEEN_STATIONS = 5


def image_paint_along(xy: np.ndarray, sample: Sampler, transform: Affine,
                      no_evidence: float = 0.5) -> tuple[float, float, float]:
    """(coverage, seen, dash length) of the `image_paint` layer along the line `xy` ((N, 2)
    city metres): at stations every `STATION_M`, the cells within `ACROSS_M` across the
    line. A station is seen when none of them is `no_evidence` (the camera saw them all
    near enough), and painted when one of them is above 0.5. Coverage is the painted share
    of the seen stations (NaN when fewer than `MIN_SEEN_STATIONS` are), seen the seen share
    of all, dash length the median length of the runs of painted stations (0 without any).
    `sample(rows, cols)` gives the layer at cells, `no_evidence` where unobserved. The
    whole joined line counts, bridged gaps too: a dashed line's gaps are in them."""
    stations = _resample(xy, STATION_M)
    if len(stations) < 2:
        return float("nan"), 0.0, 0.0
    tangent = np.gradient(stations, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    across = np.arange(-ACROSS_M, ACROSS_M + 1e-9, ACROSS_STEP_M)
    points = stations[:, None, :] + across[None, :, None] * normal[:, None, :]
    inv = ~transform
    x, y = points[..., 0].ravel(), points[..., 1].ravel()
    cols, rows = inv.a * x + inv.b * y + inv.c, inv.d * x + inv.e * y + inv.f
    values = sample(np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)).reshape(points.shape[:2])
    seen = (values != no_evidence).all(axis=1)
    if seen.sum() < MIN_SEEN_STATIONS:
        return float("nan"), float(seen.mean()), 0.0
    painted = seen & (values > 0.5).any(axis=1)
    edges = np.diff(np.concatenate([[0], painted.astype(np.int8), [0]]))
    runs = (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)) * STATION_M
    return (float(painted.sum() / seen.sum()), float(seen.mean()),
            float(np.median(runs)) if len(runs) else 0.0)


def traced_lines(skeleton: Skeleton, transform: Affine, resolution_m: float,
                 settings: LineSettings | None = None,
                 image_paint: Sampler | None = None) -> list[TracedLine]:
    """Steps 1 and 2: the skeleton's paths, joined into lines (at least `min_line_m` long),
    in their traced order. Only `min_piece_m`, `max_gap_m` and `min_line_m` of `settings`
    matter here, so a fit of the style rules traces once (`hdmap.vectorize.fit`).
    `image_paint`: a sampler of the map's `image_paint` layer (`image_paint_along`), or
    None where the map has none."""
    settings = settings or LineSettings()
    pieces = _pieces(skeleton, transform, resolution_m, settings)
    out = []
    for chain in _join(pieces, settings):
        xy = _chain_line(chain, pieces)
        length = _length(xy)
        if length < settings.min_line_m:
            continue
        members = [pieces[i] for i, _ in chain]
        cells = sum(m.cells for m in members)
        coverage = min(sum(m.paint_m for m in members) / max(length, 1e-9), 1.0)
        image = (image_paint_along(xy, image_paint, transform) if image_paint is not None
                 else (float("nan"), 0.0, 0.0))
        out.append(TracedLine(xy, coverage, sum(m.width_sum for m in members) / cells,
                              sum(m.score_sum for m in members) / cells,
                              np.sort(np.concatenate([m.logodds for m in members])),
                              sum(m.dashed_sum for m in members) / cells, *image))
    return out


def line_styles(traced: list[TracedLine], settings: LineSettings | None = None) -> list[str]:
    """Step 3: the style of each traced line by the rules of `settings` (before stripes are
    merged into double lines), see `style_flags`."""
    settings = settings or LineSettings()
    return style_names(*style_flags(line_measures(traced, settings), settings))


def style_names(dashed: np.ndarray, double: np.ndarray) -> list[str]:
    """The `LANE_STYLES` names of (dashed, double) flags."""
    return [("double_" if d2 else "") + ("dashed" if d1 else "solid") for d1, d2 in zip(dashed, double, strict=True)]


class LineMeasures(NamedTuple):
    """What `style_flags` reads of each traced line (arrays in the lines' order).

    Attributes:
        coverage, width_m: `TracedLine.coverage` and `.width_m`.
        firm_share: `TracedLine.firm_share` at the settings' `firm_margin`; None when the
            firmness rule is off.
        dashed_layer: `TracedLine.dashed` (NaN: no such layer).
        partner_m: `partner_distances`; None when the median rule is off.
        image_coverage, image_seen, image_dash_m: `TracedLine.image_coverage`,
            `.image_seen` and `.image_dash_m`; None: no line has them.
    """

    coverage: np.ndarray
    width_m: np.ndarray
    firm_share: np.ndarray | None
    dashed_layer: np.ndarray
    partner_m: np.ndarray | None = None
    image_coverage: np.ndarray | None = None
    image_seen: np.ndarray | None = None
    image_dash_m: np.ndarray | None = None


def line_measures(traced: list[TracedLine], settings: LineSettings) -> LineMeasures:
    """The `LineMeasures` of `traced` (the lines of one colour) under `settings`."""
    firm = np.array([t.firm_share(settings.firm_margin) for t in traced]) if settings.firm_share else None
    partner = partner_distances(traced, settings.double_spacing_m) if settings.median_partner_m else None
    return LineMeasures(np.array([t.coverage for t in traced]), np.array([t.width_m for t in traced]), firm,
                        np.array([t.dashed for t in traced], dtype=np.float64), partner,
                        np.array([t.image_coverage for t in traced], dtype=np.float64),
                        np.array([t.image_seen for t in traced], dtype=np.float64),
                        np.array([t.image_dash_m for t in traced], dtype=np.float64))


def partner_distances(traced: list[TracedLine], beyond_m: float, reach_m: float = PARTNER_REACH_M) -> np.ndarray:
    """Per line, how far the nearest other line runs beside it: over the other lines
    within `reach_m`, the smallest median distance of this line's points (every 0.5 m) to
    one, counting only medians above `beyond_m` (closer ones are the other stripe of a
    double line); inf where there is none. A median: the other line must run along at
    least half of this one."""
    geoms = [LineString(t.points_m) for t in traced]
    out = np.full(len(traced), np.inf)
    if len(geoms) < 2:
        return out
    tree = shapely.STRtree(geoms)
    near_i, near_j = tree.query(geoms, predicate="dwithin", distance=reach_m)
    points = {}
    for i, j in zip(near_i.tolist(), near_j.tolist(), strict=True):
        if i == j:
            continue
        if i not in points:
            points[i] = shapely.points(_resample(traced[i].points_m, 0.5))
        d = float(np.median(shapely.distance(points[i], geoms[j])))
        if beyond_m < d <= reach_m:
            out[i] = min(out[i], d)
    return out


def style_flags(measures: LineMeasures, settings: LineSettings) -> tuple[np.ndarray, np.ndarray]:
    """(dashed, double) bool arrays of lines with these measures: dashed when the paint
    covers less than `solid_coverage`, is narrower than `dashed_width_m`, is firm along
    less than `firm_share` (at `firm_margin`), or the `lane_dashed` layer averages at
    least `dashed_layer` along it (NaN, no such layer, never does); where the camera saw
    `image_seen_share` of it, dashed below `image_dashed_below` and solid above
    `image_solid_above` of image paint, whatever the rules before say; double when wider
    than `double_width_m`; neither when another line runs beside it within
    `median_partner_m` (the edge of a median)."""
    return style_grid(measures, settings, np.float64(settings.solid_coverage), np.float64(settings.dashed_width_m),
                      np.float64(settings.double_width_m))


def style_grid(measures: LineMeasures, settings: LineSettings, solid_coverage: np.ndarray,
               dashed_width_m: np.ndarray, double_width_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`style_flags` for many values of the three thresholds at once (the other rules as in
    `settings`): (K, 1) arrays of them give (K, lines) flags, the K readings of a fit."""
    m = measures
    dashed = (m.coverage < solid_coverage) | (m.width_m < dashed_width_m)
    if settings.firm_share:
        dashed |= m.firm_share < settings.firm_share
    if settings.dashed_layer:
        dashed |= np.nan_to_num(m.dashed_layer, nan=-1.0) >= settings.dashed_layer
    if m.image_coverage is not None:
        seen = np.isfinite(m.image_coverage) & (m.image_seen >= settings.image_seen_share)
        cover = np.nan_to_num(m.image_coverage, nan=0.5)
        dashed = dashed | (seen & image_dashes(cover, m.image_dash_m, settings))
        dashed = dashed & ~(seen & (cover > settings.image_solid_above))
    double = m.width_m > double_width_m
    if settings.median_partner_m:
        edge = m.partner_m <= settings.median_partner_m
        dashed, double = dashed & ~edge, double & ~edge
    return dashed, double


def image_dashes(coverage: np.ndarray, dash_m: np.ndarray, settings: LineSettings) -> np.ndarray:
    """Where the image paint reads a line dashed: it covers less than `image_dashed_below`
    of the line, in runs of at least `image_min_dash_m` (dashes, not the specks of a faint
    solid line). One rule for the network's lines (`style_grid`) and the camera's own
    (`camera_lines`)."""
    return (coverage < settings.image_dashed_below) & (dash_m >= settings.image_min_dash_m)


def read_lines(traced: list[TracedLine], color: str, settings: LineSettings | None = None) -> list[LaneLine]:
    """Steps 3 and 4: traced lines of `color` classified by the style rules of `settings`
    (`line_styles`), side-by-side stripes merged into double lines, simplified."""
    settings = settings or LineSettings()
    return styled_lines(traced, color, line_styles(traced, settings), settings)


def styled_lines(traced: list[TracedLine], color: str, styles: list[str], settings: LineSettings) -> list[LaneLine]:
    """Step 4: traced lines of `color` with these `styles`, side-by-side stripes merged into
    double lines (`double_spacing_m`), simplified (`simplify_m`)."""
    lines = [LaneLine(t.points_m, color, style, t.score) for t, style in zip(traced, styles, strict=True)]
    lines = merge_doubles(lines, settings.double_spacing_m)
    return [LaneLine(simplify(ln.points_m, settings.simplify_m), ln.color, ln.style, ln.score) for ln in lines]


def lane_lines(skeleton: Skeleton, color: str, transform: Affine, resolution_m: float,
               settings: LineSettings | None = None,
               image_paint: Sampler | None = None) -> list[LaneLine]:
    """The lane lines of one colour's paint skeleton.

    Args:
        skeleton: the thinned paint mask (`Skeleton.of`, or the union of windows' parts).
        color: "white" or "yellow".
        transform: affine from (col, row) pixel corners to city metres.
        resolution_m: cell size.
        settings: tuning (`LineSettings` defaults).
        image_paint: sampler of the map's `image_paint` layer (see `traced_lines`), or None.

    Returns:
        Lines in a deterministic order (their traced order), simplified.
    """
    return read_lines(traced_lines(skeleton, transform, resolution_m, settings, image_paint), color, settings)


# Lines the camera saw where the network painted none (`camera_lines`); fixed on the tuning
# worlds 6300..6307 (whole-map lane_white AP 0.463 -> 0.513; 0.509-0.520 for lengths of
# 2-3 m, clearances of 4-9 cells and scores of 0.1-0.6): the shortest kept, the widest (a
# line, not a blob: a car's roof, a painted arrow), and their score, below the network's.
CAMERA_LINE_MIN_M, CAMERA_LINE_MAX_WIDTH_M, CAMERA_LINE_SCORE = 3.0, 0.5, 0.3


def camera_lines(skeleton: Skeleton, transform: Affine, resolution_m: float, settings: LineSettings,
                 image_paint: Sampler) -> list[LaneLine]:
    """White lane lines from the skeleton of the image paint found away from the network's
    lines and crossings (`hdmap.vectorize.extract`): traced and joined as the network's
    lines are (`settings`: white's), kept when at least `CAMERA_LINE_MIN_M` long and at
    most `CAMERA_LINE_MAX_WIDTH_M` wide, dashed where the image paint reads them so
    (`image_dashes`), scored `CAMERA_LINE_SCORE`. White: the layer does not keep
    the colour, and the lines a network misses are mostly white (446 of 532 m on the tuning
    worlds)."""
    out = []
    for t in traced_lines(skeleton, transform, resolution_m, settings, image_paint):
        if _length(t.points_m) < CAMERA_LINE_MIN_M or t.width_m > CAMERA_LINE_MAX_WIDTH_M:
            continue
        dashed = bool(np.isfinite(t.image_coverage) and image_dashes(t.image_coverage, t.image_dash_m, settings))
        out.append(LaneLine(simplify(t.points_m, settings.simplify_m), "white", "dashed" if dashed else "solid",
                            CAMERA_LINE_SCORE))
    return out


def simplify(xy: np.ndarray, tolerance_m: float) -> np.ndarray:
    if len(xy) < 3:
        return xy
    return np.asarray(LineString(xy).simplify(tolerance_m, preserve_topology=False).coords)


def merge_doubles(lines: list[LaneLine], spacing_m: float) -> list[LaneLine]:
    """Pairs of single lines of one colour running side by side (most of the shorter one
    within `spacing_m` of the longer) -> one double line along their middle."""
    order = sorted(range(len(lines)), key=lambda i: -_length(lines[i].points_m))
    # Bounding boxes grown by the spacing: lines whose boxes miss each other cannot be stripes
    # of one double line, so most pairs are skipped before any distance is computed.
    boxes = np.array([[*ln.points_m.min(axis=0) - spacing_m, *ln.points_m.max(axis=0) + spacing_m]
                      if len(ln.points_m) else [np.inf, np.inf, -np.inf, -np.inf] for ln in lines]).reshape(-1, 4)
    used: set[int] = set()
    out: list[LaneLine] = []
    for i in order:
        if i in used:
            continue
        a = lines[i]
        la = LineString(a.points_m) if len(a.points_m) > 1 else None
        partner = None
        near_box = (boxes[:, 0] <= boxes[i, 2]) & (boxes[:, 2] >= boxes[i, 0]) & \
            (boxes[:, 1] <= boxes[i, 3]) & (boxes[:, 3] >= boxes[i, 1])
        for j in order:
            b = lines[j]
            if j == i or j in used or b.color != a.color or a.is_double or b.is_double or la is None \
                    or not near_box[j]:
                continue
            pts = shapely.points(_resample(b.points_m, 0.25))
            near = shapely.distance(pts, la) <= spacing_m
            if near.mean() >= 0.6:
                partner = j
                break
        if partner is None:
            out.append(a)
            used.add(i)
            continue
        b = lines[partner]
        used.update((i, partner))
        out.append(_double_of(a, b, spacing_m))
    # Keep the input's order for determinism of the output (by first use).
    return out


def _double_of(a: LaneLine, b: LaneLine, spacing_m: float) -> LaneLine:
    """The double line of stripes `a` (the longer) and `b`: `a` moved halfway towards `b`
    where they run together; style `left_right` seen along `a`."""
    lb = LineString(b.points_m)
    pts = shapely.points(a.points_m)
    nearest = shapely.get_coordinates(shapely.line_interpolate_point(lb, shapely.line_locate_point(lb, pts)))
    shift = nearest - a.points_m
    close = np.linalg.norm(shift, axis=1) <= spacing_m
    # Where `b` has a gap (a dash's), carry the half-way shift over from its neighbours.
    idx = np.arange(len(shift))
    known = close if close.any() else np.ones(len(shift), bool)
    half = np.column_stack([np.interp(idx, idx[known], shift[known, k]) for k in range(2)]) / 2
    mid = a.points_m + half
    t = np.gradient(a.points_m, axis=0)
    cross = t[:, 0] * (nearest[:, 1] - a.points_m[:, 1]) - t[:, 1] * (nearest[:, 0] - a.points_m[:, 0])
    b_left = float(cross[close].sum()) > 0
    left, right = (b.style, a.style) if b_left else (a.style, b.style)
    style = f"double_{left}" if left == right else f"{left}_{right}"
    return LaneLine(mid, a.color, style, (a.score + b.score) / 2)


def _resample(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Points every `spacing_m` along a polyline, both ends included."""
    if len(xy) < 2:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / spacing_m)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])
