"""`build sequence`: one log -> fused map -> exports. The product's main job.

Outputs are staged in a hidden sibling folder and renamed into place at the end, so a
failed or interrupted build never leaves a half-written output folder; `hdmap.outputs`
says what may be replaced and how.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rasterio import features
from tqdm import tqdm

from hdmap.config import from_dict, to_dict
from hdmap.data import open_rig
from hdmap.data.groundtruth import DRIVABLE, GroundTruthRasterizer, class_set, labelled_frames, same_camera
from hdmap.data.records import CameraFrame, VectorMap
from hdmap.data.rig import parse_selection
from hdmap.devices import DEVICES, select_device
from hdmap.errors import ConfigError, FormatError, HdmapError
from hdmap.export import DEFAULT_FORMATS, FORMATS
from hdmap.export.files import RASTER_ONLY_FORMATS, export_raster, needs_vectors
from hdmap.export.raster import MapRaster
from hdmap.export.rerun import LiveOptions, RerunRecorder
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import DYNAMIC_CLASSES, Fuser, FusionConfig
from hdmap.mapping.paint import IMAGE_PAINT, PaintObserver, reads_image_paint
from hdmap.mapping.tiles import TiledMap
from hdmap.outputs import OutputFolder
from hdmap.pipeline import Worker, batched_groups, ordered_map, prefetch
from hdmap.shipped import MAP_WEIGHTS, resolve_weights

log = logging.getLogger(__name__)

STATE_DIR = "map_state"
DRIVES_KEY = "drives"   # a state's map.json: {log id: the ego's (N, 2) positions}, for the lane graph of a merge
# Frames queued between reader, network and writer. Queues of 4 moments instead (28 ring
# views) took the waits for input and for the writer out of the ring's loop but made the
# builds slower (0.81x, 4 interleaved rounds, docs/performance.md).
PIPELINE_DEPTH = 4
CUDA_BATCH = 8  # frames per network call on a GPU, where batches pay (on 2 CPU cores they do not)


@dataclass(frozen=True)
class BuildOptions:
    """Attributes:
        weights: checkpoint (None: the shipped HD-map weights, `hdmap.shipped.MAP_WEIGHTS`);
            unused for groundtruth.
        cameras: the cameras to map: "front", "ring" or "NAME[,NAME...]" (`hdmap.data.rig`;
            None: front).
        every: fuse every n-th frame.
        bev_source: "model" (FTVP predictions) or "groundtruth" (BEVs from map + cuboids).
        formats: subset of FORMATS.
        origin: (lat, lon) of the city origin, overriding the log's city.
        fusion: fusion parameters.
        batch_size: frames per network call (None: 1 on the CPU, CUDA_BATCH on CUDA).
        threads: threads of the network and image resampling (None: hdmap.threads' default).
        backend: network backend, "auto", "torch" or "onnx" (hdmap.backends).
        device: "auto", "cpu" or "cuda" (hdmap.devices) for the network.
        streams: batches in the network at once (None: one per thread where the backend
            gains from it, ONNX Runtime on the CPU; `hdmap.predict.Predictor`).
        classes: class set of ground-truth BEVs (`hdmap.data.groundtruth.CLASS_SETS`; None:
            "default"). Only for bev_source "groundtruth": a network's classes are its own.
        image_paint: beside a network with lane lines, also fuse the paint seen in the
            images (`hdmap.mapping.paint`), which the lane-line reading uses.
        live: stream the build to Rerun while it runs (`hdmap.export.rerun.LiveOptions`),
            beside `map.rrd` when "rrd" is among the formats.
    """

    weights: Path | None = None
    cameras: str | None = None
    every: int = 1
    bev_source: str = "model"
    formats: tuple[str, ...] = DEFAULT_FORMATS
    origin: tuple[float, float] | None = None
    fusion: FusionConfig = field(default_factory=FusionConfig)
    batch_size: int | None = None
    threads: int | None = None
    backend: str = "auto"
    device: str = "cpu"
    streams: int | None = None
    classes: str | None = None
    image_paint: bool = True
    live: LiveOptions | None = None

    @property
    def groundtruth_classes(self) -> str:
        return self.classes or "default"

    def __post_init__(self) -> None:
        # Checked here, before any work: a bad option found after all frames wastes the run.
        if not isinstance(self.every, int) or self.every < 1:
            raise ConfigError(f"--every {self.every}: expected a whole number of frames >= 1")
        if self.batch_size is not None and (not isinstance(self.batch_size, int) or self.batch_size < 1):
            raise ConfigError(f"--batch-size {self.batch_size}: expected a whole number of frames >= 1")
        if self.device not in DEVICES:
            raise ConfigError(f"--device {self.device!r}: expected one of {DEVICES}")
        if self.streams is not None and (isinstance(self.streams, bool) or not isinstance(self.streams, int)
                                         or self.streams < 1):
            raise ConfigError(f"streams {self.streams!r}: expected a whole number of batches >= 1")
        if self.bev_source not in ("model", "groundtruth"):
            raise ConfigError(f"bev source {self.bev_source!r}; expected 'model' or 'groundtruth'")
        parse_selection(self.cameras)  # a malformed selection fails before any work
        if self.classes is not None:
            if self.bev_source != "groundtruth":
                raise ConfigError(f"--classes {self.classes}: only for --bev-source groundtruth; a network's "
                                  "classes come from its weights")
            class_set(self.classes)  # raises for an unknown set, naming the known ones
        unknown = [f for f in self.formats if f not in FORMATS]
        if unknown or not self.formats:
            raise ConfigError(f"formats {unknown or list(self.formats)}: expected a non-empty subset of {FORMATS}")


def georeference_for(city: str, origin: tuple[float, float] | None) -> GeoReference | None:
    if origin is not None:
        return GeoReference.from_origin(*origin)
    return GeoReference.for_city(city)


def georef_dict(georef: GeoReference | None) -> dict[str, Any] | None:
    if georef is None:
        return None
    return {"origin_lat_deg": georef.origin_lat_deg, "origin_lon_deg": georef.origin_lon_deg,
            "utm_zone": georef.utm_zone, "epsg": georef.epsg}


def georef_from_dict(data: dict[str, Any] | None) -> GeoReference | None:
    if not data:
        return None
    return GeoReference(data["origin_lat_deg"], data["origin_lon_deg"], data["utm_zone"])


def drivable_accuracy(raster: MapRaster, vector_map: VectorMap) -> dict[str, float | int | None]:
    """IoU of the fused drivable layer against the map's drivable areas rasterised on the
    raster's grid (cell centres inside), on observed cells.

    Args:
        raster: the exported map.
        vector_map: the log's map.

    Returns:
        `drivable_iou` (None where no observed cell is drivable in either: an IoU of
        nothing is undefined, neither 0 nor 1), `observed_cells`, and the `tp`, `fp`,
        `fn` cell counts.
    """
    shapes = [({"type": "Polygon", "coordinates": [area[:, :2].tolist()]}, 1)
              for area in vector_map.drivable_areas if len(area) >= 3]
    truth = features.rasterize(shapes, out_shape=raster.shape, transform=raster.city_transform(), fill=0,
                               dtype="uint8").astype(bool) if shapes else np.zeros(raster.shape, bool)
    pred = raster.mask(DRIVABLE)
    obs = raster.observed
    tp = int(np.count_nonzero(pred & truth & obs))
    fp = int(np.count_nonzero(pred & ~truth & obs))
    fn = int(np.count_nonzero(~pred & truth & obs))
    union = tp + fp + fn
    return {"drivable_iou": tp / union if union else None, "observed_cells": int(obs.sum()),
            "tp": tp, "fp": fp, "fn": fn}


def _frame_iou(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> float | None:
    p, t = pred[valid], truth[valid]
    union = np.count_nonzero(p | t)
    return None if union == 0 else np.count_nonzero(p & t) / union


def expected_output_bytes(sequence, classes: tuple[str, ...], options: BuildOptions) -> int:
    """A rough lower estimate of what a build of `sequence` writes: the map state (tiles
    along the path; a 40 m view touches about three 40 m tiles across), the raster exports
    beside it, and in the recording one JPEG and one BEV a frame. Used to refuse a build
    that cannot fit before it starts; a disk that fills anyway still ends in OutputError."""
    fusion = options.fusion
    tile_m = fusion.tile_px * fusion.resolution_m
    t = sequence.timestamps_ns
    path_m = sequence.trajectory.path_length_m(int(t[0]), int(t[-1])) if len(t) > 1 else 0.0
    tiles = 3 * (path_m / tile_m + 1)
    dynamic = sum(c in DYNAMIC_CLASSES for c in classes)
    tile_bytes = fusion.tile_px ** 2 * (4 * (len(classes) + 1 + dynamic) + 4 + 8 + 4 * dynamic)
    total = 2 * tiles * tile_bytes
    if "rrd" in options.formats:
        sizes = [p.stat().st_size for p in sequence.image_paths[:5] if p.is_file()]
        grid = BevGrid()
        per_frame = (float(np.mean(sizes)) if sizes else 0.0) + grid.rows * grid.cols
        total += sequence.count(options.every) * per_frame
    return int(total)


def build_sequence(log_dir: Path, out: Path, options: BuildOptions, progress: bool = True) -> dict[str, Any]:
    """Build the map of one log into `out` and return the summary (also in summary.json)."""
    started = time.perf_counter()
    output = OutputFolder(out, [log_dir, *([options.weights] if options.weights else [])], "build")
    output.check()
    sequence = open_rig(log_dir, options.cameras)
    georef = georeference_for(sequence.city, options.origin)
    vector_map = sequence.vector_map
    grid = BevGrid()
    predictor = None
    from hdmap.vectorize.evaluate import (
        frame_vector_ap,
        lane_graph_of,
        lane_graph_summary,
        map_vector_ap,
        metric_classes,
    )
    from hdmap.vectorize.extract import vectorize_raster
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, LaneReading
    from hdmap.vectorize.truth import map_elements

    # The log map's elements (the whole-map and the per-frame vector AP's truth) are built on
    # a thread beside the network's loading, which leaves the other core idle; used only if
    # the classes, known once the network is loaded, have metric classes.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="hdmap-setup") as setup:
        elements = setup.submit(map_elements, vector_map) if vector_map is not None else None
        if options.bev_source == "groundtruth":
            if vector_map is None and sequence.annotations is None:
                raise FormatError(f"{log_dir}: --bev-source groundtruth needs a log with a map or annotations")
            classes = tuple(c.name for c in class_set(options.groundtruth_classes))
        else:
            from hdmap.predict import Predictor

            device = select_device(options.device)
            batch_size = options.batch_size or (CUDA_BATCH if device.type == "cuda" else 1)
            predictor = Predictor(options.weights or resolve_weights(MAP_WEIGHTS), batch_size=batch_size,
                                  threads=options.threads, backend=options.backend, device=options.device,
                                  streams=options.streams)
            classes = predictor.classes
        truth = elements.result() if elements is not None and metric_classes(classes) else None
    # The paint the camera sees, beside the network's layers, where lane lines are read.
    paint = (PaintObserver(grid) if predictor is not None and options.image_paint and reads_image_paint(classes)
             else None)
    if paint is not None:
        classes = (*classes, IMAGE_PAINT)
    fuser = Fuser.new_map(classes, options.fusion, city=sequence.city)
    fuser.map.logs.append(sequence.log_id)
    reading = predictor.lane_reading if predictor is not None else LaneReading()  # how lane paint is read

    out = Path(out)
    recorder = None
    with output, ThreadPoolExecutor(max_workers=3, thread_name_prefix="hdmap-export") as pool:
        tmp = output.staging
        try:
            output.require_space(expected_output_bytes(sequence, classes, options))
            if "rrd" in options.formats or options.live is not None:
                recorder = RerunRecorder(tmp / "map.rrd" if "rrd" in options.formats else None, classes, georef,
                                         sequence.log_id, live=options.live, fuser=fuser)
            summary, kept = _run(sequence, predictor, fuser, recorder, grid, vector_map, truth, options, progress,
                                 classes, paint)
            if fuser.frames == 0:
                raise FormatError(f"{log_dir}: no frame could be used ({len(sequence.skipped)} skipped: "
                                  f"{sequence.skipped[0].reason if sequence.skipped else 'none read'})")
            # Scoring and the writers that need no vector elements run on the pool, beside the
            # extraction of those elements (GEOS, GDAL, OpenCV and numpy release the GIL).
            per_frame_ap = pool.submit(_timed_call, frame_vector_ap, kept, classes, vector_map, options.fusion,
                                       truth, reading) if kept else None
            t0 = time.perf_counter()
            extra = {"georeference": georef_dict(georef), "fusion": to_dict(options.fusion),
                     LINE_SETTINGS_KEY: to_dict(reading),
                     DRIVES_KEY: _drives_dict({sequence.log_id: sequence.trajectory.translations_m})}
            fuser.map.save(tmp / STATE_DIR, extra=extra)
            raster = MapRaster.from_map(fuser.map, options.fusion)
            early = tuple(f for f in options.formats if f in RASTER_ONLY_FORMATS)
            early_written = pool.submit(export_raster, raster, tmp, early, georef) if early else None
            # Extracted once: for the exports, the recording and the vector AP.
            vectors = (vectorize_raster(raster, reading) if truth is not None or needs_vectors(raster, options.formats)
                       else None)
            whole_ap = pool.submit(map_vector_ap, raster, vector_map, vectors, truth) if truth is not None else None
            graph = lane_graph_of(raster, vectors, [sequence.trajectory.translations_m])
            written = export_raster(raster, tmp, tuple(f for f in options.formats if f not in early), georef, vectors,
                                    {sequence.log_id: sequence.trajectory.translations_m}, sequence.log_id, graph)
            if early_written is not None:
                written.update(early_written.result())
            if recorder is not None:
                recorder.close(raster, vectors=vectors)
                recorder = None
                if "rrd" in options.formats:
                    written["rrd"] = "map.rrd"
            written = {f: written[f] for f in FORMATS if f in written}
            summary["timings_s"]["export"] = time.perf_counter() - t0
            summary.update(_map_summary(raster, fuser.map))
            if vector_map is not None and DRIVABLE in classes:
                summary["accuracy"] = drivable_accuracy(raster, vector_map)
            if whole_ap is not None:
                summary["vector_ap"] = whole_ap.result()
            if graph is not None:
                osm = tmp / "map.osm" if "file" in written.get("osm", {}) else None
                summary["lane_graph"] = lane_graph_summary(raster, graph, vector_map, osm, georef, sequence.trajectory)
            if per_frame_ap is not None:
                summary["per_frame_vector_ap"], summary["timings_s"]["per_frame_vector_ap"] = per_frame_ap.result()
            summary["outputs"] = {**written, "map_state": STATE_DIR, "summary": "summary.json"}
            summary["georeference"] = georef_dict(georef)
            summary["config"] = {"log": str(log_dir), "out": str(out), **to_dict(options),
                                 "model": to_dict(predictor.config) if predictor else None,
                                 "weights": str(predictor.weights) if predictor else None}
            summary["timings_s"]["total"] = time.perf_counter() - started
            output.publish(summary)
            return summary
        except BaseException:
            if recorder is not None:
                recorder.abort()
            raise


def _timed_call(fn: Callable[..., Any], *args: Any) -> tuple[Any, float]:
    """(fn(*args), seconds it took)."""
    t = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - t


def _timed(items: Iterator, timings: dict[str, float], key: str) -> Iterator:
    """`items`, adding the time spent producing each to `timings[key]`."""
    while True:
        t = time.perf_counter()
        try:
            item = next(items)
        except StopIteration:
            return
        finally:
            timings[key] += time.perf_counter() - t
        yield item


def _run(sequence, predictor, fuser: Fuser, recorder, grid: BevGrid, vector_map, truth, options: BuildOptions,
         progress: bool, classes: tuple[str, ...], paint: PaintObserver | None = None) -> tuple[dict[str, Any], list]:
    """The frame loop, pipelined (hdmap.pipeline): a reader thread loads, decodes and
    resamples the next frames (or rasterises their ground truth), the caller's thread runs
    the network, and a writer thread fuses, scores and records the frames behind it.
    Timings are per stage, each measured in its own thread: `read` (reader), `wait_input` +
    `predict` + `wait_output` (the caller's, adding up to `loop`), `fuse`,
    `per_frame_accuracy`, `record` (writer); stages in different threads overlap. With
    `paint`, the writer adds each frame's `image_paint` layer to the network's (`image_paint`).

    Returns the summary of the loop and the frames kept for the per-frame vector AP
    (`truth`: the map's elements; None keeps none)."""
    timings = dict.fromkeys(("read", "wait_input", "predict", "wait_output", "image_paint", "fuse",
                             "per_frame_accuracy", "record"), 0.0)
    drivable = classes.index(DRIVABLE) if DRIVABLE in classes else None
    per_frame_iou: dict[str, list[float]] = {name: [] for name in sequence.cameras}
    used_frames: Counter[str] = Counter()           # per camera
    rasterizers: dict[str, GroundTruthRasterizer] = {}
    moment_ns: dict[int, int] = {}  # each moment fused, its time: its first frame's (frames come in time order)
    reference = sequence.camera.name
    total = sequence.count(options.every)
    from hdmap.vectorize.evaluate import BevFrame, sampled_frames

    # The frames of the per-frame vector AP (`truth`: the map's elements, None where none
    # are scored), copied as they pass: a bounded few of the reference camera's, not the log.
    sampled = (set(sampled_frames(sequence.reference.count(options.every), options.every)) if truth is not None
               else set())
    kept: list[BevFrame] = []
    bar = tqdm(total=total, desc=f"building {sequence.log_id}", unit="frame", disable=not progress)

    def write(item: tuple[CameraFrame, np.ndarray, np.ndarray, SE3]) -> None:
        frame, probabilities, visible, city_SE3_bev_cam = item
        name = frame.camera.name
        if paint is not None:
            t = time.perf_counter()
            view = predictor.warp.camera(frame.camera)
            probabilities = paint.appended(probabilities, frame.image, frame.camera, view)
            timings["image_paint"] += time.perf_counter() - t
        t = time.perf_counter()
        # The cameras of one moment are one observation of the moving vehicles: the same time.
        time_ns = moment_ns.setdefault(frame.moment, frame.timestamp_ns)
        fuser.add(probabilities, visible, city_SE3_bev_cam, time_ns, name)
        used_frames[name] += 1
        timings["fuse"] += time.perf_counter() - t
        if name == reference and frame.index in sampled:
            kept.append(BevFrame(frame.index, probabilities.copy(), visible.copy(), city_SE3_bev_cam,
                                 frame.timestamp_ns))
        t = time.perf_counter()
        if predictor is not None and vector_map is not None and drivable is not None:
            rasterizer = rasterizers.get(name)
            if rasterizer is None or not same_camera(rasterizer.camera, frame.camera):
                rasterizer = rasterizers[name] = GroundTruthRasterizer(grid, frame.camera, class_set("default")[:1],
                                                                       predictor.warp.camera(frame.camera))
            road = rasterizer(frame.city_SE3_ego, vector_map, None).masks[0]
            iou = _frame_iou(probabilities[drivable] > options.fusion.threshold, road, visible)
            if iou is not None:
                per_frame_iou[name].append(iou)
        timings["per_frame_accuracy"] += time.perf_counter() - t
        t = time.perf_counter()
        if recorder is not None:
            recorder.frame(frame, probabilities, visible)
        timings["record"] += time.perf_counter() - t
        bar.update()

    # Each item: (frame, input image or BEV, visible cells, where the BEV lies: the pose
    # of the camera it belongs to, the network's input camera or the frame's own).
    if predictor is not None:
        def inputs() -> Iterator[tuple[CameraFrame, np.ndarray, np.ndarray, SE3]]:
            for frame in sequence.frames(every=options.every):
                yield (frame, predictor.warp(frame.image, frame.camera), predictor.warp.visible(grid, frame.camera),
                       predictor.warp.city_SE3_cam(frame))
    else:
        def inputs() -> Iterator[tuple[CameraFrame, np.ndarray, np.ndarray, SE3]]:
            for frame, labels in labelled_frames(sequence, class_set(options.groundtruth_classes), grid,
                                                 every=options.every):
                yield frame, labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam

    writer: Worker[tuple[CameraFrame, np.ndarray, np.ndarray, SE3]] | None = None
    reader = prefetch(_timed(inputs(), timings, "read"), depth=PIPELINE_DEPTH)
    results = None
    loop_start = time.perf_counter()
    try:
        writer = Worker(write, depth=PIPELINE_DEPTH)
        stream = _timed(reader, timings, "wait_input")
        size = predictor.batch_size if predictor is not None else 1
        streams = predictor.streams if predictor is not None else 1
        # The network on `streams` batches at once (one per core, on ONNX Runtime), results
        # in frame order. `results` pulls its inputs from `stream`, so the time in it is the
        # wait for inputs (all of `wait_input`, subtracted below) or for the network.
        # A batch holds whole moments: the cameras of one moment go through the network together.
        batches = batched_groups(stream, size, key=lambda item: item[0].moment)
        results = ordered_map(lambda batch: _predict(batch, predictor), batches, streams)
        for _, predicted in _timed(results, timings, "predict"):
            for result in predicted:
                t = time.perf_counter()
                writer.submit(result)
                timings["wait_output"] += time.perf_counter() - t
        timings["predict"] -= timings["wait_input"]
        t = time.perf_counter()
        writer.close()
        timings["wait_output"] += time.perf_counter() - t
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        # The network's threads and the reader stop here, not when this frame is freed:
        # an error's traceback can hold the frame for long (the CLI's, a test runner's).
        for stage in (results, reader):
            if stage is not None:
                stage.close()
        bar.close()
    loop_s = time.perf_counter() - loop_start
    skipped = [{"camera": seq.camera.name, "index": s.index, "path": s.path, "kind": s.kind, "reason": s.reason}
               for seq in sequence.sequences for s in seq.skipped]
    by_kind = dict(sorted(Counter(s["kind"] for s in skipped).items()))
    if skipped:
        log.warning("%d of %d frames skipped (%s; see summary.json)", len(skipped), total,
                    ", ".join(f"{n} {kind}" for kind, n in by_kind.items()))
    # A frame is one moment of the cameras, a view one camera's image of it (one camera: the same).
    moments = len(moment_ns)
    all_ious = [iou for ious in per_frame_iou.values() for iou in ious]
    cameras = []
    for seq in sequence.sequences:
        name = seq.camera.name
        entry: dict[str, Any] = {"name": name, "frames": len(seq), "considered": seq.count(options.every),
                                 "used": used_frames[name], "skipped": sum(s["camera"] == name for s in skipped)}
        if per_frame_iou[name]:
            entry["per_frame"] = {"drivable_iou_mean": float(np.mean(per_frame_iou[name])),
                                  "frames": len(per_frame_iou[name])}
        cameras.append(entry)
    summary: dict[str, Any] = {
        "log_id": sequence.log_id, "city": sequence.city, "format": sequence.format,
        "camera": sequence.camera.name, "cameras": cameras,
        "skipped_cameras": [{"name": c.name, "reason": c.reason} for c in sequence.skipped_cameras],
        "bev_source": options.bev_source,
        "frames": {"total": len(sequence), "considered": total, "used": fuser.frames, "skipped": len(skipped),
                   "skipped_by_kind": by_kind},
        "moments": moments,
        "skipped": skipped,
        "timings_s": {**timings, "loop": loop_s},
        "frames_per_s": moments / loop_s if loop_s > 0 else None,
        "views_per_s": fuser.frames / loop_s if loop_s > 0 else None,
    }
    if all_ious:
        summary["per_frame"] = {"drivable_iou_mean": float(np.mean(all_ious)), "frames": len(all_ious)}
    return summary, kept


def _predict(batch: list[tuple[CameraFrame, np.ndarray, np.ndarray, SE3]],
             predictor) -> list[tuple[CameraFrame, np.ndarray, np.ndarray, SE3]]:
    """The network on a batch of (frame, input image, visible, BEV pose): the same with
    the probabilities for the image. For ground truth (no predictor) the second item
    already is the BEV."""
    if predictor is None:
        return batch
    # Each view with its camera's extra offsets (hdmap.model.calibration).
    probabilities = predictor.probabilities([image for _, image, _, _ in batch],
                                            [frame.camera.name for frame, _, _, _ in batch])
    return [(frame, p, visible, pose) for (frame, _, visible, pose), p in zip(batch, probabilities, strict=True)]


def _map_summary(raster: MapRaster, tiled_map: TiledMap) -> dict[str, Any]:
    cell = raster.resolution_m ** 2
    return {"map": {"observed_area_m2": float(raster.observed.sum() * cell),
                    "class_area_m2": {c: float(raster.mask(c).sum() * cell) for c in raster.classes},
                    "tiles": len(tiled_map.tiles), "tile_m": tiled_map.tile_m,
                    "resolution_m": raster.resolution_m, "state_bytes": tiled_map.nbytes}}


def _drives_dict(drives: dict[str, np.ndarray]) -> dict[str, list[list[float]]]:
    """The drives as map.json keeps them: each log's (N, 2) positions, to the centimetre."""
    return {log_id: np.round(np.asarray(xy, np.float64)[:, :2], 2).tolist() for log_id, xy in drives.items()}


def state_drives(meta: dict[str, Any], source: Path) -> dict[str, np.ndarray]:
    """The drives a state's map.json holds (`DRIVES_KEY`; none in a state written before
    they were kept), checked: FormatError naming `source` where they are not (N, 2) finite
    positions by log id."""
    raw = meta.get(DRIVES_KEY, {})
    if not isinstance(raw, dict):
        raise FormatError(f"{source}: map.json '{DRIVES_KEY}' must map log ids to (N, 2) positions")
    out = {}
    for log_id, xy in raw.items():
        try:
            arr = np.asarray(xy, np.float64)
        except (TypeError, ValueError):   # ragged, or not numbers
            arr = None
        if arr is None or arr.ndim != 2 or arr.shape[1] != 2 or not np.isfinite(arr).all():
            raise FormatError(f"{source}: map.json '{DRIVES_KEY}' of log {log_id!r} must be (N, 2) finite "
                              "positions in metres")
        out[str(log_id)] = arr
    return out


def load_state(folder: Path) -> tuple[TiledMap, dict[str, Any]]:
    """A saved map state and the extra metadata written beside it."""
    folder = Path(folder)
    if (folder / STATE_DIR).is_dir():
        folder = folder / STATE_DIR
    tiled_map = TiledMap.load(folder)
    meta = json.loads((folder / "map.json").read_text())
    return tiled_map, meta


def export_states(states: list[Path], out: Path, formats: tuple[str, ...],
                  origin: tuple[float, float] | None = None) -> dict[str, Any]:
    """Merge one or more saved states (one: just re-export) and export into `out`."""
    if not states:
        raise FormatError("no map state given")
    out = Path(out)
    output = OutputFolder(out, states, "merge" if len(states) > 1 else "export")
    output.check()
    merged, meta = load_state(states[0])
    georef = georef_from_dict(meta.get("georeference"))
    fusion = from_dict(FusionConfig, meta.get("fusion") or {}, f"{states[0]} (fusion)")
    from hdmap.vectorize.evaluate import lane_graph_of, lane_graph_summary
    from hdmap.vectorize.extract import vectorize_raster
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, lane_reading

    reading = lane_reading(meta.get(LINE_SETTINGS_KEY), str(states[0]))  # as the first state's build read them
    drives = state_drives(meta, states[0])     # the lane graph's directions: every state's drives
    for path in states[1:]:
        other, other_meta = load_state(path)
        drives.update(state_drives(other_meta, path))
        if other_meta.get("georeference") != meta.get("georeference") and origin is None:
            raise FormatError(f"{path}: georeference differs from {states[0]}'s; pass --origin to choose one")
        try:
            merged.merge(other)
        except FormatError as err:
            raise FormatError(f"{path}: {err} (merging into {states[0]})") from err
    if origin is not None:
        georef = GeoReference.from_origin(*origin)
    with output:
        tmp = output.staging
        merged.save(tmp / STATE_DIR, extra={"georeference": georef_dict(georef), "fusion": to_dict(fusion),
                                            LINE_SETTINGS_KEY: to_dict(reading), DRIVES_KEY: _drives_dict(drives)})
        raster = MapRaster.from_map(merged, fusion)
        vectors = vectorize_raster(raster, reading) if needs_vectors(raster, formats) else None  # once for all formats
        graph = lane_graph_of(raster, vectors, list(drives.values())) if vectors is not None else None
        written = export_raster(raster, tmp, formats, georef, vectors, drives, title="+".join(merged.logs),
                                graph=graph)
        if "rrd" in formats:
            recorder = RerunRecorder(tmp / "map.rrd", merged.classes, georef, "+".join(merged.logs))
            recorder.close(raster, vectors=vectors)
            written["rrd"] = "map.rrd"
        summary = {"states": [str(s) for s in states], "logs": merged.logs, **_map_summary(raster, merged),
                   "outputs": {**written, "map_state": STATE_DIR}, "georeference": georef_dict(georef)}
        if graph is not None:
            summary["lane_graph"] = lane_graph_summary(raster, graph)
        output.publish(summary)
        return summary


__all__ = ["BuildOptions", "HdmapError", "build_sequence", "export_states", "load_state"]
