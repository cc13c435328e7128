"""Rigid transforms: `SE3` in 3-D and `Sim2` (rotation, translation, scale) in 2-D.

Names read right to left: `city_SE3_ego.transform_points(p_ego)` gives city points, and
`city_SE3_cam = city_SE3_ego.compose(ego_SE3_cam)`. Quaternions are `wxyz` (Argoverse
order); scipy (which wants `xyzw`) does the quaternion maths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hdmap.errors import FormatError


def quat_wxyz_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions, w first -> (..., 3, 3) rotation matrices."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def matrix_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions, w first, w >= 0."""
    xyzw = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    wxyz = xyzw[..., [3, 0, 1, 2]]
    return np.where(wxyz[..., :1] < 0, -wxyz, wxyz)


def yaw_to_matrix(yaw_rad: float) -> np.ndarray:
    """Rotation about +z by `yaw_rad`, as a 3x3 matrix."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform `p_dst = rotation @ p_src + translation`.

    Attributes:
        rotation: (3, 3) float64 rotation matrix.
        translation: (3,) float64 translation in metres.
    """

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        rotation = np.array(self.rotation, dtype=np.float64).reshape(3, 3)
        translation = np.array(self.translation, dtype=np.float64).reshape(3)
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            raise FormatError(f"SE3 needs finite values, got R={rotation}, t={translation}")
        rotation.setflags(write=False)
        translation.setflags(write=False)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    @classmethod
    def identity(cls) -> SE3:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_quat_wxyz(cls, quat_wxyz: np.ndarray, translation: np.ndarray) -> SE3:
        """Build from a `wxyz` quaternion (normalised here) and a translation."""
        q = np.asarray(quat_wxyz, dtype=np.float64)
        norm = np.linalg.norm(q)
        if not np.isfinite(q).all() or norm < 1e-9:
            raise FormatError(f"quaternion must be finite and non-zero, got {q}")
        return cls(quat_wxyz_to_matrix(q / norm), translation)

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> SE3:
        """Build from a (4, 4) homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def from_yaw(cls, yaw_rad: float, translation: np.ndarray) -> SE3:
        return cls(yaw_to_matrix(yaw_rad), translation)

    @property
    def quat_wxyz(self) -> np.ndarray:
        return matrix_to_quat_wxyz(self.rotation)

    @property
    def yaw_rad(self) -> float:
        """Heading of the transformed +x axis in the destination x/y plane."""
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))

    def as_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def compose(self, other: SE3) -> SE3:
        """`a_SE3_c = a_SE3_b.compose(b_SE3_c)`."""
        return SE3(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def inverse(self) -> SE3:
        rt = self.rotation.T
        return SE3(rt, -rt @ self.translation)

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points in the source frame -> (N, 3) in the destination frame."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation.T + self.translation

    def ground_projection(self) -> SE3:
        """The yaw-only transform at z = 0 that keeps this transform's x/y position and the
        heading of the x axis projected onto the ground plane (roll and pitch dropped)."""
        return SE3.from_yaw(self.yaw_rad, [self.translation[0], self.translation[1], 0.0])

    def __repr__(self) -> str:
        t = np.array2string(self.translation, precision=3)
        return f"SE3(yaw={np.degrees(self.yaw_rad):.2f} deg, t={t})"


@dataclass(frozen=True, eq=False)
class Sim2:
    """A 2-D similarity `p_dst = scale * R(theta) @ p_src + translation`.

    Attributes:
        theta_rad: rotation angle.
        translation: (2,) translation in destination units.
        scale: positive scale factor (destination units per source unit).
    """

    theta_rad: float
    translation: np.ndarray
    scale: float = 1.0

    def __post_init__(self) -> None:
        translation = np.array(self.translation, dtype=np.float64).reshape(2)
        if not (np.isfinite(translation).all() and np.isfinite(self.theta_rad)):
            raise FormatError("Sim2 needs finite values")
        if not self.scale > 0:
            raise FormatError(f"Sim2 scale must be positive, got {self.scale}")
        translation.setflags(write=False)
        object.__setattr__(self, "translation", translation)
        object.__setattr__(self, "theta_rad", float(self.theta_rad))
        object.__setattr__(self, "scale", float(self.scale))

    @classmethod
    def identity(cls) -> Sim2:
        return cls(0.0, np.zeros(2), 1.0)

    @classmethod
    def from_se3(cls, se3: SE3) -> Sim2:
        """Ground-plane part of an SE3: its yaw and x/y translation."""
        return cls(se3.yaw_rad, se3.translation[:2], 1.0)

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        return np.array([[c, -s], [s, c]])

    def as_matrix(self) -> np.ndarray:
        """(3, 3) homogeneous matrix."""
        m = np.eye(3)
        m[:2, :2] = self.scale * self.rotation
        m[:2, 2] = self.translation
        return m

    def compose(self, other: Sim2) -> Sim2:
        """`a_Sim2_c = a_Sim2_b.compose(b_Sim2_c)`."""
        t = self.scale * self.rotation @ other.translation + self.translation
        return Sim2(self.theta_rad + other.theta_rad, t, self.scale * other.scale)

    def inverse(self) -> Sim2:
        inv_scale = 1.0 / self.scale
        t = -inv_scale * self.rotation.T @ self.translation
        return Sim2(-self.theta_rad, t, inv_scale)

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) points -> (N, 2) points."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation
