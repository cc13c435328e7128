"""Ground-truth BEV layers rasterised from a log's vector map and cuboids.

A cell is labelled when its centre lies inside a polygon (rasterio's rasteriser with
`all_touched=False`), which makes labels exact to the cell: a polygon edge decides each
cell by the cell's centre alone.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from rasterio import features
from rasterio.transform import Affine

from hdmap.data.records import CameraFrame, Cuboids, VectorMap
from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

if TYPE_CHECKING:
    from hdmap.data.sequence import Sequence

DRIVABLE = "drivable"


@dataclass(frozen=True)
class LayerClass:
    """One BEV layer: the drivable area (`categories` empty) or a set of cuboid categories."""

    name: str
    categories: frozenset[str] = frozenset()

    @property
    def is_drivable(self) -> bool:
        return self.name == DRIVABLE


_VEHICLE = frozenset({"REGULAR_VEHICLE"})
_LARGE_VEHICLE = frozenset({"LARGE_VEHICLE", "BOX_TRUCK", "TRUCK", "TRUCK_CAB"})
_BUS = frozenset({"BUS", "SCHOOL_BUS", "ARTICULATED_BUS"})
_TRAILER = frozenset({"VEHICULAR_TRAILER"})
_MOTORCYCLE = frozenset({"MOTORCYCLE", "MOTORCYCLIST"})
_BICYCLE = frozenset({"BICYCLE", "BICYCLIST", "WHEELED_RIDER"})
_PEDESTRIAN = frozenset({"PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"})

# The binary "vehicle" layer covers four-wheeled and larger vehicles (cars, trucks,
# buses, trailers); two-wheelers are not counted as vehicles.
CLASS_SETS: dict[str, tuple[LayerClass, ...]] = {
    "default": (
        LayerClass(DRIVABLE),
        LayerClass("vehicle", _VEHICLE | _LARGE_VEHICLE | _BUS | _TRAILER),
    ),
    # The multi-class Argoverse set of the PON protocol.
    "argoverse": (
        LayerClass(DRIVABLE), LayerClass("vehicle", _VEHICLE),
        LayerClass("pedestrian", _PEDESTRIAN), LayerClass("large_vehicle", _LARGE_VEHICLE),
        LayerClass("bicycle", _BICYCLE), LayerClass("bus", _BUS),
        LayerClass("trailer", _TRAILER), LayerClass("motorcycle", _MOTORCYCLE),
    ),
}


def class_set(name: str) -> tuple[LayerClass, ...]:
    if name not in CLASS_SETS:
        raise ConfigError(f"unknown class set {name!r}; expected one of {sorted(CLASS_SETS)}")
    return CLASS_SETS[name]


@dataclass(frozen=True, eq=False)
class BevLabels:
    """Ground truth of one frame on a `BevGrid`.

    Attributes:
        masks: (C, H, W) bool, one layer per class of `classes`.
        visible: (H, W) bool, cells inside the camera's field of view.
        classes: names of the layers.
    """

    masks: np.ndarray
    visible: np.ndarray
    classes: tuple[str, ...]


# rasterio's pixel (col, row) spans [col, col + 1) x [row, row + 1); BevGrid cell centres
# sit at integers, so cell coordinates are shifted by half a cell.
_HALF_CELL = np.array([0.5, 0.5])


class GroundTruthRasterizer:
    """Rasterises map and cuboids into the BEV of one camera; reusable across frames."""

    def __init__(self, grid: BevGrid, camera: PinholeCamera, classes: tuple[LayerClass, ...]):
        self.grid = grid
        self.camera = camera
        self.classes = classes
        self.visible = grid.visibility_mask(camera)
        self._bev_SE3_ego = grid.ego_SE3_bev(camera).inverse()
        self._cell_from_bev = grid.cell_from_bev_matrix()
        # Anything further than this from the ego origin cannot touch the grid.
        corners = grid.cell_to_bev(np.array([[-0.5, -0.5], [-0.5, grid.cols - 0.5],
                                             [grid.rows - 0.5, -0.5], [grid.rows - 0.5, grid.cols - 0.5]]))
        ego = grid.ego_SE3_bev(camera).transform_points(np.column_stack([corners, np.zeros(4)]))
        self._reach_m = float(np.linalg.norm(ego[:, :2], axis=1).max())

    def _to_cells(self, points_ego_xy: np.ndarray) -> np.ndarray:
        """(N, 2) ego x/y -> (N, 2) rasterio pixel coordinates (col, row)."""
        pts = np.column_stack([points_ego_xy, np.zeros(len(points_ego_xy))])
        bev = self._bev_SE3_ego.transform_points(pts)[:, :2]
        m = self._cell_from_bev
        return bev @ m[:2, :2].T + m[:2, 2] + _HALF_CELL

    def _rasterize(self, polygons_ego_xy: list[np.ndarray]) -> np.ndarray:
        shapes = [({"type": "Polygon", "coordinates": [self._to_cells(p).tolist()]}, 1)
                  for p in polygons_ego_xy if len(p) >= 3]
        if not shapes:
            return np.zeros(self.grid.shape, dtype=bool)
        raster = features.rasterize(shapes, out_shape=self.grid.shape, transform=Affine.identity(),
                                    fill=0, all_touched=False, dtype="uint8")
        return raster.astype(bool)

    def drivable_polygons_ego(self, vector_map: VectorMap, city_SE3_ego: SE3) -> list[np.ndarray]:  # noqa: N803
        ego_SE3_city = city_SE3_ego.inverse()
        centre = city_SE3_ego.translation[:2]
        out = []
        for area in vector_map.drivable_areas:
            xy = area[:, :2]
            lo, hi = xy.min(0), xy.max(0)
            # Skip polygons whose bounding box is out of reach of the grid.
            if (np.maximum(lo - centre, 0) ** 2 + np.maximum(centre - hi, 0) ** 2).sum() > self._reach_m ** 2:
                continue
            out.append(ego_SE3_city.transform_points(area)[:, :2])
        return out

    def __call__(self, city_SE3_ego: SE3, vector_map: VectorMap | None,  # noqa: N803
                 cuboids_ego: Cuboids | None) -> BevLabels:
        """Labels of one frame. A class without a source (no map, no cuboids) is all zero."""
        masks = np.zeros((len(self.classes), *self.grid.shape), dtype=bool)
        footprints = cuboids_ego.footprints_xy() if cuboids_ego is not None else np.zeros((0, 4, 2))
        for i, cls in enumerate(self.classes):
            if cls.is_drivable:
                if vector_map is not None:
                    masks[i] = self._rasterize(self.drivable_polygons_ego(vector_map, city_SE3_ego))
            elif len(footprints):
                keep = np.isin(cuboids_ego.categories, list(cls.categories))
                masks[i] = self._rasterize(list(footprints[keep]))
        return BevLabels(masks, self.visible, tuple(c.name for c in self.classes))


def labelled_frames(sequence: Sequence, classes: tuple[LayerClass, ...], grid: BevGrid | None = None,
                    every: int = 1) -> Iterator[tuple[CameraFrame, BevLabels]]:
    """Frames of `sequence` with their ground truth (bad frames are skipped by the
    sequence, with a warning)."""
    grid = grid or BevGrid()
    vector_map = sequence.vector_map
    rasterizer: GroundTruthRasterizer | None = None
    for frame in sequence.frames(every=every):
        cam = frame.camera
        if rasterizer is None or not same_camera(rasterizer.camera, cam):
            rasterizer = GroundTruthRasterizer(grid, cam, classes)
        cuboids = sequence.cuboids_at(frame.timestamp_ns, frame.city_SE3_ego)
        yield frame, rasterizer(frame.city_SE3_ego, vector_map, cuboids)


def same_camera(a: PinholeCamera, b: PinholeCamera) -> bool:
    return (a is b or ((a.fx_px, a.fy_px, a.cx_px, a.cy_px, a.size) == (b.fx_px, b.fy_px, b.cx_px, b.cy_px, b.size)
                       and np.array_equal(a.ego_SE3_cam.as_matrix(), b.ego_SE3_cam.as_matrix())))
