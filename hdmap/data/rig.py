"""`Rig`: the cameras of one log read together, frames in time order, grouped in moments.

A log's cameras are not triggered together: the Argoverse 2 ring cameras fire as the
lidars sweep past them, so each camera has its own timestamps and each image gets the ego
pose interpolated at its own time (each camera's `Sequence` does that). A *moment* is one
round of the cameras: the frames whose times fall within half a period of one frame of
the reference camera (the first one selected). The cameras of one moment run through the
network as one batch, and a vehicle two of them see at one moment is one observation.

Camera selections, as the command line spells them (`--cameras`):
    front             the format's front camera (ring_front_center)
    ring              every ring camera the log calibrates (seven for Argoverse 1 and 2)
    NAME[,NAME...]    those cameras, in that order (the first is the reference)
A selected camera whose image folder is missing or empty is skipped with a warning (and
counted in `skipped_cameras`); a camera the calibration does not describe is an error
naming it. A `Rig` of one camera yields exactly that camera's `Sequence.frames`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from hdmap.data.records import CameraFrame, Cuboids, VectorMap
from hdmap.data.sequence import Sequence, SkippedFrame
from hdmap.errors import FormatError, MissingFileError
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3

log = logging.getLogger(__name__)

FRONT = "front"
RING = "ring"
# The ring in the order a rig lists it: front first (the reference), then around the car.
RING_CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_side_left",
                "ring_side_right", "ring_rear_left", "ring_rear_right")


class CameraSelectionError(FormatError):
    """A selected camera is not in the log's calibration, or the selection is malformed."""


@dataclass(frozen=True)
class SkippedCamera:
    """A selected camera left out of a rig: `reason` says why (no image folder, no images)."""

    name: str
    reason: str


def parse_selection(text: str | None) -> tuple[str, ...]:
    """`front`, `ring` or `NAME[,NAME...]` -> the selection's words (None or "" -> front).

    Raises:
        CameraSelectionError: an empty name in a list, or a name given twice.
    """
    if text is None or not text.strip():
        return (FRONT,)
    names = tuple(n.strip() for n in text.split(","))
    if any(not n for n in names):
        raise CameraSelectionError(f"--cameras {text!r}: expected front, ring or NAME[,NAME...] without empty names")
    if len(set(names)) != len(names):
        raise CameraSelectionError(f"--cameras {text!r}: a camera is named twice")
    if len(names) > 1 and (FRONT in names or RING in names):
        raise CameraSelectionError(f"--cameras {text!r}: front and ring stand alone, not in a list of names")
    return names


def resolve_selection(selection: tuple[str, ...], calibrated: tuple[str, ...], front: str,
                      source: str) -> tuple[str, ...]:
    """The camera names a selection means for a log whose calibration describes `calibrated`.

    Raises:
        CameraSelectionError: a named camera is not calibrated (the message names it, the
            calibration file `source`, and the cameras it has), or the log has no ring camera.
    """
    if selection == (FRONT,):
        return (front,)
    if selection == (RING,):
        ring = tuple(n for n in RING_CAMERAS if n in calibrated)
        ring += tuple(sorted(n for n in calibrated if n.startswith("ring_") and n not in ring))
        if not ring:
            raise CameraSelectionError(f"{source}: --cameras ring, but the calibration has no ring camera; "
                                       f"it has {sorted(calibrated)}")
        return ring
    unknown = [n for n in selection if n not in calibrated]
    if unknown:
        raise CameraSelectionError(f"{source}: no calibration for camera {unknown[0]!r}; "
                                   f"the log calibrates {sorted(calibrated)}")
    return selection


@dataclass(frozen=True)
class Moment:
    """The frames of one round of the cameras, in time order.

    Attributes:
        index: the moment's position in the log (the reference camera's frame position).
        frames: at most one frame per camera as a rule (a faster camera may add more).
    """

    index: int
    frames: list[CameraFrame]


@dataclass(eq=False)
class Rig:
    """The selected cameras of one log, one `Sequence` each, sharing its poses, map and
    annotations. It reads as a `Sequence` does (`frames`, `count`, `vector_map`,
    `cuboids_at`, ...), with the frames of all cameras merged in time order.

    Attributes:
        sequences: one per camera with images, the reference camera first.
        skipped_cameras: selected cameras left out, with why.
    """

    sequences: list[Sequence]
    skipped_cameras: list[SkippedCamera] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.sequences:
            raise MissingFileError("a rig needs at least one camera with images")

    # --- what every camera shares -------------------------------------------------------

    @property
    def reference(self) -> Sequence:
        return self.sequences[0]

    @property
    def root(self) -> Path:
        return self.reference.root

    @property
    def format(self) -> str:
        return self.reference.format

    @property
    def log_id(self) -> str:
        return self.reference.log_id

    @property
    def city(self) -> str:
        return self.reference.city

    @property
    def camera(self):  # noqa: ANN201 - a PinholeCamera: the reference camera's
        return self.reference.camera

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(s.camera.name for s in self.sequences)

    @property
    def trajectory(self):  # noqa: ANN201 - the log's Trajectory
        return self.reference.trajectory

    @property
    def annotations(self):  # noqa: ANN201 - the log's Annotations or None
        return self.reference.annotations

    @property
    def pose_tolerance_ns(self) -> int:
        return self.reference.pose_tolerance_ns

    @property
    def vector_map(self) -> VectorMap | None:
        return self.reference.vector_map

    @property
    def georeference(self) -> GeoReference | None:
        return self.reference.georeference

    def cuboids_at(self, timestamp_ns: int, city_SE3_ego: SE3 | None = None) -> Cuboids | None:  # noqa: N803
        return self.reference.cuboids_at(timestamp_ns, city_SE3_ego)

    # --- frames of all cameras -----------------------------------------------------------

    @cached_property
    def _order(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(camera, position in its sequence, moment) of every frame, in time order."""
        cams = np.concatenate([np.full(len(s), k) for k, s in enumerate(self.sequences)]).astype(np.int64)
        pos = np.concatenate([np.arange(len(s)) for s in self.sequences]).astype(np.int64)
        times = np.concatenate([s.timestamps_ns for s in self.sequences])
        order = np.lexsort((cams, times))
        return cams[order], pos[order], self._moments_of(times)[order]

    def _moments_of(self, times: np.ndarray) -> np.ndarray:
        ref = self.reference.timestamps_ns
        if len(ref) < 2:
            return np.zeros(len(times), dtype=np.int64)
        period = float(np.median(np.diff(ref)))
        # The nearest reference frame within half a period, counted on from the reference's
        # first frame (frames before it belong to moment 0; after its last, on past the end).
        return np.maximum(0, np.floor((times - ref[0]) / period + 0.5)).astype(np.int64)

    @property
    def timestamps_ns(self) -> np.ndarray:
        """(N,) int64 every camera's image times, in time order."""
        return np.sort(np.concatenate([s.timestamps_ns for s in self.sequences]))

    @property
    def image_paths(self) -> list[Path]:
        cams, pos, _ = self._order
        return [self.sequences[c].image_paths[p] for c, p in zip(cams, pos, strict=True)]

    def __len__(self) -> int:
        return sum(len(s) for s in self.sequences)

    def count(self, every: int = 1) -> int:
        """How many frames `frames(every=every)` visits (every camera's n-th frames)."""
        return sum(s.count(every) for s in self.sequences)

    @property
    def skipped(self) -> list[SkippedFrame]:
        """Frames the latest pass skipped, of every camera (`path` names the camera's image)."""
        return [s for seq in self.sequences for s in seq.skipped]

    def moments(self, every: int = 1) -> Iterator[Moment]:
        """The frames of every camera's `every`-th images, grouped in moments, in time
        order. Bad frames are skipped with a warning (and listed in `skipped`)."""
        if every < 1:
            raise FormatError(f"every must be >= 1, got {every}")
        for seq in self.sequences:
            seq.skipped.clear()
        cams, pos, moments = self._order
        keep = pos % every == 0
        cams, pos, moments = cams[keep], pos[keep], moments[keep]
        current: list[CameraFrame] = []
        current_moment = None
        for c, p, m in zip(cams.tolist(), pos.tolist(), moments.tolist(), strict=True):
            if m != current_moment and current:
                yield Moment(current_moment, current)
                current = []
            current_moment = m
            frame = self.sequences[c].load_frame(p)
            if frame is not None:
                current.append(replace(frame, moment=m))
        if current:
            yield Moment(current_moment, current)

    def frames(self, every: int = 1) -> Iterator[CameraFrame]:
        """Every camera's frames `::every`, in time order (see `moments`)."""
        for moment in self.moments(every):
            yield from moment.frames


def open_rig(path: str | Path, cameras: str | tuple[str, ...] | None = None) -> Rig:
    """Open a log's selected cameras (see the module's docstring for the selections).

    Raises:
        MissingFileError: the folder is no log.
        FormatError: no selected camera has images.
        CameraSelectionError: a selected camera is not in the log's calibration.
        CorruptFileError, FormatError: a file of the log is unreadable or malformed.
    """
    from hdmap.data import open_sequence

    selection = parse_selection(cameras) if cameras is None or isinstance(cameras, str) else tuple(cameras)
    base = open_sequence(path, None, require_images=False)
    names = resolve_selection(selection, base.calibrated_cameras, base.camera.name,
                              f"{base.root}: calibration")
    sequences, skipped = [], []
    for name in names:
        seq = base.with_camera(name)
        if len(seq) == 0:
            reason = f"{seq.image_folder}: no images" if seq.image_folder.is_dir() else \
                     f"{seq.image_folder}: no image folder"
            skipped.append(SkippedCamera(name, reason))
            log.warning("camera %s skipped: %s", name, reason)
        else:
            sequences.append(seq)
    if not sequences:
        raise FormatError(f"{base.root}: the log has no images for camera(s) {', '.join(names)} "
                          f"({'; '.join(s.reason for s in skipped)})")
    if skipped:
        log.warning("%d of %d selected cameras skipped (no images): %s", len(skipped), len(names),
                    ", ".join(s.name for s in skipped))
    return Rig(sequences, skipped)
