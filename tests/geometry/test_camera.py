"""PinholeCamera: projection, ground unprojection, resizing and cropping."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from hdmap.errors import FormatError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3


def forward_camera(pitch_deg: float = 5.0, width: int = 640, height: int = 480) -> PinholeCamera:
    """An ideal camera 1.5 m up, 1 m ahead of the ego origin, looking forward and pitched
    down by `pitch_deg`."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = np.radians(pitch_deg)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    return PinholeCamera("fwd", 500.0, 480.0, (width - 1) / 2, (height - 1) / 2 + 10, width, height,
                         SE3(base @ pitch.T, [1.0, 0.0, 1.5]))


CAM = forward_camera()

pixels = st.tuples(st.floats(-0.5, CAM.width_px - 0.5), st.floats(-0.5, CAM.height_px - 0.5))
# Rows below CAM's horizon (pitched down 5 degrees): drawing from the whole image, 43 % of
# draws saw no ground and were filtered, and Hypothesis failed its health check now and then.
HORIZON_V = CAM.cy_px - CAM.fy_px * np.tan(np.radians(5.0))
ground_pixels = st.tuples(st.floats(-0.5, CAM.width_px - 0.5), st.floats(HORIZON_V + 1.0, CAM.height_px - 0.5))
cam_points = st.tuples(st.floats(-20, 20), st.floats(-20, 20), st.floats(0.5, 100)).map(np.array)


def test_fixture_camera_geometry(simple_camera):
    # The optical axis points forward (+x ego) and slightly down; x_cam points to the right.
    r = simple_camera.ego_SE3_cam.rotation
    assert r[0, 2] > 0.99 and r[2, 2] < 0
    np.testing.assert_allclose(r[:, 0], [0, -1, 0], atol=1e-12)


def test_intrinsic_matrix_and_size():
    cam = PinholeCamera("c", 100.0, 110.0, 50.0, 40.0, 101, 81, SE3.identity())
    np.testing.assert_allclose(cam.K, [[100, 0, 50], [0, 110, 40], [0, 0, 1]])
    assert cam.size == (101, 81)
    assert not cam.is_distorted
    assert cam.undistorted().distortion == (0.0, 0.0, 0.0)


def test_project_cam_known_values():
    cam = PinholeCamera("c", 100.0, 100.0, 50.0, 40.0, 101, 81, SE3.identity())
    uv, z = cam.project_cam(np.array([[1.0, -2.0, 4.0], [0.0, 0.0, 1.0], [1.0, 1.0, -1.0]]))
    np.testing.assert_allclose(uv[:2], [[75.0, -10.0], [50.0, 40.0]])
    np.testing.assert_allclose(z, [4.0, 1.0, -1.0])
    assert np.isnan(uv[2]).all()  # behind the camera


def test_in_image_uses_pixel_edges():
    cam = PinholeCamera("c", 100.0, 100.0, 50.0, 40.0, 10, 8, SE3.identity())
    uv = np.array([[-0.5, -0.5], [9.49, 7.49], [9.5, 0.0], [0.0, 7.5], [-0.51, 0.0], [np.nan, 0.0]])
    np.testing.assert_array_equal(cam.in_image(uv), [True, True, False, False, False, False])


def test_hfov_known_values():
    # Principal point at the image centre, half width 50 px = fx: 45 deg each side.
    cam = PinholeCamera("c", 50.0, 50.0, 49.5, 10.0, 100, 20, SE3.identity())
    assert np.degrees(cam.hfov_rad) == pytest.approx(90.0)


def test_real_av2_front_camera(av2_camera):
    assert av2_camera.size == (1550, 2048)
    assert av2_camera.is_distorted
    # Portrait 1550 px wide, fx 1776 px: about 47 deg horizontally.
    assert np.degrees(av2_camera.hfov_rad) == pytest.approx(47.15, abs=0.05)
    axis = av2_camera.ego_SE3_cam.rotation[:, 2]
    assert axis[0] > 0.99  # looks forward


@given(ground_pixels)
def test_unproject_then_project_round_trip(uv):
    ground = CAM.unproject_to_ground(np.array([uv]))
    assert np.isfinite(ground).all()           # below the horizon, every pixel sees the ground
    assert ground[0, 2] == pytest.approx(0.0, abs=1e-9)
    back, depth = CAM.project_ego(ground)
    assert depth[0] > 0
    np.testing.assert_allclose(back[0], uv, atol=1e-6)


@given(st.floats(2.0, 80.0), st.floats(-30.0, 30.0), st.floats(-0.5, 0.5))
def test_ground_point_round_trip(x, y, ground_z):
    p = np.array([[x, y, ground_z]])
    uv, depth = CAM.project_ego(p)
    assume(CAM.in_image(uv)[0])
    np.testing.assert_allclose(CAM.unproject_to_ground(uv, ground_z_m=ground_z), p, atol=1e-6)


@given(st.floats(5.0, 60.0), st.floats(-0.3, 0.3))
def test_ground_round_trip_real_camera(av2_camera, x, lateral):
    # Within +-16.7 deg of the optical axis: inside the 47 deg horizontal field of view.
    p = np.array([[x, lateral * (x - 1.6), 0.0]])
    uv, _ = av2_camera.project_ego(p)
    assert av2_camera.in_image(uv)[0]
    np.testing.assert_allclose(av2_camera.unproject_to_ground(uv), p, atol=1e-6)


def test_pixels_above_horizon_give_nan():
    # The top row of a camera pitched down only 5 deg with a 48 deg vertical FOV looks up.
    top = np.array([[319.5, 0.0], [319.5, 479.0]])
    ground = CAM.unproject_to_ground(top)
    assert np.isnan(ground[0]).all()
    assert np.isfinite(ground[1]).all() and ground[1, 0] > 1.0


@given(st.floats(2.0, 80.0), st.floats(-30.0, 30.0))
def test_ground_homography_matches_projection(x, y):
    uv, _ = CAM.project_ego(np.array([[x, y, 0.0]]))
    h = CAM.ground_homography() @ np.array([x, y, 1.0])
    np.testing.assert_allclose(h[:2] / h[2], uv[0], atol=1e-6)


@given(cam_points, st.integers(1, 4000), st.integers(1, 4000))
def test_resized_keeps_pixel_centre_convention(p, width, height):
    sx, sy = width / CAM.width_px, height / CAM.height_px
    small = CAM.resized(width, height)
    assert small.size == (width, height)
    uv, _ = CAM.project_cam(p[None])
    uv2, _ = small.project_cam(p[None])
    np.testing.assert_allclose(uv2[0, 0] + 0.5, sx * (uv[0, 0] + 0.5), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(uv2[0, 1] + 0.5, sy * (uv[0, 1] + 0.5), rtol=1e-9, atol=1e-6)


def test_resized_known_values():
    cam = PinholeCamera("c", 100.0, 100.0, 49.5, 29.5, 100, 60, SE3.identity())
    half = cam.resized(50, 30)
    # The image edges map onto each other: -0.5 -> -0.5, and the centre stays centred.
    assert (half.fx_px, half.fy_px) == (50.0, 50.0)
    assert (half.cx_px, half.cy_px) == (24.5, 14.5)
    assert cam.scaled(0.5).size == (50, 30)
    assert cam.scaled(0.333).size == (33, 20)
    assert cam.scaled(1e-6).size == (1, 1)
    assert cam.resized(50, 30).ego_SE3_cam is cam.ego_SE3_cam


@given(cam_points, st.integers(-500, 500), st.integers(-500, 500), st.integers(1, 700),
       st.integers(1, 700))
def test_cropped_shifts_pixels(p, left, top, width, height):
    crop = CAM.cropped(left, top, width, height)
    assert crop.size == (width, height)
    uv, _ = CAM.project_cam(p[None])
    uv2, _ = crop.project_cam(p[None])
    np.testing.assert_allclose(uv2[0], uv[0] - [left, top], atol=1e-9)


def test_cropped_in_image_matches_array_crop():
    # Pixel (u, v) of the full image is pixel (u - left, v - top) of image[top:, left:].
    crop = CAM.cropped(100, 50, 200, 100)
    uv = np.array([[100.0, 50.0], [299.0, 149.0], [300.0, 149.0], [99.0, 60.0]])
    np.testing.assert_array_equal(crop.in_image(uv - [100, 50]), [True, True, False, False])


@pytest.mark.parametrize("w,h", [(0, 10), (10, -1)])
def test_crop_size_must_be_positive(w, h):
    with pytest.raises(FormatError, match="crop size"):
        CAM.cropped(0, 0, w, h)


@pytest.mark.parametrize("kwargs", [dict(fx_px=0.0), dict(fy_px=-1.0), dict(cx_px=np.nan),
                                    dict(width_px=0), dict(height_px=-5)])
def test_invalid_intrinsics_are_format_errors(kwargs):
    args = dict(name="bad", fx_px=100.0, fy_px=100.0, cx_px=50.0, cy_px=50.0, width_px=100,
                height_px=100, ego_SE3_cam=SE3.identity())
    args.update(kwargs)
    with pytest.raises(FormatError, match="camera bad"):
        PinholeCamera(**args)
