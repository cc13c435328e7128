"""The lane-graph score (`hdmap.vectorize.metric.lane_graph_score`): centerlines within 1 m
and 30 degrees, successor links on matched lanes, TOP_ll."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from hdmap.vectorize.metric import LaneCurve, _curve, lane_graph_score, truth_lane_curves


def straight(lane_id, x0, x1, y=0.0, successors=()) -> LaneCurve:
    return _curve(lane_id, np.array([[x0, y], [x1, y]], float), successors)


TRUTH = [straight(1, 0, 30, successors=(2,)), straight(2, 30, 60, successors=(3,)), straight(3, 60, 90)]


def test_the_truth_scores_one():
    score = lane_graph_score(TRUTH, TRUTH)
    assert score["centerline"]["f1"] == 1.0 and score["matched_lanes"] == 3
    assert score["links"] == {"truth": 2, "recall": 1.0, "predicted": 2, "precision": 1.0}
    assert score["top_ll"] == 1.0


@pytest.mark.parametrize(("offset_m", "f1"), [(0.5, 1.0), (0.95, 1.0), (1.5, 0.0)])
def test_centerlines_count_within_a_metre(offset_m, f1):
    pred = [straight(k, c.points[0, 0], c.points[-1, 0], offset_m, c.successors) for k, c in
            zip((1, 2, 3), TRUTH, strict=True)]
    assert lane_graph_score(pred, TRUTH)["centerline"]["f1"] == pytest.approx(f1)


def test_a_lane_driven_the_wrong_way_is_not_found():
    pred = [_curve(1, np.array([[90.0, 0.0], [0.0, 0.0]]), ())]
    score = lane_graph_score(pred, TRUTH)
    assert score["centerline"]["precision"] == 0.0 and score["centerline"]["recall"] == 0.0


def test_links_within_one_lanelet_or_through_an_unmatched_one_are_found():
    one = [straight(7, 0, 90)]
    assert lane_graph_score(one, TRUTH)["links"]["recall"] == 1.0
    apart = [straight(7, 0, 30), straight(8, 30, 90)]
    score = lane_graph_score(apart, TRUTH)
    assert score["links"]["recall"] == 0.5 and score["links"]["predicted"] == 0
    # A lanelet with no truth lane of its own (off to the side) between two matched ones.
    via = [straight(7, 0, 30, successors=(9,)), _curve(9, np.array([[30.0, 0.0], [30.0, 20.0]]), (8,)),
           straight(8, 30, 90)]
    score = lane_graph_score(via, TRUTH)
    assert score["links"]["recall"] == 1.0 and score["links"]["precision"] == 1.0 and score["top_ll"] == 1.0


def test_a_long_truth_lane_is_matched_in_pieces():
    # A simulated lane runs the whole road (60 m), the graph cuts it at cross-sections.
    truth = [straight(1, 0, 60, successors=(2,)), straight(2, 60, 80)]
    pred = [straight(7, 0, 20, successors=(8,)), straight(8, 20, 40, successors=(9,)), straight(9, 40, 80)]
    score = lane_graph_score(pred, truth)
    assert score["matched_lanes"] == 2 and score["matched_pieces"] == 8
    assert score["links"] == {"truth": 1, "recall": 1.0, "predicted": 2, "precision": 1.0}
    # The link 1 -> 2 lost: the lanelet at the end of lane 1 leads nowhere.
    cut = [straight(7, 0, 20, successors=(8,)), straight(8, 20, 60), straight(9, 60, 80)]
    score = lane_graph_score(cut, truth)
    assert score["links"]["recall"] == 0.0 and score["links"]["precision"] == 1.0
    # A predicted link backwards along the lane is wrong.
    back = [straight(7, 0, 20), straight(8, 20, 40, successors=(7,)), straight(9, 40, 80)]
    assert lane_graph_score(back, truth)["links"]["precision"] == 0.0


def test_a_wrong_link_costs_precision_and_top_ll():
    pred = [straight(7, 0, 30, successors=(8,)), straight(8, 30, 60), straight(9, 60, 90, successors=(7,))]
    score = lane_graph_score(pred, TRUTH)
    assert score["links"]["recall"] == 0.5          # 1 -> 2 found, 2 -> 3 not
    assert score["links"]["precision"] == 0.5       # 3 -> 1 is wrong
    assert score["top_ll"] == pytest.approx((1.0 + 0.0 + 0.0) / 3)


def test_only_the_observed_region_counts():
    region = shapely.box(-1, -5, 45, 5)
    score = lane_graph_score([straight(7, 0, 45)], TRUTH, region)
    assert score["centerline"]["f1"] == 1.0 and score["truth_lanes"] == 2
    assert score["centerline"]["truth_m"] == pytest.approx(45.0, abs=0.5)


def test_the_logs_lanes_are_vehicle_and_bus_lanes(av2_vector_map):
    curves = truth_lane_curves(av2_vector_map)
    assert len(curves) == sum(s.lane_type == "VEHICLE" for s in av2_vector_map.lane_segments) == 163
    score = lane_graph_score(curves, curves)
    assert score["centerline"]["f1"] == 1.0 and score["links"]["recall"] == 1.0 and score["top_ll"] == 1.0


def test_hdmap_eval_prints_the_lane_graph_table(capsys):
    from hdmap.cli.evaluate import _echo_lane_graph

    score = lane_graph_score(TRUTH, TRUTH)
    _echo_lane_graph({"/logs/a": {"log_id": "sim-0042", "lanelets": 3, "score": score}})
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split() == ["log", "prec", "recall", "F1", "links", "l.prec", "TOP_ll", "lanes", "R.seen"]
    assert lines[2].split() == ["sim-0042", "1.000", "1.000", "1.000", "1.000", "1.000", "1.000", "3", "1.000"]


def test_a_map_without_lanes_scores_nothing_found():
    score = lane_graph_score([], TRUTH)
    assert score["centerline"]["recall"] == 0.0 and score["centerline"]["precision"] is None
    assert score["matched_lanes"] == 0


def test_junction_lanes_into_arms_never_observed_are_told_apart():
    # An entry lane (1, observed), a junction lane (2) turning into an arm (3) the camera
    # never saw, and a junction lane (4) straight on to an observed exit (5).
    entry = straight(1, 0, 30, successors=(2, 4))
    turn = _curve(2, np.array([[30.0, 0.0], [40.0, 0.0], [45.0, 20.0]]), (3,), junction=True)
    arm = _curve(3, np.array([[45.0, 20.0], [45.0, 60.0]]), ())
    on = _curve(4, np.array([[30.0, 0.0], [50.0, 0.0]]), (5,), junction=True)
    exit_ = straight(5, 50, 80)
    truth = [entry, turn, arm, on, exit_]
    region = shapely.box(-1, -5, 81, 12)     # the arm (y >= 20) lies outside, the turn half inside
    score = lane_graph_score([straight(7, 0, 80)], truth, region)["centerline"]
    inside_turn_m = shapely.intersection(shapely.LineString(turn.points), region).length
    assert score["unseen_arms_m"] == pytest.approx(inside_turn_m, abs=0.5)
    assert score["recall"] < 1.0 and score["recall_seen_arms"] == 1.0
    # Observed, the same arm is no excuse.
    whole = lane_graph_score([straight(7, 0, 80)], truth, shapely.box(-1, -5, 81, 61))["centerline"]
    assert whole["unseen_arms_m"] == 0.0 and whole["recall_seen_arms"] == whole["recall"] < 1.0


def _line(y0: float, x0: float, x1: float, color: str = "white", y1: float | None = None):
    from hdmap.vectorize.elements import LaneLine

    return LaneLine(np.array([[x0, y0], [x1, y0 if y1 is None else y1]]), color, "solid")


def test_lane_lines_count_where_they_lie_within_a_metre_of_the_paint():
    from hdmap.vectorize.elements import MapVectors
    from hdmap.vectorize.metric import lane_line_f1

    truth = MapVectors([_line(0.0, 0, 20), _line(10.0, 0, 20, "yellow")], [], [])
    # Half of the white line found (0.5 m off), its other half read 3 m off; the yellow one
    # found whole but read as white.
    predicted = MapVectors([_line(0.5, 0, 10), _line(3.0, 10, 20), _line(10.2, 0, 20)], [], [])
    score = lane_line_f1([(predicted, truth)])
    assert score["precision"] == pytest.approx(30 / 40, abs=0.02)
    assert score["recall"] == pytest.approx((30 + np.sqrt(1 - 0.5 ** 2)) / 40, abs=0.01)   # past the end too
    assert score["truth_m"] == pytest.approx(40.0, abs=0.6)
    assert score["by_color"]["white"]["precision"] == pytest.approx(10 / 40, abs=0.02)   # the "white" at y=10 is wrong
    assert score["by_color"]["yellow"]["recall"] == 0.0 and score["by_color"]["yellow"]["precision"] is None
    # Pooled pairs: a line is only ever found against its own pair's paint.
    far = MapVectors([_line(0.0, 100, 120)], [], [])
    pooled = lane_line_f1([(predicted, truth), (truth, far)])
    assert pooled["recall"] == pytest.approx((30 + np.sqrt(0.75)) / 60, abs=0.01)
    assert pooled["precision"] == pytest.approx(30 / 80, abs=0.02)
    assert lane_line_f1([(truth, truth)])["f1"] == 1.0
