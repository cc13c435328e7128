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
from hdmap.errors import FormatError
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


def evaluate(logs: list[Path], predictor: Predictor, every: int = 1, pictures: int = 4,
             out: Path | None = None) -> dict[str, Any]:
    """Metrics of `predictor` on the frames of `logs`; with `out`, writes `pictures`
    evenly spaced side-by-side PNGs per log there."""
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
                target = out / f"{sequence.log_id}_{frame.index:05d}.png"
                tmp = target.with_name(f".{target.name}.partial.png")
                cv2.imwrite(str(tmp), picture[:, :, ::-1])
                os.replace(tmp, target)
                written.append(str(target))
    summary = metrics.summary()
    summary["weights"] = str(predictor.weights)
    summary["config"] = predictor.config.name
    summary["logs"] = [str(p) for p in logs]
    summary["pictures"] = written
    return summary
