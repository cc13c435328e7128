"""Bootstrap intervals over logs (hdmap.intervals): hand-made per-log parts with known pooled figures."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.intervals import (
    bootstrap,
    iou_interval,
    log_draws,
    mean_ap_interval,
    percentile_interval,
    ratio_interval,
)
from hdmap.vectorize.elements import LaneLine, MapVectors, RoadEdge
from hdmap.vectorize.metric import PairMatches, pooled_ap, pooled_vector_ap, vector_matches
from tests.test_vector_metric import hand_made_map


def lines_and_edges(dy: float = 0.0) -> MapVectors:
    """The hand-made map's lane lines and road edges, moved `dy` metres across them (north)."""
    m = hand_made_map()
    return MapVectors([LaneLine(ln.points_m + [0.0, dy], ln.color, ln.style, ln.score) for ln in m.lane_lines], [],
                      [RoadEdge(e.points_m + [0.0, dy], e.score) for e in m.road_edges])


def test_logs_alike_give_an_interval_of_no_width_at_their_figure():
    assert iou_interval([[30, 10, 10]] * 4) == pytest.approx([0.6, 0.6])
    assert ratio_interval([[9.0, 10.0]] * 3) == pytest.approx([0.9, 0.9])
    perfect = vector_matches([(hand_made_map(), hand_made_map())])
    assert mean_ap_interval([perfect, perfect, perfect]) == pytest.approx([1.0, 1.0])


def test_logs_apart_give_an_interval_between_them_around_the_pooled_figure():
    # Two logs of equal size, IoU 0.2 and 0.8: pooled 0.5.
    low, high = iou_interval([[20, 40, 40], [80, 10, 10]])
    assert 0.2 <= low < 0.5 < high <= 0.8
    # A log read perfectly and one 2 m off (AP 1 and 0).
    good = vector_matches([(lines_and_edges(), lines_and_edges())])
    off = vector_matches([(lines_and_edges(2.0), lines_and_edges())])
    low, high = mean_ap_interval([good, off])
    assert low == pytest.approx(0.0) and high == pytest.approx(1.0)


def test_a_single_log_has_no_interval():
    assert iou_interval([[30, 10, 10]]) is None
    assert bootstrap(1, lambda rows: 1.0) is None


def test_draws_are_seeded_with_replacement():
    a, b = log_draws(5, draws=200, seed=3), log_draws(5, draws=200, seed=3)
    assert np.array_equal(a, b) and a.shape == (200, 5)
    assert a.min() == 0 and a.max() == 4
    assert any(len(set(row)) < 5 for row in a)                       # some logs drawn twice
    assert not np.array_equal(a, log_draws(5, draws=200, seed=4))
    counts = [[20, 40, 40], [80, 10, 10], [50, 20, 30]]
    assert iou_interval(counts) == iou_interval(counts)


def test_percentile_interval_leaves_out_draws_without_a_figure():
    values = [None, *np.linspace(0.0, 1.0, 101)]
    assert percentile_interval(values, level=0.9) == pytest.approx([0.05, 0.95])
    assert percentile_interval([None, None]) is None


def test_matches_per_pair_pool_to_the_pooled_vector_ap():
    pairs = [(hand_made_map(), hand_made_map()), (lines_and_edges(0.7), lines_and_edges()),
             (lines_and_edges(2.0), lines_and_edges())]
    pooled = pooled_vector_ap(pairs)
    for cls, matches in vector_matches(pairs).items():
        assert pooled_ap(matches) == pooled["classes"][cls]["ap"]
        assert pooled_ap([PairMatches.joined(matches)]) == pooled["classes"][cls]["ap"]   # pairs as one
        assert sum(m.truths for m in matches) == pooled["classes"][cls]["truth"]
