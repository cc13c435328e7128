"""Ground-truth rasterisation of map polygons and cuboid footprints into the BevGrid."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.data import argoverse2
from hdmap.data.annotations import Annotations
from hdmap.data.groundtruth import CLASS_SETS, GroundTruthRasterizer, class_set
from hdmap.data.records import Cuboids, VectorMap
from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, yaw_to_matrix

GRID = BevGrid()
CELL = 40.0 / 256


def cells_inside(x_range, y_range, rows=256, cols=256) -> np.ndarray:
    """Cells whose centre lies in the BEV box, from the cell-centre formula written out:
    row r has its centre x = (H - 0.5 - r) * cell ahead of the camera, column c has its
    centre y = (W / 2 - 0.5 - c) * cell to the left."""
    mask = np.zeros((rows, cols), dtype=bool)
    for r in range(rows):
        x = (rows - 0.5 - r) * CELL
        for c in range(cols):
            y = (cols / 2 - 0.5 - c) * CELL
            mask[r, c] = x_range[0] < x < x_range[1] and y_range[0] < y < y_range[1]
    return mask


def bev_square_in_ego(camera, x0, x1, y0, y1) -> np.ndarray:
    bev = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    return GRID.ego_SE3_bev(camera).transform_points(bev)


def box_ahead(camera, category: str, x=10.0, y=0.0, length=2.0, width=2.0, yaw_deg=0.0) -> Cuboids:
    """One cuboid standing on the ground at BEV (x, y), yawed `yaw_deg` from the optical axis."""
    ego_SE3_bev = GRID.ego_SE3_bev(camera)
    centre = ego_SE3_bev.transform_points(np.array([[x, y, 0.75]]))
    rot = ego_SE3_bev.rotation @ yaw_to_matrix(np.radians(yaw_deg))
    return Cuboids(np.array([category], dtype=object), np.array(["t1"], dtype=object),
                   np.array([[length, width, 1.5]]), centre, rot[None])


@pytest.fixture(scope="module")
def rasterizer(av2_camera) -> GroundTruthRasterizer:
    return GroundTruthRasterizer(GRID, av2_camera, class_set("default"))


EXPECTED_SQUARE = cells_inside((9.0, 11.0), (-1.0, 1.0))


def test_hand_derived_square_cells():
    # Centres x in (9, 11): 255.5 - r in (57.6, 70.4) -> rows 186..197; centres y in
    # (-1, 1): 127.5 - c in (-6.4, 6.4) -> cols 122..133.
    rows, cols = np.nonzero(EXPECTED_SQUARE)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (186, 197, 122, 133)
    assert EXPECTED_SQUARE.sum() == 144


def test_drivable_square_10m_ahead(rasterizer, av2_camera):
    square = bev_square_in_ego(av2_camera, 9.0, 11.0, -1.0, 1.0)
    labels = rasterizer(SE3.identity(), VectorMap([square]), None)
    assert labels.classes == ("drivable", "vehicle")
    assert labels.masks.shape == (2, 256, 256) and labels.masks.dtype == bool
    np.testing.assert_array_equal(labels.masks[0], EXPECTED_SQUARE)
    assert labels.masks[0][186:198, 122:134].all() and labels.masks[0].sum() == 144
    assert not labels.masks[1].any()  # no cuboids given


def test_drivable_square_in_a_moved_city_frame(rasterizer, av2_camera):
    # The same square given in city coordinates of an ego at (5000, 2000, 60), yaw 37 deg.
    city_SE3_ego = SE3.from_yaw(np.radians(37.0), [5000.0, 2000.0, 60.0])
    square_city = city_SE3_ego.transform_points(bev_square_in_ego(av2_camera, 9.0, 11.0, -1.0, 1.0))
    labels = rasterizer(city_SE3_ego, VectorMap([square_city]), None)
    np.testing.assert_array_equal(labels.masks[0], EXPECTED_SQUARE)


def test_far_polygons_are_culled(rasterizer, av2_camera):
    square = bev_square_in_ego(av2_camera, 9.0, 11.0, -1.0, 1.0)
    far = square + [500.0, 0.0, 0.0]
    vm = VectorMap([square, far])
    assert len(rasterizer.drivable_polygons_ego(vm, SE3.identity())) == 1
    labels = rasterizer(SE3.from_yaw(0.0, [-1000.0, 0.0, 0.0]), vm, None)
    assert not labels.masks.any()


def test_vehicle_footprint_lands_on_the_vehicle_layer(rasterizer, av2_camera):
    labels = rasterizer(SE3.identity(), None, box_ahead(av2_camera, "REGULAR_VEHICLE"))
    np.testing.assert_array_equal(labels.masks[1], EXPECTED_SQUARE)
    assert not labels.masks[0].any()  # no map


@pytest.mark.parametrize("category", ["BUS", "BOX_TRUCK", "VEHICULAR_TRAILER", "LARGE_VEHICLE"])
def test_large_vehicles_are_vehicles_in_the_default_set(rasterizer, av2_camera, category):
    labels = rasterizer(SE3.identity(), None, box_ahead(av2_camera, category))
    assert labels.masks[1].sum() == 144


@pytest.mark.parametrize("category", ["PEDESTRIAN", "BICYCLE", "MOTORCYCLE", "BOLLARD",
                                      "CONSTRUCTION_CONE"])
def test_other_categories_are_not_vehicles(rasterizer, av2_camera, category):
    labels = rasterizer(SE3.identity(), None, box_ahead(av2_camera, category))
    assert not labels.masks.any()


def test_rotated_box_footprint(rasterizer, av2_camera):
    # A 4 m x 2 m box turned 90 deg: 2 m along the optical axis, 4 m across it.
    box = box_ahead(av2_camera, "REGULAR_VEHICLE", length=4.0, width=2.0, yaw_deg=90.0)
    labels = rasterizer(SE3.identity(), None, box)
    expected = cells_inside((9.0, 11.0), (-2.0, 2.0))
    np.testing.assert_array_equal(labels.masks[1], expected)
    cols = np.nonzero(expected.any(axis=0))[0]
    assert (cols.min(), cols.max()) == (115, 140)


def test_box_to_the_left_lands_on_left_columns(rasterizer, av2_camera):
    box = box_ahead(av2_camera, "REGULAR_VEHICLE", x=20.0, y=5.0)
    labels = rasterizer(SE3.identity(), None, box)
    np.testing.assert_array_equal(labels.masks[1], cells_inside((19.0, 21.0), (4.0, 6.0)))
    assert np.nonzero(labels.masks[1])[1].max() < 128


def test_argoverse_class_set(av2_camera):
    classes = class_set("argoverse")
    assert [c.name for c in classes] == ["drivable", "vehicle", "pedestrian", "large_vehicle",
                                         "bicycle", "bus", "trailer", "motorcycle"]
    r = GroundTruthRasterizer(GRID, av2_camera, classes)
    for category, layer in [("PEDESTRIAN", 2), ("BOX_TRUCK", 3), ("BICYCLE", 4), ("BUS", 5),
                            ("VEHICULAR_TRAILER", 6), ("MOTORCYCLE", 7), ("REGULAR_VEHICLE", 1)]:
        labels = r(SE3.identity(), None, box_ahead(av2_camera, category))
        assert labels.masks.sum(axis=(1, 2)).tolist() == [144 if i == layer else 0 for i in range(8)]


def test_unknown_class_set_is_config_error():
    with pytest.raises(ConfigError, match="no_such_set"):
        class_set("no_such_set")
    assert set(CLASS_SETS) >= {"default", "argoverse"}


def test_visibility_is_the_camera_fov(rasterizer, av2_camera):
    labels = rasterizer(SE3.identity(), None, None)
    np.testing.assert_array_equal(labels.visible, GRID.visibility_mask(av2_camera))
    assert not labels.masks.any()


def test_real_log_drivable_area_near_the_ego(rasterizer, av2_trajectory, av2_vector_map):
    for i in (0, 1000, len(av2_trajectory) - 1):
        pose = av2_trajectory.at(int(av2_trajectory.timestamps_ns[i]))
        labels = rasterizer(pose, av2_vector_map, None)
        drivable = labels.masks[0]
        assert drivable.sum() > 5000
        assert (drivable & labels.visible).any()
        # The car drives on the road: the cells just ahead of the camera are drivable.
        assert drivable[230:250, 122:134].all()


def test_real_log_vehicles_stand_on_the_road(rasterizer, av2_log, av2_trajectory, av2_vector_map):
    stamps, rows = argoverse2.read_cuboid_rows(av2_log / "annotations.feather")
    ann = Annotations.from_rows(stamps, rows, av2_trajectory.at)
    t = int(ann.sweep_timestamps_ns[0])
    pose = av2_trajectory.at(t)
    labels = rasterizer(pose, av2_vector_map, ann.ego_cuboids_at(t, pose))
    vehicles, drivable = labels.masks[1], labels.masks[0]
    assert vehicles.sum() > 500
    assert (vehicles & drivable).sum() > 0.9 * vehicles.sum()


def test_the_areas_in_reach_come_in_the_maps_order_and_an_empty_one_is_skipped(rasterizer, av2_camera):
    square = bev_square_in_ego(av2_camera, 9.0, 11.0, -1.0, 1.0)
    vm = VectorMap([square + [500.0, 0.0, 0.0], square, np.zeros((0, 3)), square + [1.0, 0.0, 0.0]])
    polygons = rasterizer.drivable_polygons_ego(vm, SE3.identity())
    assert len(polygons) == 2
    np.testing.assert_allclose(polygons[0], square[:, :2])
    np.testing.assert_allclose(polygons[1], square[:, :2] + [1.0, 0.0])
    # The areas' boxes are kept per map: another map is tested against its own.
    assert rasterizer.drivable_polygons_ego(VectorMap([square + [500.0, 0.0, 0.0]]), SE3.identity()) == []
    assert len(rasterizer.drivable_polygons_ego(vm, SE3.from_yaw(0.0, [499.0, 0.0, 0.0]))) == 1
