"""Annotations: cuboids grouped by sweep, queried (and interpolated) at any time; Cuboids."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.data.annotations import SWEEP_TOLERANCE_NS, Annotations
from hdmap.data.records import Cuboids
from hdmap.geometry.se3 import SE3, yaw_to_matrix

MS = 1_000_000
T0 = 315_966_253_660_357_000


def cuboids(rows: list[tuple[str, str, tuple, float]], size=(4.0, 2.0, 1.5)) -> Cuboids:
    """rows of (track id, category, centre, yaw in degrees)."""
    return Cuboids(
        categories=np.array([r[1] for r in rows], dtype=object),
        track_ids=np.array([r[0] for r in rows], dtype=object),
        sizes_m=np.array([size] * len(rows), dtype=np.float64).reshape(-1, 3),
        centers_m=np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 3),
        rotations=np.array([yaw_to_matrix(np.radians(r[3])) for r in rows]).reshape(-1, 3, 3))


def identity_pose(_t: int) -> SE3:
    return SE3.identity()


def yaw_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(rotation[1, 0], rotation[0, 0])))


def by_track(c: Cuboids) -> dict[str, int]:
    return {tid: i for i, tid in enumerate(c.track_ids)}


@pytest.fixture
def two_sweeps() -> Annotations:
    """Sweeps at T0 and T0 + 100 ms. Track "mover" drives from (0, 0) heading 0 deg to
    (10, 2) heading 90 deg; "early" is only in the first sweep, "late" only in the second.
    Rows are given out of time order."""
    rows = [("mover", "REGULAR_VEHICLE", (10, 2, 0), 90.0), ("late", "PEDESTRIAN", (-5, 5, 0), 0.0),
            ("mover", "REGULAR_VEHICLE", (0, 0, 0), 0.0), ("early", "BUS", (30, -3, 1), 180.0)]
    stamps = np.array([T0 + 100 * MS, T0 + 100 * MS, T0, T0])
    return Annotations.from_rows(stamps, cuboids(rows), identity_pose)


def test_rows_are_grouped_by_sweep(two_sweeps):
    assert len(two_sweeps) == 2
    np.testing.assert_array_equal(two_sweeps.sweep_timestamps_ns, [T0, T0 + 100 * MS])
    np.testing.assert_array_equal(two_sweeps.sweep_starts, [0, 2, 4])
    first = two_sweeps.city_cuboids_at(T0)
    assert sorted(first.track_ids) == ["early", "mover"]
    second = two_sweeps.city_cuboids_at(T0 + 100 * MS)
    assert sorted(second.track_ids) == ["late", "mover"]
    np.testing.assert_allclose(second.centers_m[by_track(second)["mover"]], [10, 2, 0])


def test_moving_track_is_interpolated_between_sweeps(two_sweeps):
    mid = two_sweeps.city_cuboids_at(T0 + 50 * MS)
    i = by_track(mid)["mover"]
    np.testing.assert_allclose(mid.centers_m[i], [5.0, 1.0, 0.0], atol=1e-9)
    assert yaw_deg(mid.rotations[i]) == pytest.approx(45.0)
    quarter = two_sweeps.city_cuboids_at(T0 + 25 * MS)
    i = by_track(quarter)["mover"]
    np.testing.assert_allclose(quarter.centers_m[i], [2.5, 0.5, 0.0], atol=1e-9)
    assert yaw_deg(quarter.rotations[i]) == pytest.approx(22.5)
    assert quarter.categories[i] == "REGULAR_VEHICLE"
    np.testing.assert_allclose(quarter.sizes_m[i], [4.0, 2.0, 1.5])


def test_track_seen_once_comes_from_the_nearer_sweep(two_sweeps):
    near_first = two_sweeps.city_cuboids_at(T0 + 40 * MS)
    assert sorted(near_first.track_ids) == ["early", "mover"]
    # Not moved: there is nothing to interpolate towards.
    np.testing.assert_allclose(near_first.centers_m[by_track(near_first)["early"]], [30, -3, 1])
    near_second = two_sweeps.city_cuboids_at(T0 + 60 * MS)
    assert sorted(near_second.track_ids) == ["late", "mover"]
    np.testing.assert_allclose(near_second.centers_m[by_track(near_second)["late"]], [-5, 5, 0])


def test_single_nearby_sweep_is_used_as_is():
    # Sweeps 1 s apart: a query 150 ms after the first is near only the first.
    rows = [("a", "REGULAR_VEHICLE", (0, 0, 0), 0.0), ("a", "REGULAR_VEHICLE", (50, 0, 0), 0.0)]
    ann = Annotations.from_rows(np.array([T0, T0 + 1000 * MS]), cuboids(rows), identity_pose)
    c = ann.city_cuboids_at(T0 + 150 * MS)
    assert len(c) == 1
    np.testing.assert_allclose(c.centers_m[0], [0, 0, 0])
    c = ann.city_cuboids_at(T0 + 900 * MS)
    np.testing.assert_allclose(c.centers_m[0], [50, 0, 0])
    assert len(ann.city_cuboids_at(T0 + 500 * MS)) == 0  # 500 ms from both


def test_empty_beyond_tolerance(two_sweeps):
    last = T0 + 100 * MS
    assert len(two_sweeps.city_cuboids_at(last + SWEEP_TOLERANCE_NS)) == 2
    assert len(two_sweeps.city_cuboids_at(last + SWEEP_TOLERANCE_NS + 1)) == 0
    assert len(two_sweeps.city_cuboids_at(T0 - SWEEP_TOLERANCE_NS)) == 2
    assert len(two_sweeps.city_cuboids_at(T0 - SWEEP_TOLERANCE_NS - 1)) == 0
    assert len(two_sweeps.city_cuboids_at(last + 10, tolerance_ns=5)) == 0
    empty = two_sweeps.city_cuboids_at(T0 - 10**10)
    assert empty.centers_m.shape == (0, 3) and empty.rotations.shape == (0, 3, 3)


def test_no_rows_gives_empty_answers():
    ann = Annotations.from_rows(np.array([], dtype=np.int64), Cuboids.empty(), identity_pose)
    assert len(ann) == 0
    assert len(ann.city_cuboids_at(T0)) == 0


def test_static_object_seen_from_moving_ego_stays_put():
    """Boxes are interpolated in the city frame: a parked car seen from an ego driving at
    10 m/s along +x is 20 m ahead at the first sweep and 19 m ahead 100 ms later; at 50 ms
    it is 19.5 m ahead in the ego frame of that time."""
    def city_SE3_ego_at(t: int) -> SE3:  # noqa: N802
        return SE3.from_yaw(0.0, [10.0 * (t - T0) / 1e9, 0.0, 0.0])

    rows = [("parked", "REGULAR_VEHICLE", (20, 3, 0), 0.0), ("parked", "REGULAR_VEHICLE", (19, 3, 0), 0.0)]
    ann = Annotations.from_rows(np.array([T0, T0 + 100 * MS]), cuboids(rows), city_SE3_ego_at)
    np.testing.assert_allclose(ann.cuboids_city.centers_m, [[20, 3, 0], [20, 3, 0]], atol=1e-9)
    t = T0 + 50 * MS
    ego = ann.ego_cuboids_at(t, city_SE3_ego_at(t))
    np.testing.assert_allclose(ego.centers_m, [[19.5, 3, 0]], atol=1e-9)


def test_ego_cuboids_rotate_with_the_ego():
    rows = [("a", "REGULAR_VEHICLE", (10, 0, 0), 0.0)]
    ann = Annotations.from_rows(np.array([T0]), cuboids(rows), identity_pose)
    # Ego at (10, -5) heading +y (90 deg): the box at city (10, 0) is 5 m ahead, turned -90.
    ego = ann.ego_cuboids_at(T0, SE3.from_yaw(np.pi / 2, [10.0, -5.0, 0.0]))
    np.testing.assert_allclose(ego.centers_m, [[5.0, 0.0, 0.0]], atol=1e-9)
    assert yaw_deg(ego.rotations[0]) == pytest.approx(-90.0)


# --- Cuboids --------------------------------------------------------------------------


def test_corners_and_footprint():
    c = cuboids([("a", "REGULAR_VEHICLE", (1, 2, 0.75), 90.0)], size=(4.0, 2.0, 1.5))
    corners = c.corners()
    assert corners.shape == (1, 8, 3)
    # Heading +y: front is +y, left is -x. Bottom face: front-left, rear-left, rear-right,
    # front-right, at z = 0.
    np.testing.assert_allclose(corners[0, :4], [[0, 4, 0], [0, 0, 0], [2, 0, 0], [2, 4, 0]],
                               atol=1e-12)
    np.testing.assert_allclose(corners[0, 4:, 2], 1.5)
    np.testing.assert_allclose(c.footprints_xy()[0], corners[0, :4, :2])
    # Counter-clockwise seen from above: positive signed area.
    x, y = c.footprints_xy()[0].T
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(8.0)


def test_transformed_and_select():
    c = cuboids([("a", "BUS", (1, 0, 0), 0.0), ("b", "PEDESTRIAN", (0, 1, 0), 0.0)])
    moved = c.transformed(SE3.from_yaw(np.pi / 2, [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(moved.centers_m, [[0, 1, 1], [-1, 0, 1]], atol=1e-12)
    assert yaw_deg(moved.rotations[0]) == pytest.approx(90.0)
    sel = c.select(c.categories == "PEDESTRIAN")
    assert list(sel.track_ids) == ["b"] and len(sel) == 1
    assert len(Cuboids.empty()) == 0
