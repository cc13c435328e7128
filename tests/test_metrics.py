"""Segmentation metrics against counts done by hand."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.metrics import SegmentationMetrics, average_precision


def test_iou_counts_only_visible_cells():
    m = SegmentationMetrics(("a",))
    truth = np.zeros((1, 4, 4), bool)
    truth[0, :2, :2] = True                 # 4 cells
    prob = np.zeros((1, 4, 4))
    prob[0, :2, :3] = 0.9                   # 6 cells: 4 TP, 2 FP
    prob[0, 3, 3] = 0.9                     # an FP outside the visible area
    visible = np.ones((4, 4), bool)
    visible[3, 3] = False
    m.update(prob, truth, visible)
    s = m.summary()["classes"]["a"]
    assert (s["tp"], s["fp"], s["fn"]) == (4, 2, 0)
    assert s["iou"] == pytest.approx(4 / 6)
    assert s["paper_protocol"]["mean_precision"] == pytest.approx(4 / 6)


def test_paper_protocol_scores_frames_without_foreground_as_one():
    m = SegmentationMetrics(("a",))
    empty = np.zeros((1, 2, 2), bool)
    m.update(np.full((1, 2, 2), 0.9), empty, np.ones((2, 2), bool))   # FPs, but no foreground
    full = np.ones((1, 2, 2), bool)
    m.update(np.zeros((1, 2, 2)), full, np.ones((2, 2), bool))        # all missed
    s = m.summary()["classes"]["a"]
    assert s["paper_protocol"]["mean_iou"] == pytest.approx(0.5)
    assert s["paper_protocol"]["mean_precision"] == pytest.approx(0.5)
    assert s["iou"] == 0.0                   # dataset level: 0 TP, 4 FP, 4 FN


def test_average_precision():
    rng = np.random.default_rng(0)
    truth = rng.random(20000) < 0.2
    perfect = np.where(truth, 0.9, 0.1)
    pos = np.bincount((perfect[truth] * 1000).astype(int), minlength=1000)
    neg = np.bincount((perfect[~truth] * 1000).astype(int), minlength=1000)
    assert average_precision(pos, neg) == pytest.approx(1.0)
    noise = rng.random(20000)
    pos = np.bincount((noise[truth] * 1000).astype(int), minlength=1000)
    neg = np.bincount((noise[~truth] * 1000).astype(int), minlength=1000)
    assert average_precision(pos, neg) == pytest.approx(0.2, abs=0.02)   # chance = prevalence


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shapes differ"):
        SegmentationMetrics(("a", "b")).update(np.zeros((1, 2, 2)), np.zeros((2, 2, 2), bool), np.ones((2, 2), bool))


def test_merged_metrics_equal_one_accumulation_of_all_frames():
    rng = np.random.default_rng(3)
    frames = [(rng.random((2, 8, 8)), rng.random((2, 8, 8)) > 0.6, rng.random((8, 8)) > 0.2) for _ in range(5)]
    whole, first, second = (SegmentationMetrics(("a", "b")) for _ in range(3))
    for k, frame in enumerate(frames):
        whole.update(*frame)
        (first if k < 2 else second).update(*frame)
    first.merge(second)
    assert first.summary() == whole.summary()
    with pytest.raises(ValueError, match="cannot merge"):
        first.merge(SegmentationMetrics(("a",)))


def test_errors_are_split_by_the_side_of_the_ego_they_lie_on():
    """Columns 0-1 of a 4-wide grid are left of the ego, 2-3 right; a 5-wide grid's centre
    column is on neither side. Invisible cells count on no side."""
    m = SegmentationMetrics(("a",))
    truth = np.zeros((1, 3, 4), bool)
    truth[0, :, 0] = True                   # 3 cells far left
    truth[0, 0, 3] = True                   # 1 cell far right
    prob = np.zeros((1, 3, 4))
    prob[0, 0, 0] = 0.9                     # left: 1 TP, 2 FN
    prob[0, :, 1] = 0.9                     # left: 3 FP
    prob[0, 1:, 2] = 0.9                    # right: 2 FP; the right cell (0, 3) is missed
    visible = np.ones((3, 4), bool)
    visible[2, 1] = False                   # one left FP out of view
    m.update(prob, truth, visible)
    s = m.summary()["classes"]["a"]
    assert s["by_side"] == {"left": {"fp": 2, "fn": 2}, "right": {"fp": 2, "fn": 1}}
    assert s["fp"] == 4 and s["fn"] == 3    # the sides add up to the totals

    odd = SegmentationMetrics(("a",))
    odd.update(np.full((1, 1, 5), 0.9), np.zeros((1, 1, 5), bool), np.ones((1, 5), bool))
    other = SegmentationMetrics(("a",))
    other.update(np.full((1, 1, 5), 0.9), np.zeros((1, 1, 5), bool), np.ones((1, 5), bool))
    odd.merge(other)
    assert odd.summary()["classes"]["a"]["by_side"] == {"left": {"fp": 4, "fn": 0}, "right": {"fp": 4, "fn": 0}}


def test_the_score_histograms_count_each_visible_cell_once_in_its_bin():
    # Against the plain count: the probabilities of the visible positive (negative) cells,
    # binned; 1.0 falls in the last bin, and cells outside `visible` in none.
    from hdmap.metrics import BINS

    rng = np.random.default_rng(5)
    p = rng.random((2, 33, 40)).astype(np.float32)
    p[0, :3] = 1.0
    p[1, :2] = 0.0
    masks = rng.random((2, 33, 40)) > 0.6
    visible = rng.random((33, 40)) > 0.3
    m = SegmentationMetrics(("a", "b"))
    m.update(p, masks, visible)
    for k, name in enumerate(("a", "b")):
        bins = np.minimum((p[k][visible] * BINS).astype(int), BINS - 1)
        truth = masks[k][visible]
        np.testing.assert_array_equal(m._stats[name].positives, np.bincount(bins[truth], minlength=BINS))
        np.testing.assert_array_equal(m._stats[name].negatives, np.bincount(bins[~truth], minlength=BINS))
    assert m._stats["a"].positives[-1] + m._stats["a"].negatives[-1] >= np.count_nonzero(visible[:3])


def test_a_frame_whose_foreground_lies_outside_the_visible_cells_has_none():
    m = SegmentationMetrics(("a",))
    truth = np.zeros((1, 4, 4), bool)
    truth[0, 0, 0] = True
    visible = np.ones((4, 4), bool)
    visible[0, 0] = False
    m.update(np.zeros((1, 4, 4), np.float32), truth, visible)
    assert m._stats["a"].image_iou == [1.0] and m._stats["a"].image_precision == [1.0]


def test_a_batch_counted_by_torch_scores_as_its_frames_one_by_one():
    # Training on a GPU scores validation batches where they lie (`update_batch`); the
    # figures must be those of `update`, frame by frame: odd width (the centre column on
    # neither side), a class with no foreground, probabilities on the threshold and on
    # the histogram's edges, masks as 0/1 bytes.
    import json

    import torch

    rng = np.random.default_rng(5)
    probs = rng.random((3, 3, 9, 11), dtype=np.float32)
    probs[0, 0, :3] = [[0.5], [1.0], [0.0]]
    masks = (rng.random(probs.shape) < 0.4).astype(np.uint8)
    masks[:, 2] = 0
    visible = rng.random((3, 9, 11)) > 0.25
    by_frame, by_batch = SegmentationMetrics(("a", "b", "c")), SegmentationMetrics(("a", "b", "c"))
    for p, m, v in zip(probs, masks.astype(bool), visible, strict=True):
        by_frame.update(p, m, v)
    by_batch.update_batch(torch.from_numpy(probs[:2]), torch.from_numpy(masks[:2]), torch.from_numpy(visible[:2]))
    by_batch.update_batch(torch.from_numpy(probs[2:]), torch.from_numpy(masks[2:]), torch.from_numpy(visible[2:]))
    assert by_batch.frames == 3
    assert json.dumps(by_batch.summary(), sort_keys=True) == json.dumps(by_frame.summary(), sort_keys=True)
    assert by_frame.summary()["classes"]["a"]["by_side"] != {"left": {"fp": 0, "fn": 0}, "right": {"fp": 0, "fn": 0}}
    with pytest.raises(ValueError, match="shapes differ"):
        by_batch.update_batch(torch.from_numpy(probs), torch.from_numpy(masks), torch.from_numpy(visible[:1]))


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA GPU")
def test_a_batch_counted_on_the_gpu_scores_as_on_the_host():
    import json

    import torch

    rng = np.random.default_rng(6)
    probs = rng.random((4, 5, 256, 256), dtype=np.float32)
    masks = rng.random(probs.shape) < 0.3
    visible = rng.random((4, 256, 256)) > 0.3
    on_host, on_gpu = SegmentationMetrics(tuple("abcde")), SegmentationMetrics(tuple("abcde"))
    for p, m, v in zip(probs, masks, visible, strict=True):
        on_host.update(p, m, v)
    on_gpu.update_batch(*(torch.from_numpy(x).cuda() for x in (probs, masks, visible)))
    assert json.dumps(on_gpu.summary(), sort_keys=True) == json.dumps(on_host.summary(), sort_keys=True)
