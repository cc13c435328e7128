"""Cuboid annotations of a log, queried at any timestamp.

Annotations come at lidar sweep times (10 Hz) in the ego frame of that sweep. They are
stored here in the city frame, so a query at a camera timestamp moves each tracked box
between its two neighbouring sweeps (linear centre, SLERP rotation) and returns it in the
ego frame of the query time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hdmap.data.records import Cuboids
from hdmap.errors import FormatError, PoseError
from hdmap.geometry.se3 import SE3

# A sweep further than this from the query time is not used (two 10 Hz periods).
SWEEP_TOLERANCE_NS = 200_000_000


@dataclass(frozen=True, eq=False)
class Annotations:
    """All cuboids of a log in the city frame, grouped by sweep.

    Attributes:
        sweep_timestamps_ns: (S,) sorted unique sweep times.
        sweep_starts: (S + 1,) row offsets of each sweep into the row arrays.
        cuboids_city: every row, ordered by sweep, in the city frame.
    """

    sweep_timestamps_ns: np.ndarray
    sweep_starts: np.ndarray
    cuboids_city: Cuboids

    @classmethod
    def from_rows(cls, timestamps_ns: np.ndarray, cuboids_ego: Cuboids,
                  city_SE3_ego_at: Callable[[int], SE3], source: str | None = None) -> Annotations:  # noqa: N803
        """Group rows by timestamp and move each sweep into the city frame with
        `city_SE3_ego_at(timestamp_ns) -> SE3`.

        Args:
            timestamps_ns: (N,) sweep time of each row.
            cuboids_ego: the N rows, each in the ego frame of its sweep.
            city_SE3_ego_at: the ego pose at a time; raises PoseError where it has none.
            source: the annotation file; given, a sweep without a pose is a FormatError
                naming it (the sweep times are what is wrong, not the poses).

        Raises:
            PoseError, FormatError: a sweep has no ego pose.
        """
        order = np.argsort(timestamps_ns, kind="stable")
        ts = np.asarray(timestamps_ns, dtype=np.int64)[order]
        rows = cuboids_ego.select(order)
        sweeps, starts = np.unique(ts, return_index=True)
        starts = np.append(starts, len(ts))
        centers = np.empty_like(rows.centers_m)
        rotations = np.empty_like(rows.rotations)
        for i, t in enumerate(sweeps):
            sl = slice(starts[i], starts[i + 1])
            try:
                pose = city_SE3_ego_at(int(t))
            except PoseError as err:
                if source is None:
                    raise
                raise FormatError(f"{source}: cuboid sweep at {int(t)} ns has no ego pose ({err})") from err
            centers[sl] = pose.transform_points(rows.centers_m[sl])
            rotations[sl] = np.einsum("ij,njk->nik", pose.rotation, rows.rotations[sl])
        city = Cuboids(rows.categories, rows.track_ids, rows.sizes_m, centers, rotations)
        return cls(sweeps, starts, city)

    def __len__(self) -> int:
        return len(self.sweep_timestamps_ns)

    def _sweep(self, i: int) -> Cuboids:
        sl = np.arange(self.sweep_starts[i], self.sweep_starts[i + 1])
        return self.cuboids_city.select(sl)

    def city_cuboids_at(self, timestamp_ns: int,
                        tolerance_ns: int = SWEEP_TOLERANCE_NS) -> Cuboids:
        """Cuboids in the city frame at `timestamp_ns`; empty when no sweep is near."""
        ts = self.sweep_timestamps_ns
        if len(ts) == 0:
            return Cuboids.empty()
        t = int(timestamp_ns)
        i1 = int(np.searchsorted(ts, t, side="left"))
        if i1 < len(ts) and ts[i1] == t:
            return self._sweep(i1)
        i0 = i1 - 1
        near0 = i0 >= 0 and t - ts[i0] <= tolerance_ns
        near1 = i1 < len(ts) and ts[i1] - t <= tolerance_ns
        if not (near0 or near1):
            return Cuboids.empty()
        if not (near0 and near1):
            return self._sweep(i0 if near0 else i1)
        a, b = self._sweep(i0), self._sweep(i1)
        alpha = (t - ts[i0]) / (ts[i1] - ts[i0])
        return _interpolate(a, b, alpha)

    def ego_cuboids_at(self, timestamp_ns: int, city_SE3_ego: SE3) -> Cuboids:  # noqa: N803
        """Cuboids at `timestamp_ns` in the ego frame whose pose is `city_SE3_ego`."""
        return self.city_cuboids_at(timestamp_ns).transformed(city_SE3_ego.inverse())


def _interpolate(a: Cuboids, b: Cuboids, alpha: float) -> Cuboids:
    """Tracks present in both sweeps move between them; the others come from the nearer."""
    index_b = {tid: j for j, tid in enumerate(b.track_ids)}
    pairs = [(i, index_b[tid]) for i, tid in enumerate(a.track_ids) if tid in index_b]
    ia = np.array([p[0] for p in pairs], dtype=np.int64)
    ib = np.array([p[1] for p in pairs], dtype=np.int64)
    matched = Cuboids.empty()
    if len(pairs):
        ra, rb = Rotation.from_matrix(a.rotations[ia]), Rotation.from_matrix(b.rotations[ib])
        delta = (ra.inv() * rb).as_rotvec()
        rot = (ra * Rotation.from_rotvec(alpha * delta)).as_matrix()
        centers = (1 - alpha) * a.centers_m[ia] + alpha * b.centers_m[ib]
        matched = Cuboids(a.categories[ia], a.track_ids[ia], a.sizes_m[ia], centers, rot)
    nearer, nearer_index = (a, ia) if alpha < 0.5 else (b, ib)
    alone = np.ones(len(nearer), dtype=bool)
    alone[nearer_index] = False
    # A track seen in only one sweep is kept only from the nearer sweep.
    rest = nearer.select(alone)
    return _concat(matched, rest)


def _concat(a: Cuboids, b: Cuboids) -> Cuboids:
    return Cuboids(
        np.concatenate([a.categories, b.categories]).astype(object),
        np.concatenate([a.track_ids, b.track_ids]).astype(object),
        np.concatenate([a.sizes_m, b.sizes_m]),
        np.concatenate([a.centers_m, b.centers_m]),
        np.concatenate([a.rotations, b.rotations]))
