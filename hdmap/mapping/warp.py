"""Placing a BEV in the city frame and resampling it into map tiles.

Pixel-centre convention everywhere: a cell's centre has integer coordinates (OpenCV's),
so a BEV cell centre lands on the map cell whose centre is at the same city position.

Map cells: global indices gx = floor(x / r), gy = floor(y / r) (r the resolution); tile
(tx, ty) holds gx in [tx N, (tx + 1) N) and gy likewise, stored north-up: array row
N - 1 - (gy - ty N), column gx - tx N.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3


def city_SE3_bev(city_SE3_cam: SE3) -> SE3:  # noqa: N802, N803 - frame names
    """The BEV frame in the city: the ground projection of the camera pose (its position
    on the ground, the heading of its optical axis); roll and pitch are dropped."""
    r, t = city_SE3_cam.rotation, city_SE3_cam.translation
    yaw = float(np.arctan2(r[1, 2], r[0, 2]))
    return SE3.from_yaw(yaw, [t[0], t[1], 0.0])


def city_from_tile_pixel(tile: tuple[int, int], tile_px: int, resolution_m: float) -> np.ndarray:
    """(3, 3) affine taking tile pixel (col, row, 1) to city (x, y, 1)."""
    tx, ty = tile
    return np.array([[resolution_m, 0.0, (tx * tile_px + 0.5) * resolution_m],
                     [0.0, -resolution_m, ((ty + 1) * tile_px - 0.5) * resolution_m],
                     [0.0, 0.0, 1.0]])


def city_to_tile_pixel(xy: np.ndarray, tile: tuple[int, int], tile_px: int, resolution_m: float) -> np.ndarray:
    """(N, 2) city x/y -> (N, 2) tile pixel (col, row): the inverse of
    `city_from_tile_pixel`, written out (it runs for every tile of every frame)."""
    tx, ty = tile
    xy = np.asarray(xy, dtype=np.float64)
    col = xy[..., 0] / resolution_m - 0.5 - tx * tile_px
    row = (ty + 1) * tile_px - 0.5 - xy[..., 1] / resolution_m
    return np.stack([col, row], axis=-1)


def tile_of(xy: np.ndarray, tile_px: int, resolution_m: float) -> np.ndarray:
    """(N, 2) city x/y -> (N, 2) int tile keys."""
    return np.floor(np.asarray(xy) / (tile_px * resolution_m)).astype(np.int64)


@dataclass(frozen=True)
class TilePatch:
    """Part of one tile touched by a frame: `values`, one resampled (h, w[, K]) array per
    input layer group, for `rows`, `cols` of tile `key`."""

    key: tuple[int, int]
    rows: slice
    cols: slice
    values: list[np.ndarray]


def warp_to_tiles(layers: list[np.ndarray], grid: BevGrid, city_SE3_bev_: SE3, tile_px: int,  # noqa: N803
                  resolution_m: float, footprint: np.ndarray | None = None) -> Iterator[TilePatch]:
    """Resample float32 BEV layer groups ((H, W) or (H, W, K) each) bilinearly into every
    tile they touch, only over the bounding box of `footprint` ((K, 2) (row, col) polygon
    of the cells that matter; the whole grid by default). Each group comes back
    contiguous, so callers add whole blocks."""
    h, w = grid.shape
    corners_cell = np.array([[-0.5, -0.5], [-0.5, w - 0.5], [h - 0.5, -0.5], [h - 0.5, w - 0.5]])  # (row, col)
    if footprint is not None:
        if len(footprint) == 0:
            return
        # One cell of margin: bilinear sampling reaches half a cell beyond the polygon.
        centre = footprint.mean(axis=0)
        direction = footprint - centre
        corners_cell = footprint + np.sign(direction) * 1.0
    corners_bev = grid.cell_to_bev(corners_cell)
    corners_city = city_SE3_bev_.transform_points(
        np.column_stack([corners_bev, np.zeros(len(corners_bev))]))[:, :2]
    lo, hi = corners_city.min(0), corners_city.max(0)
    t_lo, t_hi = tile_of(lo, tile_px, resolution_m), tile_of(hi, tile_px, resolution_m)
    bev_SE3_city = city_SE3_bev_.inverse()
    bev_from_city = np.eye(3)
    r = bev_SE3_city.rotation
    bev_from_city[:2, :2] = r[:2, :2]
    bev_from_city[:2, 2] = bev_SE3_city.translation[:2]
    cell_from_city = grid.cell_from_bev_matrix() @ bev_from_city
    for tx in range(int(t_lo[0]), int(t_hi[0]) + 1):
        for ty in range(int(t_lo[1]), int(t_hi[1]) + 1):
            key = (tx, ty)
            px = city_to_tile_pixel(corners_city, key, tile_px, resolution_m)
            c0 = max(0, int(np.floor(px[:, 0].min())))
            c1 = min(tile_px, int(np.ceil(px[:, 0].max())) + 1)
            r0 = max(0, int(np.floor(px[:, 1].min())))
            r1 = min(tile_px, int(np.ceil(px[:, 1].max())) + 1)
            if c0 >= c1 or r0 >= r1:
                continue
            shift = np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])
            m = cell_from_city @ city_from_tile_pixel(key, tile_px, resolution_m) @ shift
            values = [_warp(layer, m[:2], (c1 - c0, r1 - r0)) for layer in layers]
            yield TilePatch(key, slice(r0, r1), slice(c0, c1), values)


def _warp(layer: np.ndarray, src_from_dst: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """cv2.warpAffine of (H, W) or (H, W, K) (OpenCV takes at most 4 channels at once)."""
    def one(chunk: np.ndarray) -> np.ndarray:
        return cv2.warpAffine(chunk, src_from_dst, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if layer.ndim == 2:
        return one(layer)
    k = layer.shape[2]
    parts = [one(np.ascontiguousarray(layer[:, :, i:i + 4])).reshape(size[1], size[0], -1) for i in range(0, k, 4)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)
