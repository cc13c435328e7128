"""Placing a BEV in the city frame and resampling it into map tiles.

Pixel-centre convention everywhere: a cell's centre has integer coordinates (OpenCV's),
so a BEV cell centre lands on the map cell whose centre is at the same city position.

Map cells: global indices gx = floor(x / r), gy = floor(y / r) (r the resolution); tile
(tx, ty) holds gx in [tx N, (tx + 1) N) and gy likewise, stored north-up: array row
N - 1 - (gy - ty N), column gx - tx N. Planning works in global map pixels
(X, Y) = (x / r - 0.5, -y / r - 0.5), where tile (tx, ty) is the square
X in [tx N, tx N + N), Y in [-(ty + 1) N, -ty N) and its rows and columns are Y mod N, X mod N.

Only a frame's footprint is resampled: a camera's view covers about half of the bounding
box of its tile parts, so the footprint is cut into bands of `BAND_PX` tile rows and each
band is resampled over its own bounding box (1.4 times the footprint's area instead of 2.1).
"""

from __future__ import annotations

import bisect
import math
from typing import NamedTuple

import cv2
import numpy as np

from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

# Rows per band. Narrower bands resample fewer cells but each costs a dozen numpy and
# OpenCV calls: on the fusion benchmark 16 and 256 were slower, 32, 64 and 128 alike.
BAND_PX = 64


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
    `city_from_tile_pixel`."""
    tx, ty = tile
    xy = np.asarray(xy, dtype=np.float64)
    col = xy[..., 0] / resolution_m - 0.5 - tx * tile_px
    row = (ty + 1) * tile_px - 0.5 - xy[..., 1] / resolution_m
    return np.stack([col, row], axis=-1)


def tile_of(xy: np.ndarray, tile_px: int, resolution_m: float) -> np.ndarray:
    """(N, 2) city x/y -> (N, 2) int tile keys."""
    return np.floor(np.asarray(xy) / (tile_px * resolution_m)).astype(np.int64)


def footprint_polygon(visible: np.ndarray) -> np.ndarray:
    """(K, 2) convex polygon (row, col) in BEV cell coordinates outside which a bilinear
    resampling of layers that are zero outside `visible` is zero: a sample reads the four
    cells around it, so this is the visible cell centres' hull grown by one cell along each
    axis. (0, 2) when nothing is visible."""
    rows, cols = np.nonzero(visible)
    if len(rows) == 0:
        return np.zeros((0, 2))
    hull = cv2.convexHull(np.stack([rows, cols], axis=1).astype(np.int32)).reshape(-1, 1, 2)
    grown = (hull + np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]])).reshape(-1, 2)
    return cv2.convexHull(grown.astype(np.int32)).reshape(-1, 2).astype(np.float64)


def cell_from_map_pixel(grid: BevGrid, city_SE3_cam: SE3, resolution_m: float) -> np.ndarray:  # noqa: N803
    """(3, 3) affine taking global map pixel (X, Y, 1) to BEV cell (col, row, 1) of a camera
    at `city_SE3_cam`, the BEV placed as `city_SE3_bev` places it (written out with
    scalars: it runs for every frame)."""
    (_, _, r02), (_, _, r12), _ = city_SE3_cam.rotation.tolist()
    t0, t1, _ = city_SE3_cam.translation.tolist()
    yaw = math.atan2(r12, r02)
    c, s, r = math.cos(yaw), math.sin(yaw), resolution_m
    # bev_from_city @ city_from_pixel, city_from_pixel = [[r, 0, r / 2], [0, -r, -r / 2]]
    bev_from_pixel = np.array([[c * r, -s * r, (c - s) * r / 2 - (c * t0 + s * t1)],
                               [-s * r, -c * r, -(s + c) * r / 2 + (s * t0 - c * t1)],
                               [0.0, 0.0, 1.0]])
    return grid.cell_from_bev_matrix() @ bev_from_pixel


class TilePatch(NamedTuple):
    """A block of tile `key` (`rows`, `cols` of its arrays) that a frame touches, and the
    (2, 3) affine `src_from_dst` taking the block's pixel (col, row, 1) to BEV cell
    (col, row): OpenCV's inverse map for resampling the BEV into the block. (A named
    tuple: a frame makes several and a frozen dataclass costs more to build.)"""

    key: tuple[int, int]
    rows: slice
    cols: slice
    src_from_dst: np.ndarray


def tile_patches(footprint: np.ndarray, cell_from_pixel: np.ndarray, tile_px: int,
                 band_px: int = BAND_PX) -> list[TilePatch]:
    """The blocks covering the map cells whose centres lie in a frame's footprint.

    Args:
        footprint: (K, 2) convex polygon (row, col) in BEV cells (`footprint_polygon`).
        cell_from_pixel: (3, 3) `cell_from_map_pixel` of the frame.
        tile_px: cells per tile side.
        band_px: rows per band; a band never crosses a tile edge.

    Returns:
        One patch per tile and band, bounding the footprint's cells in that band (rounded
        outwards, so rounding never drops a cell).
    """
    if len(footprint) == 0:
        return []
    # Scalar maths in Python: the polygon has about a dozen vertices and a frame a few
    # bands, where each numpy call would cost more than the work it does.
    (a, b, e), (c, d, f) = cell_from_pixel[:2].tolist()
    det = a * d - b * c
    pixel_from_cell = np.array([[d, -c], [-b, a]]) / det                   # transposed inverse
    corners = (footprint[:, ::-1] - [e, f]) @ pixel_from_cell             # the polygon in map pixels
    xs, ys = corners.T.tolist()
    first, last = math.floor(min(ys)), math.ceil(max(ys))
    band_px = min(band_px, tile_px)
    starts, ends = [], []                               # rows [start, end) of each band
    y0 = first
    while y0 <= last:
        tile_y0 = y0 // tile_px * tile_px
        y1 = min(tile_y0 + (y0 - tile_y0) // band_px * band_px + band_px, tile_y0 + tile_px, last + 1)
        starts.append(y0)
        ends.append(y1)
        y0 = y1
    # X extent in each band: the boundary's crossings of its first and last row, and the
    # vertices between them (a convex polygon's extremes in a strip are among those).
    n = len(starts)
    left, right = _crossings(xs, ys, starts + [y - 1 for y in ends])
    lo = [min(u, v) for u, v in zip(left[:n], left[n:], strict=True)]
    hi = [max(u, v) for u, v in zip(right[:n], right[n:], strict=True)]
    for x, y in zip(xs, ys, strict=True):
        i = bisect.bisect_right(starts, y) - 1
        if i >= 0 and y <= ends[i] - 1:
            lo[i], hi[i] = min(lo[i], x), max(hi[i], x)
    patches = []
    for y0, y1, x_lo, x_hi in zip(starts, ends, lo, hi, strict=True):
        x0, x1 = math.floor(x_lo), math.ceil(x_hi)
        ty, r0 = -(y0 // tile_px) - 1, y0 % tile_px
        rows = slice(r0, r0 + y1 - y0)
        for tx in range(x0 // tile_px, x1 // tile_px + 1):
            c0, c1 = max(x0, tx * tile_px), min(x1 + 1, (tx + 1) * tile_px)
            src_from_dst = np.array([[a, b, a * c0 + b * y0 + e], [c, d, c * c0 + d * y0 + f]])
            patches.append(TilePatch((tx, ty), rows, slice(c0 - tx * tile_px, c1 - tx * tile_px), src_from_dst))
    return patches


def _crossings(xs: list[float], ys: list[float], lines: list[int]) -> tuple[list[float], list[float]]:
    """Leftmost and rightmost X where the lines Y = `lines` cross a convex polygon (the
    nearest vertex's X beyond its vertical extent): its boundary split at the top and
    bottom vertices into two chains, each a function of Y."""
    k = len(ys)
    top, bottom = ys.index(min(ys)), ys.index(max(ys))
    one = [(top + i) % k for i in range((bottom - top) % k + 1)]
    other = [(top - i) % k for i in range((top - bottom) % k + 1)]
    a = np.interp(lines, [ys[i] for i in one], [xs[i] for i in one]).tolist()
    b = np.interp(lines, [ys[i] for i in other], [xs[i] for i in other]).tolist()
    return [min(u, v) for u, v in zip(a, b, strict=True)], [max(u, v) for u, v in zip(a, b, strict=True)]


def resample(layer: np.ndarray, patch: TilePatch, out: np.ndarray) -> np.ndarray:
    """Bilinear resampling of a float32 (H, W, K <= 4) BEV layer group into `out`, a
    contiguous (rows, cols, K) array for `patch` (zero outside the BEV)."""
    h, w = out.shape[:2]
    return cv2.warpAffine(layer, patch.src_from_dst, (w, h), dst=out,
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0)
