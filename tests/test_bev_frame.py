"""A rectified network sees every frame as a level camera at the same place, in the same
heading, would (pitch and roll undone; the heading kept, so a side camera's input looks
sideways), and its BEV, its labels and where the map puts it all agree: a camera mounted
with some pitch or roll must not bend the map, nor one with some yaw turn it."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import CameraFrame, VectorMap
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.model.config import LEVEL_EGO_R_CAM, InputConfig
from hdmap.predict import InputWarp
from tests.test_predict import tilted

YAW_DEG = 2.0                                       # to the left, with some pitch and roll
CAMERA = tilted(AV2_RING_FRONT_CENTER.scaled(0.25), YAW_DEG, 1.0, 0.5)
WARP = InputWarp(InputConfig(rectify=True))
# The mounted camera's heading: the yaw above and the calibration's own (0.03 degrees).
HEADING_DEG = float(np.degrees(np.arctan2(CAMERA.ego_SE3_cam.rotation[1, 2], CAMERA.ego_SE3_cam.rotation[0, 2])))
GRID = BevGrid()
DRIVABLE = class_set("default")[:1]


def strip_ahead(city_SE3_ego: SE3, yaw_deg: float = 0.0) -> VectorMap:
    """A 1 m wide road 2 to 60 m ahead of the camera, centred on it, along the ego's x axis
    turned by `yaw_deg` about the camera's place."""
    x, y = AV2_RING_FRONT_CENTER.ego_SE3_cam.translation[:2]
    along = np.array([np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg)), 0.0])
    across = np.array([-along[1], along[0], 0.0])
    centre = np.array([x, y, 0.0])
    corners = np.array([centre + a * along + b * across for a, b in ((2, -0.5), (60, -0.5), (60, 0.5), (2, 0.5))])
    return VectorMap([city_SE3_ego.transform_points(corners)])


def column_centres(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows with cells, and the mean column of each."""
    rows = np.flatnonzero(mask.any(axis=1))
    return rows, np.array([np.flatnonzero(mask[r]).mean() for r in rows])


def test_labels_of_a_yawed_camera_lie_along_the_level_input_camera():
    level = WARP.camera(CAMERA)
    # The level input camera looks in the mounted camera's heading: a road along that
    # heading lies straight ahead in its BEV, the centre column.
    np.testing.assert_allclose(level.ego_SE3_cam.rotation[:, 2],
                               [np.cos(np.radians(HEADING_DEG)), np.sin(np.radians(HEADING_DEG)), 0.0], atol=1e-12)
    assert HEADING_DEG == pytest.approx(YAW_DEG, abs=0.1)
    road = strip_ahead(SE3.identity(), HEADING_DEG)
    labels = GroundTruthRasterizer(GRID, CAMERA, DRIVABLE, level)(SE3.identity(), road, None)
    rows, centres = column_centres(labels.masks[0])
    assert rows.min() < 30                                         # seen to about 35 m
    np.testing.assert_allclose(centres, (GRID.cols - 1) / 2, atol=0.5)
    # A road along the ego's x axis: turned by the yaw, to the right in the level BEV.
    straight = GroundTruthRasterizer(GRID, CAMERA, DRIVABLE, level)(SE3.identity(), strip_ahead(SE3.identity()), None)
    rows, centres = column_centres(straight.masks[0])
    depth_m = (GRID.rows - 0.5 - rows[0]) * GRID.forward_m / GRID.rows
    expected = depth_m * np.tan(np.radians(YAW_DEG)) * GRID.cols / GRID.width_m
    assert centres[0] - (GRID.cols - 1) / 2 == pytest.approx(expected, abs=1.0) and expected > 5
    # Visible: what the mounted camera sees, in the level camera's BEV; the network's
    # visible cells are those the input camera sees too.
    np.testing.assert_array_equal(labels.visible, GRID.visibility_mask(CAMERA, level))
    network = WARP.visible(GRID, CAMERA)
    assert network.sum() > 0.3 * labels.visible.sum() and not (network & ~labels.visible).any()


def fused_road(labels_view, pose_of) -> tuple[np.ndarray, np.ndarray]:
    """City x, y of the drivable cells of one frame's labels drawn in `labels_view`'s BEV
    and fused at `pose_of(frame)`, and the ego pose of that frame."""
    city_SE3_ego = SE3.from_yaw(np.radians(30.0), [100.0, 50.0, 10.0])
    frame = CameraFrame(0, np.zeros((CAMERA.height_px, CAMERA.width_px, 3), np.uint8), CAMERA, city_SE3_ego)
    labels = GroundTruthRasterizer(GRID, CAMERA, DRIVABLE, labels_view)(city_SE3_ego, strip_ahead(city_SE3_ego), None)
    config = FusionConfig()
    fuser = Fuser.new_map(("drivable",), config)
    fuser.add(labels.masks.astype(np.float32), labels.visible, pose_of(frame), frame.timestamp_ns)
    raster = MapRaster.from_map(fuser.map, config)
    rows, cols = np.nonzero(raster.mask("drivable"))
    r = raster.resolution_m
    xy = np.column_stack([raster.left_m + (cols + 0.5) * r, raster.top_m - (rows + 0.5) * r])
    return city_SE3_ego.inverse().transform_points(np.column_stack([xy, np.zeros(len(xy))]))[:, :2], xy


def test_the_map_puts_a_rectified_bev_where_the_road_is():
    # Labels in the level camera's BEV, placed at the level camera's pose: the road stays
    # within its metre of width, to its far end.
    ego_xy, _ = fused_road(WARP.camera(CAMERA), WARP.city_SE3_cam)
    assert ego_xy[:, 0].max() > 30
    y = AV2_RING_FRONT_CENTER.ego_SE3_cam.translation[1]
    assert np.abs(ego_xy[:, 1] - y).max() < 0.5 + 0.16
    # The same BEV placed at the ego's heading (as a forward-only rectification would):
    # turned by the yaw, the far end of the road 1 m off it.
    level_ahead = SE3(LEVEL_EGO_R_CAM, CAMERA.ego_SE3_cam.translation)
    ego_xy, _ = fused_road(WARP.camera(CAMERA), lambda frame: frame.city_SE3_ego.compose(level_ahead))
    far = ego_xy[:, 0] > 30
    assert np.abs(ego_xy[far, 1] - y).mean() > 1.0


def test_an_unrectified_input_keeps_the_mounted_camera():
    warp = InputWarp(InputConfig())
    frame = CameraFrame(0, np.zeros((CAMERA.height_px, CAMERA.width_px, 3), np.uint8), CAMERA,
                        SE3.from_yaw(0.4, [3.0, 4.0, 0.0]))
    np.testing.assert_allclose(warp.city_SE3_cam(frame).as_matrix(), frame.city_SE3_cam.as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(warp.visible(GRID, CAMERA),
                                  GRID.visibility_mask(CAMERA) & GRID.visibility_mask(warp.camera(CAMERA)))
    # A rectified one: same place, the mounted camera's heading, level.
    pose = WARP.city_SE3_cam(frame)
    np.testing.assert_allclose(pose.translation, frame.city_SE3_cam.translation, atol=1e-12)
    np.testing.assert_allclose(BevGrid.ego_SE3_bev(WARP.camera(CAMERA)).rotation,
                               SE3.from_yaw(np.radians(HEADING_DEG), np.zeros(3)).rotation, atol=1e-12)
