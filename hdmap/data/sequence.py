"""`Sequence`: one camera of one log, read lazily, whatever the log's format."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from hdmap.data.annotations import Annotations
from hdmap.data.records import CameraFrame, CameraImagesInfo, Cuboids, SequenceInfo, VectorMap
from hdmap.errors import CorruptFileError, FormatError, HdmapError, MissingFileError, PoseError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.geometry.trajectory import DEFAULT_TOLERANCE_NS, Trajectory

log = logging.getLogger(__name__)


_JPEG_SOI = b"\xff\xd8\xff"  # start-of-image marker followed by the first segment's marker
_JPEG_EOI = b"\xff\xd9"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"  # the last chunk's type and CRC

# A road vehicle's up axis stays within a few degrees of the city's (the shared Argoverse 2
# log, in Pittsburgh: at most 2.9 degrees); far past that a pose is likely stored in another
# convention, e.g. a quaternion as (x, y, z, w). Maps place a frame by its heading alone, so
# such poses make a wrong map without failing: they are reported.
MAX_EGO_TILT_DEG = 30.0


def tilted_poses(trajectory: Trajectory) -> np.ndarray:
    """Rows of `trajectory` tilted more than `MAX_EGO_TILT_DEG` from level."""
    return np.flatnonzero(trajectory.tilts_deg() > MAX_EGO_TILT_DEG)

# SkippedFrame.kind values, so summaries can count skips by cause.
SKIP_KINDS = ("pose", "missing_image", "truncated_image", "corrupt_image", "image_size", "other")


class TruncatedImageError(CorruptFileError):
    """An image file ends before its end marker (an interrupted copy or write)."""


class ImageSizeError(CorruptFileError):
    """An image decodes but its size does not fit the camera's calibration."""


@dataclass(frozen=True)
class SkippedFrame:
    """A frame `Sequence.frames()` could not use.

    Attributes:
        index: position of the frame in its sequence.
        path: its image file.
        reason: the error message, for people.
        kind: the cause, one of `SKIP_KINDS`, for counting.
    """

    index: int
    path: str
    reason: str
    kind: str = "other"


def skip_kind(err: HdmapError) -> str:
    """The `SKIP_KINDS` entry for an error `Sequence.frame` raised."""
    if isinstance(err, PoseError):
        return "pose"
    if isinstance(err, MissingFileError):
        return "missing_image"
    if isinstance(err, TruncatedImageError):
        return "truncated_image"
    if isinstance(err, ImageSizeError):
        return "image_size"
    if isinstance(err, CorruptFileError):
        return "corrupt_image"
    return "other"


def read_image(path: Path) -> np.ndarray:
    """Read and decode one image file, refusing truncated ones: (H, W, 3) uint8 BGR
    (see `read_encoded_image`)."""
    return read_encoded_image(path)[0]


def read_encoded_image(path: Path) -> tuple[np.ndarray, bytes]:
    """Read and decode one image file, refusing truncated ones.

    OpenCV's `imread` decodes a JPEG cut off mid-file as if whole (libjpeg only warns and
    fills the rest grey), so the file's end marker is checked before decoding.

    Returns:
        (H, W, 3) uint8 BGR, and the file's bytes (a recording can keep them as they are).

    Raises:
        MissingFileError: the file is gone or cannot be read.
        TruncatedImageError: a JPEG without its end-of-image marker, or a PNG without IEND.
        CorruptFileError: the bytes do not decode as an image.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError as err:
        raise MissingFileError(f"{path}: image file not found") from err
    except OSError as err:
        raise MissingFileError(f"{path}: cannot read the image ({err.strerror or err})") from err
    if not data:
        raise CorruptFileError(f"{path}: empty image file; expected a JPEG/PNG file")
    # Some writers pad files with zero bytes after the end marker; that is not truncation.
    tail = data.rstrip(b"\x00")
    if data.startswith(_JPEG_SOI) and not tail.endswith(_JPEG_EOI):
        raise TruncatedImageError(f"{path}: truncated JPEG ({len(data)} bytes, no end-of-image marker "
                                  "FFD9); expected a complete JPEG file")
    if data.startswith(_PNG_SIGNATURE) and not tail.endswith(_PNG_IEND):
        raise TruncatedImageError(f"{path}: truncated PNG ({len(data)} bytes, no IEND chunk); "
                                  "expected a complete PNG file")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as err:  # e.g. a header declaring more pixels than OpenCV allows
        raise CorruptFileError(f"{path}: cannot decode the image ({str(err).strip().splitlines()[-1]}); "
                               "expected a JPEG/PNG file") from err
    if bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise CorruptFileError(f"{path}: cannot decode the image; expected a JPEG/PNG file")
    return bgr, data


@dataclass(eq=False)
class Sequence:
    """The frames of one camera of a log, with the log's poses, map and annotations.

    Readers (`hdmap.data.argoverse2`, `hdmap.data.argoverse1`) build it; everything after
    the data layer sees only this class.

    Attributes:
        root: the log folder.
        format: "argoverse2" or "argoverse1".
        log_id, city: from the log.
        camera: calibration of the camera as stored (full size; its distortion coefficients are
            metadata: the images are published undistorted).
        image_paths: (N,) paths of the camera's images, by timestamp; empty for a log opened
            with `require_images=False` that has none.
        timestamps_ns: (N,) int64 strictly increasing image timestamps.
        trajectory: ego poses `city_SE3_ego`.
        annotations: cuboids, if the log has them.
        load_vector_map: returns the log's vector map, if it has one.
        calibrated_cameras: names of every camera the log's calibration describes.
        skipped: frames the latest `frames()` pass had to skip, with the reason.
        image_folder: where the camera's images are (or would be).
        cameras: every calibrated camera, by name, as stored.
        camera_images: name -> (image folder, image paths, timestamps) of any camera of the
            log (no images: empty), for `with_camera`.
        warn_tilt: warn about tilted poses on construction (a log's other cameras share the
            poses, so only its first `Sequence` warns).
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
    calibrated_cameras: tuple[str, ...] = ()
    skipped: list[SkippedFrame] = field(default_factory=list)
    image_folder: Path | None = None
    cameras: dict[str, PinholeCamera] = field(default_factory=dict, repr=False)
    camera_images: Callable[[str], tuple[Path, list[Path], np.ndarray]] | None = field(default=None, repr=False)
    warn_tilt: bool = field(default=True, repr=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps_ns, dtype=np.int64)
        if len(t) != len(self.image_paths):
            raise FormatError(f"{self.root}: {len(t)} timestamps for {len(self.image_paths)} images")
        if len(t) > 1 and not (np.diff(t) > 0).all():
            raise FormatError(f"{self.root}: image timestamps of {self.camera.name} must be unique "
                              "and sorted")
        self.timestamps_ns = t
        tilted = tilted_poses(self.trajectory) if self.warn_tilt else ()
        if len(tilted):
            log.warning("%s: %d of %d ego poses are tilted more than %g degrees from level (first: row %d, "
                        "%.0f degrees); a road vehicle's stay within a few degrees. Are the quaternions stored "
                        "as (w, x, y, z)? Maps place each frame by its heading alone.", self.trajectory.source,
                        len(tilted), len(self.trajectory), MAX_EGO_TILT_DEG, tilted[0],
                        self.trajectory.tilts_deg()[tilted[0]])

    def __len__(self) -> int:
        return len(self.image_paths)

    def with_camera(self, name: str) -> Sequence:
        """The log's camera `name` as a `Sequence` sharing these poses, annotations and map
        (no images for it: an empty one).

        Raises:
            FormatError: the log's calibration has no camera `name`, or this sequence was
                built without the log's other cameras.
        """
        if name == self.camera.name:
            return self
        if name not in self.cameras or self.camera_images is None:
            raise FormatError(f"{self.root}: no calibration for camera {name!r}; the log calibrates "
                              f"{sorted(self.cameras or self.calibrated_cameras)}")
        folder, paths, stamps = self.camera_images(name)
        return replace(self, camera=self.cameras[name], image_paths=paths, timestamps_ns=stamps, skipped=[],
                       image_folder=folder, warn_tilt=False)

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
            MissingFileError: the image file is gone or unreadable.
            CorruptFileError: the image is truncated (`TruncatedImageError`), cannot be decoded,
                or has the wrong shape (`ImageSizeError`).
            PoseError: no pose near the image's timestamp.
        """
        path = self.image_paths[index]
        t = int(self.timestamps_ns[index])
        city_SE3_ego = self.trajectory.at(t, self.pose_tolerance_ns)
        bgr, data = read_encoded_image(path)
        camera = self._camera_for(bgr.shape[1], bgr.shape[0], path)
        # Argoverse images are published undistorted (their k1..k3 are information only):
        # the image is used as stored, so the stored JPEG is exactly it.
        jpeg = data if data.startswith(_JPEG_SOI) else None
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        return CameraFrame(t, rgb, camera, city_SE3_ego, index, jpeg)

    def frames(self, every: int = 1, start: int = 0, stop: int | None = None) -> Iterator[CameraFrame]:
        """Frames `start:stop:every`, loaded one at a time. A frame whose image or pose is
        bad is skipped with a warning and recorded in `skipped` with its `kind` (which
        each call resets, so it always describes the latest pass)."""
        if every < 1:
            raise FormatError(f"every must be >= 1, got {every}")
        self.skipped.clear()
        for i in range(start, len(self) if stop is None else min(stop, len(self)), every):
            frame = self.load_frame(i)
            if frame is not None:
                yield frame

    def load_frame(self, index: int) -> CameraFrame | None:
        """`frame(index)`, or None for a bad frame: skipped with a warning and recorded in
        `skipped` with its `kind`."""
        try:
            return self.frame(index)
        except HdmapError as err:
            self.skipped.append(SkippedFrame(index, str(self.image_paths[index]), str(err), skip_kind(err)))
            log.warning("skipping frame %d of %s: %s", index, self.camera.name, err)
            return None

    def cuboids_at(self, timestamp_ns: int, city_SE3_ego: SE3 | None = None) -> Cuboids | None:  # noqa: N803
        """Annotated cuboids in the ego frame at `timestamp_ns`; None if the log has none."""
        if self.annotations is None:
            return None
        pose = (city_SE3_ego if city_SE3_ego is not None
                else self.trajectory.at(timestamp_ns, self.pose_tolerance_ns))
        return self.annotations.ego_cuboids_at(timestamp_ns, pose)

    def info(self) -> SequenceInfo:
        """The log's summary (reads the vector map and up to five images).

        Raises:
            CorruptFileError, FormatError: the vector map is unreadable or malformed.
        """
        t = self.timestamps_ns
        duration = float((t[-1] - t[0]) / 1e9) if len(t) > 1 else 0.0
        length = self.trajectory.path_length_m(int(t[0]), int(t[-1])) if len(t) else 0.0
        traj = self.trajectory
        vector_map = self.vector_map
        ann = self.annotations
        return SequenceInfo(
            path=str(self.root), format=self.format, log_id=self.log_id, city=self.city,
            camera=self.camera.name, image_size=self._stored_image_size(),
            calibrated_size=self.camera.size, num_frames=len(self),
            duration_s=duration, path_length_m=length,
            has_map=vector_map is not None, has_annotations=ann is not None,
            georeferenced=self.georeference is not None, has_images=len(self) > 0,
            calibrated_cameras=self.calibrated_cameras or (self.camera.name,),
            num_poses=len(traj), poses_duration_s=(traj.end_ns - traj.start_ns) / 1e9,
            poses_tilted=len(tilted_poses(traj)),
            poses_path_length_m=traj.path_length_m(),
            map_drivable_areas=len(vector_map.drivable_areas) if vector_map else None,
            map_lane_segments=len(vector_map.lane_segments) if vector_map else None,
            map_pedestrian_crossings=len(vector_map.pedestrian_crossings) if vector_map else None,
            annotation_sweeps=len(ann) if ann is not None else None,
            annotation_cuboids=len(ann.cuboids_city) if ann is not None else None,
            cameras=self._camera_images_info())

    def _camera_images_info(self) -> tuple[CameraImagesInfo, ...]:
        """Frames and rate of every calibrated camera (only this one's without `camera_images`)."""
        out = []
        for name in sorted(self.cameras) or [self.camera.name]:
            stamps = (self.timestamps_ns if name == self.camera.name or self.camera_images is None
                      else self.camera_images(name)[2])
            rate = 1e9 / float(np.median(np.diff(stamps))) if len(stamps) > 1 else None
            out.append(CameraImagesInfo(name, len(stamps), rate))
        return tuple(out)

    def _stored_image_size(self) -> tuple[int, int] | None:
        for path in self.image_paths[:5]:
            try:
                bgr = read_image(path)
            except HdmapError:
                continue
            return bgr.shape[1], bgr.shape[0]
        return None

    def _camera_for(self, width: int, height: int, path: Path) -> PinholeCamera:
        """The calibrated camera, rescaled when the image was stored at another size."""
        cam = self.camera
        if (width, height) == cam.size:
            return cam
        if abs(width / height - cam.width_px / cam.height_px) > 0.01:
            raise ImageSizeError(
                f"{path}: image is {width}x{height}, expected {cam.width_px}x{cam.height_px} "
                f"(or the same aspect ratio) for camera {cam.name}")
        return cam.resized(width, height)
