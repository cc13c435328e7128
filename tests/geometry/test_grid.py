"""BevGrid: cell <-> metre conversions, layout, placement under the camera, visibility."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, yaw_to_matrix

GRID = BevGrid()
CELL = 40.0 / 256  # 0.15625 m

grids = st.builds(BevGrid, st.floats(1.0, 100.0), st.floats(1.0, 100.0), st.integers(1, 512),
                  st.integers(1, 512))


def test_default_grid():
    assert GRID.shape == (256, 256)
    assert GRID.cell_forward_m == CELL and GRID.cell_lateral_m == CELL == 0.15625


def test_cells_next_to_the_camera():
    # The camera sits at the bottom centre, between columns 127 and 128: the centres of
    # cells (255, 127) and (255, 128) are half a cell ahead and half a cell left / right.
    xy = GRID.cell_to_bev(np.array([[255, 127], [255, 128]]))
    np.testing.assert_allclose(xy, [[0.078125, 0.078125], [0.078125, -0.078125]])
    np.testing.assert_allclose(GRID.bev_to_cell(np.array([[0.0, 0.0]])), [[255.5, 127.5]])


def test_row_zero_is_the_far_edge():
    far = GRID.cell_to_bev(np.array([[0, 127], [0, 128]]))
    np.testing.assert_allclose(far[:, 0], 40.0 - CELL / 2)
    # The outer edge of row 0 is at 40 m.
    assert GRID.bev_to_cell(np.array([[40.0, 0.0]]))[0, 0] == pytest.approx(-0.5)


def test_columns_run_left_to_right():
    y = GRID.cell_to_bev(np.array([[100, c] for c in range(256)]))[:, 1]
    assert (np.diff(y) < 0).all()  # y is "left": it falls as the column grows
    assert y[0] == pytest.approx(20.0 - CELL / 2) and y[-1] == pytest.approx(-20.0 + CELL / 2)
    # A point 5 m to the left is in the left half of the image.
    assert GRID.bev_to_cell(np.array([[10.0, 5.0]]))[0, 1] < 127.5


def test_cell_centres_array():
    centres = GRID.cell_centers_bev()
    assert centres.shape == (256, 256, 2)
    np.testing.assert_allclose(centres[255, 127], [0.078125, 0.078125])
    np.testing.assert_allclose(centres[0, 0], [40 - CELL / 2, 20 - CELL / 2])
    np.testing.assert_allclose(centres[10, 20], GRID.cell_to_bev(np.array([[10, 20]]))[0])


@given(grids, st.floats(-1.0, 1.5), st.floats(-1.0, 1.5))
def test_cell_bev_round_trip(grid, fr, fc):
    rc = np.array([[fr * grid.rows, fc * grid.cols]])
    np.testing.assert_allclose(grid.bev_to_cell(grid.cell_to_bev(rc)), rc, atol=1e-9)
    xy = np.array([[fr * grid.forward_m, (fc - 0.5) * grid.width_m]])
    np.testing.assert_allclose(grid.cell_to_bev(grid.bev_to_cell(xy)), xy, atol=1e-9)


@given(grids, st.floats(-50.0, 50.0), st.floats(-50.0, 50.0))
def test_affine_matrix_matches_bev_to_cell(grid, x, y):
    col, row, one = grid.cell_from_bev_matrix() @ np.array([x, y, 1.0])
    np.testing.assert_allclose([row, col], grid.bev_to_cell(np.array([[x, y]]))[0], atol=1e-9)
    assert one == 1.0


def test_non_square_grid():
    grid = BevGrid(forward_m=30.0, width_m=20.0, rows=120, cols=80)
    assert grid.cell_forward_m == 0.25 and grid.cell_lateral_m == 0.25
    np.testing.assert_allclose(grid.cell_to_bev(np.array([[119, 39], [0, 79]])),
                               [[0.125, 0.125], [29.875, -9.875]])


@pytest.mark.parametrize("kwargs", [dict(forward_m=0.0), dict(width_m=-1.0), dict(rows=0),
                                    dict(cols=-3)])
def test_invalid_grid_is_config_error(kwargs):
    with pytest.raises(ConfigError):
        BevGrid(**kwargs)


def yawed_camera(yaw_deg: float, pitch_deg: float = 0.0) -> PinholeCamera:
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = np.radians(pitch_deg)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    r = yaw_to_matrix(np.radians(yaw_deg)) @ base @ pitch.T
    return PinholeCamera("yawed", 500.0, 500.0, 319.5, 239.5, 640, 480, SE3(r, [1.2, -0.4, 1.6]))


@pytest.mark.parametrize("pitch_deg", [0.0, 10.0])
def test_bev_frame_follows_camera_yaw_only(pitch_deg):
    cam = yawed_camera(30.0, pitch_deg)
    ego_SE3_bev = GRID.ego_SE3_bev(cam)
    assert np.degrees(ego_SE3_bev.yaw_rad) == pytest.approx(30.0)
    np.testing.assert_allclose(ego_SE3_bev.translation, [1.2, -0.4, 0.0])
    np.testing.assert_allclose(ego_SE3_bev.rotation, yaw_to_matrix(np.radians(30.0)), atol=1e-12)


def test_cell_centres_in_ego_frame():
    cam = yawed_camera(90.0)  # looking left (+y ego)
    pts = GRID.cell_centers_ego(cam)
    assert pts.shape == (256, 256, 3)
    assert (pts[..., 2] == 0).all()
    # Row 0, column 127 is 39.92 m along the optical axis (+y) and half a cell to its left
    # (-x, since the camera faces +y).
    np.testing.assert_allclose(pts[0, 127], [1.2 - CELL / 2, -0.4 + 40 - CELL / 2, 0.0], atol=1e-9)


def test_visibility_mask_real_front_camera(av2_camera):
    vis = GRID.visibility_mask(av2_camera)
    assert vis.shape == (256, 256) and vis.dtype == bool
    # Straight ahead: 10 m, 20 m and 39.9 m in front of the camera.
    for row in (192, 128, 0):
        assert vis[row, 127] and vis[row, 128]
    # At 90 degrees to the side (the bottom row's outer cells, 20 m left/right) and at 45
    # degrees (20 m ahead, 20 m to the side): outside the 47 deg horizontal field of view.
    assert not vis[255, 0] and not vis[255, 255]
    assert not vis[128, 0] and not vis[128, 255]
    # Right under the camera: below the bottom edge of the image.
    assert not vis[255, 127] and not vis[255, 128]
    assert not vis[250, 127]
    # The visible wedge widens with distance and is about symmetric.
    assert vis[0].sum() > vis[128].sum() > vis[200].sum() > 0
    assert abs(int(vis[:, :128].sum()) - int(vis[:, 128:].sum())) < 0.02 * vis.sum()


def test_visibility_mask_agrees_with_fov_angle(av2_camera):
    vis = GRID.visibility_mask(av2_camera)
    half_fov = av2_camera.hfov_rad / 2
    xy = GRID.cell_centers_bev()
    angle = np.abs(np.arctan2(xy[..., 1], xy[..., 0]))
    far = xy[..., 0] > 5.0  # beyond the blind zone in front of the bumper
    assert vis[far & (angle < half_fov - 0.02)].all()
    assert not vis[far & (angle > half_fov + 0.02)].any()
