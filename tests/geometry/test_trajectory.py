"""Trajectory: validation and pose interpolation (linear translation, SLERP rotation)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hdmap.errors import FormatError, PoseError
from hdmap.geometry.se3 import yaw_to_matrix
from hdmap.geometry.trajectory import DEFAULT_TOLERANCE_NS, Trajectory

# Realistic absolute timestamps (Argoverse, ~3.2e17 ns): too large for float64 to hold
# exactly, which the interpolation must cope with.
T0 = 315_966_253_572_412_942
SECOND = 1_000_000_000
H = np.sqrt(0.5)


def quat_about(axis: str, deg: float) -> list[float]:
    x, y, z, w = Rotation.from_euler(axis, deg, degrees=True).as_quat()
    return [w, x, y, z]


@pytest.fixture
def yaw_traj() -> Trajectory:
    """Identity at T0, then 1 s later yaw 90 deg and moved to (10, 20, 2)."""
    return Trajectory([T0, T0 + SECOND], [[1, 0, 0, 0], [H, 0, 0, H]],
                      [[0, 0, 0], [10, 20, 2]], source="test-poses")


def angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(r_a.T @ r_b).magnitude()))


def test_midpoint_is_linear_translation_and_slerp_rotation(yaw_traj):
    mid = yaw_traj.at(T0 + SECOND // 2)
    np.testing.assert_allclose(mid.translation, [5.0, 10.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(mid.rotation, yaw_to_matrix(np.radians(45.0)), atol=1e-9)


def test_quarter_point_is_slerp_not_nlerp(yaw_traj):
    # SLERP turns at constant rate: a quarter of the way is 22.5 deg. Normalised linear
    # quaternion interpolation would give 21.6 deg.
    q = yaw_traj.at(T0 + SECOND // 4)
    np.testing.assert_allclose(q.translation, [2.5, 5.0, 0.5], atol=1e-9)
    assert np.degrees(q.yaw_rad) == pytest.approx(22.5, abs=1e-6)


def test_slerp_about_another_axis():
    traj = Trajectory([0, 100], [[1, 0, 0, 0], quat_about("x", 120.0)], np.zeros((2, 3)))
    np.testing.assert_allclose(traj.at(50).rotation,
                               Rotation.from_euler("x", 60.0, degrees=True).as_matrix(), atol=1e-9)


def test_slerp_takes_the_short_way_for_opposite_signed_quaternions():
    # q and -q are the same rotation: 170 deg stored as -q must not become a 190 deg turn.
    q1 = -np.array(quat_about("z", 170.0))
    traj = Trajectory([0, 100], [[1, 0, 0, 0], q1], np.zeros((2, 3)))
    assert np.degrees(traj.at(50).yaw_rad) == pytest.approx(85.0, abs=1e-6)


def test_exact_at_samples():
    quats = [[1, 0, 0, 0], quat_about("z", 30.0), quat_about("y", -20.0)]
    trans = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [-7.0, 8.0, 0.5]]
    stamps = [T0, T0 + 7, T0 + 123_456_789]
    traj = Trajectory(stamps, quats, trans)
    for t, q, p in zip(stamps, quats, trans, strict=True):
        pose = traj.at(t)
        np.testing.assert_allclose(pose.translation, p, atol=1e-12)
        np.testing.assert_allclose(pose.rotation, Rotation.from_quat(np.roll(q, -1)).as_matrix(),
                                   atol=1e-12)


@given(st.integers(0, SECOND))
def test_interpolation_is_proportional_in_time(dt):
    traj = Trajectory([T0, T0 + SECOND], [[1, 0, 0, 0], quat_about("z", 80.0)],
                      [[0, 0, 0], [10, -4, 2]])
    alpha = dt / SECOND
    pose = traj.at(T0 + dt)
    np.testing.assert_allclose(pose.translation, alpha * np.array([10, -4, 2]), atol=1e-9)
    assert angle_deg(np.eye(3), pose.rotation) == pytest.approx(80.0 * alpha, abs=1e-6)


def test_interpolation_uses_the_right_interval():
    traj = Trajectory([0, 10, 30], [[1, 0, 0, 0]] * 3, [[0, 0, 0], [10, 0, 0], [10, 40, 0]])
    np.testing.assert_allclose(traj.at(5).translation, [5, 0, 0])
    np.testing.assert_allclose(traj.at(20).translation, [10, 20, 0])
    np.testing.assert_allclose(traj.at(10).translation, [10, 0, 0])


def test_holds_within_tolerance_on_both_ends(yaw_traj):
    tol = DEFAULT_TOLERANCE_NS
    before = yaw_traj.at(T0 - tol)
    np.testing.assert_allclose(before.as_matrix(), np.eye(4), atol=1e-12)
    after = yaw_traj.at(T0 + SECOND + tol)
    np.testing.assert_allclose(after.translation, [10, 20, 2])
    np.testing.assert_allclose(after.rotation, yaw_to_matrix(np.pi / 2), atol=1e-12)
    assert yaw_traj.covers(T0 - tol) and yaw_traj.covers(T0 + SECOND + tol)


@pytest.mark.parametrize("offset", [-DEFAULT_TOLERANCE_NS - 1, SECOND + DEFAULT_TOLERANCE_NS + 1,
                                    -10 * SECOND, 10 * SECOND])
def test_pose_error_beyond_tolerance(yaw_traj, offset):
    assert not yaw_traj.covers(T0 + offset)
    with pytest.raises(PoseError, match="test-poses") as err:
        yaw_traj.at(T0 + offset)
    assert str(T0 + offset) in str(err.value)


def test_custom_tolerance(yaw_traj):
    with pytest.raises(PoseError):
        yaw_traj.at(T0 - 1, tolerance_ns=0)
    with pytest.raises(PoseError):
        yaw_traj.at(T0 + SECOND + 1, tolerance_ns=0)
    yaw_traj.at(T0 - SECOND, tolerance_ns=SECOND)


def test_single_pose_is_held_within_tolerance():
    traj = Trajectory([T0], [[H, 0, 0, H]], [[1, 2, 3]])
    np.testing.assert_allclose(traj.at(T0 + DEFAULT_TOLERANCE_NS).rotation, yaw_to_matrix(np.pi / 2),
                               atol=1e-12)
    np.testing.assert_allclose(traj.at(T0 - 5).translation, [1, 2, 3])
    with pytest.raises(PoseError):
        traj.at(T0 + DEFAULT_TOLERANCE_NS + 1)


def test_quaternions_are_normalised():
    traj = Trajectory([0, 1], [[2, 0, 0, 0], [0, 0, 0, 3]], np.zeros((2, 3)))
    np.testing.assert_allclose(np.linalg.norm(traj.quats_wxyz, axis=1), 1.0)
    np.testing.assert_allclose(traj.at(1).rotation, np.diag([-1, -1, 1]), atol=1e-12)


def test_properties_and_path_length():
    traj = Trajectory([10, 20, 30, 40], [[1, 0, 0, 0]] * 4,
                      [[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12]])
    assert len(traj) == 4 and traj.start_ns == 10 and traj.end_ns == 40
    assert traj.path_length_m() == pytest.approx(17.0)
    assert traj.path_length_m(start_ns=20) == pytest.approx(12.0)
    assert traj.path_length_m(end_ns=25) == pytest.approx(5.0)
    assert traj.path_length_m(start_ns=35) == 0.0


def test_arrays_are_read_only(yaw_traj):
    with pytest.raises(ValueError):
        yaw_traj.translations_m[0, 0] = 1.0


# --- invalid input --------------------------------------------------------------------


def make(stamps, quats=None, trans=None):
    n = len(stamps)
    quats = [[1, 0, 0, 0]] * n if quats is None else quats
    trans = [[0, 0, 0]] * n if trans is None else trans
    return Trajectory(stamps, quats, trans, source="bad-poses.feather")


@pytest.mark.parametrize("stamps", [[0, 20, 10], [30, 20, 10], [0, 10, 10]],
                         ids=["unsorted", "decreasing", "duplicate"])
def test_timestamps_must_strictly_increase(stamps):
    with pytest.raises(FormatError, match="bad-poses.feather.*strictly increasing"):
        make(stamps)


def test_nan_row_is_format_error():
    with pytest.raises(FormatError, match=r"bad-poses.feather: pose rows \[1\]"):
        make([0, 1, 2], trans=[[0, 0, 0], [np.nan, 0, 0], [0, 0, 0]])
    with pytest.raises(FormatError, match=r"rows \[2\]"):
        make([0, 1, 2], quats=[[1, 0, 0, 0], [1, 0, 0, 0], [1, np.inf, 0, 0]])


def test_zero_quaternion_is_format_error():
    with pytest.raises(FormatError, match=r"bad-poses.feather: zero-length quaternion at rows \[1\]"):
        make([0, 1], quats=[[1, 0, 0, 0], [0, 0, 0, 0]])


def test_empty_is_format_error():
    with pytest.raises(FormatError, match="bad-poses.feather: no poses"):
        make([])


def test_mismatched_lengths_is_format_error():
    with pytest.raises(FormatError, match="bad-poses.feather"):
        make([0, 1, 2], trans=[[0, 0, 0], [1, 1, 1]])


def test_tilts_are_the_angles_of_the_poses_up_axes_from_the_frames():
    rotations = Rotation.from_euler("xyz", [[0, 0, 0], [0, 0, 2.5], [np.pi, 0, 0], [0, np.pi / 2, 1.0],
                                            [np.radians(20), 0, 0.3]])
    xyzw = rotations.as_quat()
    traj = Trajectory(np.arange(5), xyzw[:, [3, 0, 1, 2]], np.zeros((5, 3)))
    np.testing.assert_allclose(traj.tilts_deg(), [0, 0, 180, 90, 20], atol=1e-6)   # yaw alone tilts nothing
