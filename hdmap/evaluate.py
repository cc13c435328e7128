"""Evaluate a checkpoint on logs: metrics per class, the vector AP of the fused map and
of single frames, and side-by-side pictures."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from hdmap.config import to_dict
from hdmap.data import open_rig
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.errors import ConfigError, FormatError
from hdmap.intervals import DRAWS, LEVEL, LogParts, differences, log_intervals
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.mapping.paint import IMAGE_PAINT, PaintObserver, reads_image_paint
from hdmap.metrics import SegmentationMetrics
from hdmap.predict import Predictor
from hdmap.vectorize.evaluate import (
    BevFrame,
    VectorPair,
    frame_pairs,
    frames_scored,
    lane_graph_of,
    lane_graph_summary,
    map_elements,
    map_pair,
    metric_classes,
    observed_raster,
    sampled_frames,
    score_pairs,
)
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.metric import PairMatches, lane_attribute_sums, vector_matches
from hdmap.visualize import bev_to_rgb


@dataclass(frozen=True)
class _LogVectors:
    """What the vector AP keeps of one log: its map's pair, its frames' pairs, which frames."""

    log_id: str
    whole_map: VectorPair
    frames: list[VectorPair]
    frames_scored: dict[str, Any]


def side_by_side(image: np.ndarray, probabilities: np.ndarray, masks: np.ndarray, visible: np.ndarray,
                 classes: tuple[str, ...], height: int = 256) -> np.ndarray:
    """image | prediction | ground truth, each `height` tall, RGB uint8."""
    scale = height / image.shape[0]
    img = cv2.resize(image, (max(1, round(image.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
    pred = cv2.resize(bev_to_rgb(probabilities, classes, visible), (height, height), interpolation=cv2.INTER_NEAREST)
    gt = cv2.resize(bev_to_rgb(masks, classes, visible), (height, height), interpolation=cv2.INTER_NEAREST)
    gap = np.full((height, 4, 3), 255, np.uint8)
    return np.concatenate([img, gap, pred, gap, gt], axis=1)


def picture_name(log_id: str, frame_index: int, camera: str | None = None) -> str:
    """File name of the picture of one frame (of `camera`, when several are evaluated):
    prefixed, so it cannot be mistaken for (or overwrite) a file eval did not write."""
    return f"hdmap-eval_{log_id}_{camera + '_' if camera else ''}{frame_index:05d}.png"


def evaluate(logs: list[Path], predictor: Predictor, every: int = 1, pictures: int = 4,
             out: Path | None = None, cameras: str | None = None) -> dict[str, Any]:
    """The summary of `evaluate_with_parts`."""
    return evaluate_with_parts(logs, predictor, every, pictures, out, cameras)[0]


def compare(summary: dict[str, Any], parts: list[LogParts], baseline: dict[str, Any],
            baseline_parts: list[LogParts]) -> dict[str, Any]:
    """`summary` with `baseline`'s (another checkpoint on the same logs) under "baseline",
    and under "difference" each pooled figure's difference (`hdmap.intervals.differences`:
    the value on all logs and its paired bootstrap interval over them).

    Raises:
        ConfigError: the two were not measured on the same logs.
    """
    return {**summary, "baseline": baseline,
            "difference": {"level": LEVEL, "draws": DRAWS, "figures": differences(parts, baseline_parts)}}


def evaluate_with_parts(logs: list[Path], predictor: Predictor, every: int = 1, pictures: int = 4,
                        out: Path | None = None, cameras: str | None = None,
                        ) -> tuple[dict[str, Any], list[LogParts]]:
    """Metrics of `predictor` on the frames of `logs`; with `out`, writes `pictures`
    evenly spaced side-by-side PNGs per log there.

    The pictures are named `picture_name(log_id, frame_index[, camera])`: eval overwrites only its
    own pictures of an earlier run, never another file in `out`.

    Args:
        logs: log folders.
        predictor: the network to evaluate.
        every: use every n-th frame.
        pictures: pictures per log (0: none).
        out: folder for the pictures, created when the first one is written.
        cameras: the cameras of each log (`hdmap.data.rig`: front, ring or names; None: front).

    Returns:
        The metrics (`SegmentationMetrics.summary`, pooled over all frames) plus `per_camera`
        (each camera's pooled `iou` per class and `frames`), `weights`,
        `config`, `logs`, `per_log` (per log folder: `log_id`, `frames` and per class its
        `iou`, `tp`, `fp`, `fn`: the worst log is what pooling hides),
        `pictures` (the paths written), `pictures_dir` (absolute; None without pictures),
        `vector_ap` (`_vector_summary`; None where no log has a map, or the classes
        give no vector elements), `lane_graph` (per log folder with a map, the
        `lane_graph_summary` of its map's lane graph; None for classes without lane
        lines) and `intervals` (`_interval_summary`); and each log's `LogParts`, what a
        comparison with another checkpoint on the same logs needs (`compare`).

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
    fusion = FusionConfig()
    # The maps are fused as a build fuses them: with the paint the camera sees, where lane
    # lines are read (`hdmap.mapping.paint`).
    paint = PaintObserver(predictor.grid) if reads_image_paint(metrics.classes) else None
    map_classes = (*metrics.classes, IMAGE_PAINT) if paint is not None else metrics.classes
    vector_logs: dict[str, _LogVectors] = {}
    lane_graphs: dict[str, dict[str, Any]] = {}
    per_log: dict[str, dict[str, Any]] = {}
    per_camera: dict[str, SegmentationMetrics] = {}
    for path in logs:
        sequence = open_rig(path, cameras)
        several = len(sequence.cameras) > 1
        if sequence.vector_map is None and sequence.annotations is None:
            raise FormatError(f"{path}: evaluation needs a log with a map and/or annotations")
        n = sequence.count(every)
        chosen = set(np.linspace(0, n - 1, min(pictures, n)).round().astype(int).tolist()) if out else set()
        # The log's predictions fused as a build fuses them, and a few frames kept to be
        # scored alone, for the vector AP of the map and of the frames.
        fuser = (Fuser.new_map(map_classes, fusion, city=sequence.city)
                 if sequence.vector_map is not None and metric_classes(metrics.classes) else None)
        sampled = set(sampled_frames(sequence.reference.count(every), every)) if fuser is not None else set()
        kept: list[BevFrame] = []
        log_cameras: dict[str, SegmentationMetrics] = {}     # each frame scored once, under its camera
        labelled = labelled_frames(sequence, classes, predictor.grid, every=every, view=predictor.warp.camera)
        predictions = predictor.predict_with(labelled)
        for k, (frame, labels, prediction) in enumerate(tqdm(predictions, total=n, desc=f"evaluating {sequence.log_id}",
                                                             unit="frame", leave=False)):
            visible = labels.visible & prediction.visible
            camera_metrics = log_cameras.setdefault(frame.camera.name,
                                                    SegmentationMetrics(metrics.classes, metrics.threshold))
            camera_metrics.update(prediction.probabilities, labels.masks, visible)
            if fuser is not None:
                layers = (paint.appended(prediction.probabilities, frame.image, frame.camera,
                                         predictor.warp.camera(frame.camera))
                          if paint is not None else prediction.probabilities)
                fuser.add(layers, prediction.visible, prediction.city_SE3_cam, frame.timestamp_ns, frame.camera.name)
                if frame.camera.name == sequence.camera.name and frame.index in sampled:
                    kept.append(BevFrame(frame.index, layers.copy(), prediction.visible.copy(),
                                         prediction.city_SE3_cam, frame.timestamp_ns))
            if k in chosen:
                picture = side_by_side(frame.image, prediction.probabilities, labels.masks, visible,
                                       metrics.classes)
                out.mkdir(parents=True, exist_ok=True)
                target = out / picture_name(sequence.log_id, frame.index, frame.camera.name if several else None)
                tmp = target.with_name(f".{target.name}.partial.png")
                cv2.imwrite(str(tmp), picture[:, :, ::-1])
                os.replace(tmp, target)
                written.append(str(target))
        log_metrics = SegmentationMetrics(metrics.classes, metrics.threshold)
        for name, camera_metrics in log_cameras.items():
            log_metrics.merge(camera_metrics)
            per_camera.setdefault(name, SegmentationMetrics(metrics.classes, metrics.threshold)).merge(camera_metrics)
        metrics.merge(log_metrics)
        per_log[str(path)] = {"log_id": sequence.log_id, "frames": log_metrics.frames,
                              "classes": {name: {k: v[k] for k in ("iou", "tp", "fp", "fn")}
                                          for name, v in log_metrics.summary()["classes"].items()}}
        raster = observed_raster(fuser.map, fusion) if fuser is not None else None
        if raster is not None:
            truth = map_elements(sequence.vector_map)
            reading = predictor.lane_reading
            vectors = vectorize_raster(raster, reading)
            vector_logs[str(path)] = _LogVectors(sequence.log_id, map_pair(raster, truth, vectors),
                                                 frame_pairs(kept, map_classes, truth, fusion, reading),
                                                 frames_scored(kept))
            graph = lane_graph_of(raster, vectors, [sequence.trajectory.translations_m])
            if graph is not None:
                lane_graphs[str(path)] = {"log_id": sequence.log_id,
                                          **lane_graph_summary(raster, graph, sequence.vector_map)}
    summary = metrics.summary()
    summary["per_camera"] = {name: {"frames": m.frames,
                                    "iou": {c: v["iou"] for c, v in m.summary()["classes"].items()}}
                             for name, m in per_camera.items()}
    summary["weights"] = str(predictor.weights)
    summary["config"] = predictor.config.name
    summary["logs"] = [str(p) for p in logs]
    summary["per_log"] = per_log
    summary["pictures"] = written
    summary["pictures_dir"] = str(Path(out).resolve()) if written else None
    summary["vector_ap"] = (_vector_summary(vector_logs, metric_classes(metrics.classes), fusion) if vector_logs
                            else None)
    summary["lane_graph"] = lane_graphs or None
    parts = _log_parts(per_log, vector_logs, metric_classes(metrics.classes))
    summary["intervals"] = _interval_summary(parts)
    return summary, parts


def _log_parts(per_log: dict[str, dict[str, Any]], vector_logs: dict[str, _LogVectors],
               vector_classes: tuple[str, ...]) -> list[LogParts]:
    """Each log's `LogParts`, in the order of `per_log`."""
    lanes = tuple(c for c in vector_classes if c.startswith("lane_"))
    out = []
    for path, log in per_log.items():
        cells = {name: (c["tp"], c["fp"], c["fn"]) for name, c in log["classes"].items()}
        vectors = vector_logs.get(path)
        if vectors is None:
            out.append(LogParts(log["log_id"], cells))
            continue
        whole = vectors.whole_map
        frames = vector_matches([(f.predicted, f.truth) for f in vectors.frames], classes=vector_classes)
        styles = None
        if lanes:
            sums = lane_attribute_sums(whole.predicted, whole.truth, lanes)
            styles = (sums.style, sums.length)
        out.append(LogParts(log["log_id"], cells,
                            {c: m[0] for c, m in vector_matches([(whole.predicted, whole.truth)],
                                                                 classes=vector_classes).items()},
                            {c: PairMatches.joined(m) for c, m in frames.items()}, styles))
    return out


def _interval_summary(parts: list[LogParts]) -> dict[str, Any] | None:
    """Bootstrap intervals over the logs (`hdmap.intervals.log_intervals`) of the pooled
    IoU per class and, over the logs with a map, of the pooled whole-map and per-frame
    vector mAP and the lane style accuracy; None for a single log.

    Returns:
        {"level", "draws", "logs", "iou": {class: [low, high]}, "vector_logs",
        "whole_map_mean_ap", "per_frame_mean_ap", "style_accuracy"} (each [low, high], or
        None where the logs give no such figure: no map, no lane line matched).
    """
    intervals = log_intervals(parts)
    if intervals is None:
        return None
    return {"level": LEVEL, "draws": DRAWS, "logs": len(parts),
            "iou": {name[len("iou/"):]: v for name, v in intervals.items() if name.startswith("iou/")},
            "vector_logs": sum(p.whole_map is not None for p in parts),
            **{k: intervals[k] for k in ("whole_map_mean_ap", "per_frame_mean_ap", "style_accuracy")}}


def _vector_summary(logs: dict[str, _LogVectors], classes: tuple[str, ...], fusion: FusionConfig) -> dict[str, Any]:
    """The vector AP of each log's fused map and of its sampled frames, and over the logs.

    Args:
        logs: per log folder, its pairs.
        classes: the metric classes the predictions can produce.
        fusion: the fusion parameters of the maps.

    Returns:
        `logs`: per log folder {"log_id", "whole_map", "per_frame"} (`score_pairs`
        results; per_frame with `frames`); `mean_ap`: {"whole_map", "per_frame"}, the mean
        of the logs' mean AP (None where no log has one); `pooled`: {"whole_map",
        "per_frame"}, all logs' pairs scored together; `fusion`: the fusion parameters.
    """
    per_log = {}
    for path, log in logs.items():
        per_frame = score_pairs(log.frames, classes)
        per_frame["frames"] = log.frames_scored
        per_log[path] = {"log_id": log.log_id, "whole_map": score_pairs([log.whole_map], classes),
                         "per_frame": per_frame}
    means = {}
    for kind in ("whole_map", "per_frame"):
        values = [v[kind]["mean_ap"] for v in per_log.values() if v[kind]["mean_ap"] is not None]
        means[kind] = float(np.mean(values)) if values else None
    pooled = {"whole_map": score_pairs([log.whole_map for log in logs.values()], classes),
              "per_frame": score_pairs([p for log in logs.values() for p in log.frames], classes)}
    return {"logs": per_log, "mean_ap": means, "pooled": pooled, "fusion": to_dict(fusion)}
