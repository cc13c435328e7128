"""Vectorising by windows: the same lane lines, crossings and road edges as the whole
raster, whatever the window size, with reads bounded by a window and its margin."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hdmap.vectorize.extract import MARGIN_M, WindowedRaster, vectorize_raster, vectorize_windows
from hdmap.vectorize.lines import LineSettings
from tests.vectorize.test_vectorize import CLASSES, R, east_band, raster_of

SHAPE = (200, 320)


def city_block() -> np.ndarray:
    """Layers of a street: a dashed white line along it, a curved yellow line, a noisy
    white line that branches, a crossing, the road itself (drivable); the east end of the
    map unobserved."""
    layers = {name: np.zeros(SHAPE, np.float32) for name in CLASSES}
    layers["lane_white"] += east_band(SHAPE, 99, 2, [(10 + k * 58, 29 + k * 58) for k in range(5)])
    rows, cols = np.mgrid[:SHAPE[0], :SHAPE[1]]
    arc = np.abs(np.hypot(rows - 260.0, cols - 160.0) - 200.0) < 0.8          # bends across many windows
    layers["lane_yellow"][arc & (cols > 30) & (cols < 290)] = 1.0
    noisy = east_band(SHAPE, 150, 2, [(20, 300)])
    noisy[150:180, 200:202] = 1.0                                               # a branch off it
    speckle = np.random.default_rng(3).uniform(0, 0.6, SHAPE).astype(np.float32)
    speckle[:140] = speckle[185:] = 0.0                                         # specks and spurs near it
    layers["lane_white"] = np.clip(layers["lane_white"] + noisy + speckle, 0, 1)
    layers["ped_crossing"][110:140, 120:155] = 1.0                              # 5.5 m x 4.7 m
    layers["drivable"][60:190, :] = 1.0
    observed = np.ones(SHAPE, bool)
    observed[:, 300:] = False
    return raster_of(layers, SHAPE, observed=observed)


def same_elements(a, b) -> None:
    """`a` and `b` hold the same elements in the same order: points within 1e-9 m (well
    within a cell), styles and scores equal."""
    for kind in ("lane_lines", "crossings", "road_edges"):
        assert len(getattr(a, kind)) == len(getattr(b, kind)), kind
    for x, y in zip(a.lane_lines, b.lane_lines, strict=True):
        assert (x.color, x.style) == (y.color, y.style)
        assert x.points_m.shape == y.points_m.shape and np.abs(x.points_m - y.points_m).max() < 1e-9
        assert x.score == pytest.approx(y.score, abs=1e-6)
    for x, y in zip(a.crossings, b.crossings, strict=True):
        assert x.polygon_m.shape == y.polygon_m.shape and np.abs(x.polygon_m - y.polygon_m).max() < 1e-9
        assert x.score == pytest.approx(y.score, abs=1e-6)
    for x, y in zip(a.road_edges, b.road_edges, strict=True):
        assert x.points_m.shape == y.points_m.shape and np.abs(x.points_m - y.points_m).max() < 1e-9
        assert x.score == pytest.approx(y.score, abs=1e-6)


# A network's fitted reading too: its firmness rule reads the cells' log-odds, which a
# window holds as the whole raster does.
FITTED = LineSettings(solid_coverage=0.93, dashed_width_m=0.2, double_width_m=0.8, firm_margin=2.0, firm_share=0.6)


@pytest.mark.parametrize("settings", [None, FITTED])
@pytest.mark.parametrize("window_px", [37, 64, 150])
def test_the_elements_are_the_whole_rasters_whatever_the_windows(window_px, settings):
    raster = city_block()
    whole = vectorize_raster(raster, settings)
    assert len(whole.lane_lines) >= 4 and len(whole.crossings) == 1 and len(whole.road_edges) == 2
    # The lines and the crossing straddle window borders: the windows have pieces to join.
    cols_of = lambda xy: set(np.floor(xy[:, 0] / R / window_px).astype(int))  # noqa: E731
    dashed = next(ln for ln in whole.lane_lines if ln.style == "dashed")
    assert len(cols_of(dashed.points_m)) > 1
    assert len(cols_of(whole.crossings[0].polygon_m)) == 2
    same_elements(vectorize_raster(raster, settings, window_px=window_px), whole)


@pytest.mark.parametrize("window_px", [37, 150])
def test_the_median_rule_reads_the_whole_maps_lines_whatever_the_windows(window_px):
    # The white lines of rows 99 and 150 run 8 m apart: with the rule reaching 10 m each is
    # the other's partner, read solid, though the windows hold them in separate pieces.
    raster = city_block()
    median = replace(FITTED, median_partner_m=10.0)
    whole = vectorize_raster(raster, median)
    styles = lambda v: [ln.style for ln in v.lane_lines if ln.color == "white"]  # noqa: E731
    assert "dashed" in styles(vectorize_raster(raster, FITTED)) and "dashed" not in styles(whole)
    same_elements(vectorize_raster(raster, median, window_px=window_px), whole)


def test_a_line_and_a_crossing_split_by_a_window_border_stay_one():
    layers = {"lane_yellow": east_band((160, 640), 79, 2, [(20, 600)]), "ped_crossing": np.zeros((160, 640))}
    layers["ped_crossing"][40:60, 100:180] = 1.0
    raster = raster_of(layers)
    # Windows of 128 cells: the line crosses four borders, the crossing the one at col 128.
    by_windows = vectorize_raster(raster, window_px=128)
    assert [(ln.color, ln.style) for ln in by_windows.lane_lines] == [("yellow", "solid")]
    assert len(by_windows.crossings) == 1
    assert by_windows.crossings[0].polygon().area == pytest.approx(80 * 20 * R * R, rel=0.05)
    same_elements(by_windows, vectorize_raster(raster))


def test_reads_stay_within_a_window_and_its_margin():
    raster = city_block()
    reads = []

    def read(row0, col0, rows, cols):
        reads.append((row0, col0, rows, cols))
        return (raster.probabilities[:, row0:row0 + rows, col0:col0 + cols],
                raster.observed[row0:row0 + rows, col0:col0 + cols])

    windows = WindowedRaster(read, raster.shape, raster.classes, raster.city_transform(), R, raster.threshold, 40)
    vectors = vectorize_windows(windows)
    margin = math.ceil(MARGIN_M / R)
    assert max(rows for _, _, rows, _ in reads) <= 40 + 2 * margin
    assert max(cols for _, _, _, cols in reads) <= 40 + 2 * margin
    assert all(r >= 0 and c >= 0 and r + h <= SHAPE[0] and c + w <= SHAPE[1] for r, c, h, w in reads)
    same_elements(vectors, vectorize_raster(raster))
