"""Typed records passed between the data layer and the rest of hdmap, and the value checks
the readers share before building them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hdmap.errors import FormatError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3

# Stored rotations are unit quaternions up to float rounding; a norm further off means a
# damaged value (e.g. a flipped exponent bit), which normalising would hide.
UNIT_QUATERNION_TOLERANCE = 1e-3


def check_unit_quaternions(quats_wxyz: np.ndarray, source: str) -> np.ndarray:
    """(N, 4) quaternions as stored -> the same, normalised, float64.

    Raises:
        FormatError: a quaternion is not finite or its norm is not 1 (within
            `UNIT_QUATERNION_TOLERANCE`); the message names `source` and the first bad rows.
    """
    q = np.asarray(quats_wxyz, dtype=np.float64).reshape(-1, 4)
    with np.errstate(over="ignore", invalid="ignore"):
        norms = np.linalg.norm(q, axis=1)
        bad = ~(np.isfinite(q).all(axis=1) & (np.abs(norms - 1.0) <= UNIT_QUATERNION_TOLERANCE))
    if bad.any():
        rows = np.flatnonzero(bad)
        raise FormatError(f"{source}: rows {rows[:5].tolist()} hold quaternions {q[rows[0]].tolist()} "
                          f"(norm {norms[rows[0]]:.6g}); expected finite unit quaternions (w, x, y, z)")
    return q / norms[:, None]


def check_boxes(sizes_m: np.ndarray, centers_m: np.ndarray, source: str) -> None:
    """Refuse cuboid rows with non-finite values or negative sizes (FormatError naming `source`)."""
    bad = ~(np.isfinite(sizes_m).all(axis=1) & np.isfinite(centers_m).all(axis=1) & (sizes_m >= 0).all(axis=1))
    if bad.any():
        rows = np.flatnonzero(bad)
        raise FormatError(f"{source}: cuboid rows {rows[:5].tolist()} have size {sizes_m[rows[0]].tolist()} "
                          f"at {centers_m[rows[0]].tolist()}; expected finite centres and sizes >= 0")


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera image with everything needed to place it.

    Attributes:
        timestamp_ns: camera exposure time.
        image: (H, W, 3) uint8 RGB as stored (Argoverse publishes undistorted images),
            matching `camera`'s size.
        camera: intrinsics/extrinsics valid for `image`.
        city_SE3_ego: ego pose interpolated at `timestamp_ns`.
        index: position of the frame in its sequence.
        jpeg: the stored JPEG file of `image` (None for a PNG), so a recording can keep it
            instead of encoding it again.
        moment: the round of the log's cameras the frame belongs to (`hdmap.data.rig`);
            for one camera, its `index`.
    """

    timestamp_ns: int
    image: np.ndarray
    camera: PinholeCamera
    city_SE3_ego: SE3
    index: int = 0
    jpeg: bytes | None = None
    moment: int | None = None

    def __post_init__(self) -> None:
        if self.moment is None:
            object.__setattr__(self, "moment", self.index)

    @property
    def city_SE3_cam(self) -> SE3:  # noqa: N802
        return self.city_SE3_ego.compose(self.camera.ego_SE3_cam)


@dataclass(frozen=True, eq=False)
class Cuboids:
    """3-D boxes in one frame (ego frame unless said otherwise).

    Attributes:
        categories: (N,) str, Argoverse 2 category names (e.g. "REGULAR_VEHICLE").
        track_ids: (N,) str.
        sizes_m: (N, 3) float64 length (x), width (y), height (z).
        centers_m: (N, 3) float64 box centres.
        rotations: (N, 3, 3) float64 box orientations (box x along its length).
    """

    categories: np.ndarray
    track_ids: np.ndarray
    sizes_m: np.ndarray
    centers_m: np.ndarray
    rotations: np.ndarray

    def __len__(self) -> int:
        return len(self.categories)

    @classmethod
    def empty(cls) -> Cuboids:
        return cls(np.array([], dtype=object), np.array([], dtype=object), np.zeros((0, 3)),
                   np.zeros((0, 3)), np.zeros((0, 3, 3)))

    @classmethod
    def concat(cls, parts: list[Cuboids]) -> Cuboids:
        parts = [p for p in parts if len(p)] or [cls.empty()]
        return cls(np.concatenate([p.categories for p in parts]).astype(object),
                   np.concatenate([p.track_ids for p in parts]).astype(object),
                   np.concatenate([p.sizes_m for p in parts]),
                   np.concatenate([p.centers_m for p in parts]),
                   np.concatenate([p.rotations for p in parts]))

    def transformed(self, dst_SE3_src: SE3) -> Cuboids:  # noqa: N803
        return Cuboids(
            self.categories, self.track_ids, self.sizes_m,
            dst_SE3_src.transform_points(self.centers_m),
            np.einsum("ij,njk->nik", dst_SE3_src.rotation, self.rotations))

    def select(self, mask: np.ndarray) -> Cuboids:
        return Cuboids(self.categories[mask], self.track_ids[mask], self.sizes_m[mask],
                       self.centers_m[mask], self.rotations[mask])

    def corners(self) -> np.ndarray:
        """(N, 8, 3) box corners; the first four are the bottom face, counter-clockwise
        seen from above (front-left, rear-left, rear-right, front-right)."""
        signs = np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1],
                          [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]], dtype=np.float64)
        local = signs[None] * self.sizes_m[:, None, :] / 2
        return np.einsum("nij,nkj->nki", self.rotations, local) + self.centers_m[:, None, :]

    def footprints_xy(self) -> np.ndarray:
        """(N, 4, 2) bottom-face corners projected on the x/y plane."""
        return self.corners()[:, :4, :2]


# Argoverse 2 mark types are `[DOUBLE_|SOLID_|DASH_]<STYLE>_<COLOUR>`; the painted ones are
# white or yellow (SOLID_BLUE marks parking, not lanes; NONE and UNKNOWN paint nothing).
PAINTED_COLORS = ("white", "yellow")
_STYLE_WORDS = {"SOLID": "solid", "DASH": "dashed", "DASHED": "dashed"}


@dataclass(frozen=True)
class LaneMark:
    """A painted lane boundary's look, parsed from an Argoverse 2 mark type.

    Attributes:
        color: "white" or "yellow".
        lines: style of each painted line, left to right seen along the boundary's
            direction: ("solid",), ("dashed",), or two entries for double lines
            (DASH_SOLID_* is dashed left, solid right).
    """

    color: str
    lines: tuple[str, ...]

    @property
    def style(self) -> str:
        """The style as DESIGN.md spells it: solid, dashed, double_solid, double_dashed,
        solid_dashed, dashed_solid."""
        if len(self.lines) == 1:
            return self.lines[0]
        if self.lines[0] == self.lines[1]:
            return f"double_{self.lines[0]}"
        return "_".join(self.lines)

    @classmethod
    def parse(cls, mark_type: str) -> LaneMark | None:
        """The mark of an Argoverse 2 mark type, None when nothing white or yellow is painted."""
        words = mark_type.upper().split("_")
        color = words[-1].lower()
        if color not in PAINTED_COLORS or len(words) < 2:
            return None
        styles = words[:-1]
        if styles[0] == "DOUBLE" and len(styles) == 2:
            styles = [styles[1], styles[1]]
        if not styles or len(styles) > 2 or any(w not in _STYLE_WORDS for w in styles):
            return None
        return cls(color, tuple(_STYLE_WORDS[w] for w in styles))


@dataclass(frozen=True)
class LaneSegment:
    """A lane of the vector map (city frame).

    Attributes:
        id: map element id.
        left_boundary_m, right_boundary_m: (N, 3) polylines.
        left_mark_type, right_mark_type: Argoverse 2 mark types ("DASHED_WHITE", "NONE", ...).
        is_intersection: lies inside an intersection.
        lane_type: "VEHICLE", "BUS" or "BIKE".
        successors: ids of the lanes that continue this one (Argoverse 2 `successors`;
            some may lie outside the log's map).
        left_neighbor_id, right_neighbor_id: the lane beside it, or None.
    """

    id: int
    left_boundary_m: np.ndarray
    right_boundary_m: np.ndarray
    left_mark_type: str = "NONE"
    right_mark_type: str = "NONE"
    is_intersection: bool = False
    lane_type: str = "VEHICLE"
    successors: tuple[int, ...] = ()
    left_neighbor_id: int | None = None
    right_neighbor_id: int | None = None


@dataclass(frozen=True)
class VectorMap:
    """The log's vector map in the city frame.

    Attributes:
        drivable_areas: list of (N, 3) closed polygon boundaries (no repeated end point).
        lane_segments: lanes with their boundaries.
        pedestrian_crossings: list of ((N, 3) edge1, (N, 3) edge2) pairs.
        source: file it came from.
    """

    drivable_areas: list[np.ndarray]
    lane_segments: list[LaneSegment] = field(default_factory=list)
    pedestrian_crossings: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    source: str = ""


@dataclass(frozen=True)
class CameraImagesInfo:
    """The images of one calibrated camera: how many, and their median rate (None for
    fewer than two)."""

    name: str
    frames: int
    rate_hz: float | None


@dataclass(frozen=True)
class SequenceInfo:
    """Summary of a log, as `hdmap inspect` prints it.

    `image_size` is the (width, height) of the stored images (read from the first one
    that decodes; None without images), `calibrated_size` the size the calibration
    describes. They differ when images were stored resized. `duration_s` and
    `path_length_m` span the camera's frames (0 without images); the `poses_*` fields span
    every pose of the log; `poses_tilted` counts those tilted more than
    `hdmap.data.sequence.MAX_EGO_TILT_DEG` from level. Map and annotation counts are None
    when the log has none.
    """

    path: str
    format: str
    log_id: str
    city: str
    camera: str
    image_size: tuple[int, int] | None
    calibrated_size: tuple[int, int]
    num_frames: int
    duration_s: float
    path_length_m: float
    has_map: bool
    has_annotations: bool
    georeferenced: bool
    has_images: bool = True
    calibrated_cameras: tuple[str, ...] = ()
    num_poses: int = 0
    poses_duration_s: float = 0.0
    poses_path_length_m: float = 0.0
    poses_tilted: int = 0
    map_drivable_areas: int | None = None
    map_lane_segments: int | None = None
    map_pedestrian_crossings: int | None = None
    annotation_sweeps: int | None = None
    annotation_cuboids: int | None = None
    cameras: tuple[CameraImagesInfo, ...] = ()
