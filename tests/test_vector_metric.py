"""Chamfer-distance AP of vector map elements on hand-made maps."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString

from hdmap.errors import ConfigError
from hdmap.vectorize.elements import Crossing, LaneLine, MapVectors, RoadEdge
from hdmap.vectorize.metric import Instance, average_precision, chamfer, pooled_vector_ap, resample, vector_ap


def hand_made_map(dx: float = 0.0) -> MapVectors:
    """Two lane lines, a crossing and two road edges, shifted `dx` metres east."""
    x = np.linspace(0.0, 25.0, 6) + dx
    return MapVectors(
        [LaneLine(np.column_stack([x, np.full(6, 1.0)]), "white", "dashed", 0.9),
         LaneLine(np.column_stack([x, np.full(6, 4.5)]), "yellow", "double_solid", 0.8)],
        [Crossing(np.array([[2.0, 6.0], [5.0, 6.0], [5.0, 14.0], [2.0, 14.0]]) + [dx, 0.0], 0.7)],
        [RoadEdge(np.column_stack([x, np.full(6, -1.0)]), 0.9),
         RoadEdge(np.column_stack([x, np.full(6, 8.0)]), 0.6)])


def test_identical_maps_score_1():
    result = vector_ap(hand_made_map(), hand_made_map())
    assert result["mean_ap"] == 1.0
    for cls in ("lane_white", "lane_yellow", "ped_crossing", "road_edge"):
        assert result["classes"][cls]["ap"] == {"0.5": 1.0, "1": 1.0, "1.5": 1.0}
    attrs = result["lane_attributes"]
    assert attrs["color_accuracy"] == attrs["style_accuracy"] == 1.0 and attrs["placement_m"] == 0.0


def test_a_map_shifted_by_2_m_scores_0():
    # Across the lines (north): every point of every line and edge moves 2 m.
    shifted = MapVectors(
        [LaneLine(ln.points_m + [0.0, 2.0], ln.color, ln.style, ln.score) for ln in hand_made_map().lane_lines],
        [], [RoadEdge(e.points_m + [0.0, 2.0], e.score) for e in hand_made_map().road_edges])
    truth = MapVectors(hand_made_map().lane_lines, [], hand_made_map().road_edges)
    result = vector_ap(shifted, truth)
    assert result["mean_ap"] == 0.0
    assert all(v["mean_ap"] in (0.0, None) for v in result["classes"].values())


def test_a_crossing_shifted_by_2_m_fails_the_tight_thresholds():
    # A 3 m wide crossing moved 2 m across still overlaps itself by a third: its outline's
    # Chamfer distance is 1.22 m, inside the loosest threshold only (as in MapTR's metric).
    truth = MapVectors([], hand_made_map().crossings)
    shifted = MapVectors([], [Crossing(c.polygon_m + [2.0, 0.0]) for c in truth.crossings])
    assert vector_ap(shifted, truth)["classes"]["ped_crossing"]["ap"] == {"0.5": 0.0, "1": 0.0, "1.5": 1.0}
    moved = MapVectors([], [Crossing(c.polygon_m + [4.0, 0.0]) for c in truth.crossings])
    assert vector_ap(moved, truth)["classes"]["ped_crossing"]["mean_ap"] == 0.0


def test_a_shift_between_thresholds_passes_only_the_looser_ones():
    lines = [LaneLine(np.array([[0.0, 0.0], [20.0, 0.0]]), "white", "solid")]
    shifted = [LaneLine(np.array([[0.0, 0.7], [20.0, 0.7]]), "white", "solid")]
    ap = vector_ap(MapVectors(shifted), MapVectors(lines))["classes"]["lane_white"]["ap"]
    assert ap == {"0.5": 0.0, "1": 1.0, "1.5": 1.0}


def test_chamfer_of_parallel_segments_is_their_offset():
    def inst(xy):
        xy = np.asarray(xy, float)
        return Instance(LineString(xy), resample(xy), "road_edge", 1.0, (0, 0))

    assert chamfer(inst([[0, 0], [10, 0]]), inst([[0, 0.3], [10, 0.3]])) == pytest.approx(0.3)
    # A piece half the length: the far half of its partner's points are 0.25 .. 5 m from it.
    assert chamfer(inst([[0, 0], [10, 0]]), inst([[0, 0], [5, 0]])) == pytest.approx(52.5 / 41 / 2)


def test_false_positives_and_misses_lower_the_ap():
    truth = MapVectors([], [], [RoadEdge(np.array([[0.0, 0.0], [20.0, 0.0]])),
                                RoadEdge(np.array([[0.0, 10.0], [20.0, 10.0]]))])
    # One right (high score), one wrong (low score): recall 0.5 at precision 1.
    pred = MapVectors([], [], [RoadEdge(np.array([[0.0, 0.1], [20.0, 0.1]]), 0.9),
                               RoadEdge(np.array([[0.0, 20.0], [20.0, 20.0]]), 0.2)])
    assert vector_ap(pred, truth)["classes"]["road_edge"]["mean_ap"] == pytest.approx(0.5)
    # A wrong one ranked first halves the precision of the right one.
    pred = MapVectors([], [], [RoadEdge(np.array([[0.0, 0.1], [20.0, 0.1]]), 0.2),
                               RoadEdge(np.array([[0.0, 20.0], [20.0, 20.0]]), 0.9)])
    assert vector_ap(pred, truth)["classes"]["road_edge"]["mean_ap"] == pytest.approx(0.25)


def test_a_class_without_truth_has_no_ap():
    result = vector_ap(hand_made_map(), MapVectors())
    assert result["mean_ap"] is None and result["classes"]["lane_white"]["ap"]["0.5"] is None


def test_wrong_style_is_counted_in_the_attributes_not_in_the_ap():
    truth = MapVectors([LaneLine(np.array([[0.0, 0.0], [20.0, 0.0]]), "white", "dashed")])
    pred = MapVectors([LaneLine(np.array([[0.0, 0.1], [20.0, 0.1]]), "white", "solid")])
    result = vector_ap(pred, truth)
    assert result["classes"]["lane_white"]["mean_ap"] == 1.0
    assert result["lane_attributes"]["style_accuracy"] == 0.0
    assert result["lane_attributes"]["color_accuracy"] == 1.0
    assert result["lane_attributes"]["placement_m"] == pytest.approx(0.1)
    assert result["lane_attributes"]["style_confusion_m"] == {"dashed": {"solid": 20.0}}


def test_style_confusion_splits_the_matched_length_by_true_and_read_style():
    # Three true lines: a 20 m dashed one read solid, a 10 m dashed one and a 15 m double
    # yellow read right; a fourth true line has no prediction and is in no cell.
    def line(y: float, length: float, color: str, style: str) -> LaneLine:
        return LaneLine(np.array([[0.0, y], [length, y]]), color, style)

    truth = MapVectors([line(0.0, 20.0, "white", "dashed"), line(5.0, 10.0, "white", "dashed"),
                        line(10.0, 15.0, "yellow", "double_solid"), line(30.0, 12.0, "white", "solid")])
    pred = MapVectors([line(0.1, 20.0, "white", "solid"), line(5.1, 10.0, "white", "dashed"),
                       line(10.1, 15.0, "yellow", "double_solid")])
    attrs = vector_ap(pred, truth)["lane_attributes"]
    assert attrs["style_confusion_m"] == {"dashed": {"dashed": 10.0, "solid": 20.0},
                                          "double_solid": {"double_solid": 15.0}}
    assert attrs["matched_length_m"] == 45.0 and attrs["style_accuracy"] == pytest.approx(25.0 / 45.0)
    # Pooled over two pairs, the cells add up.
    pooled = pooled_vector_ap([(pred, truth), (pred, truth)])["lane_attributes"]
    assert pooled["style_confusion_m"] == {"dashed": {"dashed": 20.0, "solid": 40.0},
                                           "double_solid": {"double_solid": 30.0}}


def test_average_precision_is_the_area_under_the_monotone_curve():
    assert average_precision(np.array([1.0, 0.0, 1.0]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert average_precision(np.array([]), 3) == 0.0


def edges(*ys: float, score: float = 1.0, x0: float = 0.0) -> MapVectors:
    """Road edges 20 m long along x (from `x0`), one at each y."""
    return MapVectors([], [], [RoadEdge(np.array([[x0, y], [x0 + 20.0, y]]), score) for y in ys])


def test_pooling_one_pair_is_the_single_pair_metric():
    pred = MapVectors(hand_made_map(0.7).lane_lines, [], edges(-1.0, 20.0, score=0.5).road_edges)
    pooled = pooled_vector_ap([(pred, hand_made_map())])
    assert pooled == vector_ap(pred, hand_made_map())
    assert pooled["pairs"] == 1 and 0.0 < pooled["mean_ap"] < 1.0


def test_pairs_are_ranked_together_not_averaged():
    # Pair 0: one edge found (score 0.5). Pair 1: a wrong edge ranked first (0.9), then the
    # right one (0.2). Apart their APs are 1 and 0.5; pooled, the ranking is FP, TP, TP of
    # 2 truths: precision 2/3 at both recalls.
    pairs = [(edges(0.0, score=0.5), edges(0.0)),
             (MapVectors([], [], edges(20.0, score=0.9).road_edges + edges(10.0, score=0.2).road_edges),
              edges(10.0))]
    result = pooled_vector_ap(pairs)
    assert result["classes"]["road_edge"]["mean_ap"] == pytest.approx(2 / 3)
    assert result["classes"]["road_edge"]["truth"] == 2 and result["classes"]["road_edge"]["predicted"] == 3
    assert result["pairs"] == 2
    # The same as one map holding both pairs, far enough apart not to share a window.
    far = 1000.0
    one_map = (MapVectors([], [], [*pairs[0][0].road_edges,
                                   *(RoadEdge(e.points_m + [far, 0.0], e.score) for e in pairs[1][0].road_edges)]),
               MapVectors([], [], [*pairs[0][1].road_edges, *edges(10.0, x0=far).road_edges]))
    assert vector_ap(*one_map)["classes"]["road_edge"]["ap"] == result["classes"]["road_edge"]["ap"]


def test_a_prediction_never_matches_the_truth_of_another_pair():
    # Pair 0 predicts exactly where pair 1's truth lies (same window, same place), not
    # where its own truth is: a false positive, and both truths are missed.
    pairs = [(edges(0.0), edges(10.0)), (MapVectors(), edges(0.0))]
    result = pooled_vector_ap(pairs)["classes"]["road_edge"]
    assert result["mean_ap"] == 0.0 and result["truth"] == 2 and result["predicted"] == 1
    # Matched within one pair, the same prediction finds its truth.
    assert vector_ap(edges(0.0), edges(0.0))["classes"]["road_edge"]["mean_ap"] == 1.0


def test_only_the_classes_asked_for_are_scored():
    result = pooled_vector_ap([(hand_made_map(), hand_made_map())], classes=("road_edge",))
    assert set(result["classes"]) == {"road_edge"} and result["mean_ap"] == 1.0
    assert result["lane_attributes"]["color_accuracy"] is None        # no lane class scored
    with pytest.raises(ConfigError, match="lane_red"):
        pooled_vector_ap([], classes=("lane_red",))


def test_a_lane_matcher_scores_each_reading_as_the_metric_does():
    # A fit scores many readings of one map: the same lines with other styles, and some
    # lines replaced. The matcher keeps each line's pieces and distances; its sums must
    # equal the metric's own for every reading, whatever it saw before.
    from hdmap.vectorize.metric import LaneMatcher

    rng = np.random.default_rng(3)
    truth = hand_made_map()
    base = [LaneLine(np.column_stack([np.linspace(-5.0, 45.0, 9), y + rng.normal(0.0, 0.2, 9)]), color, "solid", s)
            for y, color, s in ((1.0, "white", 0.9), (4.4, "yellow", 0.8), (30.0, "white", 0.5))]
    readings = [base, [LaneLine(ln.points_m, ln.color, "dashed", ln.score) for ln in base],
                [base[0], LaneLine(base[1].points_m + [0.0, 0.3], "yellow", "double_solid", 0.8)], base]
    matcher = LaneMatcher(truth)
    for lines in readings:
        fresh = vector_ap(MapVectors(lines), truth, classes=("lane_white", "lane_yellow"))["lane_attributes"]
        assert matcher.sums(lines).as_dict() == fresh
    # The styles are each reading's own, not the first one's.
    assert matcher.sums(readings[0]).as_dict()["style_confusion_m"] == {"dashed": {"solid": 25.0},
                                                                        "double_solid": {"solid": 25.0}}
    assert matcher.sums(readings[1]).as_dict()["style_confusion_m"] == {"dashed": {"dashed": 25.0},
                                                                        "double_solid": {"dashed": 25.0}}
