"""`Sequence`: one camera of one log, read lazily, whatever the log's format."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from hdmap.data.annotations import Annotations
from hdmap.data.records import CameraFrame, Cuboids, SequenceInfo, VectorMap
from hdmap.errors import CorruptFileError, FormatError, HdmapError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.geometry.trajectory import DEFAULT_TOLERANCE_NS, Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SkippedFrame:
    index: int
    path: str
    reason: str


@dataclass(eq=False)
class Sequence:
    """The frames of one camera of a log, with the log's poses, map and annotations.

    Readers (`hdmap.data.argoverse2`, `hdmap.data.argoverse1`) build it; everything after
    the data layer sees only this class.

    Attributes:
        root: the log folder.
        format: "argoverse2" or "argoverse1".
        log_id, city: from the log.
        camera: calibration of the camera as stored (full size, possibly distorted).
        image_paths: (N,) paths of the camera's images, by timestamp.
        timestamps_ns: (N,) int64 strictly increasing image timestamps.
        trajectory: ego poses `city_SE3_ego`.
        annotations: cuboids, if the log has them.
        load_vector_map: returns the log's vector map, if it has one.
        skipped: frames the latest `frames()` pass had to skip, with the reason.
    """

    root: Path
    format: str
    log_id: str
    city: str
    camera: PinholeCamera
    image_paths: list[Path]
    timestamps_ns: np.ndarray
    trajectory: Trajectory
    annotations: Annotations | None = None
    load_vector_map: Callable[[], VectorMap | None] | None = None
    pose_tolerance_ns: int = DEFAULT_TOLERANCE_NS
    skipped: list[SkippedFrame] = field(default_factory=list)

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps_ns, dtype=np.int64)
        if len(t) != len(self.image_paths):
            raise FormatError(f"{self.root}: {len(t)} timestamps for {len(self.image_paths)} images")
        if len(t) > 1 and not (np.diff(t) > 0).all():
            raise FormatError(f"{self.root}: image timestamps of {self.camera.name} must be unique "
                              "and sorted")
        self.timestamps_ns = t

    def __len__(self) -> int:
        return len(self.image_paths)

    def count(self, every: int = 1) -> int:
        """How many frames `frames(every=every)` visits (before any bad one is skipped)."""
        return len(range(0, len(self), every))

    @cached_property
    def vector_map(self) -> VectorMap | None:
        return self.load_vector_map() if self.load_vector_map else None

    @property
    def georeference(self) -> GeoReference | None:
        return GeoReference.for_city(self.city)

    def frame(self, index: int) -> CameraFrame:
        """Load frame `index`.

        Raises:
            CorruptFileError: the image cannot be decoded or has the wrong shape.
            PoseError: no pose near the image's timestamp.
        """
        path = self.image_paths[index]
        t = int(self.timestamps_ns[index])
        city_SE3_ego = self.trajectory.at(t, self.pose_tolerance_ns)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CorruptFileError(f"{path}: cannot decode the image; expected a JPEG/PNG file")
        camera = self._camera_for(bgr.shape[1], bgr.shape[0], path)
        if camera.is_distorted:
            map1, map2 = self._undistort_maps(camera)
            bgr = cv2.remap(bgr, map1, map2, cv2.INTER_LINEAR)
            camera = camera.undistorted()
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        return CameraFrame(t, rgb, camera, city_SE3_ego, index)

    def frames(self, every: int = 1, start: int = 0, stop: int | None = None) -> Iterator[CameraFrame]:
        """Frames `start:stop:every`, loaded one at a time. A frame whose image or pose is
        bad is skipped with a warning and recorded in `skipped` (which each call resets,
        so it always describes the latest pass)."""
        if every < 1:
            raise FormatError(f"every must be >= 1, got {every}")
        self.skipped.clear()
        for i in range(start, len(self) if stop is None else min(stop, len(self)), every):
            try:
                yield self.frame(i)
            except HdmapError as err:
                self.skipped.append(SkippedFrame(i, str(self.image_paths[i]), str(err)))
                log.warning("skipping frame %d: %s", i, err)

    def cuboids_at(self, timestamp_ns: int, city_SE3_ego: SE3 | None = None) -> Cuboids | None:  # noqa: N803
        """Annotated cuboids in the ego frame at `timestamp_ns`; None if the log has none."""
        if self.annotations is None:
            return None
        pose = (city_SE3_ego if city_SE3_ego is not None
                else self.trajectory.at(timestamp_ns, self.pose_tolerance_ns))
        return self.annotations.ego_cuboids_at(timestamp_ns, pose)

    def info(self) -> SequenceInfo:
        t = self.timestamps_ns
        duration = float((t[-1] - t[0]) / 1e9) if len(t) > 1 else 0.0
        start, end = (int(t[0]), int(t[-1])) if len(t) else (None, None)
        return SequenceInfo(
            path=str(self.root), format=self.format, log_id=self.log_id, city=self.city,
            camera=self.camera.name, image_size=self._stored_image_size(),
            calibrated_size=self.camera.size, num_frames=len(self),
            duration_s=duration, path_length_m=self.trajectory.path_length_m(start, end),
            has_map=self.vector_map is not None, has_annotations=self.annotations is not None,
            georeferenced=self.georeference is not None)

    def _stored_image_size(self) -> tuple[int, int] | None:
        for path in self.image_paths[:5]:
            bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if bgr is not None:
                return bgr.shape[1], bgr.shape[0]
        return None

    def _camera_for(self, width: int, height: int, path: Path) -> PinholeCamera:
        """The calibrated camera, rescaled when the image was stored at another size."""
        cam = self.camera
        if (width, height) == cam.size:
            return cam
        if abs(width / height - cam.width_px / cam.height_px) > 0.01:
            raise CorruptFileError(
                f"{path}: image is {width}x{height}, expected {cam.width_px}x{cam.height_px} "
                f"(or the same aspect ratio) for camera {cam.name}")
        return cam.resized(width, height)

    def _undistort_maps(self, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
        cache = self.__dict__.setdefault("_maps", {})
        if camera.size not in cache:
            cache[camera.size] = camera.undistort_maps()
        return cache[camera.size]
