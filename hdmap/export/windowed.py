"""Exports of a map on disk (`hdmap.mapping.store.TileStore`), window by window.

A city map need not fit in memory, so nothing here makes the whole raster that
`MapRaster.from_map` makes for one log. `StoreRaster` presents the store as that raster,
the same crop and the same numbers, but hands it out in windows, computing each tile's
probabilities with `MapRaster.from_map` on that tile alone (the per-cell math is the same,
so a city's GeoTIFF equals the one `hdmap merge` writes for the same tiles). The working
set is a bounded cache of tiles plus one window; what grows with the city is on disk (and
the vector features: the GeoJSON's regions, the HD-map elements).

- GeoTIFF: written block by block into a tiled GeoTIFF, overviews built by GDAL from it,
  then copied into a Cloud Optimized GeoTIFF (GDAL's COG driver keeps those overviews).
- XYZ tiles: each web tile at the finest zoom reprojected from its own window; coarser
  zooms halved from the four tiles below, read back from disk.
- map.png: an overview picture, subsampled to at most `OVERVIEW_PX` a side.
- GeoJSON: each tile's regions traced, then united across tile edges and simplified.
- HD-map vectors (vectors.geojson, map.osm): `hdmap.vectorize.extract` by windows, which
  gives the elements of the whole raster whatever the windows.
- Lane graph: `hdmap.vectorize.lanegraph.build_lane_graph` over those city-wide elements,
  with the observed region united from the tiles' observed cells (the whole raster's
  `observed_region`) and the drivable side read by windows: the graph `hdmap merge` makes
  of the same tiles, with lanes running on across the logs' seams.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections import OrderedDict
from collections.abc import Iterator
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rasterio
import rasterio.shutil
import shapely
from rasterio import features
from rasterio.enums import Resampling
from rasterio.transform import Affine
from rasterio.warp import reproject, transform_bounds
from shapely import STRtree
from shapely.geometry import Polygon, box
from tqdm import tqdm

from hdmap.data.groundtruth import DRIVABLE, LANE_CLASSES
from hdmap.errors import FormatError
from hdmap.export.geotiff import COUNT_BAND, GDAL_CACHE_MB
from hdmap.export.png import TILE_PX, WEB_MERCATOR_HALF, _halve, colorize, web_zoom_for, write_picture_png
from hdmap.export.raster import MapRaster
from hdmap.export.vector import clean_regions, region_features, region_settings
from hdmap.geometry.geo import GeoReference
from hdmap.mapping.fusion import FusionConfig, enough_evidence
from hdmap.mapping.store import Key, TileStore
from hdmap.vectorize.areas import cell_polygons, cells_at, mask_polygons, quiet_rasterio_warnings, region_of, shrunk
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.extract import WindowedRaster, vectorize_windows
from hdmap.vectorize.lanegraph import LaneGraph, build_lane_graph
from hdmap.vectorize.lines import LaneReading, LineSettings

OVERVIEW_PX = 4096   # longest side of map.png and of the map in the recording
CACHE_TILES = 64     # tiles' probabilities kept in memory (about 0.8 MB each with 2 classes)
MAX_PYRAMID_LEVELS = 12


class StoreRaster:
    """The store's map as the north-up raster `MapRaster.from_map` would make (cropped to
    the observed cells plus a 2-cell margin), read by windows.

    Args:
        store: a finished tile store.
        fusion: the fusion parameters (evidence minimum, clamp, threshold).
        progress: show a progress bar while the store is scanned.

    Attributes:
        shape: (rows, cols) of the cropped raster.
        left_m, top_m: city x of its left edge and city y of its top edge.
        observed_cells, class_cells: cell counts over the whole map (from the scan).
    """

    def __init__(self, store: TileStore, fusion: FusionConfig, progress: bool = False):
        self.store, self.fusion = store, fusion
        layout = store.layout
        self.classes, self.resolution_m, self.n = layout.classes, layout.resolution_m, layout.tile_px
        self.tx0, self.ty0, self.tx1, self.ty1 = store.bounds_tiles()
        self._cache: OrderedDict[Key, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        n = self.n
        full_h, full_w = (self.ty1 - self.ty0 + 1) * n, (self.tx1 - self.tx0 + 1) * n
        rows, cols = [full_h, -1], [full_w, -1]
        self.observed_cells = 0
        self.class_cells = dict.fromkeys(self.classes, 0)
        for key in tqdm(sorted(store.keys), desc="scanning the city map", unit="tile", disable=not progress,
                        leave=False):
            probs, count = self._layers(key)
            seen = count > 0
            if not seen.any():
                continue
            self.observed_cells += int(seen.sum())
            for i, name in enumerate(self.classes):
                self.class_cells[name] += int(np.count_nonzero(seen & (np.nan_to_num(probs[i]) > fusion.threshold)))
            r, c = self._tile_origin(key)
            tr, tc = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
            rows = [min(rows[0], r + tr[0]), max(rows[1], r + tr[-1])]
            cols = [min(cols[0], c + tc[0]), max(cols[1], c + tc[-1])]
        if rows[1] < 0:
            raise FormatError(f"{store.folder}: no cell of the city map received enough evidence "
                              f"({len(store.keys)} tiles); fuse more frames or lower the fusion minimum")
        # The crop of MapRaster.cropped: observed cells and a 2-cell margin.
        self.r0, self.c0 = max(rows[0] - 2, 0), max(cols[0] - 2, 0)
        r1, c1 = min(rows[1] + 3, full_h), min(cols[1] + 3, full_w)
        self.shape = (int(r1 - self.r0), int(c1 - self.c0))
        self.left_m = self.tx0 * layout.tile_m + self.c0 * self.resolution_m
        self.top_m = (self.ty1 + 1) * layout.tile_m - self.r0 * self.resolution_m

    # -- tiles -----------------------------------------------------------------------------
    def _tile_origin(self, key: Key) -> tuple[int, int]:
        """(row, col) of the tile's top-left cell in the uncropped grid."""
        return (self.ty1 - key[1]) * self.n, (key[0] - self.tx0) * self.n

    def _layers(self, key: Key) -> tuple[np.ndarray, np.ndarray]:
        """(C, N, N) probabilities (NaN unobserved) and (N, N) counts of one tile (cached)."""
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        tile = self.store.read(key)
        if enough_evidence(tile.weight, tile.count, self.fusion).any():
            one = self.store.layout.empty_map()
            one.tiles[key] = tile
            raster = MapRaster.from_map(one, self.fusion, crop=False)
            layers = (raster.probabilities, raster.count)
        else:
            layers = (np.full((len(self.classes), self.n, self.n), np.nan, np.float32),
                      np.zeros((self.n, self.n), np.int32))
        self._cache[key] = layers
        if len(self._cache) > CACHE_TILES:
            self._cache.popitem(last=False)
        return layers

    def keys_in(self, row0: int, col0: int, rows: int, cols: int) -> list[Key]:
        """Stored tiles that intersect the window (cropped-raster cells)."""
        n = self.n
        g0, g1 = self.r0 + row0, self.r0 + row0 + rows - 1
        h0, h1 = self.c0 + col0, self.c0 + col0 + cols - 1
        keys = []
        for ty in range(self.ty1 - g1 // n, self.ty1 - g0 // n + 1):
            for tx in range(self.tx0 + h0 // n, self.tx0 + h1 // n + 1):
                if (tx, ty) in self.store.keys:
                    keys.append((tx, ty))
        return keys

    def window(self, row0: int, col0: int, rows: int, cols: int) -> MapRaster:
        """The cells [row0, row0 + rows) x [col0, col0 + cols) of the cropped raster (cells
        outside it, or in no stored tile, are unobserved)."""
        probs = np.full((len(self.classes), rows, cols), np.nan, np.float32)
        count = np.zeros((rows, cols), np.int32)
        g0, h0 = self.r0 + row0, self.c0 + col0
        for key in self.keys_in(row0, col0, rows, cols):
            tr, tc = self._tile_origin(key)
            a0, a1 = max(g0, tr), min(g0 + rows, tr + self.n)
            b0, b1 = max(h0, tc), min(h0 + cols, tc + self.n)
            p, c = self._layers(key)
            probs[:, a0 - g0:a1 - g0, b0 - h0:b1 - h0] = p[:, a0 - tr:a1 - tr, b0 - tc:b1 - tc]
            count[a0 - g0:a1 - g0, b0 - h0:b1 - h0] = c[a0 - tr:a1 - tr, b0 - tc:b1 - tc]
        # Clip to the cropped raster: beyond it the whole-map raster has no cells.
        count[max(0, self.shape[0] - row0):, :] = 0
        count[:, max(0, self.shape[1] - col0):] = 0
        probs[:, max(0, self.shape[0] - row0):, :] = np.nan
        probs[:, :, max(0, self.shape[1] - col0):] = np.nan
        r = self.resolution_m
        return MapRaster(probs, count, self.classes, r, self.left_m + col0 * r, self.top_m - row0 * r,
                         self.fusion.threshold)

    def blocks(self, size: int = TILE_PX) -> Iterator[tuple[int, int, int, int]]:
        """(row0, col0, rows, cols) of the `size`-cell blocks of the cropped raster that
        touch a stored tile, row by row (blocks at the right and bottom edges are smaller)."""
        h, w = self.shape
        for row0 in range(0, h, size):
            for col0 in range(0, w, size):
                rows, cols = min(size, h - row0), min(size, w - col0)
                if self.keys_in(row0, col0, rows, cols):
                    yield row0, col0, rows, cols

    def tile_windows(self) -> Iterator[tuple[int, int, int, int]]:
        """(row0, col0, rows, cols) of each stored tile's part of the cropped raster."""
        for key in sorted(self.store.keys):
            tr, tc = self._tile_origin(key)
            a0, a1 = max(tr, self.r0), min(tr + self.n, self.r0 + self.shape[0])
            b0, b1 = max(tc, self.c0), min(tc + self.n, self.c0 + self.shape[1])
            if a1 > a0 and b1 > b0:
                yield a0 - self.r0, b0 - self.c0, a1 - a0, b1 - b0

    def city_transform(self) -> Affine:
        r = self.resolution_m
        return Affine(r, 0.0, self.left_m, 0.0, -r, self.top_m)

    def utm_transform(self, georef: GeoReference) -> Affine:
        e0, n0 = georef.utm_origin_m
        r = self.resolution_m
        return Affine(r, 0.0, self.left_m + e0, 0.0, -r, self.top_m + n0)

    @property
    def cell_m2(self) -> float:
        return self.resolution_m ** 2

    @cached_property
    def observed_region(self) -> shapely.Geometry:
        """`MapRaster.observed_region` of the whole map: the tiles' observed cells united
        (`region_of` makes the union canonical, so it is the one the whole raster gives) and
        shrunk by the same edge margin. It grows with the city's outline, as its regions do."""
        pieces: list[Polygon] = []
        for row0, col0, rows, cols in self.tile_windows():
            pieces += cell_polygons(self.window(row0, col0, rows, cols).observed, row0, col0)
        return shrunk(region_of(pieces, self.city_transform()))


# -- GeoTIFF -----------------------------------------------------------------------------
def write_geotiff_windowed(raster: StoreRaster, path: Path, georef: GeoReference | None,
                           progress: bool = False) -> None:
    """Write `path` as `hdmap.export.geotiff.write_geotiff` does (bands, nodata, CRS, tags,
    deflate, 256-px blocks, average overviews), block by block."""
    path = Path(path)
    h, w = raster.shape
    bands = len(raster.classes) + 1
    transform = raster.utm_transform(georef) if georef else raster.city_transform()
    stage = path.with_name(f".{path.stem}.blocks.tif")
    tmp = path.with_name(f".{path.stem}.partial.tif")
    profile = {"driver": "GTiff", "width": w, "height": h, "count": bands, "dtype": "float32",
               "nodata": float("nan"), "transform": transform, "tiled": True, "blockxsize": TILE_PX,
               "blockysize": TILE_PX, "compress": "deflate", "predictor": 3, "bigtiff": "if_safer",
               "sparse_ok": True}
    if georef:
        profile["crs"] = f"EPSG:{georef.epsg}"
    overviews = int(min(8, max(1, np.ceil(np.log2(max(h, w) / 128)))))
    try:
        with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB):
            with rasterio.open(stage, "w", **profile) as dst:
                for row0, col0, rows, cols in tqdm(list(raster.blocks()), desc="writing map.tif", unit="block",
                                                   disable=not progress, leave=False):
                    win = raster.window(row0, col0, rows, cols)
                    data = np.concatenate([win.probabilities,
                                           np.where(win.observed, win.count, np.nan)[None]]).astype(np.float32)
                    dst.write(data, window=rasterio.windows.Window(col0, row0, cols, rows))
                for i, name in enumerate((*raster.classes, COUNT_BAND), start=1):
                    dst.set_band_description(i, name)
                dst.update_tags(software="hdmap", resolution_m=str(raster.resolution_m),
                                threshold=str(raster.fusion.threshold))
            with rasterio.open(stage, "r+") as dst:
                dst.build_overviews([2 ** k for k in range(1, overviews + 1)], Resampling.average)
            # The COG driver reuses the overviews it finds, and copies block by block.
            rasterio.shutil.copy(stage, tmp, driver="COG", compress="deflate", predictor=3, blocksize=TILE_PX,
                                 bigtiff="if_safer", overview_resampling="average")
        os.replace(tmp, path)
    finally:
        for p in (stage, tmp, stage.with_name(stage.name + ".ovr")):
            p.unlink(missing_ok=True)


# -- overview picture ----------------------------------------------------------------------
def overview(raster: StoreRaster, max_side_px: int = OVERVIEW_PX) -> tuple[np.ndarray, np.ndarray, int]:
    """The map subsampled to at most `max_side_px` a side, as `write_map_png` subsamples.

    Returns:
        (H, W, 4) uint8 colours (`colorize`), (H, W) uint8 class ids
        (`hdmap.export.rerun.class_ids`), and the factor (cells per pixel).
    """
    from hdmap.export.rerun import class_ids

    f = max(1, math.ceil(max(raster.shape) / max_side_px))
    h, w = math.ceil(raster.shape[0] / f), math.ceil(raster.shape[1] / f)
    rgba = np.zeros((h, w, 4), np.uint8)
    ids = np.full((h, w), 255, np.uint8)
    for row0, col0, rows, cols in raster.tile_windows():
        # The window's cells on the picture's grid: rows and columns that are multiples of f.
        a, b = -(-row0 // f) * f, -(-col0 // f) * f
        if a >= row0 + rows or b >= col0 + cols:
            continue
        win = raster.window(row0, col0, rows, cols)
        sub = MapRaster(win.probabilities[:, a - row0::f, b - col0::f], win.count[a - row0::f, b - col0::f],
                        win.classes, win.resolution_m * f, 0.0, 0.0, win.threshold)
        pr, pc = a // f, b // f
        rgba[pr:pr + sub.shape[0], pc:pc + sub.shape[1]] = colorize(sub)
        ids[pr:pr + sub.shape[0], pc:pc + sub.shape[1]] = class_ids(sub.probabilities, sub.classes, sub.observed,
                                                                    sub.threshold)
    return rgba, ids, f


# -- XYZ tiles -----------------------------------------------------------------------------
def _write_tile_png(path: Path, rgba: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), rgba[:, :, [2, 1, 0, 3]]):
        raise OSError(f"{path}: could not write PNG")


def _read_tile_png(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if image is None else image[:, :, [2, 1, 0, 3]]


def _xyz_tiles_z_max(raster: StoreRaster, georef: GeoReference, zoom: int, progress: bool,
                     folder: Path) -> set[tuple[int, int]]:
    """Write the web tiles of zoom `zoom`, each reprojected from its own window."""
    crs = f"EPSG:{georef.epsg}"
    tile_m = 2 * WEB_MERCATOR_HALF / 2 ** zoom
    utm = raster.utm_transform(georef)
    wanted: set[tuple[int, int]] = set()
    quiet_rasterio_warnings()     # its tiles reproject beside other export threads (hdmap.vectorize.areas)
    for row0, col0, rows, cols in raster.tile_windows():
        left, top = utm @ (col0, row0)
        right, bottom = utm @ (col0 + cols, row0 + rows)
        mx0, my0, mx1, my1 = transform_bounds(crs, "EPSG:3857", left, bottom, right, top)
        for x in range(int((mx0 + WEB_MERCATOR_HALF) // tile_m), int((mx1 + WEB_MERCATOR_HALF) // tile_m) + 1):
            for y in range(int((WEB_MERCATOR_HALF - my1) // tile_m), int((WEB_MERCATOR_HALF - my0) // tile_m) + 1):
                wanted.add((x, y))
    inverse = ~utm
    written = set()
    px = tile_m / TILE_PX
    for x, y in tqdm(sorted(wanted), desc="writing web tiles", unit="tile", disable=not progress, leave=False):
        mx0, my1 = -WEB_MERCATOR_HALF + x * tile_m, WEB_MERCATOR_HALF - y * tile_m
        left, bottom, right, top = transform_bounds("EPSG:3857", crs, mx0, my1 - tile_m, mx0 + tile_m, my1)
        c0, r0 = inverse @ (left, top)
        c1, r1 = inverse @ (right, bottom)
        r0, c0 = max(0, int(math.floor(r0)) - 2), max(0, int(math.floor(c0)) - 2)
        r1, c1 = min(raster.shape[0], int(math.ceil(r1)) + 2), min(raster.shape[1], int(math.ceil(c1)) + 2)
        if r1 <= r0 or c1 <= c0 or not raster.keys_in(r0, c0, r1 - r0, c1 - c0):
            continue
        win = raster.window(r0, c0, r1 - r0, c1 - c0)
        canvas = np.zeros((4, TILE_PX, TILE_PX), np.uint8)
        reproject(np.moveaxis(colorize(win), 2, 0), canvas, src_transform=utm @ Affine.translation(c0, r0),
                  src_crs=crs, dst_transform=Affine(px, 0, mx0, 0, -px, my1), dst_crs="EPSG:3857",
                  resampling=Resampling.nearest)
        if canvas[3].any():
            _write_tile_png(folder / str(zoom) / str(x) / f"{y}.png", np.moveaxis(canvas, 0, 2))
            written.add((x, y))
    return written


def _local_tiles_z_max(raster: StoreRaster, zoom: int, progress: bool, folder: Path) -> set[tuple[int, int]]:
    """Tiles of the map's own grid: tile (x, y) is the raster's block (x, y)."""
    written = set()
    for row0, col0, rows, cols in tqdm(list(raster.blocks()), desc="writing tiles", unit="tile",
                                       disable=not progress, leave=False):
        rgba = np.zeros((TILE_PX, TILE_PX, 4), np.uint8)
        rgba[:rows, :cols] = colorize(raster.window(row0, col0, rows, cols))
        if rgba[:, :, 3].any():
            key = (col0 // TILE_PX, row0 // TILE_PX)
            _write_tile_png(folder / str(zoom) / str(key[0]) / f"{key[1]}.png", rgba)
            written.add(key)
    return written


def write_tiles_windowed(raster: StoreRaster, folder: Path, georef: GeoReference | None,
                         progress: bool = False) -> dict[str, Any]:
    """The tile pyramid of `hdmap.export.png.write_tiles` (same schemes and index), for the
    whole city: the finest zoom from windows, each coarser zoom from the one below, down to
    one tile (at most MAX_PYRAMID_LEVELS zooms)."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if georef:
        centre = np.array([[raster.left_m + raster.shape[1] * raster.resolution_m / 2,
                            raster.top_m - raster.shape[0] * raster.resolution_m / 2]])
        z_max = web_zoom_for(raster.resolution_m, float(georef.city_to_wgs84(centre)[0, 1]))
        level = _xyz_tiles_z_max(raster, georef, z_max, progress, tmp)
        index: dict[str, Any] = {"scheme": "xyz", "crs": "EPSG:3857", "url": "{z}/{x}/{y}.png"}
    else:
        z_max = 18
        level = _local_tiles_z_max(raster, z_max, progress, tmp)
        index = {"scheme": "local", "crs": None, "url": "{z}/{x}/{y}.png",
                 "origin_city_m": [raster.left_m, raster.top_m],
                 "note": f"zoom {z_max} is the map grid; tile (x, y) at zoom z covers city x from "
                         "origin_x + x * 256 * r_z, y downwards from origin_y, r_z = resolution * 2^(z_max - z)"}
    count, z = len(level), z_max
    while len(level) > 1 and z_max - z + 1 < MAX_PYRAMID_LEVELS:
        parents = sorted({(x // 2, y // 2) for x, y in level})
        for px_, py_ in parents:
            canvas = np.zeros((2 * TILE_PX, 2 * TILE_PX, 4), np.uint8)
            for dx in (0, 1):
                for dy in (0, 1):
                    child = _read_tile_png(tmp / str(z) / str(2 * px_ + dx) / f"{2 * py_ + dy}.png")
                    if child is not None:
                        canvas[dy * TILE_PX:(dy + 1) * TILE_PX, dx * TILE_PX:(dx + 1) * TILE_PX] = child
            _write_tile_png(tmp / str(z - 1) / str(px_) / f"{py_}.png", _halve(canvas))
        level, z = set(parents), z - 1
        count += len(parents)
    from hdmap.visualize import CLASS_COLORS

    index.update({"tile_px": TILE_PX, "zoom_min": z, "zoom_max": z_max, "tiles": count,
                  "resolution_m": raster.resolution_m, "classes": list(raster.classes),
                  "colors": {c: CLASS_COLORS.get(c, (160, 160, 160)) for c in raster.classes}})
    (tmp / "index.json").write_text(json.dumps(index, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return index


# -- GeoJSON -------------------------------------------------------------------------------
def write_geojson_windowed(raster: StoreRaster, path: Path, georef: GeoReference) -> int:
    """`hdmap.export.vector.write_geojson` for the city: each tile's regions traced, then
    united across tile edges (pixel outlines meet exactly there) and simplified.
    Returns the number of features."""
    pieces: dict[str, list[Polygon]] = {name: [] for name in raster.classes}
    for row0, col0, rows, cols in raster.tile_windows():
        win = raster.window(row0, col0, rows, cols)
        for name in raster.classes:
            pieces[name] += mask_polygons(win.mask(name), win.city_transform())
    feats = []
    for name in raster.classes:
        feats += region_features(name, clean_regions(pieces[name], *region_settings(name)), georef)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    os.replace(tmp, path)
    return len(feats)


# -- HD-map vectors ------------------------------------------------------------------------
def _windows(raster: StoreRaster, window_px: int = TILE_PX) -> WindowedRaster:
    """The city map as `hdmap.vectorize.extract` reads it: by windows of `window_px` cells."""

    def read(row0: int, col0: int, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
        win = raster.window(row0, col0, rows, cols)
        return win.probabilities, win.observed

    return WindowedRaster(read, raster.shape, raster.classes, raster.city_transform(), raster.resolution_m,
                          raster.fusion.threshold, window_px, tuple(raster.blocks(window_px)))


def vectorize_windowed(raster: StoreRaster, window_px: int = TILE_PX,
                       settings: LineSettings | LaneReading | None = None) -> MapVectors:
    """`hdmap.vectorize.extract.vectorize_raster` of the city map (lane lines, crossings,
    road edges in city metres), read by windows of `window_px` cells plus a margin."""
    return vectorize_windows(_windows(raster, window_px), settings, raster.observed_region)


def lane_graph_windowed(raster: StoreRaster, vectors: MapVectors | None,
                        trajectories: list[np.ndarray] | None = None) -> LaneGraph | None:
    """`hdmap.vectorize.evaluate.lane_graph_of` of the city map: the lane graph of its
    (city-wide) `vectors`, directions from the logs' `trajectories` (ego positions, city
    metres, each in time order), lanes carried on to the edge of the observed region and
    the drivable side of lone kerbs read by windows; None for a map without lane lines."""
    if vectors is None or not set(LANE_CLASSES.values()) & set(raster.classes):
        return None
    drivable = None
    if DRIVABLE in raster.classes:
        sample = _windows(raster).sampler(DRIVABLE)
        transform = raster.city_transform()

        def drivable(xy: np.ndarray) -> np.ndarray:
            rows, cols, _ = cells_at(np.asarray(xy, np.float64).reshape(-1, 2), transform, raster.shape)
            return sample(rows, cols) > raster.fusion.threshold   # unobserved cells sample 0: not drivable

    return build_lane_graph(vectors, trajectories, raster.observed_region, drivable)


# -- accuracy ------------------------------------------------------------------------------
def drivable_accuracy_windowed(raster: StoreRaster, areas: list[np.ndarray]) -> dict[str, float | int | None]:
    """`hdmap.build.drivable_accuracy` of the city map against drivable polygons (city
    metres, e.g. the union of its logs' maps), window by window."""
    polygons = [Polygon(a[:, :2]) for a in areas if len(a) >= 3]
    tree = STRtree(polygons)
    tp = fp = fn = 0
    for row0, col0, rows, cols in raster.tile_windows():
        win = raster.window(row0, col0, rows, cols)
        r = raster.resolution_m
        bounds = box(win.left_m, win.top_m - rows * r, win.left_m + cols * r, win.top_m)
        shapes = [({"type": "Polygon", "coordinates": [list(polygons[i].exterior.coords)]}, 1)
                  for i in tree.query(bounds)]
        truth = (features.rasterize(shapes, out_shape=(rows, cols), transform=win.city_transform(), fill=0,
                                    dtype="uint8").astype(bool) if shapes else np.zeros((rows, cols), bool))
        pred, obs = win.mask(DRIVABLE), win.observed
        tp += int(np.count_nonzero(pred & truth & obs))
        fp += int(np.count_nonzero(pred & ~truth & obs))
        fn += int(np.count_nonzero(~pred & truth & obs))
    union = tp + fp + fn
    return {"drivable_iou": tp / union if union else None, "observed_cells": raster.observed_cells,
            "tp": tp, "fp": fp, "fn": fn}


__all__ = ["OVERVIEW_PX", "StoreRaster", "drivable_accuracy_windowed", "lane_graph_windowed", "overview",
           "vectorize_windowed", "write_geojson_windowed", "write_geotiff_windowed", "write_picture_png",
           "write_tiles_windowed"]
