"""Chamfer-distance average precision of vector map elements (the HDMapNet / MapTR protocol).

- Instances: lane lines (per colour class), crossings (their outline: exterior and
  holes) and road edges. A map is cut into `WINDOW_M` squares of the city grid, the
  size of the local patches those benchmarks score (60 m x 30 m there), so a whole map
  is scored like a set of frames: each instance piece lives in one window and is matched
  within it. Pieces shorter than `MIN_PIECE_M` are dropped on both sides.
- Chamfer distance between two instances: each is resampled every `SPACING_M`; the mean
  distance of one's points to the other polyline, both ways, averaged.
- Matching, per class and threshold (0.5, 1.0, 1.5 m): predictions in decreasing score;
  each is a true positive when its nearest truth (smallest Chamfer distance) is within
  the threshold and not taken yet, else a false positive. AP is the area under the
  precision-recall curve with precision made monotone (VOC "area", as MapTR).
- A class without truth instances has no AP (None), neither 0 nor 1.
- Pooled over pairs (`pooled_vector_ap`, the per-frame protocol of those benchmarks): the
  predictions of all (predicted, truth) pairs are ranked together per class, but the
  windows are keyed by the pair too, so a prediction is only ever matched against the
  truth of its own pair. One pair is the whole-map case (`vector_ap`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from shapely.geometry import LineString

from hdmap.errors import ConfigError
from hdmap.vectorize.elements import ROAD_EDGE, LaneLine, MapVectors

THRESHOLDS_M = (0.5, 1.0, 1.5)
SPACING_M = 0.25
WINDOW_M = 30.0
MIN_PIECE_M = 1.0
CLASSES = ("lane_white", "lane_yellow", "ped_crossing", ROAD_EDGE)


@dataclass(frozen=True, eq=False)
class Instance:
    """One piece of an element in one window of one (predicted, truth) pair: its
    polyline, class, score and attributes."""

    line: shapely.Geometry  # a LineString, or a crossing's outline (MultiLineString with holes)
    points: np.ndarray      # (N, 2) resampled every SPACING_M
    cls: str
    score: float
    window: tuple[int, int]
    color: str = ""
    style: str = ""
    pair: int = 0


def resample(xy: np.ndarray, spacing_m: float = SPACING_M) -> np.ndarray:
    """(N, 2) polyline -> points every `spacing_m` along it (at least its two ends)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / spacing_m)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])])


def chamfer(a: Instance, b: Instance) -> float:
    """Symmetric Chamfer distance (metres) of two instances."""
    ab = shapely.distance(shapely.points(a.points), b.line).mean()
    ba = shapely.distance(shapely.points(b.points), a.line).mean()
    return float((ab + ba) / 2)


def _pieces(xy: np.ndarray) -> list[tuple[LineString, tuple[int, int]]]:
    line = LineString(xy)
    x0, y0, x1, y1 = line.bounds
    out = []
    for ix in range(int(np.floor(x0 / WINDOW_M)), int(np.floor(x1 / WINDOW_M)) + 1):
        for iy in range(int(np.floor(y0 / WINDOW_M)), int(np.floor(y1 / WINDOW_M)) + 1):
            box = shapely.box(ix * WINDOW_M, iy * WINDOW_M, (ix + 1) * WINDOW_M, (iy + 1) * WINDOW_M)
            part = shapely.intersection(line, box)
            for g in getattr(part, "geoms", [part]):
                if g.geom_type == "LineString" and g.length >= MIN_PIECE_M:
                    out.append((g, (ix, iy)))
    return out


def _area_pieces(poly: shapely.Polygon) -> list[tuple[shapely.Geometry, tuple[int, int]]]:
    """A polygon cut into windows; each piece's outline (exterior and holes) is one instance."""
    x0, y0, x1, y1 = poly.bounds
    out = []
    for ix in range(int(np.floor(x0 / WINDOW_M)), int(np.floor(x1 / WINDOW_M)) + 1):
        for iy in range(int(np.floor(y0 / WINDOW_M)), int(np.floor(y1 / WINDOW_M)) + 1):
            box = shapely.box(ix * WINDOW_M, iy * WINDOW_M, (ix + 1) * WINDOW_M, (iy + 1) * WINDOW_M)
            part = shapely.intersection(poly, box)
            for g in getattr(part, "geoms", [part]):
                if g.geom_type == "Polygon" and g.area >= 1.0:
                    out.append((g.boundary, (ix, iy)))
    return out


def _resample_all(geom: shapely.Geometry) -> np.ndarray:
    parts = getattr(geom, "geoms", [geom])
    return np.concatenate([resample(np.asarray(g.coords)) for g in parts])


def instances(vectors: MapVectors, pair: int = 0) -> list[Instance]:
    """The window pieces of every element of `vectors` (of pair number `pair`), in a
    deterministic order."""
    out = []
    for ln in vectors.lane_lines:
        for g, w in _pieces(ln.points_m):
            out.append(Instance(g, resample(np.asarray(g.coords)), ln.cls, ln.score, w, ln.color, ln.style, pair))
    for c in vectors.crossings:
        for g, w in _area_pieces(c.polygon()):
            out.append(Instance(g, _resample_all(g), "ped_crossing", c.score, w, pair=pair))
    for e in vectors.road_edges:
        for g, w in _pieces(e.points_m):
            out.append(Instance(g, resample(np.asarray(g.coords)), ROAD_EDGE, e.score, w, pair=pair))
    return out


def _by_window(items: list[Instance]) -> dict[tuple[int, tuple[int, int]], list[int]]:
    out: dict[tuple[int, tuple[int, int]], list[int]] = {}
    for i, x in enumerate(items):
        out.setdefault((x.pair, x.window), []).append(i)
    return out


def _distances(preds: list[Instance], truths: list[Instance]) -> list[list[tuple[float, int]]]:
    """For each prediction, (Chamfer distance, truth index) to the truths of its window
    in its own pair."""
    windows = _by_window(truths)
    return [[(chamfer(p, truths[j]), j) for j in windows.get((p.pair, p.window), [])] for p in preds]


def average_precision(tp: np.ndarray, n_truth: int) -> float:
    """VOC area under the precision-recall curve of predictions in decreasing score."""
    if n_truth == 0 or not len(tp):
        return 0.0
    ctp = np.cumsum(tp)
    recall = ctp / n_truth
    precision = ctp / np.arange(1, len(tp) + 1)
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    p = np.maximum.accumulate(p[::-1])[::-1]
    steps = np.flatnonzero(r[1:] != r[:-1])
    return float(np.sum((r[steps + 1] - r[steps]) * p[steps + 1]))


@dataclass(frozen=True, eq=False)
class PairMatches:
    """One pair's predictions of one class matched against its own truth, at each
    threshold: what pooled APs are made of. A match never crosses pairs, so the pooled
    ranking matches each pair's predictions as the pair alone would, and any selection of
    pairs (a bootstrap draw of logs, `hdmap.intervals`) is scored from these without
    measuring a distance again.

    Attributes:
        scores: (N,) the predictions' scores, in the pair's ranking order.
        hits: (N, T) bool, whether each is a true positive at each threshold.
        truths: the pair's truth instances of the class.
    """

    scores: np.ndarray
    hits: np.ndarray
    truths: int

    @classmethod
    def joined(cls, matches: Sequence[PairMatches], thresholds: int = len(THRESHOLDS_M)) -> PairMatches:
        """Several pairs' matches as one, in the order given: `pooled_ap` of it is that of
        the pairs (it ranks the predictions of all together, ties in that order)."""
        if not matches:
            return cls(np.zeros(0), np.zeros((0, thresholds), bool), 0)
        return cls(np.concatenate([m.scores for m in matches]), np.concatenate([m.hits for m in matches]),
                   sum(m.truths for m in matches))


def pair_matches(preds: list[Instance], truths: list[Instance], thresholds: tuple[float, ...] = THRESHOLDS_M
                 ) -> PairMatches:
    """Predictions of one class and pair in decreasing score (ties keep their order), each a
    true positive at a threshold when its nearest truth (smallest Chamfer distance) is
    within it and not taken yet."""
    order = sorted(range(len(preds)), key=lambda i: -preds[i].score)  # stable: ties keep their order
    preds = [preds[i] for i in order]
    dists = _distances(preds, truths)
    hits = np.zeros((len(preds), len(thresholds)), bool)
    for t, thr in enumerate(thresholds):
        taken = np.zeros(len(truths), bool)
        for k, cand in enumerate(dists):
            if not cand:
                continue
            d, j = min(cand)
            if d <= thr and not taken[j]:
                taken[j] = True
                hits[k, t] = True
    return PairMatches(np.array([p.score for p in preds], np.float64), hits, len(truths))


def pooled_ap(matches: Sequence[PairMatches], thresholds: tuple[float, ...] = THRESHOLDS_M
              ) -> dict[str, float | None]:
    """AP at each threshold (key "0.5" ...) of pairs' matches ranked together (ties in
    the order of the pairs, then of their own ranking), or None without truth."""
    pooled = PairMatches.joined(matches, len(thresholds))
    if not pooled.truths:
        return {f"{thr:g}": None for thr in thresholds}
    order = np.argsort(-pooled.scores, kind="stable")
    return {f"{thr:g}": average_precision(pooled.hits[order, t].astype(np.float64), pooled.truths)
            for t, thr in enumerate(thresholds)}


def vector_matches(pairs: Sequence[tuple[MapVectors, MapVectors]], thresholds: tuple[float, ...] = THRESHOLDS_M,
                   classes: tuple[str, ...] = CLASSES) -> dict[str, list[PairMatches]]:
    """Per class, the `pair_matches` of each (predicted, truth) pair, in the order of `pairs`."""
    return _matches([(instances(p, k), instances(t, k)) for k, (p, t) in enumerate(pairs)], thresholds, classes)


def _matches(per_pair: list[tuple[list[Instance], list[Instance]]], thresholds: tuple[float, ...],
             classes: tuple[str, ...]) -> dict[str, list[PairMatches]]:
    return {cls: [pair_matches([x for x in p if x.cls == cls], [x for x in t if x.cls == cls], thresholds)
                  for p, t in per_pair] for cls in classes}


def class_mean_aps(matches: dict[str, Sequence[PairMatches]], thresholds: tuple[float, ...] = THRESHOLDS_M
                   ) -> dict[str, float | None]:
    """Per class, its pooled AP averaged over the thresholds (None without truth)."""
    return {cls: _threshold_mean(pooled_ap(m, thresholds)) for cls, m in matches.items()}


def mean_over_classes(class_means: dict[str, float | None]) -> float | None:
    """The mean of the classes' mean APs over those with truth (None if none has)."""
    means = [v for v in class_means.values() if v is not None]
    return float(np.mean(means)) if means else None


def _threshold_mean(ap: dict[str, float | None]) -> float | None:
    return None if None in ap.values() else float(np.mean(list(ap.values())))


@dataclass
class AttributeSums:
    """The sums `lane_attributes` are made of; those of separate pairs add up to their pooled
    ones (a match never crosses pairs), so a fit can score each map apart and keep it."""

    length: float = 0.0
    color: float = 0.0
    offsets: list[float] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    styles: Counter = field(default_factory=Counter)   # (true, read) style: matched length

    @property
    def style(self) -> float:
        """The matched length whose style was read right."""
        return sum(length for (true, read), length in self.styles.items() if true == read)

    def __add__(self, other: AttributeSums) -> AttributeSums:
        styles = Counter(self.styles)
        styles.update(other.styles)   # adds, and keeps every cell (`+` would drop zeros)
        return AttributeSums(self.length + other.length, self.color + other.color,
                             self.offsets + other.offsets, self.weights + other.weights, styles)

    def as_dict(self) -> dict:
        """Matched length, colour and style accuracy, placement, and `style_confusion_m`:
        {true style: {style read: matched metres}}, what a wrong style was read as."""
        if not self.length:
            return {"matched_length_m": 0.0, "color_accuracy": None, "style_accuracy": None, "placement_m": None,
                    "style_confusion_m": {}}
        confusion: dict[str, dict[str, float]] = {}
        for (true, read), length in sorted(self.styles.items()):
            confusion.setdefault(true, {})[read] = round(length, 1)
        return {"matched_length_m": round(self.length, 1), "color_accuracy": self.color / self.length,
                "style_accuracy": self.style / self.length,
                "placement_m": float(np.average(self.offsets, weights=self.weights)),
                "style_confusion_m": confusion}


def attribute_sums(preds: list[Instance], truths: list[Instance], threshold_m: float = 1.0,
                   distances: list[list[tuple[float, int]]] | None = None) -> AttributeSums:
    """Lane lines of both colours matched one to one within `threshold_m` (closest first):
    the matched truth length, the part of it whose colour and style the prediction got
    right, that length by (true, read) style, and how far each predicted line lies from
    the true one (mean distance of its points, weighted by its length). `distances`:
    what `_distances(preds, truths)` gives, where the caller already has it."""
    if distances is None:
        distances = _distances(preds, truths)
    pairs = sorted((d, i, j) for i, cand in enumerate(distances) for d, j in cand if d <= threshold_m)
    used_p, used_t = set(), set()
    sums = AttributeSums()
    for _, i, j in pairs:
        if i in used_p or j in used_t:
            continue
        used_p.add(i)
        used_t.add(j)
        t, p = truths[j], preds[i]
        sums.length += t.line.length
        sums.color += t.line.length * (p.color == t.color)
        sums.styles[t.style, p.style] += t.line.length
        sums.offsets.append(float(shapely.distance(shapely.points(p.points), t.line).mean()))
        sums.weights.append(p.line.length)
    return sums


def vector_ap(predicted: MapVectors, truth: MapVectors, thresholds: tuple[float, ...] = THRESHOLDS_M,
              classes: tuple[str, ...] = CLASSES) -> dict:
    """Chamfer AP of `predicted` against `truth` (both already clipped to one region):
    `pooled_vector_ap` of the one pair."""
    return pooled_vector_ap([(predicted, truth)], thresholds, classes)


def pooled_vector_ap(pairs: Sequence[tuple[MapVectors, MapVectors]], thresholds: tuple[float, ...] = THRESHOLDS_M,
                     classes: tuple[str, ...] = CLASSES) -> dict:
    """Chamfer AP of all (predicted, truth) pairs pooled: per class, the predictions of
    every pair ranked together, each matched only against the truth of its own pair.

    Args:
        pairs: (predicted, truth) of each map or frame, both clipped to its region.
        thresholds: Chamfer distances (metres) a match may have.
        classes: the classes scored, a subset of `CLASSES` (those the maps can produce).

    Returns:
        `classes`: per class {"ap": {threshold: AP}, "mean_ap", "truth", "predicted"}
        (instance counts over all pairs); `mean_ap`: the mean over classes with truth of
        their mean AP (None if none has); `pairs`; `thresholds_m`; `lane_attributes`
        (`_attributes`, of the lane classes among `classes`); `lane_lines` (`lane_line_f1`
        of the lane classes' colours among `classes`, None without one).

    Raises:
        ConfigError: a class not in `CLASSES`.
    """
    unknown = [c for c in classes if c not in CLASSES]
    if unknown:
        raise ConfigError(f"vector AP of classes {unknown}: expected a subset of {CLASSES}")
    per_pair = [(instances(p, k), instances(t, k)) for k, (p, t) in enumerate(pairs)]
    matches = _matches(per_pair, thresholds, classes)
    result: dict = {"thresholds_m": list(thresholds), "window_m": WINDOW_M, "spacing_m": SPACING_M,
                    "pairs": len(pairs), "classes": {}}
    for cls in classes:
        ap = pooled_ap(matches[cls], thresholds)
        result["classes"][cls] = {"ap": ap, "mean_ap": _threshold_mean(ap),
                                  "truth": sum(m.truths for m in matches[cls]),
                                  "predicted": sum(len(m.scores) for m in matches[cls])}
    result["mean_ap"] = mean_over_classes({cls: v["mean_ap"] for cls, v in result["classes"].items()})
    pred_inst = [x for p, _ in per_pair for x in p]
    truth_inst = [x for _, t in per_pair for x in t]
    result["lane_attributes"] = _lane_sums(pred_inst, truth_inst, classes).as_dict()
    lanes = _lane_classes(classes)
    result["lane_lines"] = lane_line_f1(pairs, tuple(c.removeprefix("lane_") for c in lanes)) if lanes else None
    return result


LINE_F1_M = 1.0          # a lane line point this close to the other side's lines is found


def lane_line_f1(pairs: Sequence[tuple[MapVectors, MapVectors]], colors: tuple[str, ...] = ("white", "yellow")
                 ) -> dict:
    """Where the map's lane lines lie against the painted lane boundaries: the lines of
    each (predicted, truth) pair (both clipped to its region) sampled every `SPACING_M`; a
    point is found when a line of the other side of its pair passes within `LINE_F1_M`,
    whatever its colour or style. Precision (predicted points found), recall (truth points
    found) and F1 over all pairs, and `by_color` the same with the lines of one of
    `colors` on both sides. Unlike the Chamfer AP, a line is not one instance to be matched
    whole: a line found over half its length counts for that half.

    Returns:
        {"precision", "recall", "f1" (None where a side has no point), "predicted_m",
        "truth_m", "threshold_m", "by_color": {color: the same without by_color}}.
    """
    def score(keep: Callable[[LaneLine], bool]) -> dict:
        found_p = found_t = n_p = n_t = 0
        for predicted, truth in pairs:
            p_lines = [ln.points_m[:, :2] for ln in predicted.lane_lines if keep(ln) and len(ln.points_m) > 1]
            t_lines = [ln.points_m[:, :2] for ln in truth.lane_lines if keep(ln) and len(ln.points_m) > 1]
            p_pts = np.concatenate([resample(xy) for xy in p_lines]) if p_lines else np.zeros((0, 2))
            t_pts = np.concatenate([resample(xy) for xy in t_lines]) if t_lines else np.zeros((0, 2))
            n_p, n_t = n_p + len(p_pts), n_t + len(t_pts)
            if len(p_pts) and len(t_pts):
                found_p += _within(p_pts, t_lines)
                found_t += _within(t_pts, p_lines)
        precision = found_p / n_p if n_p else None
        recall = found_t / n_t if n_t else None
        return {"precision": precision, "recall": recall, "f1": _f1(precision, recall),
                "predicted_m": round(n_p * SPACING_M, 1), "truth_m": round(n_t * SPACING_M, 1),
                "threshold_m": LINE_F1_M}

    out = score(lambda ln: True)
    out["by_color"] = {c: score(lambda ln, c=c: ln.color == c) for c in colors}
    return out


def _f1(precision: float | None, recall: float | None) -> float | None:
    """Their harmonic mean: None without one of them, 0 where both are 0."""
    if precision is None or recall is None:
        return None
    return 2 * precision * recall / (precision + recall) if precision + recall else 0.0


def _within(points: np.ndarray, lines: list[np.ndarray]) -> int:
    """How many of `points` lie within `LINE_F1_M` of one of `lines` (an STRtree of the
    lines: a city map's lines are many)."""
    tree = shapely.STRtree([LineString(xy) for xy in lines])
    hits, _ = tree.query(shapely.points(points), predicate="dwithin", distance=LINE_F1_M)
    return len(np.unique(hits))


def lane_attribute_sums(predicted: MapVectors, truth: MapVectors,
                        classes: tuple[str, ...] = ("lane_white", "lane_yellow")) -> AttributeSums:
    """The `AttributeSums` of one (predicted, truth) pair's lane lines of `classes`, without
    the APs."""
    return LaneMatcher(truth, classes).sums(predicted.lane_lines)


class LaneMatcher:
    """`lane_attribute_sums` of many sets of lane lines against one truth. Each distinct
    line is cut into windows, resampled and measured against the truth once: a fit of the
    style rules (`hdmap.vectorize.fit`) scores hundreds of readings of one map, and most
    of their lines are the same lines with other styles."""

    def __init__(self, truth: MapVectors, classes: tuple[str, ...] = ("lane_white", "lane_yellow")):
        self.lanes = _lane_classes(classes)
        self.truths = [x for x in instances(MapVectors(truth.lane_lines, [], [])) if x.cls in self.lanes]
        # {a line's points: [(a piece of it, unlabelled; (distance, truth) of its window)]}
        self._measured: dict[bytes, list[tuple[Instance, list[tuple[float, int]]]]] = {}

    def sums(self, lines: Sequence[LaneLine]) -> AttributeSums:
        """The `AttributeSums` of `lines` (those of the matcher's classes) against the truth."""
        preds, distances = [], []
        for ln in lines:
            if ln.cls not in self.lanes:
                continue
            for piece, candidates in self._pieces(ln.points_m):
                preds.append(replace(piece, cls=ln.cls, score=ln.score, color=ln.color, style=ln.style))
                distances.append(candidates)
        return attribute_sums(preds, self.truths, distances=distances)

    def _pieces(self, xy: np.ndarray) -> list[tuple[Instance, list[tuple[float, int]]]]:
        key = np.ascontiguousarray(xy, np.float64).tobytes()
        if key not in self._measured:
            pieces = [Instance(g, resample(np.asarray(g.coords)), "", 0.0, w) for g, w in _pieces(xy)]
            self._measured[key] = list(zip(pieces, _distances(pieces, self.truths), strict=True))
        return self._measured[key]


def _lane_classes(classes: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(c for c in ("lane_white", "lane_yellow") if c in classes)


def _lane_sums(preds: list[Instance], truths: list[Instance], classes: tuple[str, ...]) -> AttributeSums:
    lanes = _lane_classes(classes)
    return attribute_sums([x for x in preds if x.cls in lanes], [x for x in truths if x.cls in lanes])


# --- the lane graph (hdmap.vectorize.lanegraph) against the map's lane segments ----------

LANE_THRESHOLD_M = 1.0
LANE_HEADING_DEG = 30.0
LANE_SPACING_M = 0.25
LANE_MATCH_SHARE = 0.5   # a truth lane's piece is matched to the lanelet covering this share of it
LANE_PIECE_M = 10.0      # truth lanes are matched in pieces this long at most (simulated lanes run a whole road)
LANE_TYPES = ("VEHICLE", "BUS")
UNSEEN_ARM_M = 1.0       # a lane observed for less than this is an arm the camera never saw


@dataclass(frozen=True, eq=False)
class LaneCurve:
    """A lane's centerline for scoring: id, (N, 2) points every `LANE_SPACING_M` in
    driving order, the ids of its successors, and whether it is a junction's lane (truth)."""

    id: int
    points: np.ndarray
    successors: tuple[int, ...]
    junction: bool = False


def _curve(lane_id: int, xy: np.ndarray, successors: tuple[int, ...], junction: bool = False) -> LaneCurve:
    return LaneCurve(lane_id, resample(np.asarray(xy, np.float64)[:, :2], LANE_SPACING_M), tuple(successors),
                     junction)


def truth_lane_curves(vector_map) -> list[LaneCurve]:
    """The centerlines of a `VectorMap`'s vehicle and bus lane segments."""
    from hdmap.vectorize.lanegraph import segment_centerline

    return [_curve(s.id, segment_centerline(s, 41), s.successors, s.is_intersection) for s in vector_map.lane_segments
            if s.lane_type.upper() in LANE_TYPES]


def graph_lane_curves(graph) -> list[LaneCurve]:
    """The centerlines of a `LaneGraph`'s lanelets."""
    return [_curve(lane.id, graph.centerline_m(lane, 41), lane.successors) for lane in graph.lanes]


def _headings(points: np.ndarray) -> np.ndarray:
    d = np.gradient(points, axis=0) if len(points) > 1 else np.zeros_like(points)
    return np.arctan2(d[:, 1], d[:, 0])


def _samples(curves: list[LaneCurve], region: shapely.Geometry | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N, 2), headings (N,), curve index (N,)) of every curve's points inside `region`."""
    pts, hs, idx = [], [], []
    for k, c in enumerate(curves):
        keep = (shapely.contains_xy(region, c.points[:, 0], c.points[:, 1]) if region is not None
                else np.ones(len(c.points), bool))
        pts.append(c.points[keep])
        hs.append(_headings(c.points)[keep])
        idx.append(np.full(int(keep.sum()), k))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, int)
    return np.concatenate(pts), np.concatenate(hs), np.concatenate(idx)


def _near(a_pts: np.ndarray, a_h: np.ndarray, b_pts: np.ndarray, b_h: np.ndarray, b_idx: np.ndarray,
          n_curves: int) -> tuple[np.ndarray, np.ndarray]:
    """For each point of a: whether a point of b lies within `LANE_THRESHOLD_M` heading
    within `LANE_HEADING_DEG`, and (N, n_curves) bool: which of b's curves do."""
    from scipy.spatial import cKDTree

    hit = np.zeros(len(a_pts), bool)
    which = np.zeros((len(a_pts), n_curves), bool)
    if not len(a_pts) or not len(b_pts):
        return hit, which
    cos_max = np.cos(np.radians(LANE_HEADING_DEG))
    for i, near in enumerate(cKDTree(b_pts).query_ball_point(a_pts, LANE_THRESHOLD_M)):
        near = np.asarray(near, int)
        if len(near):
            ok = near[np.cos(b_h[near] - a_h[i]) >= cos_max]
            hit[i] = len(ok) > 0
            which[i, np.unique(b_idx[ok])] = True
    return hit, which


def lane_graph_score(predicted: list[LaneCurve], truth: list[LaneCurve], region: shapely.Geometry | None = None
                     ) -> dict:
    """Centerlines and successor links of a lane graph against the map's lanes, on `region`
    (the observed area; None: everywhere).

    - Centerlines: the points of each side (every `LANE_SPACING_M`, inside the region); a
      point is found when the other side has one within `LANE_THRESHOLD_M` whose heading is
      within `LANE_HEADING_DEG`. Precision: the predicted points found; recall: the truth
      points found; F1 of the two.
    - Matches: each truth lane is cut into pieces of at most `LANE_PIECE_M` (a simulated
      lane runs a whole road, longer than any lanelet cut at the road's cross-sections); a
      piece is matched to the predicted lanelet that finds the most of its points, if that
      is at least `LANE_MATCH_SHARE` of them (several pieces may match one lanelet).
    - Successor links of the truth a -> b, between the last piece of a and the first of b,
      both matched: recalled when the lanelet of b's piece is that of a's, follows it, or
      follows a lanelet without a match that follows it (a junction lanelet the truth splits
      otherwise). Predicted links between matched lanelets p -> q: correct when a piece of q
      is a piece of p or follows one (the next piece of its lane, or the first of a
      successor lane), or follows a piece without a match that follows one.
    - TOP_ll (OpenLane-V2's lane-lane topology score) on the same matches: per matched
      lanelet, the average precision of its predicted successors against the truth's (the
      lanelets of the pieces that follow its pieces); every predicted link has confidence 1,
      so a lanelet's AP is its precision times its recall; lanelets with neither predicted nor
      true successors are left out; the mean over lanelets.
    - What the camera could not know (a diagnosis, not part of the score): the truth inside
      the region that is a junction's lane into or out of an arm observed for less than
      `UNSEEN_ARM_M` (its course across the junction depends on where that arm lies), and
      the recall of the rest.

    Returns:
        `centerline`: {"precision", "recall", "f1", "predicted_m", "truth_m",
        "unseen_arms_m", "recall_seen_arms"} (None without points); `matched_lanes`,
        `truth_lanes`; `links`: {"recall", "precision", "truth", "predicted"}; `top_ll`; the
        thresholds.
    """
    p_pts, p_h, p_idx = _samples(predicted, region)
    t_pts, t_h, t_idx = _samples(truth, region)
    p_hit, _ = _near(p_pts, p_h, t_pts, t_h, t_idx, len(truth))
    t_hit, t_which = _near(t_pts, t_h, p_pts, p_h, p_idx, len(predicted))
    precision = float(p_hit.mean()) if len(p_hit) else None
    recall = float(t_hit.mean()) if len(t_hit) else None
    f1 = _f1(precision, recall)
    blind = np.isin(t_idx, np.flatnonzero(_into_unseen_arms(truth, t_idx)))
    recall_seen = float(t_hit[~blind].mean()) if (~blind).any() else None
    # Matches: truth piece index -> predicted lane index.
    pieces, piece_succ, first, last = _truth_pieces(truth, t_idx)
    match: dict[int, int] = {}
    for k, rows_of in enumerate(pieces):
        rows = t_which[rows_of]
        if not len(rows) or not predicted:      # no point of it, or no predicted lane to match
            continue
        counts = rows.sum(axis=0)
        # Ties (lanes that split share their first metres) go to the lanelet finding more of the whole lane.
        whole = t_which[t_idx == t_idx[rows_of[0]]].sum(axis=0)
        best = int(np.argmax(counts + whole / (len(t_idx) + 1.0)))
        if counts[best] >= LANE_MATCH_SHARE * len(rows):
            match[k] = best
    t_index = {c.id: k for k, c in enumerate(truth)}
    p_index = {c.id: k for k, c in enumerate(predicted)}
    p_succ = [{p_index[j] for j in c.successors if j in p_index} for c in predicted]
    t_succ = piece_succ
    p_matched = set(match.values())

    def reaches(graph: list[set[int]], matched: set[int], a: int, b: int) -> bool:
        # a == b, a -> b, or a -> x -> b through an x without a match.
        return a == b or b in graph[a] or any(b in graph[x] for x in graph[a] if x not in matched)

    # The truth's own links, from the last piece of a lane to the first of its successor.
    truth_links = [(last[a], first[t_index[j]]) for a, c in enumerate(truth) for j in c.successors
                   if j in t_index and last[a] in match and first[t_index[j]] in match]
    found = sum(reaches(p_succ, p_matched, match[a], match[b]) for a, b in truth_links)
    by_lanelet: dict[int, set[int]] = {}
    for a, p in match.items():
        by_lanelet.setdefault(p, set()).add(a)
    t_matched = set(match)
    pred_links = [(p, q) for p in by_lanelet for q in _successors_beyond(p_succ, p_matched, p) if q in by_lanelet]
    correct = sum(any(reaches(t_succ, t_matched, a, b) for a in by_lanelet[p] for b in by_lanelet[q])
                  for p, q in pred_links)
    aps = []
    for p, lanes in by_lanelet.items():
        true = {match[b] for a in lanes for b in t_succ[a] if b in match} - {p}
        pred = {q for q in _successors_beyond(p_succ, p_matched, p) if q in by_lanelet} - {p}
        if true or pred:
            hit = len(true & pred)
            aps.append(hit / len(pred) * hit / len(true) if true and pred else 0.0)
    return {"centerline": {"precision": precision, "recall": recall, "f1": f1,
                           "predicted_m": round(len(p_pts) * LANE_SPACING_M, 1),
                           "truth_m": round(len(t_pts) * LANE_SPACING_M, 1),
                           "unseen_arms_m": round(int(blind.sum()) * LANE_SPACING_M, 1),
                           "recall_seen_arms": recall_seen},
            "truth_lanes": int(len(np.unique(t_idx))),
            "matched_lanes": len({int(t_idx[pieces[k][0]]) for k in match}), "matched_pieces": len(match),
            "links": {"truth": len(truth_links), "recall": found / len(truth_links) if truth_links else None,
                      "predicted": len(pred_links), "precision": correct / len(pred_links) if pred_links else None},
            "top_ll": float(np.mean(aps)) if aps else None,
            "threshold_m": LANE_THRESHOLD_M, "heading_deg": LANE_HEADING_DEG}


def _into_unseen_arms(truth: list[LaneCurve], t_idx: np.ndarray) -> np.ndarray:
    """(len(truth),) bool: junction lanes with a predecessor or successor lane of which
    fewer than `UNSEEN_ARM_M` lie inside the region (`t_idx`: the curve of each point inside)."""
    seen_m = np.bincount(t_idx, minlength=len(truth)) * LANE_SPACING_M
    index = {c.id: k for k, c in enumerate(truth)}
    arms: list[list[int]] = [[index[j] for j in c.successors if j in index] for c in truth]
    for k, c in enumerate(truth):
        for j in c.successors:
            if j in index:
                arms[index[j]].append(k)
    return np.array([c.junction and any(seen_m[a] < UNSEEN_ARM_M for a in arms[k]) for k, c in enumerate(truth)],
                    bool)


def _truth_pieces(truth: list[LaneCurve], t_idx: np.ndarray
                  ) -> tuple[list[np.ndarray], list[set[int]], list[int], list[int]]:
    """The truth lanes' sampled points (`t_idx`: the lane of each) cut into pieces of at most
    `LANE_PIECE_M` along each lane, for matching: (the sample indices of each piece, each
    piece's successors (the next piece of its lane, or the first pieces of the lane's
    successors), the first and the last piece of each lane (-1 for a lane without samples)).
    A lane without samples in the region still links its predecessors to its successors
    through one empty piece."""
    index = {c.id: k for k, c in enumerate(truth)}
    pieces: list[np.ndarray] = []
    first, last = [], []
    for k in range(len(truth)):
        rows = np.flatnonzero(t_idx == k)
        n = max(int(np.ceil((len(rows) - 1) * LANE_SPACING_M / LANE_PIECE_M - 1e-9)), 1)
        first.append(len(pieces))
        pieces += list(np.array_split(rows, n))
        last.append(len(pieces) - 1)
    succ: list[set[int]] = [set() for _ in pieces]
    for k, c in enumerate(truth):
        for p in range(first[k], last[k]):
            succ[p].add(p + 1)
        succ[last[k]] |= {first[index[j]] for j in c.successors if j in index}
    return pieces, succ, first, last


def _successors_beyond(graph: list[set[int]], matched: set[int], a: int) -> set[int]:
    """The successors of lanelet a, those without a match stepped over once."""
    out = set()
    for x in graph[a]:
        out |= {x} if x in matched else graph[x]
    return out
