"""Bootstrap intervals over logs: how far a figure pooled over a few logs could move
with another draw of logs like them, and whether one checkpoint beats another on them.

A handful of logs is a small sample of the drives it stands for. On three sets of
unseen simulated seeds of one kind (6 to 8 logs each, the shipped HD-map weights), the
pooled whole-map vector mAP was 0.59, 0.62 and 0.72 and the lane styles read right 89.2,
86.7 and 84.9 %: differences between two weights or two readings of that size, measured
on one such set, may be the sets and not the change.

Each figure is recomputed on `DRAWS` draws of the logs with replacement (the percentile
bootstrap), from parts of each log that add up over logs (`LogParts`): IoU from the true
positive, false positive and missed cells; vector AP from each log's predictions matched
within the log (`hdmap.vectorize.metric.PairMatches`: a match never crosses logs, so a draw
is scored without measuring a distance again); style accuracy from the matched and the
rightly read length. Two checkpoints on the same logs are compared on the same draws (the
paired bootstrap): the logs' own ease or difficulty, which moves both alike, drops out of
their difference. The draws are seeded: the same logs give the same intervals. A
bootstrap of n logs sees at most n distinct ones, so with few logs the intervals are too
narrow: read them as the least the figures could move, not the most.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hdmap.errors import ConfigError
from hdmap.vectorize.metric import PairMatches, class_mean_aps, mean_over_classes

DRAWS = 1000
LEVEL = 0.95
SEED = 0


@dataclass(frozen=True, eq=False)
class LogParts:
    """What one log adds to the figures pooled over logs.

    Attributes:
        log_id: the log.
        cells: per class, its (true positive, false positive, missed) cells.
        whole_map: per metric class, the matches of the log's fused map; None without a map.
        per_frame: per metric class, the matches of its scored frames, joined; None without a map.
        styles: (matched lane-line length read with the right style, matched length);
            None without lane layers or a map.
    """

    log_id: str
    cells: dict[str, tuple[int, int, int]]
    whole_map: dict[str, PairMatches] | None = None
    per_frame: dict[str, PairMatches] | None = None
    styles: tuple[float, float] | None = None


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


def figures(parts: Sequence[LogParts], rows: Sequence[int] | None = None) -> dict[str, float | None]:
    """The pooled figures of the logs at `rows` (all of them if None; a log drawn twice
    counts twice): "iou/<class>" per class, "whole_map_mean_ap" and "per_frame_mean_ap"
    (over each checkpoint's own metric classes), "whole_map_ap/<class>" and
    "per_frame_ap/<class>" per metric class, and "style_accuracy" (None where the logs give
    none: no cell of a class, no map, no truth of a class, no lane line matched)."""
    chosen = [parts[k] for k in (range(len(parts)) if rows is None else rows)]
    out: dict[str, float | None] = {}
    for name in chosen[0].cells if chosen else ():
        tp, fp, fn = np.sum([p.cells[name] for p in chosen], axis=0)
        out[f"iou/{name}"] = float(tp / (tp + fp + fn)) if tp + fp + fn else None
    for kind in ("whole_map", "per_frame"):
        mapped = [getattr(p, kind) for p in chosen if getattr(p, kind) is not None]
        per_class = class_mean_aps({cls: [m[cls] for m in mapped] for cls in (mapped[0] if mapped else ())})
        out[f"{kind}_mean_ap"] = mean_over_classes(per_class)
        out.update({f"{kind}_ap/{cls}": v for cls, v in per_class.items()})
    styles = [p.styles for p in chosen if p.styles is not None]
    right, matched = np.sum(styles, axis=0) if styles else (0.0, 0.0)
    out["style_accuracy"] = float(right / matched) if matched else None
    return out


def log_intervals(parts: Sequence[LogParts], draws: int = DRAWS, seed: int = SEED,
                  level: float = LEVEL) -> dict[str, list[float] | None] | None:
    """Per figure (`figures`), its interval over `draws` draws of the logs; None for fewer
    than 2 logs, whose draws are all the same."""
    if len(parts) < 2:
        return None
    drawn = [figures(parts, rows) for rows in log_draws(len(parts), draws, seed)]
    return {name: percentile_interval([d[name] for d in drawn], level) for name in drawn[0]}


def differences(parts: Sequence[LogParts], baseline: Sequence[LogParts], draws: int = DRAWS, seed: int = SEED,
                level: float = LEVEL) -> dict[str, dict[str, float | list[float] | None]]:
    """Per figure, `parts`' minus `baseline`'s on the same logs: {"value": the difference on
    all logs, "interval": its interval over the same draws of the logs for both (None for
    fewer than 2 logs)}; a figure either lacks is left out.

    Raises:
        ConfigError: the two were not measured on the same logs, in the same order.
    """
    if [p.log_id for p in parts] != [p.log_id for p in baseline]:
        raise ConfigError("a comparison needs both checkpoints measured on the same logs, in the same order; got "
                          f"{[p.log_id for p in parts]} and {[p.log_id for p in baseline]}")
    mine, theirs = figures(parts), figures(baseline)
    names = [n for n in mine if mine[n] is not None and theirs.get(n) is not None]
    drawn: dict[str, list[float | None]] = {n: [] for n in names}
    if len(parts) >= 2:
        for rows in log_draws(len(parts), draws, seed):
            a, b = figures(parts, rows), figures(baseline, rows)
            for n in names:
                drawn[n].append(a[n] - b[n] if a[n] is not None and b[n] is not None else None)
    return {n: {"value": mine[n] - theirs[n],
                "interval": percentile_interval(drawn[n], level) if len(parts) >= 2 else None} for n in names}
