"""`Path2D`: a polyline parametrised by arc length (roads, lanes, driving routes)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Path2D:
    """A 2-D polyline with cumulative arc length.

    Attributes:
        points: (N, 2) vertices, N >= 2, consecutive vertices distinct.
    """

    points: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64).reshape(-1, 2)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
        p = p[keep]
        if len(p) < 2:
            raise ValueError("a path needs two distinct points")
        object.__setattr__(self, "points", p)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        object.__setattr__(self, "_s", s)

    @classmethod
    def static(cls, xy: np.ndarray, yaw_rad: float) -> Path2D:
        """A stub path at `xy` heading `yaw_rad`, for things that do not move."""
        d = np.array([np.cos(yaw_rad), np.sin(yaw_rad)]) * 0.01
        return cls(np.stack([xy, np.asarray(xy) + d]))

    @property
    def arc_length_m(self) -> np.ndarray:
        return self._s

    @property
    def length_m(self) -> float:
        return float(self._s[-1])

    def point_at(self, s_m: float | np.ndarray) -> np.ndarray:
        """Points at arc lengths `s_m` (clamped to the path)."""
        s = np.clip(s_m, 0.0, self.length_m)
        return np.stack([np.interp(s, self._s, self.points[:, 0]),
                         np.interp(s, self._s, self.points[:, 1])], axis=-1)

    def heading_at(self, s_m: float | np.ndarray) -> float | np.ndarray:
        """Heading of the segment containing each arc length."""
        s = np.clip(s_m, 0.0, self.length_m)
        i = np.clip(np.searchsorted(self._s, s, side="right") - 1, 0, len(self.points) - 2)
        d = self.points[i + 1] - self.points[i]
        return np.arctan2(d[..., 1], d[..., 0])

    def resampled(self, step_m: float) -> Path2D:
        n = max(2, int(np.ceil(self.length_m / step_m)) + 1)
        return Path2D(self.point_at(np.linspace(0.0, self.length_m, n)))

    def sub(self, s0_m: float, s1_m: float) -> Path2D:
        """The part between two arc lengths, keeping the vertices in between."""
        inner = self.points[(self._s > s0_m) & (self._s < s1_m)]
        return Path2D(np.vstack([self.point_at(s0_m), inner, self.point_at(s1_m)]))

    def reversed(self) -> Path2D:
        return Path2D(self.points[::-1])

    def normals(self) -> np.ndarray:
        """(N, 2) unit left normals at the vertices (averaged over adjacent segments)."""
        d = np.diff(self.points, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        t = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
        return np.column_stack([-t[:, 1], t[:, 0]])

    def offset(self, distance_m: float | np.ndarray) -> Path2D:
        """The parallel path `distance_m` to the left (negative: right); an (N,) array
        gives each vertex its own distance."""
        if np.ndim(distance_m):
            return Path2D(self.points + np.asarray(distance_m)[:, None] * self.normals())
        return Path2D(self.points + distance_m * self.normals())

    def curvature(self) -> np.ndarray:
        """(N,) unsigned curvature at the vertices (1 / radius), from turning angles."""
        d = np.diff(self.points, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        turn = np.abs(np.angle(np.exp(1j * np.diff(h))))
        seg = np.linalg.norm(d, axis=1)
        k = turn / np.maximum((seg[:-1] + seg[1:]) / 2, 1e-9)
        return np.concatenate([[0.0], k, [0.0]])
