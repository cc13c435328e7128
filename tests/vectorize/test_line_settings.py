"""Reading lane paint by width (`LineSettings.dashed_width_m`), the settings' checks, and
fitting them to maps whose true styles are known (`hdmap.vectorize.fit`)."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.errors import ConfigError
from hdmap.vectorize.elements import LaneLine, MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.fit import LaneMap, fit_line_settings, style_accuracy
from hdmap.vectorize.lines import LineSettings, line_settings
from tests.vectorize.test_vectorize import R, east_band, raster_of, row_y

SHAPE = (160, 640)


def blurred_map() -> tuple:
    """What a blurring network makes of two white lines: the dashed one (row 40) as an
    unbroken band 2 cells wide, the solid one (row 110) 5 cells wide; and their truth."""
    paint = east_band(SHAPE, 39, 2, [(20, 600)]) + east_band(SHAPE, 108, 5, [(20, 600)])
    raster = raster_of({"lane_white": paint})
    x = np.array([20 * R, 600 * R])
    truth = MapVectors([LaneLine(np.column_stack([x, np.full(2, row_y(40))]), "white", "dashed"),
                        LaneLine(np.column_stack([x, np.full(2, row_y(110.5))]), "white", "solid")], [], [])
    return raster, truth


def styles(vectors: MapVectors) -> list[str]:
    """The lines' styles, north (row 40) to south (row 110)."""
    return [ln.style for ln in sorted(vectors.lane_lines, key=lambda ln: -ln.points_m[:, 1].mean())]


def test_the_width_rule_reads_a_thin_unbroken_line_as_dashed():
    raster, _ = blurred_map()
    # Widths measured on the skeleton: 2 cells -> 1 cell (0.16 m), 5 cells -> 5 cells (0.78 m).
    assert styles(vectorize_raster(raster)) == ["solid", "double_solid"]
    fitted = LineSettings(dashed_width_m=0.3, double_width_m=0.9)
    assert styles(vectorize_raster(raster, fitted)) == ["dashed", "solid"]


def test_a_gappy_line_stays_dashed_whatever_its_width():
    spans = [(20 + k * 58, 39 + k * 58) for k in range(10)]
    raster = raster_of({"lane_white": east_band(SHAPE, 79, 5, spans)})
    assert [ln.style for ln in vectorize_raster(raster, LineSettings(double_width_m=0.9)).lane_lines] == ["dashed"]


@pytest.mark.parametrize("bad", [{"dashed_width_m": -0.1}, {"double_width_m": float("nan")},
                                 {"dashed_width_m": 0.5, "double_width_m": 0.4}, {"solid_coverage": "high"}])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ConfigError, match="line settings"):
        LineSettings(**bad)


def test_settings_from_a_checkpoint_entry_name_their_file():
    assert line_settings(None, "w.pt") == LineSettings()
    assert line_settings({"dashed_width_m": 0.3, "double_width_m": 0.7}, "w.pt").dashed_width_m == 0.3
    with pytest.raises(ConfigError, match=r"w\.pt.*line_settings"):
        line_settings({"dashed_widht_m": 0.3}, "w.pt")
    with pytest.raises(ConfigError, match=r"w\.pt.*line_settings"):
        line_settings({"dashed_width_m": -1.0}, "w.pt")
    with pytest.raises(ConfigError, match=r"w\.pt"):
        line_settings([0.3], "w.pt")


def test_the_fit_finds_widths_that_read_both_styles_right():
    raster, truth = blurred_map()
    maps = [LaneMap.of(raster, truth)]
    assert style_accuracy(maps, LineSettings())["style_accuracy"] == 0.0
    settings, report = fit_line_settings(maps)
    assert report["after"]["style_accuracy"] == pytest.approx(1.0)
    assert report["before"]["style_accuracy"] == 0.0
    assert 0.16 < settings.dashed_width_m <= 0.78 < settings.double_width_m
    assert report["after"]["matched_length_m"] == pytest.approx(2 * 580 * R, abs=2.0)
    # Ties go to the smallest widths of the grids: the fit is deterministic.
    assert fit_line_settings(maps)[0] == settings


def test_the_fit_refuses_maps_without_a_matched_line():
    raster, _ = blurred_map()
    far = MapVectors([LaneLine(np.array([[0.0, 0.0], [50.0, 0.0]]), "white", "solid")], [], [])
    with pytest.raises(ValueError, match="nothing to fit"):
        fit_line_settings([LaneMap.of(raster, far)])
