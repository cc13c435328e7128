"""The fast `Fuser` agrees with a straightforward reference: the fusion rule of fusion.py
evaluated in float64 for every cell of every tile the BEV's bounding box touches, with
exact bilinear sampling, no footprint, no bands, no reused buffers."""

from __future__ import annotations

import numpy as np
import pytest

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig, confidence_weights
from hdmap.mapping.tiles import NEVER
from hdmap.mapping.warp import city_from_tile_pixel, city_SE3_bev, tile_of

GRID = BevGrid()
CAMERA = AV2_RING_FRONT_CENTER
# Float32 rounding, per frame: the fuser resamples and sums in float32, the reference in
# float64. Each frame's term is below 8 in magnitude (|logit(p) - logit(prior)| <= 3.9 +
# 2.2 here; one unit in the last place of 8 is 2**-20) and each addition rounds the running
# sum by at most 2**-24 of it: allow 4 units of 8 plus 2**-22 of the sum per frame.
ABSOLUTE_PER_FRAME, RELATIVE_PER_FRAME = 4 * 2.0**-20, 2.0**-22


def reference_map(frames, classes, dynamic, priors, config):
    """{tile key: (sums (N, N, C + 1 + D) float64, count, latest_t, latest)}."""
    n, r = config.tile_px, config.resolution_m
    prior_logit = np.log(np.array(priors) / (1 - np.array(priors)))
    tiles = {}
    for probabilities, visible, city_SE3_cam, t in frames:
        w = confidence_weights(GRID, visible, config).astype(np.float64)
        p = np.clip(probabilities.astype(np.float64), config.eps, 1 - config.eps)
        evidence = w * (np.log(p / (1 - p)) - prior_logit[:, None, None])
        layers = np.concatenate([evidence, w[None], w * p[[classes.index(k) for k in dynamic]]])
        bev_SE3_city = city_SE3_bev(city_SE3_cam).inverse()
        corners = GRID.cell_to_bev(np.array([[-0.5, -0.5], [-0.5, 255.5], [255.5, -0.5], [255.5, 255.5]]))
        corners = city_SE3_bev(city_SE3_cam).transform_points(np.c_[corners, np.zeros(4)])[:, :2]
        (tx0, ty0), (tx1, ty1) = tile_of(corners.min(0), n, r), tile_of(corners.max(0), n, r)
        for key in ((tx, ty) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1)):
            rows, cols = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
            city = np.c_[cols.ravel(), rows.ravel(), np.ones(n * n)] @ city_from_tile_pixel(key, n, r).T
            bev = bev_SE3_city.transform_points(np.c_[city[:, :2], np.zeros(n * n)])[:, :2]
            values = bilinear(layers, GRID.bev_to_cell(bev)).reshape(len(layers), n, n).transpose(1, 2, 0)
            sums, count, latest_t, latest = tiles.setdefault(key, (
                np.zeros((n, n, len(layers))), np.zeros((n, n), np.int64), np.full((n, n), NEVER),
                np.zeros((n, n, len(dynamic)))))
            sums += values
            weight = values[:, :, len(classes)].astype(np.float32)   # what the map stores and compares
            seen = weight >= config.observed_weight
            count += seen
            newer = seen & (t > latest_t)
            same = seen & (t == latest_t)       # another view of the same moment: the larger
            latest_t[newer] = t
            probability = np.minimum(values[:, :, len(classes) + 1:] / np.maximum(weight, 1e-6)[:, :, None], 1.0)
            latest[newer] = probability[newer]
            latest[same] = np.maximum(latest[same], probability[same])
    return tiles


def bilinear(layers: np.ndarray, row_col: np.ndarray) -> np.ndarray:
    """(K, H, W) sampled at (M, 2) continuous (row, col) -> (K, M); zero outside the grid."""
    row0, col0 = np.floor(row_col[:, 0]).astype(int), np.floor(row_col[:, 1]).astype(int)
    fr, fc = row_col[:, 0] - row0, row_col[:, 1] - col0
    out = np.zeros((len(layers), len(row_col)))
    for dr, dc, weight in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        r, c = row0 + dr, col0 + dc
        inside = (r >= 0) & (r < layers.shape[1]) & (c >= 0) & (c < layers.shape[2])
        out[:, inside] += layers[:, r[inside], c[inside]] * weight[inside]
    return out


def random_frames(rng: np.random.Generator, classes: int, count: int, tile_m: float):
    """Frames at random headings near a tile corner (so they span several tiles), with
    repeated and out-of-order timestamps; the camera's mask, or part of it."""
    camera_mask = GRID.visibility_mask(CAMERA)
    partial = camera_mask.copy()
    partial[:, :100] = False
    partial[180:] = False
    frames = []
    for i in range(count):
        pose = SE3.from_yaw(rng.uniform(-np.pi, np.pi), [*(rng.uniform(-30, 30, 2) + tile_m), 0.0]).compose(
            CAMERA.ego_SE3_cam)
        frames.append((rng.random((classes, *GRID.shape), dtype=np.float32), partial if i % 3 == 2 else camera_mask,
                       pose, int(rng.integers(0, 4)) * 10**8))
    return frames


@pytest.mark.parametrize(("classes", "priors", "tile_px", "resolution_m"), [
    (("drivable", "vehicle"), {}, 256, 0.15625),
    (("drivable", "vehicle"), {"drivable": 0.3, "vehicle": 0.1}, 100, 0.15625),   # bands cut at tile edges
    (("drivable", "vehicle", "pedestrian", "lane_white", "bus"), {"lane_white": 0.2}, 64, 0.15625),  # 3 groups
    (("drivable", "vehicle"), {}, 128, 0.1),                                       # map cells finer than the BEV's
])
def test_the_fuser_matches_the_reference_within_float32_rounding(classes, priors, tile_px, resolution_m):
    config = FusionConfig(tile_px=tile_px, priors=priors, resolution_m=resolution_m)
    fuser = Fuser.new_map(classes, config)
    frames = random_frames(np.random.default_rng(7), len(classes), 9, tile_px * config.resolution_m)
    for frame in frames:
        fuser.add(*frame)
    reference = reference_map(frames, classes, fuser.map.dynamic, fuser.map.priors, config)
    assert set(fuser.map.tiles) <= set(reference)
    observed = 0
    for key, (sums, count, latest_t, latest) in reference.items():
        tile = fuser.map.tiles.get(key)
        if tile is None:           # the footprint never reached it: the reference saw nothing there
            assert not count.any() and np.abs(sums).max() < ABSOLUTE_PER_FRAME * len(frames), key
            continue
        np.testing.assert_allclose(tile.sums, sums, rtol=RELATIVE_PER_FRAME * len(frames),
                                   atol=ABSOLUTE_PER_FRAME * len(frames))
        np.testing.assert_array_equal(tile.count, count)
        np.testing.assert_array_equal(tile.latest_t, latest_t)
        np.testing.assert_allclose(tile.latest, latest, rtol=0, atol=1e-6)
        observed += int(count.sum())
    assert observed > 100_000                  # the frames did land on the map
