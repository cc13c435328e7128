"""Evaluate a checkpoint on logs: metrics per class and side-by-side pictures."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.errors import ConfigError, FormatError
from hdmap.metrics import SegmentationMetrics
from hdmap.predict import Predictor
from hdmap.visualize import bev_to_rgb


def side_by_side(image: np.ndarray, probabilities: np.ndarray, masks: np.ndarray, visible: np.ndarray,
                 classes: tuple[str, ...], height: int = 256) -> np.ndarray:
    """image | prediction | ground truth, each `height` tall, RGB uint8."""
    scale = height / image.shape[0]
    img = cv2.resize(image, (max(1, round(image.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
    pred = cv2.resize(bev_to_rgb(probabilities, classes, visible), (height, height), interpolation=cv2.INTER_NEAREST)
    gt = cv2.resize(bev_to_rgb(masks, classes, visible), (height, height), interpolation=cv2.INTER_NEAREST)
    gap = np.full((height, 4, 3), 255, np.uint8)
    return np.concatenate([img, gap, pred, gap, gt], axis=1)


def picture_name(log_id: str, frame_index: int) -> str:
    """File name of the picture of one frame: prefixed, so it cannot be mistaken for (or
    overwrite) a file eval did not write."""
    return f"hdmap-eval_{log_id}_{frame_index:05d}.png"


def evaluate(logs: list[Path], predictor: Predictor, every: int = 1, pictures: int = 4,
             out: Path | None = None) -> dict[str, Any]:
    """Metrics of `predictor` on the frames of `logs`; with `out`, writes `pictures`
    evenly spaced side-by-side PNGs per log there.

    The pictures are named `picture_name(log_id, frame_index)`: eval overwrites only its
    own pictures of an earlier run, never another file in `out`.

    Args:
        logs: log folders.
        predictor: the network to evaluate.
        every: use every n-th frame.
        pictures: pictures per log (0: none).
        out: folder for the pictures, created when the first one is written.

    Returns:
        The metrics (`SegmentationMetrics.summary`) plus `weights`, `config`, `logs`,
        `pictures` (the paths written) and `pictures_dir` (absolute; None without pictures).

    Raises:
        ConfigError: `out` exists and is not a folder, or `pictures` is negative.
        FormatError: a log has neither a map nor annotations.
    """
    if pictures < 0:
        raise ConfigError(f"pictures per log: {pictures}; expected 0 or more")
    if out is not None and out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder; the pictures need a folder (--out)")
    classes = class_set(predictor.config.classes)
    metrics = SegmentationMetrics(tuple(c.name for c in classes))
    written: list[str] = []
    for path in logs:
        sequence = open_sequence(path)
        if sequence.vector_map is None and sequence.annotations is None:
            raise FormatError(f"{path}: evaluation needs a log with a map and/or annotations")
        n = sequence.count(every)
        chosen = set(np.linspace(0, n - 1, min(pictures, n)).round().astype(int).tolist()) if out else set()
        labelled = labelled_frames(sequence, classes, predictor.grid, every=every)
        predictions = predictor.predict_with(labelled)
        for k, (frame, labels, prediction) in enumerate(tqdm(predictions, total=n, desc=f"evaluating {sequence.log_id}",
                                                             unit="frame", leave=False)):
            visible = labels.visible & prediction.visible
            metrics.update(prediction.probabilities, labels.masks, visible)
            if k in chosen:
                picture = side_by_side(frame.image, prediction.probabilities, labels.masks, visible,
                                       metrics.classes)
                out.mkdir(parents=True, exist_ok=True)
                target = out / picture_name(sequence.log_id, frame.index)
                tmp = target.with_name(f".{target.name}.partial.png")
                cv2.imwrite(str(tmp), picture[:, :, ::-1])
                os.replace(tmp, target)
                written.append(str(target))
    summary = metrics.summary()
    summary["weights"] = str(predictor.weights)
    summary["config"] = predictor.config.name
    summary["logs"] = [str(p) for p in logs]
    summary["pictures"] = written
    summary["pictures_dir"] = str(Path(out).resolve()) if written else None
    return summary
