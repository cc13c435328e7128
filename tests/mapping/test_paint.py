"""The image paint layer: paint on known ground cells found there, and nowhere else."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.paint import NO_EVIDENCE, PaintConfig, PaintObserver, cell_to_image, reads_image_paint

GRID = BevGrid()


def _ground_image(camera, paint_cells: np.ndarray, rgb=(235, 235, 230), seed: int = 0) -> np.ndarray:
    """The camera's image of flat grey asphalt (seeded grain) painted where `paint_cells`
    ((H, W) bool on GRID, the camera's own BEV) is set, by warping the BEV picture into
    the image with the ground homography."""
    rng = np.random.default_rng(seed)
    bev = np.clip(rng.normal(90.0, 6.0, (*GRID.shape, 3)), 0, 255)
    bev[paint_cells] = rgb
    warp = cell_to_image(GRID, camera, camera)
    image = cv2.warpPerspective(bev.astype(np.uint8), warp, camera.size, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(90, 90, 90))
    return image


def _stripe(y_left_m: float, width_m: float, x0_m: float, x1_m: float) -> np.ndarray:
    """(H, W) bool cells whose centres lie in the band y in [y_left - width, y_left], x in [x0, x1]."""
    xy = GRID.cell_centers_bev()
    return ((xy[..., 1] <= y_left_m) & (xy[..., 1] >= y_left_m - width_m)
            & (xy[..., 0] >= x0_m) & (xy[..., 0] <= x1_m))


def test_cell_to_image_is_the_projection_of_the_cell_centres(simple_camera):
    cells = np.array([[200.0, 128.0], [150.0, 40.0], [250.0, 230.0]])     # (row, col)
    ego = GRID.cell_centers_ego(simple_camera)[cells[:, 0].astype(int), cells[:, 1].astype(int)]
    uv, _ = simple_camera.project_ego(ego)
    h = cell_to_image(GRID, simple_camera, simple_camera)
    p = h @ np.column_stack([cells[:, 1], cells[:, 0], np.ones(3)]).T
    np.testing.assert_allclose((p[:2] / p[2]).T, uv, atol=1e-6)


def test_a_painted_stripe_is_found_on_its_cells(simple_camera):
    # A 0.45 m white band 1.5 m left of the camera, 4 to 18 m ahead (3 cells wide).
    stripe = _stripe(1.5, 0.45, 4.0, 18.0)
    p = PaintObserver(GRID)(_ground_image(simple_camera, stripe), simple_camera)
    near = GRID.cell_centers_bev()[..., 0] <= 20.0
    seen = near & GRID.visibility_mask(simple_camera)
    core = _stripe(1.45, 0.35, 5.0, 17.0)          # inside the band, off its blurred rims
    assert p[core].min() > 0.9
    road = seen & ~_stripe(2.0, 1.45, 3.0, 19.0)   # the asphalt off the band and its rims
    # One frame's grain gives a few specks (the fusion of many views votes them out).
    assert (p[road] > 0.5).mean() < 0.02
    assert np.median(p[road]) < 0.1
    # Cells beyond the reach or outside the image carry no evidence.
    assert np.all(p[~near] == NO_EVIDENCE)
    assert np.all(p[~GRID.visibility_mask(simple_camera)] == NO_EVIDENCE)


def test_dull_yellow_paint_is_found_by_its_colour(simple_camera):
    # Yellow as bright as the asphalt in grey: only its yellowness tells it.
    stripe = _stripe(-1.0, 0.45, 5.0, 15.0)
    p = PaintObserver(GRID)(_ground_image(simple_camera, stripe, rgb=(120, 110, 40)), simple_camera)
    core = _stripe(-1.05, 0.35, 6.0, 14.0)
    assert p[core].min() > 0.9


def test_no_paint_no_evidence_for_it(simple_camera):
    p = PaintObserver(GRID)(_ground_image(simple_camera, np.zeros(GRID.shape, bool)), simple_camera)
    seen = p != NO_EVIDENCE
    assert seen.sum() > 10_000
    assert (p[seen] > 0.5).mean() < 0.02


def test_the_reach_limits_the_evidence(simple_camera):
    image = _ground_image(simple_camera, _stripe(1.5, 0.45, 4.0, 30.0))
    p = PaintObserver(GRID, PaintConfig(reach_m=10.0))(image, simple_camera)
    x = GRID.cell_centers_bev()[..., 0]
    assert np.all(p[x > 10.1] == NO_EVIDENCE)
    assert (p[x < 9.9] != NO_EVIDENCE).any()


def test_same_image_same_layer(simple_camera):
    image = _ground_image(simple_camera, _stripe(1.5, 0.45, 4.0, 18.0))
    observer = PaintObserver(GRID)
    np.testing.assert_array_equal(observer(image, simple_camera), PaintObserver(GRID)(image.copy(), simple_camera))


def test_bad_input_is_refused(simple_camera):
    with pytest.raises(ConfigError, match=r"expected \(480, 640, 3\)"):
        PaintObserver(GRID)(np.zeros((100, 100, 3), np.uint8), simple_camera)
    with pytest.raises(ConfigError, match="reach_m"):
        PaintConfig(reach_m=0.0)


def test_only_networks_with_lane_lines_get_the_layer():
    assert reads_image_paint(("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing"))
    assert not reads_image_paint(("drivable", "vehicle"))


def _whole_band(image, camera, bev_camera) -> np.ndarray:
    """The layer as the module docstring describes it (default settings), every cell of the
    band within reach warped and filtered (what the observer's box around the seen cells
    must give)."""
    config = PaintConfig()
    row0 = int(round(GRID.rows - config.reach_m / GRID.cell_forward_m))
    window = int(round(config.background_m / GRID.cell_lateral_m)) | 1
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, row0], [0.0, 0.0, 1.0]])
    bev = cv2.warpPerspective(image, cell_to_image(GRID, camera, bev_camera) @ shift, (GRID.cols, GRID.rows - row0),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    f = bev.astype(np.float32)
    grey, yellow = f.mean(axis=2), 0.5 * (f[..., 0] + f[..., 1]) - f[..., 2]

    def median(layer):
        return cv2.medianBlur(np.clip(layer, 0, 255).astype(np.uint8), window).astype(np.float32)

    contrast = np.maximum(grey - median(grey), yellow - median(yellow + 128.0) + 128.0)
    seen = GRID.visibility_mask(camera, bev_camera)[row0:]
    values = contrast[seen]
    scale = 1.4826 * float(np.median(np.abs(values - np.median(values)))) + 1.0
    out = np.full(GRID.shape, NO_EVIDENCE, np.float32)
    out[row0:][seen] = 1.0 / (1.0 + np.exp(-np.clip(values / scale - config.z0, -30.0, 30.0)))
    return out


@pytest.mark.parametrize("yaw_deg", [0.0, 25.0, -40.0])
def test_filtering_the_seen_cells_box_gives_the_whole_bands_layer(simple_camera, yaw_deg):
    # A camera turned away from its BEV camera sees a wedge off the band's centre, cut by
    # the band's edges on one side: the layer is the whole band's, bit for bit.
    turned = replace(simple_camera, ego_SE3_cam=SE3.from_yaw(np.radians(yaw_deg), [0.0, 0.0, 0.0]).compose(
        simple_camera.ego_SE3_cam))
    image = _ground_image(turned, _stripe(1.5, 0.45, 4.0, 18.0) | _stripe(-2.0, 0.3, 2.0, 25.0), seed=3)
    layer = PaintObserver(GRID)(image, turned, simple_camera)
    np.testing.assert_array_equal(layer, _whole_band(image, turned, simple_camera))
    assert (layer != NO_EVIDENCE).sum() > 2_000
