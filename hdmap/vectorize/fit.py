"""Fitting how lane lines are read from a network's maps: the style rules of `LineSettings`.

The default rules suit sharp paint (ground truth, or a network that draws it crisply): a
dashed line has gaps, a double line is wider than a single one. A trained network blurs:
the CPU models draw a dashed line as an unbroken but thinner band (about 0.35 m wide at
p > 0.5 on fused maps, against 0.65 m for a solid one), and wider than a sharp single
line. It paints the gaps of dashed lines it saw only from afar, but less surely than their
dashes. So the widths, coverage and firmness that tell the styles apart are a property of
the weights, fitted on maps those weights built from validation logs (never the logs a
figure is then reported on) and stored with them (`LINE_SETTINGS_KEY` in the checkpoint:
`hdmap model fit-lines`).

The fit is a grid search of `solid_coverage`, `dashed_width_m`, `double_width_m`, the
firmness rule (`firm_margin`, `firm_share`), the median rule (`median_partner_m`) and,
for weights whose class set has the lines' type, the `dashed_layer` rule, for each colour
apart (double lines are yellow centre lines: on the CPU models' maps a yellow line wider
than 0.5 m is one, a white one is not), for the largest share of matched lane-line length
whose style is right (`hdmap.vectorize.metric`'s `lane_attributes`), pooled over the
maps; ties go to the rule off and the smaller values (the search order). The skeleton of
each map is thinned and traced once; the candidates of one setting of the rules label
the lines at once (`style_grid`), and each distinct labelling is scored once. Labellings
differ in a few lines only (a double line merged from two stripes), so each distinct line
is clipped to the region, cut into windows and measured against the truth once
(`LaneMatcher`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.data.groundtruth import LANE_CLASSES, LANE_DASHED
from hdmap.export.raster import MapRaster
from hdmap.mapping.paint import IMAGE_PAINT, NO_EVIDENCE
from hdmap.vectorize.areas import Sampler, array_sampler, clipped
from hdmap.vectorize.elements import LaneLine, MapVectors
from hdmap.vectorize.lines import (
    LaneReading,
    LineMeasures,
    LineSettings,
    Skeleton,
    TracedLine,
    line_measures,
    style_flags,
    style_grid,
    style_names,
    styled_lines,
    traced_lines,
)
from hdmap.vectorize.metric import AttributeSums, LaneMatcher

DASHED_WIDTHS_M = tuple(np.round(np.arange(0.0, 0.81, 0.05), 2).tolist())
DOUBLE_WIDTHS_M = tuple(np.round(np.arange(0.25, 1.21, 0.05), 2).tolist())
# A network fills most of a dashed line's gaps: on fused maps of the shipped cpu_hdmap its
# paint covers 0.55 to 0.95 of the line, a solid line's all of it (10 tuning worlds).
SOLID_COVERAGES = (0.75, 0.80, 0.85, 0.90, 0.93, 0.95, 0.97, 0.99)
# (firm_margin, firm_share) of the firmness rule, off first: the gaps a network paints in a
# dashed line it saw only from afar are less sure than its dashes (fused log-odds 3-15
# against 30 and more before the clamp, on the validation worlds of the shipped cpu_hdmap).
FIRM_RULES = ((0.0, 0.0), *itertools.product((1.0, 2.0, 3.0), (0.4, 0.5, 0.6, 0.7, 0.8)))
# `dashed_layer`, off first: searched only on maps of a class set with the lines' type.
DASHED_LAYERS = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
# `median_partner_m`, off first: the single yellow lines edging a median, which the CPU
# models' maps blur as wide as a double line (0.38-0.48 m against 0.51-0.56 m, their
# partner 2.5-6.4 m away; cpu_hdmap on 26 validation and tuning worlds).
MEDIAN_PARTNERS_M = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)
# The rules a fit can be limited to (`fit_line_settings(only=...)`): "firm" is the pair
# (firm_margin, firm_share).
FIT_RULES = ("solid_coverage", "dashed_width_m", "double_width_m", "firm", "dashed_layer", "median_partner_m")


@dataclass(frozen=True, eq=False)
class LaneMap:
    """What the fit needs of one map: its paint skeletons and the true lines around them.

    Attributes:
        skeletons: {colour: `Skeleton` of that colour's paint} of the whole map.
        region: the observed region (city metres) the lines are compared inside.
        truth: the log map's lane lines (`map_elements`), clipped to `region`.
        transform, resolution_m: the raster's geometry.
        image_paint: the raster's `image_paint` layer, `NO_EVIDENCE` where unobserved;
            None where it has none.
    """

    skeletons: dict[str, Skeleton]
    region: Any
    truth: MapVectors
    transform: Any
    resolution_m: float
    image_paint: np.ndarray | None = None
    # {(colour, tracing settings): traced lines}: the fit varies only the style rules, so
    # each skeleton is traced and joined once.
    _traced: dict = field(default_factory=dict, repr=False)
    # {styles of all traced lines: AttributeSums}: most candidates of a fit label the lines
    # as another one did, and then score the same.
    _sums: dict = field(default_factory=dict, repr=False)
    # {(colour, tracing settings, firm margin): measures the style rules read}
    _measures: dict = field(default_factory=dict, repr=False)
    # {a line's points: its pieces inside `region`}, and {classes: `LaneMatcher` of the
    # truth}: readings share most of their lines, so each is clipped and measured once.
    _clips: dict = field(default_factory=dict, repr=False)
    _matchers: dict = field(default_factory=dict, repr=False)

    @classmethod
    def of(cls, raster: MapRaster, truth: MapVectors) -> LaneMap:
        """The lane map of a fused `raster` against the map's elements `truth` (unclipped)."""
        def layer(name: str) -> np.ndarray:
            return np.nan_to_num(raster.probabilities[raster.classes.index(name)], nan=0.0)

        region = raster.observed_region
        skeletons = {}
        dashed = layer(LANE_DASHED) if LANE_DASHED in raster.classes else None
        for color, name in LANE_CLASSES.items():
            if name in raster.classes:
                p = layer(name)
                skeletons[color] = Skeleton.of(raster.observed & (p > raster.threshold), p, dashed=dashed)
        lanes = MapVectors([ln for ln in truth.lane_lines if ln.color in skeletons], [], [])
        image = (np.nan_to_num(raster.probabilities[raster.classes.index(IMAGE_PAINT)], nan=NO_EVIDENCE)
                 if IMAGE_PAINT in raster.classes else None)
        return cls(skeletons, region, clipped(lanes, region), raster.city_transform(), raster.resolution_m, image)

    def lines(self, settings: LineSettings | LaneReading) -> MapVectors:
        """The map's lane lines read with `settings` (as `read_lines` reads them, from the
        kept measures), clipped to its region."""
        reading = LaneReading.of_settings(settings)
        found = []
        for color in self.skeletons:
            s = reading.of(color)
            styles = style_names(*style_flags(self.measures(color, s), s))
            found += styled_lines(self.traced(color, s), color, styles, s)
        return MapVectors(self._clipped(found), [], [])

    def _clipped(self, lines: list[LaneLine]) -> list[LaneLine]:
        """`lines` cut to the region (`clipped`), each distinct line cut once."""
        out = []
        for ln in lines:
            key = np.ascontiguousarray(ln.points_m, np.float64).tobytes()
            if key not in self._clips:
                self._clips[key] = [p.points_m for p in clipped(MapVectors([ln], [], []), self.region).lane_lines]
            out += [LaneLine(points, ln.color, ln.style, ln.score) for points in self._clips[key]]
        return out

    def _matcher(self, classes: tuple[str, ...]) -> LaneMatcher:
        if classes not in self._matchers:
            self._matchers[classes] = LaneMatcher(self.truth, classes)
        return self._matchers[classes]

    def attribute_sums(self, settings: LineSettings | LaneReading) -> AttributeSums:
        """The lane attributes of the map read with `settings` against its truth, as sums."""
        reading = LaneReading.of_settings(settings)
        key = tuple((*_tracing(color, s), s.double_spacing_m, s.simplify_m, *self._styles(color, s))
                    for color, s in ((color, reading.of(color)) for color in self.skeletons))
        if key not in self._sums:
            classes = tuple(LANE_CLASSES[c] for c in self.skeletons)
            self._sums[key] = self._matcher(classes).sums(self.lines(reading).lane_lines)
        return self._sums[key]

    def _styles(self, color: str, settings: LineSettings) -> tuple[bytes, bytes]:
        """`style_flags` of the traced lines of `color`, as bytes (a cache key)."""
        dashed, double = style_flags(self.measures(color, settings), settings)
        return dashed.tobytes(), double.tobytes()

    def measures(self, color: str, settings: LineSettings) -> LineMeasures:
        """`line_measures` of the traced lines of `color`, kept for the next call."""
        key = (*_tracing(color, settings), settings.firm_margin if settings.firm_share else None,
               settings.double_spacing_m if settings.median_partner_m else None)
        if key not in self._measures:
            self._measures[key] = line_measures(self.traced(color, settings), settings)
        return self._measures[key]

    def styled_sums(self, color: str, settings: LineSettings, dashed: np.ndarray, double: np.ndarray) -> AttributeSums:
        """The lane attributes of this map (of `color` alone, `only`) with its traced lines
        flagged `dashed` and `double` (what `style_flags` gives), against its truth."""
        key = (*_tracing(color, settings), settings.double_spacing_m, settings.simplify_m, dashed.tobytes(),
               double.tobytes())
        if key not in self._sums:
            lines = styled_lines(self.traced(color, settings), color, style_names(dashed, double), settings)
            self._sums[key] = self._matcher((LANE_CLASSES[color],)).sums(self._clipped(lines))
        return self._sums[key]

    def traced(self, color: str, settings: LineSettings) -> list[TracedLine]:
        """The traced lines of `color`'s paint (`traced_lines`), kept for the next call."""
        key = _tracing(color, settings)
        if key not in self._traced:
            self._traced[key] = traced_lines(self.skeletons[color], self.transform, self.resolution_m, settings,
                                             self._image_sampler())
        return self._traced[key]

    def _image_sampler(self) -> Sampler | None:
        """A sampler of `image_paint` at cells (`NO_EVIDENCE` outside), or None."""
        return array_sampler(self.image_paint, NO_EVIDENCE) if self.image_paint is not None else None

    def only(self, color: str) -> LaneMap:
        """This map with the lines of `color` alone."""
        truth = MapVectors([ln for ln in self.truth.lane_lines if ln.color == color], [], [])
        skeletons = {c: k for c, k in self.skeletons.items() if c == color}
        return LaneMap(skeletons, self.region, truth, self.transform, self.resolution_m, self.image_paint,
                       self._traced, {}, self._measures, self._clips)


def _tracing(color: str, settings: LineSettings) -> tuple:
    """What `traced_lines` of a colour depends on."""
    return color, settings.min_piece_m, settings.max_gap_m, settings.min_line_m


def lane_maps(weights: Path, logs: list[Path], every: int = 1, progress: bool = True) -> list[LaneMap]:
    """The `LaneMap` of each of `logs` as `weights` map it (`hdmap build sequence`, into a
    temporary folder), against the log's own map.

    Raises:
        FormatError: a log without a map (no true lines to fit on).
    """
    import tempfile

    from hdmap.build import BuildOptions, build_sequence, load_state
    from hdmap.config import from_dict
    from hdmap.data import open_sequence
    from hdmap.errors import FormatError
    from hdmap.mapping.fusion import FusionConfig
    from hdmap.vectorize.truth import map_elements

    maps = []
    with tempfile.TemporaryDirectory(prefix="hdmap-fit-lines-") as tmp:
        for k, log_dir in enumerate(logs):
            vector_map = open_sequence(log_dir).vector_map
            if vector_map is None:
                raise FormatError(f"{log_dir}: the log has no map; fitting lane styles needs its true lines")
            out = Path(tmp) / f"log{k}"
            build_sequence(log_dir, out, BuildOptions(weights=weights, every=every, formats=("png",)),
                           progress=progress)
            tiled_map, meta = load_state(out)
            fusion = from_dict(FusionConfig, meta.get("fusion") or {}, f"{out} (fusion)")
            maps.append(LaneMap.of(MapRaster.from_map(tiled_map, fusion), map_elements(vector_map)))
    return maps


def style_accuracy(maps: list[LaneMap], settings: LineSettings | LaneReading) -> dict[str, float | None]:
    """`lane_attributes` (matched length, colour, style, placement) of `maps` read with
    `settings`, pooled."""
    return sum((m.attribute_sums(settings) for m in maps), AttributeSums()).as_dict()


def fit_line_settings(maps: list[LaneMap], base: LaneReading | None = None,
                      dashed_widths_m: tuple[float, ...] = DASHED_WIDTHS_M,
                      double_widths_m: tuple[float, ...] = DOUBLE_WIDTHS_M,
                      coverages: tuple[float, ...] = SOLID_COVERAGES,
                      firm_rules: tuple[tuple[float, float], ...] = FIRM_RULES,
                      dashed_layers: tuple[float, ...] = DASHED_LAYERS,
                      median_partners_m: tuple[float, ...] = MEDIAN_PARTNERS_M,
                      only: tuple[str, ...] | None = None) -> tuple[LaneReading, dict[str, Any]]:
    """Per colour, the `dashed_width_m`, `double_width_m`, `solid_coverage`,
    (`firm_margin`, `firm_share`), `median_partner_m` and `dashed_layer` (from the grids;
    the other settings as in `base`) that read the styles of `maps` best; `dashed_layer`
    only where the maps have the `lane_dashed` layer (else it stays as in `base`).
    `only`: fit just these of `FIT_RULES`, the others kept as in `base` (a rule added to
    weights whose other rules were fitted before).

    The search tries every combination (dashed-layer rule, median rule, firmness rule,
    coverage, double width, then dashed width, each in grid order: the rules off first,
    the values from the smallest); a candidate must score strictly better than the best
    so far, so ties keep the rules off and the smaller values, and the fit is
    deterministic.

    Returns:
        (reading, report): the report has "before" and "after" (`style_accuracy` of `base`
        and of the fit, all colours pooled), per colour the same with its "settings", and
        "candidates" (how many were tried).

    Raises:
        ValueError: no map holds a matched lane line (nothing to fit on), or `only` names
            no rule of `FIT_RULES`.
    """
    base = base or LaneReading()
    fitting = set(FIT_RULES if only is None else only)
    if not fitting or fitting - set(FIT_RULES):
        raise ValueError(f"rules to fit: {', '.join(sorted(fitting - set(FIT_RULES))) or 'none'}; expected some of "
                         f"{', '.join(FIT_RULES)}")
    before = style_accuracy(maps, base)
    if not before["matched_length_m"]:
        raise ValueError("no lane line of these maps matches the logs' own; nothing to fit the styles on")
    fitted, report, tried = {}, {}, 0

    def grid_of(rule: str, values: tuple, kept: Any) -> tuple:
        return values if rule in fitting else (kept,)

    for color in ("white", "yellow"):
        alone = [m.only(color) for m in maps if color in m.skeletons]
        best = base.of(color)
        # (coverage, dashed width, double width) of each candidate, as (K, 1) columns, in the
        # search order (coverage, then double width, then dashed width, from the smallest).
        grid = [(c, dashed, double) for c, double, dashed in itertools.product(
                    grid_of("solid_coverage", coverages, best.solid_coverage),
                    grid_of("double_width_m", double_widths_m, best.double_width_m),
                    grid_of("dashed_width_m", dashed_widths_m, best.dashed_width_m)) if dashed <= double]
        thresholds = tuple(np.array(column, np.float64)[:, None] for column in zip(*grid, strict=True))
        start = style_accuracy(alone, best) if alone else {"matched_length_m": 0.0}
        if not start["matched_length_m"]:   # nothing of this colour to fit on: keep what it was
            fitted[color] = best
            continue
        best_acc = start["style_accuracy"] or 0.0
        typed = any(np.isfinite(m.skeletons[color].dashed).any() for m in alone)
        rules = itertools.product(
            grid_of("dashed_layer", dashed_layers if typed else (best.dashed_layer,), best.dashed_layer),
            grid_of("median_partner_m", median_partners_m, best.median_partner_m),
            grid_of("firm", firm_rules, (best.firm_margin, best.firm_share)))
        for layer, partner, (margin, share) in rules:
            rule = replace(base.of(color), firm_margin=float(margin), firm_share=float(share),
                           dashed_layer=float(layer), median_partner_m=float(partner))
            acc = _grid_accuracy(alone, color, rule, *thresholds)
            tried += len(acc)
            k = int(np.argmax(acc))   # the first of the best: the grid's order breaks ties
            if acc[k] > best_acc + 1e-9:
                best = replace(rule, solid_coverage=float(thresholds[0][k, 0]),
                               dashed_width_m=float(thresholds[1][k, 0]), double_width_m=float(thresholds[2][k, 0]))
                best_acc = float(acc[k])
        fitted[color] = best
        report[color] = {"before": start, "after": style_accuracy(alone, best),
                         "settings": {"dashed_width_m": best.dashed_width_m, "double_width_m": best.double_width_m,
                                      "solid_coverage": best.solid_coverage, "firm_margin": best.firm_margin,
                                      "firm_share": best.firm_share, "dashed_layer": best.dashed_layer,
                                      "median_partner_m": best.median_partner_m}}
    reading = LaneReading(**fitted)
    report.update({"before": before, "after": style_accuracy(maps, reading), "candidates": tried})
    return reading, report


def _grid_accuracy(maps: list[LaneMap], color: str, rule: LineSettings, coverages: np.ndarray,
                   dashed_widths_m: np.ndarray, double_widths_m: np.ndarray) -> np.ndarray:
    """(K,) pooled style accuracy of `maps` (of `color` alone) read with `rule` at each of
    the K (coverage, dashed width, double width) rows: the readings are flagged at once
    (`style_grid`), and each distinct labelling of the maps is scored once."""
    flags = [style_grid(m.measures(color, rule), rule, coverages, dashed_widths_m, double_widths_m) for m in maps]
    # One code per candidate and line (dashed + 2 double), all maps side by side: candidates
    # that label every line alike score alike.
    codes = [dashed.astype(np.uint8) + 2 * double.astype(np.uint8) for dashed, double in flags]
    codes = np.concatenate([np.zeros((len(coverages), 0), np.uint8), *codes], axis=1)
    unique, first, inverse = np.unique(codes, axis=0, return_index=True, return_inverse=True)
    acc = np.zeros(len(unique))
    for u, k in enumerate(first):
        total = sum((m.styled_sums(color, rule, dashed[k], double[k]) for m, (dashed, double) in zip(maps, flags,
                                                                                                   strict=True)),
                    AttributeSums())
        acc[u] = total.style / total.length if total.length else 0.0
    return acc[inverse.reshape(-1)]
