"""Bootstrap intervals over logs (hdmap.intervals): hand-made per-log parts with known pooled figures."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.errors import ConfigError
from hdmap.intervals import LogParts, differences, figures, log_draws, log_intervals, percentile_interval
from hdmap.vectorize.elements import LaneLine, MapVectors, RoadEdge
from hdmap.vectorize.metric import PairMatches, pooled_ap, pooled_vector_ap, vector_matches
from tests.test_vector_metric import hand_made_map


def lines_and_edges(dy: float = 0.0) -> MapVectors:
    """The hand-made map's lane lines and road edges, moved `dy` metres across them (north)."""
    m = hand_made_map()
    return MapVectors([LaneLine(ln.points_m + [0.0, dy], ln.color, ln.style, ln.score) for ln in m.lane_lines], [],
                      [RoadEdge(e.points_m + [0.0, dy], e.score) for e in m.road_edges])


def log(name: str, cells: tuple[int, int, int] = (30, 10, 10), dy: float | None = None,
        styles: tuple[float, float] | None = None) -> LogParts:
    """A log's parts: drivable cells, and with `dy` a map read `dy` metres off (its frames alike)."""
    if dy is None:
        return LogParts(name, {"drivable": cells})
    matches = {cls: m[0] for cls, m in vector_matches([(lines_and_edges(dy), lines_and_edges())]).items()}
    return LogParts(name, {"drivable": cells}, matches, matches, styles)


def test_the_figures_of_all_logs_are_the_pooled_ones():
    parts = [log("a", (20, 40, 40), 0.0, (9.0, 10.0)), log("b", (80, 10, 10), 2.0, (1.0, 10.0))]
    f = figures(parts)
    assert f["iou/drivable"] == pytest.approx(100 / 200)
    assert f["style_accuracy"] == pytest.approx(0.5)
    pooled = pooled_vector_ap([(lines_and_edges(), lines_and_edges()), (lines_and_edges(2.0), lines_and_edges())])
    assert f["whole_map_mean_ap"] == pytest.approx(pooled["mean_ap"])
    assert f["whole_map_ap/road_edge"] == pytest.approx(pooled["classes"]["road_edge"]["mean_ap"])
    assert f["whole_map_ap/ped_crossing"] is None                      # no crossing in the truth
    assert figures(parts, [0, 0])["iou/drivable"] == pytest.approx(0.2)  # a log drawn twice
    assert figures([log("c")])["whole_map_mean_ap"] is None            # no map


def test_logs_alike_give_intervals_of_no_width_at_their_figures():
    intervals = log_intervals([log(name, (30, 10, 10), 0.0, (9.0, 10.0)) for name in "abc"])
    assert intervals["iou/drivable"] == pytest.approx([0.6, 0.6])
    assert intervals["style_accuracy"] == pytest.approx([0.9, 0.9])
    assert intervals["whole_map_mean_ap"] == pytest.approx([1.0, 1.0])


def test_logs_apart_give_an_interval_between_them_around_the_pooled_figure():
    intervals = log_intervals([log("a", (20, 40, 40), 0.0), log("b", (80, 10, 10), 2.0)])
    low, high = intervals["iou/drivable"]
    assert 0.2 <= low < 0.5 < high <= 0.8
    assert intervals["whole_map_mean_ap"] == pytest.approx([0.0, 1.0])  # AP 1 and 0, drawn alone


def test_a_single_log_has_no_interval():
    assert log_intervals([log("a", dy=0.0)]) is None
    assert differences([log("a")], [log("a", (20, 10, 10))])["iou/drivable"]["interval"] is None


def test_draws_are_seeded_with_replacement():
    a, b = log_draws(5, draws=200, seed=3), log_draws(5, draws=200, seed=3)
    assert np.array_equal(a, b) and a.shape == (200, 5)
    assert a.min() == 0 and a.max() == 4
    assert any(len(set(row)) < 5 for row in a)                         # some logs drawn twice
    assert not np.array_equal(a, log_draws(5, draws=200, seed=4))
    parts = [log("a", (20, 40, 40)), log("b", (80, 10, 10)), log("c", (50, 20, 30))]
    assert log_intervals(parts) == log_intervals(parts)


def test_percentile_interval_leaves_out_draws_without_a_figure():
    values = [None, *np.linspace(0.0, 1.0, 101)]
    assert percentile_interval(values, level=0.9) == pytest.approx([0.05, 0.95])
    assert percentile_interval([None, None]) is None


def test_a_paired_difference_drops_what_the_logs_share():
    # Logs of very different ease; one checkpoint finds 10 more true cells than the other on
    # each, out of 100. Apart, their intervals overlap; paired, the gain is never below 0.
    easy, hard = (80, 10, 10), (20, 40, 40)
    better = [log("a", (90, 5, 5)), log("b", (30, 35, 35)), log("c", (90, 5, 5)), log("d", (30, 35, 35))]
    worse = [log("a", easy), log("b", hard), log("c", easy), log("d", hard)]
    apart = log_intervals(better)["iou/drivable"], log_intervals(worse)["iou/drivable"]
    assert apart[0][0] < apart[1][1]                                    # the intervals overlap
    diff = differences(better, worse)["iou/drivable"]
    assert diff["value"] == pytest.approx(figures(better)["iou/drivable"] - figures(worse)["iou/drivable"])
    assert 0.0 < diff["interval"][0] <= diff["value"] <= diff["interval"][1]
    # Figures only one side has are left out.
    assert "whole_map_mean_ap" not in differences([log("a", dy=0.0), log("b", dy=0.0)], [log("a"), log("b")])


def test_a_comparison_on_other_logs_is_refused():
    with pytest.raises(ConfigError, match="same logs"):
        differences([log("a"), log("b")], [log("b"), log("a")])


def test_matches_per_pair_pool_to_the_pooled_vector_ap():
    pairs = [(hand_made_map(), hand_made_map()), (lines_and_edges(0.7), lines_and_edges()),
             (lines_and_edges(2.0), lines_and_edges())]
    pooled = pooled_vector_ap(pairs)
    for cls, matches in vector_matches(pairs).items():
        assert pooled_ap(matches) == pooled["classes"][cls]["ap"]
        assert pooled_ap([PairMatches.joined(matches)]) == pooled["classes"][cls]["ap"]   # pairs as one
        assert sum(m.truths for m in matches) == pooled["classes"][cls]["truth"]
