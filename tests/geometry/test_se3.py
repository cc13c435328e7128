"""SE3 and Sim2: composition, inversion, quaternions, point transforms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hdmap.errors import FormatError, HdmapError
from hdmap.geometry.se3 import (
    SE3,
    Sim2,
    matrix_to_quat_wxyz,
    quat_wxyz_to_matrix,
    yaw_to_matrix,
)

finite = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
vec2 = st.tuples(finite, finite).map(np.array)
angle = st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False)
unit_quat = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: q / np.linalg.norm(q))
)
se3s = st.builds(lambda q, t: SE3.from_quat_wxyz(q, t), unit_quat, vec3)
points3 = st.lists(vec3, min_size=1, max_size=8).map(np.array)
sim2s = st.builds(Sim2, angle, vec2, st.floats(0.1, 10.0))
points2 = st.lists(vec2, min_size=1, max_size=8).map(np.array)


def assert_se3_close(a: SE3, b: SE3, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(a.as_matrix(), b.as_matrix(), atol=atol)


# --- SE3 ------------------------------------------------------------------------------


@given(se3s)
def test_compose_with_inverse_is_identity(t):
    assert_se3_close(t.compose(t.inverse()), SE3.identity())
    assert_se3_close(t.inverse().compose(t), SE3.identity())


@given(se3s)
def test_double_inverse_is_itself(t):
    assert_se3_close(t.inverse().inverse(), t)


@given(se3s, se3s, se3s)
def test_compose_is_associative(a, b, c):
    assert_se3_close(a.compose(b).compose(c), a.compose(b.compose(c)), atol=1e-7)


@given(se3s, se3s)
def test_compose_matches_matrix_product(a, b):
    np.testing.assert_allclose(a.compose(b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-9)


@given(se3s, se3s)
def test_inverse_of_composition(a, b):
    assert_se3_close(a.compose(b).inverse(), b.inverse().compose(a.inverse()), atol=1e-7)


@given(se3s, points3)
def test_transform_points_matches_matrix(t, pts):
    homo = np.column_stack([pts, np.ones(len(pts))]) @ t.as_matrix().T
    np.testing.assert_allclose(t.transform_points(pts), homo[:, :3], atol=1e-9)


@given(se3s, se3s, points3)
def test_compose_reads_right_to_left(a_SE3_b, b_SE3_c, p_c):  # noqa: N803
    via = a_SE3_b.transform_points(b_SE3_c.transform_points(p_c))
    np.testing.assert_allclose(a_SE3_b.compose(b_SE3_c).transform_points(p_c), via, atol=1e-8)


@given(se3s, points3)
def test_inverse_undoes_transform(t, pts):
    np.testing.assert_allclose(t.inverse().transform_points(t.transform_points(pts)), pts, atol=1e-8)


@given(unit_quat)
def test_quaternion_wxyz_round_trip(q):
    back = SE3.from_quat_wxyz(q, np.zeros(3)).quat_wxyz
    assert back[0] >= 0
    # q and -q are the same rotation; the stored one has w >= 0.
    sign = 1.0 if np.dot(back, q) >= 0 else -1.0
    np.testing.assert_allclose(back, sign * q, atol=1e-9)
    np.testing.assert_allclose(quat_wxyz_to_matrix(back), quat_wxyz_to_matrix(q), atol=1e-9)


@given(unit_quat)
def test_quaternion_matrix_is_a_rotation(q):
    r = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_quaternion_order_is_wxyz():
    # 90 degrees about +z: w = cos 45, z = sin 45 (w first). x -> y.
    h = np.sqrt(0.5)
    r = quat_wxyz_to_matrix([h, 0.0, 0.0, h])
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_wxyz(r), [h, 0.0, 0.0, h], atol=1e-12)
    # 180 degrees about +x.
    np.testing.assert_allclose(quat_wxyz_to_matrix([0, 1, 0, 0]), np.diag([1, -1, -1]), atol=1e-12)


def test_from_quat_normalises():
    t = SE3.from_quat_wxyz([2.0, 0.0, 0.0, 0.0], [1, 2, 3])
    np.testing.assert_allclose(t.rotation, np.eye(3))
    np.testing.assert_allclose(t.translation, [1, 2, 3])


@pytest.mark.parametrize("q", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [1, np.inf, 0, 0]])
def test_bad_quaternion_is_format_error(q):
    with pytest.raises(FormatError, match="quaternion"):
        SE3.from_quat_wxyz(q, [0, 0, 0])


def test_non_finite_se3_is_format_error():
    with pytest.raises(FormatError):
        SE3(np.eye(3), [0.0, np.nan, 0.0])
    assert issubclass(FormatError, HdmapError) and issubclass(FormatError, ValueError)


def test_se3_is_immutable():
    t = SE3.identity()
    with pytest.raises(ValueError):
        t.translation[0] = 1.0


def test_from_matrix_round_trip():
    m = np.eye(4)
    m[:3, :3] = yaw_to_matrix(0.3)
    m[:3, 3] = [1, -2, 3]
    np.testing.assert_allclose(SE3.from_matrix(m).as_matrix(), m)


def test_known_transform():
    # Ego at (10, 5) heading +y (yaw 90 deg): a point 2 m ahead is at (10, 7).
    city_SE3_ego = SE3.from_yaw(np.pi / 2, [10.0, 5.0, 0.0])
    np.testing.assert_allclose(city_SE3_ego.transform_points([[2.0, 0.0, 0.0]]), [[10.0, 7.0, 0.0]],
                               atol=1e-12)
    assert city_SE3_ego.yaw_rad == pytest.approx(np.pi / 2)


@given(angle, vec3)
def test_yaw_and_ground_projection(yaw, t):
    se3 = SE3.from_yaw(yaw, t)
    assert np.cos(se3.yaw_rad - yaw) == pytest.approx(1.0)
    g = se3.ground_projection()
    assert g.translation[2] == 0.0
    np.testing.assert_allclose(g.translation[:2], t[:2])
    np.testing.assert_allclose(g.rotation, se3.rotation, atol=1e-12)


def test_ground_projection_drops_roll_and_pitch():
    # Yaw 30 deg, then a pitch of 10 deg about the (new) y axis.
    yaw, pitch = np.radians(30), np.radians(10)
    ry = np.array([[np.cos(pitch), 0, np.sin(pitch)], [0, 1, 0], [-np.sin(pitch), 0, np.cos(pitch)]])
    se3 = SE3(yaw_to_matrix(yaw) @ ry, [1.0, 2.0, 3.0])
    g = se3.ground_projection()
    np.testing.assert_allclose(g.rotation, yaw_to_matrix(yaw), atol=1e-12)
    np.testing.assert_allclose(g.translation, [1.0, 2.0, 0.0])


# --- Sim2 -----------------------------------------------------------------------------


def assert_sim2_close(a: Sim2, b: Sim2, atol: float = 1e-8) -> None:
    np.testing.assert_allclose(a.as_matrix(), b.as_matrix(), atol=atol)


@given(sim2s)
def test_sim2_compose_with_inverse_is_identity(s):
    assert_sim2_close(s.compose(s.inverse()), Sim2.identity())
    assert_sim2_close(s.inverse().compose(s), Sim2.identity())
    assert s.compose(s.inverse()).scale == pytest.approx(1.0)


@given(sim2s, sim2s)
def test_sim2_compose_matches_matrix_product(a, b):
    np.testing.assert_allclose(a.compose(b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-7)


@given(sim2s, points2)
def test_sim2_transform_points_matches_matrix_and_inverse(s, pts):
    homo = np.column_stack([pts, np.ones(len(pts))]) @ s.as_matrix().T
    np.testing.assert_allclose(s.transform_points(pts), homo[:, :2], atol=1e-8)
    np.testing.assert_allclose(s.inverse().transform_points(s.transform_points(pts)), pts, atol=1e-7)


@given(sim2s, sim2s, points2)
def test_sim2_compose_reads_right_to_left(a, b, pts):
    np.testing.assert_allclose(a.compose(b).transform_points(pts),
                               a.transform_points(b.transform_points(pts)), atol=1e-6)


def test_sim2_known_values():
    s = Sim2(np.pi / 2, [1.0, 0.0], 2.0)
    np.testing.assert_allclose(s.transform_points([[1.0, 0.0]]), [[1.0, 2.0]], atol=1e-12)
    inv = s.inverse()
    assert inv.scale == pytest.approx(0.5)
    assert inv.theta_rad == pytest.approx(-np.pi / 2)


@given(se3s, points3)
def test_sim2_from_se3_for_yaw_only_transforms(se3, pts):
    g = se3.ground_projection()
    s = Sim2.from_se3(g)
    np.testing.assert_allclose(s.transform_points(pts[:, :2]), g.transform_points(pts)[:, :2],
                               atol=1e-8)


@pytest.mark.parametrize("scale", [0.0, -1.0, np.nan])
def test_sim2_needs_positive_scale(scale):
    with pytest.raises(FormatError):
        Sim2(0.0, [0.0, 0.0], scale)


def test_sim2_needs_finite_values():
    with pytest.raises(FormatError):
        Sim2(np.nan, [0.0, 0.0])
    with pytest.raises(FormatError):
        Sim2(0.0, [np.inf, 0.0])
