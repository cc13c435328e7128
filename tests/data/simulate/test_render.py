"""What the renderer draws agrees with the camera model and the BEV ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import Cuboids, VectorMap
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import Building
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, yaw_to_matrix

CAMERA = AV2_RING_FRONT_CENTER.scaled(0.25)
WHITE = (240, 240, 240)
ASPHALT = (70, 70, 70)


def _palette() -> Palette:
    # Noise-free and nearly haze-free, with colours far apart, so pixels can be classified.
    return Palette(asphalt=ASPHALT, sidewalk=(150, 150, 150), kerb=(200, 200, 200), terrain=(40, 120, 40),
                   white_paint=WHITE, yellow_paint=(220, 180, 50), sky_zenith=(70, 120, 200),
                   sky_horizon=(180, 190, 200), sun_direction=(0.0, 0.0, 1.0), ambient=0.5,
                   haze_m=1e9, noise_sigma=0.0)


def _straight_road_scene(marking_y_m: float) -> tuple[Scene, VectorMap]:
    road = np.array([[-10.0, 5.0], [200.0, 5.0], [200.0, -5.0], [-10.0, -5.0]])
    marking = np.array([[0.0, marking_y_m], [100.0, marking_y_m]])
    scene = Scene(sidewalk_polys=[], kerb_polys=[], road_polys=[[road]], paint_polys=[],
                  strokes=[(marking, "white", 0.15)], buildings=[])
    vector_map = VectorMap([np.column_stack([road, np.zeros(4)])])
    return scene, vector_map


def _renderer(scene: Scene) -> Renderer:
    renderer = Renderer(CAMERA, scene, _palette(), seed=0)
    renderer._texture[:] = 1.0  # flat asphalt: colours stay exact
    return renderer


def test_lane_marking_pixels_unproject_onto_the_marking_line():
    scene, _ = _straight_road_scene(marking_y_m=2.0)
    image = _renderer(scene).render(SE3.identity(), None).astype(int)
    white = (np.abs(image - WHITE).max(axis=2) < 25)
    v, u = np.nonzero(white)
    assert len(u) > 100
    ground = CAMERA.unproject_to_ground(np.column_stack([u, v]).astype(float))
    near = ground[:, 0] < 40.0
    # Half the stroke width plus a pixel's footprint at 40 m, plus antialiasing.
    assert np.abs(ground[near, 1] - 2.0).max() < 0.25
    assert ground[near, 0].min() < 8.0 and ground[near, 0].max() > 30.0


def test_road_pixels_land_on_drivable_ground_truth_cells():
    scene, vector_map = _straight_road_scene(marking_y_m=2.0)
    image = _renderer(scene).render(SE3.identity(), None).astype(int)
    grid = BevGrid()
    gt = GroundTruthRasterizer(grid, CAMERA, class_set("default"))(SE3.identity(), vector_map, None)
    road = np.abs(image - ASPHALT).max(axis=2) < 8
    terrain = np.abs(image - (40, 120, 40)).max(axis=2) < 8
    for mask, expected in ((road, True), (terrain, False)):
        v, u = np.nonzero(mask)
        ego = CAMERA.unproject_to_ground(np.column_stack([u, v]).astype(float))
        bev = grid.ego_SE3_bev(CAMERA).inverse().transform_points(ego)[:, :2]
        rc = np.round(grid.bev_to_cell(bev)).astype(int)
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < grid.rows) & (rc[:, 1] >= 0) & (rc[:, 1] < grid.cols)
        labels = gt.masks[0][rc[inside, 0], rc[inside, 1]]
        assert inside.sum() > 1000
        # Cells straddling the road edge may disagree with a pixel inside them.
        assert (labels == expected).mean() > 0.98


def test_vehicle_ground_truth_cells_project_onto_the_drawn_vehicle():
    scene, vector_map = _straight_road_scene(marking_y_m=-30.0)
    renderer = _renderer(scene)
    yaw = 0.3
    cuboid = Cuboids(np.array(["REGULAR_VEHICLE"], dtype=object), np.array(["car"], dtype=object),
                     np.array([[4.5, 1.9, 1.6]]), np.array([[14.0, 1.5, 0.8]]), yaw_to_matrix(yaw)[None])
    empty = renderer.render(SE3.identity(), None).astype(int)
    with_car = renderer.render(SE3.identity(), cuboid).astype(int)
    changed = np.abs(with_car - empty).max(axis=2) > 10
    grid = BevGrid()
    gt = GroundTruthRasterizer(grid, CAMERA, class_set("default"))(SE3.identity(), vector_map, cuboid)
    cells = np.argwhere(gt.masks[1])
    assert 250 < len(cells) < 450  # 4.5 m x 1.9 m = 350 cells of 0.156 m
    ego = grid.cell_centers_ego(CAMERA)[cells[:, 0], cells[:, 1]]
    uv, _ = CAMERA.project_ego(ego)
    px = np.round(uv).astype(int)
    assert changed[px[:, 1], px[:, 0]].mean() > 0.97
    # And the drawing stays within the projection of the cuboid's corners, widened by the
    # contact shadow (the footprint grown by 6 %).
    corners = cuboid.corners()[0].copy()
    corners[:, 2] -= corners[:, 2].min()
    centre = corners[:, :2].mean(0)
    corners[:, :2] = centre + 1.06 * (corners[:, :2] - centre)
    cuv, _ = CAMERA.project_ego(corners)
    v, u = np.nonzero(changed)
    margin = 2
    assert u.min() >= cuv[:, 0].min() - margin and u.max() <= cuv[:, 0].max() + margin
    assert v.min() >= cuv[:, 1].min() - margin and v.max() <= cuv[:, 1].max() + margin


def test_render_is_deterministic_and_noise_is_seeded():
    scene, _ = _straight_road_scene(2.0)
    palette = Palette.random(np.random.default_rng(3))
    a = Renderer(CAMERA, scene, palette, seed=5).render(SE3.identity(), None)
    b = Renderer(CAMERA, scene, palette, seed=5).render(SE3.identity(), None)
    c = Renderer(CAMERA, scene, palette, seed=6).render(SE3.identity(), None)
    assert a.shape == (CAMERA.height_px, CAMERA.width_px, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("ego_x", [0.0, 35.0])
def test_boxes_behind_or_beside_the_camera_do_not_break_rendering(ego_x):
    scene, _ = _straight_road_scene(2.0)
    footprint = np.array([[30.0, 6.0], [30.0, 20.0], [60.0, 20.0], [60.0, 6.0]])
    scene.buildings.append(Building(footprint, 12.0, (150, 120, 100)))
    scene.__post_init__()
    image = _renderer(scene).render(SE3.from_yaw(0.0, [ego_x, 0.0, 0.0]), None)
    assert np.isfinite(image).all()
