"""Bootstrap intervals over logs: how far a figure pooled over a few logs could move
with another draw of logs like them.

A handful of logs is a small sample of the drives it stands for. On three sets of
unseen simulated seeds of one kind (6 to 8 logs each, the shipped HD-map weights), the
pooled whole-map vector mAP was 0.59, 0.62 and 0.72 and the lane styles read right 89.2,
86.7 and 84.9 %: differences between two weights or two readings of that size, measured
on one such set, may be the sets and not the change.

Each figure is recomputed on `DRAWS` draws of the logs with replacement (the percentile
bootstrap), from parts of each log that add up over logs: IoU from the true positive,
false positive and missed cells; vector AP from each log's predictions matched within the
log (`hdmap.vectorize.metric.PairMatches`: a match never crosses logs, so a draw is scored
without measuring a distance again); style accuracy from the matched and the rightly read
length. The draws are seeded: the same logs give the same interval. A bootstrap of n logs
sees at most n distinct ones, so with few logs the interval is too narrow: read it as the
least the figure could move, not the most.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from hdmap.vectorize.metric import THRESHOLDS_M, PairMatches, mean_ap

DRAWS = 1000
LEVEL = 0.95
SEED = 0


def log_draws(logs: int, draws: int = DRAWS, seed: int = SEED) -> np.ndarray:
    """(draws, logs) int: each row the logs of one draw, with replacement."""
    return np.random.default_rng(seed).integers(0, logs, size=(draws, logs))


def percentile_interval(values: Sequence[float | None], level: float = LEVEL) -> list[float] | None:
    """[low, high] holding the central `level` of `values` (the draws without a value
    left out; None if none has one)."""
    kept = np.asarray([v for v in values if v is not None], np.float64)
    if not len(kept):
        return None
    tail = (1.0 - level) / 2 * 100
    return [float(np.percentile(kept, tail)), float(np.percentile(kept, 100 - tail))]


def bootstrap(logs: int, statistic: Callable[[np.ndarray], float | None], draws: int = DRAWS,
              seed: int = SEED, level: float = LEVEL) -> list[float] | None:
    """The percentile interval of `statistic` (a figure of the logs at the given indices,
    repeats counted again) over `draws` draws of `logs` logs; None for fewer than 2 logs,
    whose draws are all the same."""
    if logs < 2:
        return None
    return percentile_interval([statistic(rows) for rows in log_draws(logs, draws, seed)], level)


def iou_interval(counts: np.ndarray, **options) -> list[float] | None:
    """Interval of the pooled IoU of one class from its (logs, 3) true positive, false
    positive and missed cell counts per log."""
    counts = np.asarray(counts, np.float64)

    def iou(rows: np.ndarray) -> float | None:
        tp, fp, fn = counts[rows].sum(axis=0)
        return float(tp / (tp + fp + fn)) if tp + fp + fn else None

    return bootstrap(len(counts), iou, **options)


def mean_ap_interval(matches: Sequence[dict[str, Sequence[PairMatches]]],
                     thresholds: tuple[float, ...] = THRESHOLDS_M, **options) -> list[float] | None:
    """Interval of the pooled vector mAP from each log's matches ({class: that log's
    `PairMatches`, one for its whole map or one per scored frame}); a draw pools the
    matches of the logs drawn."""
    classes = list(matches[0]) if matches else []
    # Each log's frames as one: a draw then joins a match per log and class, not per frame.
    logs = [{cls: PairMatches.joined(log[cls], len(thresholds)) for cls in classes} for log in matches]

    def pooled(rows: np.ndarray) -> float | None:
        return mean_ap({cls: [logs[k][cls] for k in rows] for cls in classes}, thresholds)

    return bootstrap(len(matches), pooled, **options)


def ratio_interval(parts: np.ndarray, **options) -> list[float] | None:
    """Interval of sum(numerators) / sum(denominators) from (logs, 2) parts per log (e.g.
    the rightly read and the matched length of lane lines)."""
    parts = np.asarray(parts, np.float64)

    def ratio(rows: np.ndarray) -> float | None:
        num, den = parts[rows].sum(axis=0)
        return float(num / den) if den else None

    return bootstrap(len(parts), ratio, **options)
