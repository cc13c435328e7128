"""Timestamped poses and their interpolation (linear translation, SLERP rotation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hdmap.errors import FormatError, PoseError
from hdmap.geometry.se3 import SE3

# A pose may be held past the first/last sample by this much (one 20 Hz camera period),
# never further: extrapolating a vehicle's motion is guessing.
DEFAULT_TOLERANCE_NS = 50_000_000


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses `city_SE3_ego` sampled at strictly increasing timestamps.

    Attributes:
        timestamps_ns: (N,) int64, strictly increasing.
        quats_wxyz: (N, 4) float64 unit quaternions.
        translations_m: (N, 3) float64.
        source: where the poses came from, for error messages.
    """

    timestamps_ns: np.ndarray
    quats_wxyz: np.ndarray
    translations_m: np.ndarray
    source: str = "<poses>"

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps_ns, dtype=np.int64).reshape(-1)
        q = np.asarray(self.quats_wxyz, dtype=np.float64).reshape(-1, 4)
        p = np.asarray(self.translations_m, dtype=np.float64).reshape(-1, 3)
        if not len(t) == len(q) == len(p):
            raise FormatError(f"{self.source}: {len(t)} timestamps but {len(q)} rotations "
                              f"and {len(p)} translations")
        if len(t) == 0:
            raise FormatError(f"{self.source}: no poses; expected at least one")
        if not (np.isfinite(q).all() and np.isfinite(p).all()):
            bad = np.flatnonzero(~(np.isfinite(q).all(1) & np.isfinite(p).all(1)))
            raise FormatError(f"{self.source}: pose rows {bad[:5].tolist()} contain NaN or "
                              "infinite values; expected finite quaternions and translations")
        norms = np.linalg.norm(q, axis=1)
        if (norms < 1e-9).any():
            raise FormatError(f"{self.source}: zero-length quaternion at rows "
                              f"{np.flatnonzero(norms < 1e-9)[:5].tolist()}")
        if len(t) > 1 and not (np.diff(t) > 0).all():
            row = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise FormatError(f"{self.source}: timestamps must be strictly increasing; row {row} "
                              f"({t[row]}) follows {t[row - 1]}")
        q = q / norms[:, None]
        for name, value in (("timestamps_ns", t), ("quats_wxyz", q), ("translations_m", p)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        rotations = Rotation.from_quat(q[:, [1, 2, 3, 0]])
        # Slerp needs two key times; a single pose is served without interpolation. Times
        # are made relative to the first: absolute ns do not fit a float64 exactly.
        slerp = Slerp((t - t[0]).astype(np.float64), rotations) if len(t) > 1 else None
        object.__setattr__(self, "_slerp", slerp)
        object.__setattr__(self, "_rotations", rotations)

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    @property
    def start_ns(self) -> int:
        return int(self.timestamps_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.timestamps_ns[-1])

    def covers(self, timestamp_ns: int, tolerance_ns: int = DEFAULT_TOLERANCE_NS) -> bool:
        return self.start_ns - tolerance_ns <= timestamp_ns <= self.end_ns + tolerance_ns

    def at(self, timestamp_ns: int, tolerance_ns: int = DEFAULT_TOLERANCE_NS) -> SE3:
        """The pose at `timestamp_ns`, interpolated between the two nearest samples.

        Raises:
            PoseError: the timestamp is further than `tolerance_ns` outside the samples.
        """
        t = int(timestamp_ns)
        if not self.covers(t, tolerance_ns):
            raise PoseError(
                f"{self.source}: no pose for timestamp {t} ns; poses cover "
                f"{self.start_ns}..{self.end_ns} ns (tolerance {tolerance_ns / 1e6:.0f} ms)")
        tc = min(max(t, self.start_ns), self.end_ns)
        if self._slerp is None:
            return SE3(self._rotations.as_matrix()[0], self.translations_m[0])
        i = int(np.clip(np.searchsorted(self.timestamps_ns, tc, side="right") - 1, 0, len(self) - 2))
        t0, t1 = self.timestamps_ns[i], self.timestamps_ns[i + 1]
        alpha = (tc - t0) / (t1 - t0)
        translation = (1 - alpha) * self.translations_m[i] + alpha * self.translations_m[i + 1]
        rotation = self._slerp(float(tc - self.start_ns)).as_matrix()
        return SE3(rotation, translation)

    def tilts_deg(self) -> np.ndarray:
        """(N,) the angle between each pose's z axis and its frame's z axis, in degrees:
        0 for a level pose, 180 for one upside down."""
        _, x, y, _ = self.quats_wxyz.T
        return np.degrees(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))

    def path_length_m(self, start_ns: int | None = None, end_ns: int | None = None) -> float:
        """Length of the polyline through the translations between two times (x/y/z)."""
        t = self.timestamps_ns
        keep = np.ones(len(t), dtype=bool)
        if start_ns is not None:
            keep &= t >= start_ns
        if end_ns is not None:
            keep &= t <= end_ns
        p = self.translations_m[keep]
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
