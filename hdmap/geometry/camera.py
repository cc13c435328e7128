"""Pinhole camera model with its pose on the vehicle.

Pixel convention (OpenCV): pixel (u, v) = (column, row) has its centre at integer
coordinates; the image spans [-0.5, width - 0.5] x [-0.5, height - 0.5].
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hdmap.errors import FormatError
from hdmap.geometry.se3 import SE3


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Intrinsics, image size and extrinsics of one camera.

    Attributes:
        name: sensor name, e.g. "ring_front_center".
        fx_px, fy_px, cx_px, cy_px: focal lengths and principal point in pixels.
        width_px, height_px: image size the intrinsics belong to.
        ego_SE3_cam: camera pose in the ego frame (camera frame: x right, y down, z forward).
        distortion: radial coefficients (k1, k2, k3) as the calibration states them, kept as
            metadata. Projection here is the pinhole model: Argoverse 1 and 2 publish their
            images already undistorted, the coefficients for information only
            (argoverse-api#81, av2-api#219/#226), so images are used as stored.
    """

    name: str
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    ego_SE3_cam: SE3
    distortion: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        values = (self.fx_px, self.fy_px, self.cx_px, self.cy_px)
        if not all(np.isfinite(values)) or self.fx_px <= 0 or self.fy_px <= 0:
            raise FormatError(f"camera {self.name}: invalid intrinsics {values}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise FormatError(f"camera {self.name}: invalid image size "
                              f"{self.width_px}x{self.height_px}")
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        object.__setattr__(self, "distortion", tuple(float(k) for k in self.distortion))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width_px, self.height_px

    @property
    def is_distorted(self) -> bool:
        return any(k != 0.0 for k in self.distortion)

    @property
    def hfov_rad(self) -> float:
        """Full horizontal field of view through the image's outer pixel edges."""
        left = np.arctan((self.cx_px + 0.5) / self.fx_px)
        right = np.arctan((self.width_px - 0.5 - self.cx_px) / self.fx_px)
        return float(left + right)

    def project_cam(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) camera-frame points -> (N, 2) pixel (u, v) and (N,) depth z.

        Points at or behind the camera get NaN pixels.
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx_px * p[:, 0] / z + self.cx_px
            v = self.fy_px * p[:, 1] / z + self.cy_px
        uv = np.stack([u, v], axis=1)
        uv[z <= 1e-9] = np.nan
        return uv, z

    def project_ego(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) ego-frame points -> (N, 2) pixels and (N,) depth (see `project_cam`)."""
        return self.project_cam(self.ego_SE3_cam.inverse().transform_points(points_ego))

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: pixel coordinates fall inside the image."""
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u < self.width_px - 0.5) & (v >= -0.5) & (v < self.height_px - 0.5)

    def rays_cam(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) camera-frame ray directions with z = 1."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        x = (uv[:, 0] - self.cx_px) / self.fx_px
        y = (uv[:, 1] - self.cy_px) / self.fy_px
        return np.stack([x, y, np.ones_like(x)], axis=1)

    def unproject_to_ground(self, uv: np.ndarray, ground_z_m: float = 0.0) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) ego-frame points where their rays meet z = ground_z_m.

        Rays parallel to or pointing away from the ground give NaN.
        """
        rays_ego = self.rays_cam(uv) @ self.ego_SE3_cam.rotation.T
        origin = self.ego_SE3_cam.translation
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (ground_z_m - origin[2]) / rays_ego[:, 2]
        s[~(s > 0)] = np.nan
        return origin + s[:, None] * rays_ego

    def ground_homography(self) -> np.ndarray:
        """(3, 3) H mapping ego ground-plane points (x, y, 1) at z = 0 to pixels (u, v, 1)."""
        cam_SE3_ego = self.ego_SE3_cam.inverse()
        r, t = cam_SE3_ego.rotation, cam_SE3_ego.translation
        return self.K @ np.column_stack([r[:, 0], r[:, 1], t])

    def resized(self, width_px: int, height_px: int) -> PinholeCamera:
        """The camera after resizing its image to `width_px` x `height_px` (pixel centres
        kept consistent: u' + 0.5 = s (u + 0.5))."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return replace(
            self, fx_px=self.fx_px * sx, fy_px=self.fy_px * sy,
            cx_px=(self.cx_px + 0.5) * sx - 0.5, cy_px=(self.cy_px + 0.5) * sy - 0.5,
            width_px=width_px, height_px=height_px)

    def scaled(self, scale: float) -> PinholeCamera:
        """Resize by one factor, rounding the image size to whole pixels."""
        return self.resized(max(1, round(self.width_px * scale)), max(1, round(self.height_px * scale)))

    def cropped(self, left_px: int, top_px: int, width_px: int, height_px: int) -> PinholeCamera:
        """The camera seeing `image[top:top + height, left:left + width]`."""
        if width_px <= 0 or height_px <= 0:
            raise FormatError(f"crop size must be positive, got {width_px}x{height_px}")
        return replace(self, cx_px=self.cx_px - left_px, cy_px=self.cy_px - top_px,
                       width_px=width_px, height_px=height_px)

    def undistorted(self) -> PinholeCamera:
        """The same camera with zero distortion coefficients (keeping K), e.g. for rendered images."""
        return replace(self, distortion=(0.0, 0.0, 0.0))
