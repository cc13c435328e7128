"""Inference: camera frames -> per-frame class probabilities on the BevGrid.

Every frame is resampled into the network's virtual input camera (same pose, the
config's intrinsics), so a model trained on one camera model serves logs recorded at
another resolution or focal length. Everything the network needs travels with the
checkpoint's config: the input camera, the class set (the layer names) and the output
size; normalisation is fixed inside the network, and the per-class logit offsets fitted
for the weights (hdmap.model.calibration) are folded into its output head; a camera's
extra offsets are subtracted from the logits of its views (`probabilities(images,
cameras)`). A checkpoint the map builder cannot use is refused with a ConfigError naming
the file. The network runs in eager torch or
ONNX Runtime (hdmap.backends) under the thread policy of hdmap.threads.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import torch

from hdmap.backends import make_backend
from hdmap.data.records import CameraFrame
from hdmap.devices import select_device
from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.model.calibration import apply_offsets, camera_offsets_of, offsets_of, view_offsets
from hdmap.model.checkpoint import load_model
from hdmap.model.config import InputConfig, ModelConfig
from hdmap.pipeline import batched, ordered_map
from hdmap.shipped import resolve_weights
from hdmap.threads import configure_threads
from hdmap.vectorize.lines import LINE_SETTINGS_KEY, lane_reading

T = TypeVar("T")


MAX_CACHED_VIEWS = 16  # visibility masks kept: a log's cameras (seven for the ring), a few more


class InputWarp:
    """Resamples images of any pinhole camera into the network's input camera.

    Without rectification the map is a scale and a shift: u_in = f_in / f_src (u_src -
    cx_src) + cx_in. With it (`InputConfig.rectify`), the homography of the rotation from
    the frame's camera to the level input camera: u_in ~ K_in R_in^T R_src K_src^-1 u_src.
    A large reduction first goes through an area resize, so that bilinear sampling does
    not alias.
    """

    def __init__(self, config: InputConfig):
        self.config = config
        self._visible: dict[tuple, np.ndarray] = {}

    def camera(self, source: PinholeCamera) -> PinholeCamera:
        """The input camera at `source`'s place: the camera whose BEV the network predicts
        (and learns from), level along the ego's x axis when the input is rectified."""
        return self.config.camera(source.ego_SE3_cam, name=f"{source.name}@input")

    def city_SE3_cam(self, frame: CameraFrame) -> SE3:  # noqa: N802 - frame names
        """Where the network's BEV of `frame` lies in the city: the pose of the input camera
        (`camera`), which differs from the frame's camera in heading when the input is
        rectified and the camera mounted with some yaw."""
        return frame.city_SE3_ego.compose(self.camera(frame.camera).ego_SE3_cam)

    def __call__(self, image: np.ndarray, camera: PinholeCamera) -> np.ndarray:
        """(H, W, 3) uint8 of `camera` -> (h_in, w_in, 3) uint8 of the input camera."""
        cfg = self.config
        scale = cfg.focal_px / np.sqrt(camera.fx_px * camera.fy_px)
        if scale < 0.5:
            # Area-reduce to about twice the final scale first.
            pre = camera.scaled(2 * scale)
            image = cv2.resize(image, pre.size, interpolation=cv2.INTER_AREA)
            camera = pre
        if cfg.rectify:
            target = self.camera(camera)
            rotation = target.ego_SE3_cam.rotation.T @ camera.ego_SE3_cam.rotation
            homography = target.K @ rotation @ np.linalg.inv(camera.K)
            return cv2.warpPerspective(image, homography, (cfg.width_px, cfg.height_px), flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        sx, sy = cfg.focal_px / camera.fx_px, cfg.focal_px / camera.fy_px
        matrix = np.array([[sx, 0.0, cfg.cx_px - sx * camera.cx_px],
                           [0.0, sy, cfg.cy_px - sy * camera.cy_px]])
        return cv2.warpAffine(image, matrix, (cfg.width_px, cfg.height_px), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))

    def visible(self, grid: BevGrid, camera: PinholeCamera) -> np.ndarray:
        """(H, W) bool: cells of the input camera's BEV seen by the source camera and by
        the input camera."""
        key = (camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.size,
               camera.ego_SE3_cam.as_matrix().tobytes())
        if key not in self._visible:
            if len(self._visible) >= MAX_CACHED_VIEWS:   # one per camera of a rig, as a rule
                self._visible.clear()
            view = self.camera(camera)
            self._visible[key] = grid.visibility_mask(camera, view) & grid.visibility_mask(view)
        return self._visible[key]


def images_to_tensor(images: list[np.ndarray] | np.ndarray) -> torch.Tensor:
    """list of (H, W, 3) uint8, or (B, H, W, 3) -> (B, 3, H, W) float in [0, 1]."""
    return unit_float(images_to_uint8(images))


def images_to_uint8(images: list[np.ndarray] | np.ndarray) -> torch.Tensor:
    """`images_to_tensor` before the conversion to float: (B, 3, H, W) uint8 (what the
    training loader sends, a quarter of the floats' bytes)."""
    # Contiguous NCHW: a channels-last view reaches oneDNN kernels that crash in backward
    # for narrow layers (seen with 8-channel stems on torch 2.13 CPU).
    batch = images if isinstance(images, np.ndarray) else np.stack(images)
    return torch.from_numpy(batch).permute(0, 3, 1, 2).contiguous()


def unit_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images -> float in [0, 1], on their device."""
    return images.float().div_(255.0)


@dataclass(frozen=True, eq=False)
class BevPrediction:
    """Class probabilities of one frame on the BevGrid of the network's input camera.

    Attributes:
        probabilities: (C, H, W) float32 in [0, 1], one independent layer per class.
        visible: (H, W) bool, cells inside the camera's field of view.
        classes: layer names.
        timestamp_ns: the frame's time.
        city_SE3_cam: where the BEV lies: the input camera's pose (`InputWarp.city_SE3_cam`).
    """

    probabilities: np.ndarray
    visible: np.ndarray
    classes: tuple[str, ...]
    timestamp_ns: int
    city_SE3_cam: SE3


class Predictor:
    """Loads a checkpoint and predicts BEVs for frames.

    Args:
        weights: checkpoint path or shipped weights' name (`resolve_weights`); None for
            the shipped CPU-default weights.
        config: if given, the checkpoint must have been trained with it.
        batch_size: frames per forward pass.
        threads: threads of torch, OpenCV and ONNX Runtime (None: hdmap.threads'
            default, the cores this process may use).
        backend: "auto" (ONNX Runtime where it can run the model, else torch), "torch"
            or "onnx" (hdmap.backends).
        device: "auto" (CUDA where available), "cpu" or "cuda" (hdmap.devices); on CUDA the
            network runs in torch, and batches of `batch_size` frames pay.
        streams: calls of `probabilities` the caller runs at once from its own threads
            (`hdmap.pipeline.ordered_map`); None: one per thread where the backend gains
            from it (ONNX Runtime on the CPU), else 1. `self.streams` is what the backend
            took: a caller that calls from one thread passes 1.
    """

    def __init__(self, weights: Path | None = None, config: ModelConfig | None = None,
                 batch_size: int = 1, threads: int | None = None, backend: str = "auto",
                 device: str = "cpu", streams: int | None = 1):
        self.weights = resolve_weights(weights)
        self.model, payload = load_model(self.weights, expected=config)
        self.config: ModelConfig = self.model.config
        self.classes = self.model.classes
        self.metrics = payload.get("metrics", {})
        # Where these weights' probabilities are cut into masks (`hdmap model calibrate`).
        self.offsets = offsets_of(payload, self.classes, str(self.weights))
        apply_offsets(self.model, self.offsets)
        # And per camera, on top of those, for the views of that camera (`calibrate --per-camera`).
        self.camera_offsets = camera_offsets_of(payload, self.classes, str(self.weights))
        # How to read these weights' lane paint into lines (`hdmap model fit-lines`).
        self.lane_reading = lane_reading(payload.get(LINE_SETTINGS_KEY), str(self.weights))
        self.batch_size = max(1, int(batch_size))
        self.grid = BevGrid()
        if self.config.output_size != self.grid.rows:
            raise ConfigError(f"{self.weights}: model output is {self.config.output_size} cells a side; the map "
                              f"builder needs the BevGrid's {self.grid.shape}")
        self.warp = InputWarp(self.config.input)
        self.thread_policy = configure_threads(threads)
        self.device = select_device(device)
        threads = self.thread_policy.threads
        self.backend = make_backend(backend, self.model, self.weights, threads, self.device,
                                    streams=threads if streams is None else max(1, int(streams)))
        self.streams = self.backend.streams

    @torch.inference_mode()
    def probabilities(self, images: list[np.ndarray], cameras: Sequence[str] | None = None) -> np.ndarray:
        """Preprocessed input images -> (B, C, H, W) float32 probabilities; with `cameras`
        (each image's camera name), each view shifted by its camera's extra offsets."""
        offsets = None if cameras is None else view_offsets(self.camera_offsets, self.classes, cameras)
        return self.backend(images_to_tensor(images), offsets)

    def predict(self, frames: Iterable[CameraFrame]) -> Iterator[tuple[CameraFrame, BevPrediction]]:
        """Lazily predict, batching `batch_size` frames at a time."""
        for frame, _, prediction in self.predict_with((f, None) for f in frames):
            yield frame, prediction

    def predict_with(self, items: Iterable[tuple[CameraFrame, T]]) -> Iterator[tuple[CameraFrame, T, BevPrediction]]:
        """Like `predict`, carrying a companion of each frame (e.g. its labels) along;
        `streams` batches in the network at once (`hdmap.pipeline.ordered_map`), in order."""
        for _, predicted in ordered_map(self._run, batched(items, self.batch_size), self.streams):
            yield from predicted

    def _run(self, items: list[tuple[CameraFrame, T]]) -> list[tuple[CameraFrame, T, BevPrediction]]:
        probs = self.probabilities([self.warp(f.image, f.camera) for f, _ in items],
                                   [f.camera.name for f, _ in items])
        return [(frame, extra, BevPrediction(p, self.warp.visible(self.grid, frame.camera), self.classes,
                                             frame.timestamp_ns, self.warp.city_SE3_cam(frame)))
                for (frame, extra), p in zip(items, probs, strict=True)]
