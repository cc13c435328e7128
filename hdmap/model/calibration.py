"""Per-class logit offsets: where a network's probabilities are cut into masks.

The training loss weighs each class's positive cells by `pos_weight = sqrt((1 - f) / f)`
(`hdmap.model.losses`, f the class's frequency). Weighted BCE is minimised by
logit(p) = logit(q) + log(pos_weight), q the true frequency of the class in such a cell:
the network states every rare class too strongly, and its masks at the metric's threshold
0.5 cover far more than the class. The shipped cpu_hdmap weights (stage 7) marked 1.25
cells as vehicle for every true vehicle cell on the unseen seeds (857 053 false positives
against 684 232 true ones), and 1.6 crossing cells per true one.

An offset per class is subtracted from the network's final logits, folded into the bias of
its output head (`apply_offsets`), so that eager torch, the inference form and the
exported ONNX model all carry it at no cost. The offsets are a property of the weights,
fitted on validation logs (never those a figure is reported on) and stored with them
(`OFFSETS_KEY` in the checkpoint: `hdmap model calibrate`). The fit is a grid search per
class (`OFFSET_GRID`) for the largest IoU at threshold 0.5 pooled over the logs' frames.
The IoU-best cut of a calibrated probability lies below 0.5 (about IoU / (1 + IoU)), so
the fitted offset is smaller than log(pos_weight).

Two rules keep the fit from moving what it should not (`calibrated_classes`, `MIN_GAIN`):
- The painted classes (lane lines, crossings: `PAINT_PRIORS`) keep offset 0. They reach
  the user as vectors read from the fused map, and how their evidence adds up there is
  set by their fusion priors, chosen for the vector AP on the network's own outputs. An
  offset moves the fused paint in a way no prior undoes, because fusion clips p to
  [eps, 1 - eps] first: on 8 validation and tuning worlds, offsets for lane lines and
  crossings with priors shifted to match lowered the per-frame vector mAP from 0.590 to
  0.558.
- An offset must raise its class's IoU by at least `MIN_GAIN`; below that the IoU curve
  is flat (drivable: 0.9018 at 0, 0.9021 at -0.25), and moving the cut would move every
  road edge for nothing.

Per camera, an extra offset per class may follow (`CAMERA_OFFSETS_KEY`: `hdmap model
calibrate --per-camera`). The network has mostly seen front-camera views; the views of the
other ring cameras, resampled into its input camera, are biased differently (the shipped
weights understate vehicles and road on side and rear views). The extras are fitted with
the same search and rules (`MIN_GAIN`, painted classes 0) on each camera's views alone,
on a grid reaching as far below 0 as above (`CAMERA_OFFSET_GRID`), on top of the class
offsets, which stay as they are (a camera whose extra is 0 gives what it gave). They
cannot be folded into the head, which every camera shares: the predictor subtracts each
view's extras from its logits before the sigmoid, in the network's graph of either
backend (`view_offsets`, hdmap.backends).

Everything downstream reads the offset network: masks, the fused map (its priors are
relative to the network's output), vectors and pictures. Training (`--init`) starts from
the raw weights.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hdmap.errors import ConfigError
from hdmap.mapping.fusion import PAINT_PRIORS

OFFSETS_KEY = "logit_offsets"  # where a checkpoint keeps {class: offset}
CAMERA_OFFSETS_KEY = "camera_logit_offsets"  # {camera: {class: extra offset}}, after OFFSETS_KEY's
OFFSET_GRID = tuple(np.round(np.arange(-1.0, 3.001, 0.25), 2).tolist())
# A camera's extra goes either way: the ring tuning worlds' side and rear views of the
# shipped weights understate vehicles and road (best extras -0.5 to below -1; the front +0).
CAMERA_OFFSET_GRID = tuple(np.round(np.arange(-3.0, 3.001, 0.25), 2).tolist())
MIN_GAIN = 0.005  # IoU an offset must buy


def calibrated_classes(classes: tuple[str, ...]) -> tuple[str, ...]:
    """The classes among `classes` whose offsets are fitted: all but the painted ones."""
    return tuple(c for c in classes if c not in PAINT_PRIORS)


def offsets_of(payload: dict[str, Any], classes: tuple[str, ...], source: str) -> dict[str, float]:
    """The checkpoint's offsets ({} where it has none), checked against its `classes`.

    Raises:
        ConfigError: not a table of finite numbers for classes of the model, naming `source`.
    """
    data = payload.get(OFFSETS_KEY)
    return {} if data is None else _class_table(data, classes, f"{source}: {OFFSETS_KEY}")


def camera_offsets_of(payload: dict[str, Any], classes: tuple[str, ...], source: str) -> dict[str, dict[str, float]]:
    """The checkpoint's extra offsets per camera ({} where it has none), checked against its
    `classes`; any camera name is taken (a camera a log does not have is never used).

    Raises:
        ConfigError: not a table {camera: {class: offset}} of finite numbers for classes of
            the model, naming `source`.
    """
    data = payload.get(CAMERA_OFFSETS_KEY)
    if data is None:
        return {}
    where = f"{source}: {CAMERA_OFFSETS_KEY}"
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ConfigError(f"{where} is {type(data).__name__}; expected a table {{camera: {{class: offset}}}}")
    return {camera: _class_table(table, classes, f"{where}[{camera!r}]") for camera, table in data.items()}


def _class_table(data: Any, classes: tuple[str, ...], where: str) -> dict[str, float]:
    if not isinstance(data, dict):
        raise ConfigError(f"{where} is {type(data).__name__}; expected a table {{class: offset}}")
    unknown = sorted(set(data) - set(classes), key=str)
    if unknown:
        raise ConfigError(f"{where} for {unknown}: not classes of this model ({list(classes)})")
    bad = {c: v for c, v in data.items()
           if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v)}
    if bad:
        raise ConfigError(f"{where} {bad}: expected finite numbers")
    return {c: float(v) for c, v in data.items()}


def view_offsets(camera_offsets: dict[str, dict[str, float]], classes: tuple[str, ...],
                 cameras: Sequence[str]) -> np.ndarray | None:
    """(B, C) float32: the extra offset of each view's camera for each class, to subtract from
    its logits; None where no view has one (nothing to subtract)."""
    rows = [[camera_offsets.get(name, {}).get(c, 0.0) for c in classes] for name in cameras]
    if not any(v for row in rows for v in row):
        return None
    return np.asarray(rows, np.float32).reshape(len(rows), len(classes))


def apply_offsets(model: torch.nn.Module, offsets: dict[str, float]) -> None:
    """Subtract each class's offset from `model`'s final logits (its output heads' biases),
    in place."""
    if not offsets:
        return
    with torch.no_grad():
        for _, head, classes in model.decoder.heads():
            head.bias.sub_(torch.tensor([offsets.get(model.classes[k], 0.0) for k in classes], dtype=head.bias.dtype))


@dataclass
class OffsetSweep:
    """True and false positives and false negatives per class at every offset of `grid`,
    summed over frames: probabilities p cut at sigmoid(offset) are the masks the network
    would give with that offset subtracted."""

    classes: tuple[str, ...]
    grid: tuple[float, ...] = OFFSET_GRID

    def __post_init__(self) -> None:
        if list(self.grid) != sorted(set(self.grid)):
            raise ConfigError(f"offset grid {self.grid}: expected increasing values")
        self.cuts = (1.0 / (1.0 + np.exp(-np.asarray(self.grid, np.float64)))).astype(np.float32)
        self.counts = np.zeros((len(self.classes), len(self.grid), 3), np.int64)   # tp, fp, fn
        self.frames = 0

    def add(self, probabilities: np.ndarray, masks: np.ndarray, valid: np.ndarray) -> None:
        """One frame: (C, H, W) probabilities, (C, H, W) masks in {0, 1}, (H, W) bool valid."""
        k = len(self.grid)
        for c in range(len(self.classes)):
            p = probabilities[c][valid]
            truth = masks[c][valid] > 0.5
            # A cell is positive at the cuts below its probability: count cells by how many.
            above = np.searchsorted(self.cuts, p, side="right")
            pos = np.bincount(above[truth], minlength=k + 1)
            neg = np.bincount(above[~truth], minlength=k + 1)
            # Positive at offset j: cells with more than j cuts below them.
            tp = np.cumsum(pos[::-1])[::-1][1:]
            fp = np.cumsum(neg[::-1])[::-1][1:]
            self.counts[c, :, 0] += tp
            self.counts[c, :, 1] += fp
            self.counts[c, :, 2] += int(truth.sum()) - tp
        self.frames += 1

    def iou(self) -> np.ndarray:
        """(C, K) pooled IoU per class and offset (nan where a class never occurs)."""
        total = self.counts.sum(axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, self.counts[..., 0] / np.maximum(total, 1), np.nan)

    def best(self, min_gain: float = 0.0) -> dict[str, float]:
        """Per class, the offset of the largest IoU where it beats offset 0 (or the grid's
        smallest |offset|) by at least `min_gain`, else that one; ties (and classes that
        never occur) go to the smallest |offset|."""
        iou = np.nan_to_num(self.iou(), nan=-1.0)
        order = sorted(range(len(self.grid)), key=lambda j: (abs(self.grid[j]), self.grid[j]))
        out = {}
        for c, name in enumerate(self.classes):
            best = max(order, key=lambda j: iou[c, j])   # the first of equals: the smallest |offset|
            # No true cell (tp + fn, the same at every offset): an offset could only add false ones.
            never = self.counts[c, 0, 0] + self.counts[c, 0, 2] == 0
            if never or iou[c, best] < iou[c, order[0]] + min_gain:
                best = order[0]
            out[name] = float(self.grid[best])
        return out


def fit_offsets(frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], classes: tuple[str, ...],
                current: dict[str, float] | None = None, grid: tuple[float, ...] = OFFSET_GRID,
                min_gain: float = MIN_GAIN, only: tuple[str, ...] | None = None
                ) -> tuple[dict[str, float], dict[str, Any]]:
    """The offsets, added to `current` (those the predictions were made with), that give
    the best pooled IoU of `frames` ((probabilities, masks, valid) of a network's frames)
    for the `calibrated_classes` (with `only`, those of them it names); the others keep
    their current offset. `only` is for a network of which one part was retrained (a
    decoder branch, `TrainConfig.train_only`): the classes it did not touch keep the
    offsets they were shipped with.

    Returns:
        (offsets, report): the report has per class its IoU "before" (at the current
        offsets) and "after", the offset, whether it was "fitted", and "frames".

    Raises:
        ValueError: no frame was given.
        ConfigError: `only` names a class not in `classes`, or a painted one.
    """
    fitted = _fitted_classes(classes, only)
    sweep = OffsetSweep(classes, grid)
    for probabilities, masks, valid in frames:
        sweep.add(probabilities, masks, valid)
    if not sweep.frames:
        raise ValueError("no frames to fit the offsets on")
    return _fitted(sweep, fitted, current or {}, min_gain)


def fit_camera_offsets(views: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]], classes: tuple[str, ...],
                       current: dict[str, dict[str, float]] | None = None,
                       grid: tuple[float, ...] = CAMERA_OFFSET_GRID,
                       min_gain: float = MIN_GAIN, only: tuple[str, ...] | None = None
                       ) -> tuple[dict[str, dict[str, float]], dict[str, Any]]:
    """`fit_offsets` for each camera on its own views ((camera, probabilities, masks,
    valid)): per camera of `views`, its extra offsets added to `current[camera]` (those the
    predictions were made with, on top of the network's class offsets). The default grid
    reaches as far below 0 as above (`CAMERA_OFFSET_GRID`).

    Returns:
        ({camera: {class: offset}}, {"frames": views, "cameras": {camera: fit_offsets' report}}).

    Raises:
        ValueError: no view was given.
        ConfigError: `only` names a class not in `classes`, or a painted one.
    """
    fitted = _fitted_classes(classes, only)
    sweeps: dict[str, OffsetSweep] = {}
    for camera, probabilities, masks, valid in views:
        sweeps.setdefault(camera, OffsetSweep(classes, grid)).add(probabilities, masks, valid)
    if not sweeps:
        raise ValueError("no frames to fit the offsets on")
    current = current or {}
    offsets, report = {}, {"frames": sum(s.frames for s in sweeps.values()), "min_gain": min_gain, "cameras": {}}
    for camera, sweep in sweeps.items():
        offsets[camera], report["cameras"][camera] = _fitted(sweep, fitted, current.get(camera, {}), min_gain)
    return offsets, report


def _fitted_classes(classes: tuple[str, ...], only: tuple[str, ...] | None) -> tuple[str, ...]:
    fitted = calibrated_classes(classes)
    if only is None:
        return fitted
    unknown = [c for c in only if c not in classes]
    if unknown:
        raise ConfigError(f"classes to calibrate {unknown}: not classes of the network {list(classes)}")
    painted = [c for c in only if c not in fitted]
    if painted:
        raise ConfigError(f"classes to calibrate {painted}: painted classes keep offset 0 "
                          "(their fusion priors set how they add up)")
    return tuple(c for c in fitted if c in only)


def _fitted(sweep: OffsetSweep, fitted: tuple[str, ...], current: dict[str, float],
            min_gain: float) -> tuple[dict[str, float], dict[str, Any]]:
    grid = sweep.grid
    iou = sweep.iou()
    zero = grid.index(0.0) if 0.0 in grid else None
    best = sweep.best(min_gain)
    offsets, report = {}, {"frames": sweep.frames, "min_gain": min_gain, "classes": {}}
    for c, name in enumerate(sweep.classes):
        step = best[name] if name in fitted else 0.0
        offsets[name] = round(current.get(name, 0.0) + step, 4)
        after = iou[c, grid.index(step)] if step in grid else np.nan
        report["classes"][name] = {"offset": offsets[name], "fitted": name in fitted,
                                   "iou_before": None if zero is None else _finite(iou[c, zero]),
                                   "iou_after": _finite(after),
                                   "iou_by_offset": {str(g): _finite(v) for g, v in zip(grid, iou[c], strict=True)}}
    return offsets, report


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None
