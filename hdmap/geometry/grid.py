"""`BevGrid`: the bird's-eye-view raster attached to a camera, and the only place that
converts BEV cells to metres and back.

The BEV frame lies on the ground (ego z = 0) below the camera: origin at the camera's
ground point, x along the camera's optical axis projected on the ground, y to the left,
z up. Camera roll and pitch are ignored when placing the BEV (flat ground, yaw only).

Array layout `[C, H, W]`: row 0 is the far edge, the camera sits at the bottom centre,
columns run left to right as seen from the camera. Cell (row, col) has its centre at
integer coordinates (the OpenCV pixel convention), so the grid spans
[-0.5, W - 0.5] x [-0.5, H - 0.5] in cell coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3


@dataclass(frozen=True)
class BevGrid:
    """A ground-plane grid in front of the camera.

    Attributes:
        forward_m: depth covered ahead of the camera.
        width_m: lateral extent, centred on the optical axis.
        rows, cols: cells along forward (H) and lateral (W).
    """

    forward_m: float = 40.0
    width_m: float = 40.0
    rows: int = 256
    cols: int = 256

    def __post_init__(self) -> None:
        if not (self.forward_m > 0 and self.width_m > 0 and self.rows > 0 and self.cols > 0):
            raise ConfigError(f"BevGrid needs positive extents and sizes, got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows, self.cols

    @property
    def cell_forward_m(self) -> float:
        return self.forward_m / self.rows

    @property
    def cell_lateral_m(self) -> float:
        return self.width_m / self.cols

    def cell_from_bev_matrix(self) -> np.ndarray:
        """(3, 3) affine taking BEV metres (x, y, 1) to cell coordinates (col, row, 1)."""
        return np.array([
            [0.0, -1.0 / self.cell_lateral_m, self.cols / 2 - 0.5],
            [-1.0 / self.cell_forward_m, 0.0, self.rows - 0.5],
            [0.0, 0.0, 1.0],
        ])

    def bev_to_cell(self, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) BEV metres (x forward, y left) -> (N, 2) continuous (row, col)."""
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        row = self.rows - 0.5 - xy[:, 0] / self.cell_forward_m
        col = self.cols / 2 - 0.5 - xy[:, 1] / self.cell_lateral_m
        return np.stack([row, col], axis=1)

    def cell_to_bev(self, row_col: np.ndarray) -> np.ndarray:
        """(N, 2) continuous (row, col) -> (N, 2) BEV metres (x forward, y left)."""
        rc = np.asarray(row_col, dtype=np.float64).reshape(-1, 2)
        x = (self.rows - 0.5 - rc[:, 0]) * self.cell_forward_m
        y = (self.cols / 2 - 0.5 - rc[:, 1]) * self.cell_lateral_m
        return np.stack([x, y], axis=1)

    def cell_centers_bev(self) -> np.ndarray:
        """(H, W, 2) BEV metres of every cell centre."""
        rows, cols = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        rc = np.stack([rows.ravel(), cols.ravel()], axis=1)
        return self.cell_to_bev(rc).reshape(self.rows, self.cols, 2)

    @staticmethod
    def ego_SE3_bev(camera: PinholeCamera) -> SE3:  # noqa: N802 - frame names
        """Pose of the BEV frame in the ego frame for `camera` (yaw of its optical axis,
        position of its ground point)."""
        r, t = camera.ego_SE3_cam.rotation, camera.ego_SE3_cam.translation
        yaw = float(np.arctan2(r[1, 2], r[0, 2]))
        return SE3.from_yaw(yaw, [t[0], t[1], 0.0])

    def cell_centers_ego(self, camera: PinholeCamera) -> np.ndarray:
        """(H, W, 3) ego-frame points (z = 0) of every cell centre."""
        xy = self.cell_centers_bev().reshape(-1, 2)
        pts = np.column_stack([xy, np.zeros(len(xy))])
        return self.ego_SE3_bev(camera).transform_points(pts).reshape(self.rows, self.cols, 3)

    def visibility_mask(self, camera: PinholeCamera, bev_camera: PinholeCamera | None = None) -> np.ndarray:
        """(H, W) bool: cells whose centre on the ground projects inside the image, in front
        of the camera. This is the camera's field of view (horizontal and vertical) on
        flat ground, in the BEV of `bev_camera` (None: `camera`'s own)."""
        cells = self.cell_centers_ego(bev_camera if bev_camera is not None else camera)
        uv, depth = camera.project_ego(cells.reshape(-1, 3))
        return (camera.in_image(uv) & (depth > 0)).reshape(self.rows, self.cols)
