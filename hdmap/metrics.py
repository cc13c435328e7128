"""BEV segmentation metrics on valid (visible) cells.

- Dataset-level IoU per class: TP/FP/FN summed over all frames, threshold 0.5 (the PON
  protocol).
- Average precision: area under the precision-recall curve of the probabilities, from
  1000-bin histograms of positive and negative cells.
- "Paper protocol" (the FTVP/PYVA/MonoLayout tables): the per-image mean of foreground
  IoU and of foreground precision; a frame without foreground in the ground truth scores 1
  on both, and a frame with foreground but no predicted cell scores precision 0.
- Errors by side: the false and missed cells left and right of the ego (the BEV's two
  halves of columns, `BevGrid`: column 0 is the far left), which pooled IoU cannot tell
  apart. A network that learned on which side road lies from right-hand traffic shows it
  here (stages 12 and 13, docs/training.md's configs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

BINS = 1000


@dataclass
class _ClassStats:
    tp: int = 0
    fp: int = 0
    fn: int = 0
    positives: np.ndarray = field(default_factory=lambda: np.zeros(BINS, dtype=np.int64))
    negatives: np.ndarray = field(default_factory=lambda: np.zeros(BINS, dtype=np.int64))
    image_iou: list[float] = field(default_factory=list)
    image_precision: list[float] = field(default_factory=list)
    side_fp: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=np.int64))  # (left, right)
    side_fn: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=np.int64))

    def add_frame(self, tp: int, fp: int, fn: int, side_fp: tuple[int, int], side_fn: tuple[int, int]) -> None:
        """One frame's visible counts: (left, right) for the sides; a frame without visible
        foreground scores 1 in the paper protocol."""
        self.tp, self.fp, self.fn = self.tp + tp, self.fp + fp, self.fn + fn
        self.side_fp += side_fp
        self.side_fn += side_fn
        if tp + fn == 0:
            self.image_iou.append(1.0)
            self.image_precision.append(1.0)
        else:
            self.image_iou.append(tp / (tp + fp + fn))
            self.image_precision.append(tp / (tp + fp) if tp + fp else 0.0)

    def add_histogram(self, counts: np.ndarray) -> None:
        """Counts of (bin, truth) cells, at index 2 * bin + truth (a last, dropped bin beyond)."""
        self.positives += counts[1:2 * BINS:2]
        self.negatives += counts[0:2 * BINS:2]


def average_precision(positives: np.ndarray, negatives: np.ndarray) -> float:
    """AP from score histograms (bin i holds scores in [i/B, (i+1)/B)): the
    precision-recall curve swept from the highest threshold down, integrated as the
    sum of precision times recall increments (as scikit-learn's average_precision_score)."""
    tp = np.cumsum(positives[::-1])
    fp = np.cumsum(negatives[::-1])
    total = tp[-1] if len(tp) else 0
    if total == 0:
        return float("nan")
    predicted = tp + fp
    precision = np.divide(tp, predicted, out=np.ones(len(tp)), where=predicted > 0)
    recall = tp / total
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


class SegmentationMetrics:
    """Accumulates frames; `summary()` gives the per-class and mean figures."""

    def __init__(self, classes: tuple[str, ...], threshold: float = 0.5):
        self.classes = classes
        self.threshold = threshold
        self.frames = 0
        self._stats = {c: _ClassStats() for c in classes}

    def update(self, probabilities: np.ndarray, masks: np.ndarray, visible: np.ndarray) -> None:
        """probabilities (C, H, W) float, masks (C, H, W) bool, visible (H, W) bool."""
        if probabilities.shape != masks.shape or probabilities.shape[0] != len(self.classes):
            raise ValueError(f"shapes differ: probabilities {probabilities.shape}, masks {masks.shape}, "
                             f"classes {self.classes}")
        self.frames += 1
        width = visible.shape[1]
        left, right = slice(0, width // 2), slice(width - width // 2, width)  # odd: the centre column on neither
        for name, p, m in zip(self.classes, probabilities, masks, strict=True):
            s = self._stats[name]
            pred, m = p >= self.threshold, m.astype(bool)
            false, missed = pred & ~m & visible, ~pred & m & visible
            s.add_frame(int(np.count_nonzero(pred & m & visible)), int(np.count_nonzero(false)),
                        int(np.count_nonzero(missed)),
                        (np.count_nonzero(false[:, left]), np.count_nonzero(false[:, right])),
                        (np.count_nonzero(missed[:, left]), np.count_nonzero(missed[:, right])))
            # One histogram of (bin, truth) over all cells, those outside `visible` in a last
            # bin that is dropped: gathering the visible cells first took 4x as long.
            index = np.clip((p * BINS).astype(np.int64), 0, BINS - 1) * 2 + m
            index[~visible] = 2 * BINS
            s.add_histogram(np.bincount(index.ravel(), minlength=2 * BINS + 1))

    def update_batch(self, probabilities: torch.Tensor, masks: torch.Tensor, visible: torch.Tensor) -> None:
        """`update` with each frame of a batch, counted where the tensors lie: on a
        training run's GPU only the counts come to the host, one small copy a batch.

        Args:
            probabilities: (B, C, H, W) float.
            masks: (B, C, H, W) bool, or 0/1 of any dtype.
            visible: (B, H, W) bool, or 0/1.
        """
        if probabilities.shape != masks.shape or probabilities.shape[1] != len(self.classes) \
                or visible.shape != probabilities.shape[:1] + probabilities.shape[2:]:
            raise ValueError(f"shapes differ: probabilities {tuple(probabilities.shape)}, masks "
                             f"{tuple(masks.shape)}, visible {tuple(visible.shape)}, classes {self.classes}")
        frames, classes, _, width = probabilities.shape
        half = width // 2   # odd: the centre column on neither side, as in `update`
        truth, seen = masks.bool(), visible.bool()[:, None]
        pred = probabilities >= self.threshold
        hit, false, missed = pred & truth & seen, pred & ~truth & seen, ~pred & truth & seen

        def cells(x: torch.Tensor) -> torch.Tensor:
            return x.sum(dim=(2, 3))

        counts = torch.stack([cells(hit), cells(false), cells(missed), cells(false[..., :half]),
                              cells(false[..., width - half:]), cells(missed[..., :half]),
                              cells(missed[..., width - half:])], dim=-1)        # (B, C, 7)
        # The histograms of all frames of a class at once, each class in a block of its own
        # (the cells outside `visible` in the block's last bin, dropped).
        block = 2 * BINS + 1
        index = (probabilities * BINS).long().clamp(0, BINS - 1) * 2 + truth.long()
        index = torch.where(seen, index, 2 * BINS)
        index = index + torch.arange(classes, device=index.device).view(1, classes, 1, 1) * block
        hist = torch.bincount(index.flatten(), minlength=classes * block).view(classes, block)
        counts, hist = counts.cpu().numpy(), hist.cpu().numpy()
        self.frames += frames
        for c, name in enumerate(self.classes):
            s = self._stats[name]
            s.add_histogram(hist[c])
            for tp, fp, fn, fp_left, fp_right, fn_left, fn_right in counts[:, c].tolist():
                s.add_frame(tp, fp, fn, (fp_left, fp_right), (fn_left, fn_right))

    def merge(self, other: SegmentationMetrics) -> None:
        """Add the frames `other` accumulated (same classes and threshold), as if they had
        been updated here in order."""
        if other.classes != self.classes or other.threshold != self.threshold:
            raise ValueError(f"cannot merge metrics of {other.classes} at {other.threshold} into "
                             f"{self.classes} at {self.threshold}")
        self.frames += other.frames
        for name, s in self._stats.items():
            o = other._stats[name]
            s.tp, s.fp, s.fn = s.tp + o.tp, s.fp + o.fp, s.fn + o.fn
            s.positives += o.positives
            s.negatives += o.negatives
            s.image_iou.extend(o.image_iou)
            s.image_precision.extend(o.image_precision)
            s.side_fp += o.side_fp
            s.side_fn += o.side_fn

    def summary(self) -> dict:
        per_class = {}
        for name, s in self._stats.items():
            union = s.tp + s.fp + s.fn
            per_class[name] = {
                "iou": s.tp / union if union else float("nan"),
                "ap": average_precision(s.positives, s.negatives),
                "paper_protocol": {"mean_iou": float(np.mean(s.image_iou)) if s.image_iou else float("nan"),
                                   "mean_precision": (float(np.mean(s.image_precision))
                                                      if s.image_precision else float("nan"))},
                "tp": s.tp, "fp": s.fp, "fn": s.fn,
                "by_side": {side: {"fp": int(s.side_fp[k]), "fn": int(s.side_fn[k])}
                            for k, side in enumerate(("left", "right"))},
            }
        def mean(key, sub=None):
            vals = [(v[key] if sub is None else v[key][sub]) for v in per_class.values()]
            return float(np.nanmean(vals)) if vals and not np.all(np.isnan(vals)) else float("nan")
        return {"frames": self.frames, "threshold": self.threshold, "classes": per_class,
                "mean": {"iou": mean("iou"), "ap": mean("ap"),
                         "paper_protocol": {"mean_iou": mean("paper_protocol", "mean_iou"),
                                            "mean_precision": mean("paper_protocol", "mean_precision")}}}
