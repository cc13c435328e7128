"""Reading lane paint by width (`LineSettings.dashed_width_m`) and by the lines beside it
(`median_partner_m`), per colour (`LaneReading`),
the settings' checks, and fitting them to maps whose true styles are known
(`hdmap.vectorize.fit`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hdmap.errors import ConfigError
from hdmap.export.raster import MapRaster
from hdmap.vectorize.elements import LaneLine, MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.fit import MEDIAN_PARTNERS_M, LaneMap, fit_line_settings, style_accuracy
from hdmap.vectorize.lines import LaneReading, LineSettings, TracedLine, lane_reading, partner_distances
from tests.vectorize.test_vectorize import R, east_band, raster_of, row_y

SHAPE = (160, 640)


def blurred_map() -> tuple:
    """What a blurring network makes of two white lines, the dashed one (row 40) as an
    unbroken band 2 cells wide, the solid one (row 110) 5 cells wide, and of a yellow
    double line (row 75) 5 cells wide too; and their truth."""
    white = east_band(SHAPE, 39, 2, [(20, 600)]) + east_band(SHAPE, 108, 5, [(20, 600)])
    raster = raster_of({"lane_white": white, "lane_yellow": east_band(SHAPE, 73, 5, [(20, 600)])})
    x = np.array([20 * R, 600 * R])

    def line(row: float, color: str, style: str) -> LaneLine:
        return LaneLine(np.column_stack([x, np.full(2, row_y(row))]), color, style)

    truth = MapVectors([line(40, "white", "dashed"), line(110.5, "white", "solid"),
                        line(75.5, "yellow", "double_solid")], [], [])
    return raster, truth


def styles(vectors: MapVectors) -> list[str]:
    """The lines' styles, north (row 40) to south (row 110)."""
    return [ln.style for ln in sorted(vectors.lane_lines, key=lambda ln: -ln.points_m[:, 1].mean())]


def test_each_colour_is_read_with_its_own_settings():
    raster, _ = blurred_map()
    one = LineSettings(dashed_width_m=0.3, double_width_m=0.9)
    assert styles(vectorize_raster(raster, one)) == ["dashed", "solid", "solid"]
    reading = LaneReading(white=one, yellow=LineSettings(dashed_width_m=0.3, double_width_m=0.5))
    assert styles(vectorize_raster(raster, reading)) == ["dashed", "double_solid", "solid"]


def test_the_width_rule_reads_a_thin_unbroken_line_as_dashed():
    raster, _ = blurred_map()
    # Widths measured on the skeleton: 2 cells -> 1 cell (0.16 m), 5 cells -> 5 cells (0.78 m).
    # Rows 40, 75 (yellow), 110.
    assert styles(vectorize_raster(raster)) == ["solid", "double_solid", "double_solid"]
    fitted = LineSettings(dashed_width_m=0.3, double_width_m=0.9)
    assert styles(vectorize_raster(raster, fitted))[::2] == ["dashed", "solid"]


def test_a_gappy_line_stays_dashed_whatever_its_width():
    spans = [(20 + k * 58, 39 + k * 58) for k in range(10)]
    raster = raster_of({"lane_white": east_band(SHAPE, 79, 5, spans)})
    assert [ln.style for ln in vectorize_raster(raster, LineSettings(double_width_m=0.9)).lane_lines] == ["dashed"]


@pytest.mark.parametrize("bad", [{"dashed_width_m": -0.1}, {"double_width_m": float("nan")}, {"firm_share": 1.5},
                                 {"dashed_layer": 1.5}, {"median_partner_m": 12.5}, {"median_partner_m": -1.0},
                                 {"dashed_width_m": 0.5, "double_width_m": 0.4}, {"solid_coverage": "high"}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ConfigError, match="line settings"):
        LineSettings(**bad)


def test_settings_from_a_checkpoint_entry_name_their_file():
    assert lane_reading(None, "w.pt") == LaneReading()
    both = lane_reading({"dashed_width_m": 0.3, "double_width_m": 0.7}, "w.pt")      # one table: both colours
    assert both.white == both.yellow == LineSettings(dashed_width_m=0.3, double_width_m=0.7)
    apart = lane_reading({"white": {"dashed_width_m": 0.2}, "yellow": {"double_width_m": 0.5}}, "w.pt")
    assert (apart.white.dashed_width_m, apart.yellow.double_width_m, apart.yellow.dashed_width_m) == (0.2, 0.5, 0.0)
    with pytest.raises(ConfigError, match=r"w\.pt.*line_settings"):
        lane_reading({"dashed_widht_m": 0.3}, "w.pt")
    with pytest.raises(ConfigError, match=r"w\.pt.*line_settings.*yellow"):
        lane_reading({"yellow": {"dashed_width_m": -1.0}}, "w.pt")
    with pytest.raises(ConfigError, match=r"w\.pt"):
        lane_reading([0.3], "w.pt")


def test_the_fit_finds_widths_that_read_both_styles_right():
    raster, truth = blurred_map()
    maps = [LaneMap.of(raster, truth)]
    before = style_accuracy(maps, LineSettings())["style_accuracy"]
    assert before == pytest.approx(1 / 3, abs=0.01)                 # only the yellow double is right
    reading, report = fit_line_settings(maps)
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert report["before"]["style_accuracy"] == pytest.approx(before)
    assert 0.16 < reading.white.dashed_width_m <= 0.78 < reading.white.double_width_m
    assert reading.yellow.double_width_m < 0.78                    # the wide yellow band is a double line
    assert report["after"]["matched_length_m"] == pytest.approx(3 * 580 * R, abs=3.0)
    assert report["white"]["after"]["style_accuracy"] == report["yellow"]["after"]["style_accuracy"] == 1.0
    # Ties go to the smallest widths of the grids: the fit is deterministic.
    assert fit_line_settings(maps)[0] == reading


def test_the_fit_refuses_maps_without_a_matched_line():
    raster, _ = blurred_map()
    far = MapVectors([LaneLine(np.array([[0.0, 0.0], [50.0, 0.0]]), "white", "solid")], [], [])
    with pytest.raises(ValueError, match="nothing to fit"):
        fit_line_settings([LaneMap.of(raster, far)])


def half_filled_map() -> tuple:
    """What a network makes of a dashed white line whose gaps it mostly fills (row 40: as
    wide as the solid line, 5 cells, with 1.25 m gaps every 8.3 m: paint over about 87 % of
    it) beside a solid one (row 110); and their truth."""
    spans = [(20 + k * 53, 65 + k * 53) for k in range(11)]
    white = east_band(SHAPE, 38, 5, spans) + east_band(SHAPE, 108, 5, [(20, 603)])
    return raster_of({"lane_white": white}), white_truth(603, ((40.5, "dashed"), (110.5, "solid")))


def white_truth(col1: int, rows: tuple[tuple[float, str], ...]) -> MapVectors:
    """True white lines running east from column 20 to `col1`, one per (row, style)."""
    x = np.array([20 * R, col1 * R])
    return MapVectors([LaneLine(np.column_stack([x, np.full(2, row_y(r))]), "white", style) for r, style in rows],
                      [], [])


def test_a_line_whose_gaps_are_mostly_filled_is_read_dashed_by_a_fitted_coverage():
    raster, truth = half_filled_map()
    wide = LineSettings(double_width_m=0.9)
    assert styles(vectorize_raster(raster, wide)) == ["solid", "solid"]       # 87 % covered: above 75 %
    maps = [LaneMap.of(raster, truth)]
    assert style_accuracy(maps, wide)["style_accuracy"] == pytest.approx(0.5, abs=0.02)
    reading, report = fit_line_settings(maps)
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    # Widths cannot tell the two apart (both 5 cells); the coverage does.
    assert 0.87 < reading.white.solid_coverage <= 0.99
    assert report["white"]["settings"]["solid_coverage"] == reading.white.solid_coverage
    assert styles(vectorize_raster(raster, reading)) == ["dashed", "solid"]


def test_the_fit_scores_as_the_full_metric_does():
    """`style_accuracy` adds per-map sums kept by labelling; it must equal scoring all maps
    pooled with `pooled_vector_ap` afresh."""
    from hdmap.vectorize.metric import pooled_vector_ap

    maps = [LaneMap.of(*blurred_map()), LaneMap.of(*half_filled_map())]
    for reading in (LineSettings(), LineSettings(dashed_width_m=0.3, double_width_m=0.9, solid_coverage=0.95),
                    LaneReading(LineSettings(solid_coverage=0.9), LineSettings(double_width_m=0.5))):
        fresh = pooled_vector_ap([(m.lines(reading), m.truth) for m in maps],
                                 classes=("lane_white", "lane_yellow"))["lane_attributes"]
        got = style_accuracy(maps, reading)
        assert got["matched_length_m"] == fresh["matched_length_m"]
        assert got["style_accuracy"] == pytest.approx(fresh["style_accuracy"], abs=1e-12)
        assert got["placement_m"] == pytest.approx(fresh["placement_m"], abs=1e-12)
        assert style_accuracy(maps, reading) == got                   # the kept sums, again


def test_the_kept_scores_tell_tracing_settings_apart():
    """Scores are kept per labelling of the traced lines; two tracings (here `min_piece_m`)
    that happen to give the same labels are still two entries, each scored afresh."""
    raster, truth = blurred_map()
    m = LaneMap.of(raster, truth)
    one, other = LineSettings(min_piece_m=0.6), LineSettings(min_piece_m=0.7)
    assert style_accuracy([m], one) == style_accuracy([m], other)     # the same lines either way
    assert len(m._sums) == 2


def far_seen_map() -> tuple:
    """What fusion makes of a dashed white line seen only from afar (row 40): paint all
    along and as wide as the solid line beside it (row 110), but its gaps (5 m of every 9 m)
    less sure than its dashes, log-odds 5 against the clamp's 11.4 that the solid line
    reaches all along; and their truth."""
    firm, faint = 1 / (1 + np.exp(-11.4)), 1 / (1 + np.exp(-5.0))
    dashes = east_band(SHAPE, 38, 5, [(20 + k * 58, 46 + k * 58) for k in range(10)])
    white = np.where(dashes > 0, firm, faint) * east_band(SHAPE, 38, 5, [(20, 600)])
    white += firm * east_band(SHAPE, 108, 5, [(20, 600)])
    return raster_of({"lane_white": white.astype(np.float32)}), white_truth(600, ((40, "dashed"), (110, "solid")))


def test_a_far_seen_dashed_line_is_told_from_a_solid_one_by_its_firmness():
    raster, truth = far_seen_map()
    wide = LineSettings(double_width_m=0.9)
    assert styles(vectorize_raster(raster, wide)) == ["solid", "solid"]     # both fully covered, both as wide
    # Dashes are 26 of every 58 cells: 45 % of the skeleton within 2 of the line's firmest paint.
    firm = LineSettings(double_width_m=0.9, firm_margin=2.0, firm_share=0.6)
    assert styles(vectorize_raster(raster, firm)) == ["dashed", "solid"]
    assert styles(vectorize_raster(raster, LineSettings(double_width_m=0.9, firm_margin=2.0,
                                                        firm_share=0.4))) == ["solid", "solid"]
    # A margin wider than the gap between dashes and gaps takes the gaps as firm too.
    assert styles(vectorize_raster(raster, LineSettings(double_width_m=0.9, firm_margin=7.0,
                                                        firm_share=0.6))) == ["solid", "solid"]


def test_the_fit_turns_the_firmness_rule_on_only_where_it_reads_better():
    raster, truth = far_seen_map()
    reading, report = fit_line_settings([LaneMap.of(raster, truth)])
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert reading.white.firm_share > 0.45 and reading.white.firm_margin < 6.4
    assert report["white"]["settings"]["firm_share"] == reading.white.firm_share
    assert styles(vectorize_raster(raster, reading)) == ["dashed", "solid"]
    # Where width and coverage already read every style, the rule stays off (ties keep it off).
    reading, _ = fit_line_settings([LaneMap.of(*blurred_map())])
    assert reading.white.firm_share == reading.yellow.firm_share == 0.0


def typed_map() -> tuple:
    """Two white lines a network paints alike, unbroken, as wide and as firm (rows 38-42 and
    108-112), told apart only by the `lane_dashed` layer: 0.9 on a 2-cell band one cell off
    the dashed line's skeleton (rows 41-42), 0.1 on the solid one's; and their truth."""
    white = east_band(SHAPE, 38, 5, [(20, 600)]) + east_band(SHAPE, 108, 5, [(20, 600)])
    dashed = 0.9 * east_band(SHAPE, 41, 2, [(20, 600)]) + 0.1 * east_band(SHAPE, 109, 3, [(20, 600)])
    probs = np.stack([np.zeros(SHAPE), np.zeros(SHAPE), white, np.zeros(SHAPE), np.zeros(SHAPE), dashed])
    classes = ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing", "lane_dashed")
    raster = MapRaster(probs.astype(np.float32), np.ones(SHAPE, np.int32), classes, R, 0.0, 100.0)
    return raster, white_truth(600, ((40, "dashed"), (110, "solid")))


def test_the_dashed_layer_reads_the_type_the_paint_does_not_show():
    raster, _ = typed_map()
    wide = LineSettings(double_width_m=0.9)
    assert styles(vectorize_raster(raster, wide)) == ["solid", "solid"]
    assert styles(vectorize_raster(raster, LineSettings(double_width_m=0.9, dashed_layer=0.5))) == ["dashed", "solid"]
    assert styles(vectorize_raster(raster, LineSettings(double_width_m=0.9, dashed_layer=0.95))) == ["solid", "solid"]
    # The same whatever the windows (the layer is read within one cell of the skeleton).
    typed = LineSettings(double_width_m=0.9, dashed_layer=0.5)
    assert styles(vectorize_raster(raster, typed, window_px=41)) == ["dashed", "solid"]


def test_without_a_dashed_layer_the_rule_reads_nothing():
    raster, _ = blurred_map()                       # the "hdmap" classes: no lane_dashed layer
    one = LineSettings(dashed_width_m=0.3, double_width_m=0.9)
    assert styles(vectorize_raster(raster, replace(one, dashed_layer=0.2))) == styles(vectorize_raster(raster, one))


def test_the_fit_turns_the_dashed_layer_rule_on_where_the_maps_have_the_layer():
    raster, truth = typed_map()
    reading, report = fit_line_settings([LaneMap.of(raster, truth)], firm_rules=((0.0, 0.0),))
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert 0.1 < reading.white.dashed_layer <= 0.9
    assert report["white"]["settings"]["dashed_layer"] == reading.white.dashed_layer
    # Maps without the layer never try the rule: its grid is not searched.
    _, plain = fit_line_settings([LaneMap.of(*blurred_map())], firm_rules=((0.0, 0.0),))
    _, typed = fit_line_settings([LaneMap.of(*blurred_map())], firm_rules=((0.0, 0.0),), dashed_layers=(0.0, 0.5))
    assert plain["candidates"] == typed["candidates"]


def median_map() -> tuple:
    """Two yellow lines edging a median 30 cells (4.69 m) apart, rows 40 and 70, and a
    double yellow line alone at row 130 (9.38 m from the nearer), all blurred into bands
    5 cells wide (0.78 m); and their truth."""
    bands = sum(east_band(SHAPE, row, 5, [(20, 600)]) for row in (40, 70, 130))
    raster = raster_of({"lane_yellow": bands})
    x = np.array([20 * R, 600 * R])

    def line(row: float, style: str) -> LaneLine:
        return LaneLine(np.column_stack([x, np.full(2, row_y(row))]), "yellow", style)

    return raster, MapVectors([line(42.5, "solid"), line(72.5, "solid"), line(132.5, "double_solid")], [], [])


def test_two_wide_lines_edging_a_median_are_single_and_solid():
    raster, _ = median_map()
    wide = LineSettings(double_width_m=0.5)
    assert styles(vectorize_raster(raster, wide)) == ["double_solid"] * 3
    median = replace(wide, median_partner_m=6.0)
    assert styles(vectorize_raster(raster, median)) == ["solid", "solid", "double_solid"]
    # A median wider than the rule's reach leaves the lines as their width reads them.
    assert styles(vectorize_raster(raster, replace(wide, median_partner_m=4.0))) == ["double_solid"] * 3
    # The rule overrides the dashed rules as well: a median's edge lines are solid.
    thin = LineSettings(dashed_width_m=0.9, double_width_m=0.9, median_partner_m=6.0)
    assert styles(vectorize_raster(raster, thin)) == ["solid", "solid", "dashed"]


def test_partner_distances_skip_the_other_stripe_of_a_double_line():
    def traced(y: float, x1: float = 90.0) -> TracedLine:
        return TracedLine(np.array([[0.0, y], [x1, y]]), 1.0, 0.2, 0.9, np.zeros(1, np.float32))

    lines = [traced(0.0), traced(0.3), traced(4.0), traced(20.0), traced(-3.0, x1=30.0)]
    d = partner_distances(lines, beyond_m=0.45)
    # Line 0: its stripe partner at 0.3 m does not count, the line 4 m off does; the short
    # line 3 m off runs along a third of it (its median distance is farther).
    assert d[0] == pytest.approx(4.0)
    assert d[1] == pytest.approx(3.7)
    assert d[3] == np.inf                                   # 16 m from the nearest: beyond the reach
    assert d[4] == pytest.approx(3.0)                       # the long line runs along all of it
    assert np.isinf(partner_distances(lines[:1], beyond_m=0.45)).all()


def test_the_fit_turns_the_median_rule_on_where_it_reads_better():
    raster, truth = median_map()
    reading, report = fit_line_settings([LaneMap.of(raster, truth)], firm_rules=((0.0, 0.0),))
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert reading.yellow.median_partner_m == 6.0           # the smallest of the grid that reaches 4.69 m
    assert report["yellow"]["settings"]["median_partner_m"] == 6.0
    assert reading.yellow.double_width_m < 0.78
    # With the rule off the three bands read alike: two lines of three right at best.
    _, off = fit_line_settings([LaneMap.of(raster, truth)], firm_rules=((0.0, 0.0),), median_partners_m=(0.0,))
    assert off["after"]["style_accuracy"] == pytest.approx(2 / 3, abs=0.01)


def test_a_fit_limited_to_one_rule_keeps_the_others_as_they_were():
    raster, truth = median_map()
    base = LaneReading(yellow=LineSettings(dashed_width_m=0.1, double_width_m=0.5, solid_coverage=0.8))
    reading, report = fit_line_settings([LaneMap.of(raster, truth)], base, only=("median_partner_m",))
    y = reading.yellow
    assert (y.dashed_width_m, y.double_width_m, y.solid_coverage, y.median_partner_m) == (0.1, 0.5, 0.8, 6.0)
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert report["candidates"] == len(MEDIAN_PARTNERS_M)    # one candidate per value (yellow lines alone)
    with pytest.raises(ValueError, match="rules to fit: widths"):
        fit_line_settings([LaneMap.of(raster, truth)], only=("widths",))


def test_the_grid_fit_picks_what_scoring_each_candidate_alone_picks():
    """The fit labels a rule setting's candidates at once and scores each distinct
    labelling once; scoring every candidate with `style_accuracy`, in the same order and
    with the same strict-improvement rule, must pick the same settings."""
    maps = [LaneMap.of(*blurred_map()), LaneMap.of(*median_map()), LaneMap.of(*half_filled_map())]
    grids = {"dashed_widths_m": (0.0, 0.2, 0.3, 0.5), "double_widths_m": (0.3, 0.5, 0.7, 0.9),
             "coverages": (0.75, 0.9), "firm_rules": ((0.0, 0.0),), "median_partners_m": (0.0, 4.0, 6.0)}
    reading, report = fit_line_settings(maps, **grids)
    for color in ("white", "yellow"):
        alone = [m.only(color) for m in maps if color in m.skeletons]
        best = LineSettings()
        best_acc = style_accuracy(alone, best)["style_accuracy"]
        for partner in grids["median_partners_m"]:
            for coverage in grids["coverages"]:
                for double in grids["double_widths_m"]:
                    for dashed in grid_values(grids["dashed_widths_m"], double):
                        candidate = LineSettings(solid_coverage=coverage, dashed_width_m=dashed, double_width_m=double,
                                                 median_partner_m=partner)
                        acc = style_accuracy(alone, candidate)["style_accuracy"]
                        if acc > best_acc + 1e-9:
                            best, best_acc = candidate, acc
        assert reading.of(color) == best
        assert report[color]["after"]["style_accuracy"] == pytest.approx(best_acc)
    assert reading.yellow.median_partner_m == 6.0 and reading.white.dashed_width_m == 0.2   # not the defaults


def grid_values(dashed_widths_m: tuple[float, ...], double_width_m: float) -> list[float]:
    return [d for d in dashed_widths_m if d <= double_width_m]
