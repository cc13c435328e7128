"""PNG exports: the stitched colour map with a legend, and a tile pyramid.

Tiles are `tiles/{z}/{x}/{y}.png` (256 px, y growing southwards). With a georeference
they are XYZ web tiles (EPSG:3857, the slippy-map scheme of OpenStreetMap and every web
map); without one they cut the map's own grid, zoom z_max at the map resolution. Both
come with `tiles/index.json` describing the grid.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
from rasterio.transform import Affine
from rasterio.warp import Resampling, reproject

from hdmap.export.geotiff import utm_transform
from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.areas import apply, quiet_rasterio_warnings
from hdmap.vectorize.elements import MapVectors
from hdmap.visualize import BACKGROUND, CLASS_COLORS

TILE_PX = 256
OBSERVED_GROUND = (58, 64, 70)
WEB_MERCATOR_HALF = 20037508.342789244  # m, half the side of the EPSG:3857 square


def colorize(raster: MapRaster) -> np.ndarray:
    """(H, W, 4) uint8 RGBA: class colours (later classes over earlier), dark grey for
    observed cells of no class, transparent where unobserved."""
    h, w = raster.shape
    rgba = np.zeros((h, w, 4), np.uint8)
    observed = raster.observed
    rgba[observed, :3] = OBSERVED_GROUND
    rgba[observed, 3] = 255
    for name in raster.classes:
        rgba[raster.mask(name), :3] = CLASS_COLORS.get(name, (160, 160, 160))
    return rgba


def _atomic_png(path: Path, rgb_or_rgba: np.ndarray) -> None:
    tmp = path.with_name(f".{path.stem}.partial.png")
    image = rgb_or_rgba[:, :, [2, 1, 0, 3]] if rgb_or_rgba.shape[2] == 4 else rgb_or_rgba[:, :, ::-1]
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"{path}: could not write PNG")
    os.replace(tmp, path)


# Vector elements drawn over the map (RGB): painted-line colours, crossings magenta,
# road edges orange.
VECTOR_COLORS = {"white": (255, 255, 255), "yellow": (255, 200, 0), "ped_crossing": (230, 60, 230),
                 "road_edge": (255, 120, 40)}


def draw_vectors(rgba: np.ndarray, vectors: MapVectors, raster: MapRaster) -> np.ndarray:
    """`rgba` (the raster's `colorize`) with lane lines, crossing outlines and road edges
    drawn on it, one pixel wide; dashed lines are drawn whole (their style is a tag)."""
    out = rgba.copy()
    inv = ~raster.city_transform()

    def px(xy: np.ndarray) -> np.ndarray:
        cols, rows = apply(inv, xy[:, 0], xy[:, 1])
        return np.round(np.column_stack([cols, rows]) - 0.5).astype(np.int32)

    def draw(xy: np.ndarray, color: tuple[int, int, int], closed: bool = False) -> None:
        cv2.polylines(out, [px(xy)], closed, (*color, 255), 1, cv2.LINE_8)

    for e in vectors.road_edges:
        draw(e.points_m, VECTOR_COLORS["road_edge"])
    for c in vectors.crossings:
        for ring in (c.polygon_m, *c.holes_m):
            draw(ring, VECTOR_COLORS["ped_crossing"], closed=True)
    for ln in vectors.lane_lines:
        draw(ln.points_m, VECTOR_COLORS[ln.color])
    return out


def write_map_png(raster: MapRaster, path: Path, max_side_px: int = 8192, vectors: MapVectors | None = None) -> None:
    """The whole map on a dark background, north up, with a legend and a scale bar (and
    the `vectors` drawn over it when given)."""
    rgba = colorize(raster)
    if vectors is not None:
        rgba = draw_vectors(rgba, vectors, raster)
    factor = max(1, math.ceil(max(raster.shape) / max_side_px))
    if factor > 1:
        rgba = rgba[::factor, ::factor]
    write_picture_png(rgba, raster.classes, raster.resolution_m * factor, path)


def write_picture_png(rgba: np.ndarray, classes: tuple[str, ...], pixel_m: float, path: Path) -> None:
    """Write an (H, W, 4) map picture (`colorize`'s colours, `pixel_m` metres a pixel) on
    the dark background, with the legend and a 20 m scale bar: `write_map_png`'s page, for
    pictures made elsewhere (the windowed city overview)."""
    rgb = np.empty(rgba.shape[:2] + (3,), np.uint8)
    rgb[:] = BACKGROUND
    opaque = rgba[:, :, 3] > 0
    rgb[opaque] = rgba[opaque, :3]
    legend_h = 28 + 22 * (len(classes) + 2)
    canvas = np.full((max(rgb.shape[0], legend_h + 20), rgb.shape[1] + 230, 3), BACKGROUND, np.uint8)
    canvas[:rgb.shape[0], :rgb.shape[1]] = rgb
    x0 = rgb.shape[1] + 15
    entries = [(name, CLASS_COLORS.get(name, (160, 160, 160))) for name in classes]
    entries += [("observed, no class", OBSERVED_GROUND), ("not observed", BACKGROUND)]
    cv2.putText(canvas, "hdmap", (x0, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (235, 235, 235), 1, cv2.LINE_AA)
    for k, (name, color) in enumerate(entries):
        y = 40 + 22 * k
        cv2.rectangle(canvas, (x0, y), (x0 + 16, y + 16), color, -1)
        cv2.rectangle(canvas, (x0, y), (x0 + 16, y + 16), (200, 200, 200), 1)
        cv2.putText(canvas, name, (x0 + 24, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1,
                    cv2.LINE_AA)
    # A 20 m scale bar.
    px = 20.0 / pixel_m
    y = 40 + 22 * len(entries) + 20
    cv2.line(canvas, (x0, y), (x0 + int(round(px)), y), (235, 235, 235), 2)
    cv2.putText(canvas, "20 m", (x0, y + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
    _atomic_png(Path(path), canvas)


def _xyz_canvas(raster: MapRaster, rgba: np.ndarray, georef: GeoReference,
                zoom: int) -> tuple[np.ndarray, int, int]:
    """Reproject the map into web-mercator pixels at `zoom`, aligned to its tile grid.
    -> (canvas, x0, y0): canvas pixel (0, 0) is the corner of XYZ tile (x0, y0)."""
    from rasterio.warp import transform_bounds

    src_transform = utm_transform(raster, georef)
    h, w = raster.shape
    left, bottom = src_transform @ (0, h)
    right, top = src_transform @ (w, 0)
    mx0, my0, mx1, my1 = transform_bounds(f"EPSG:{georef.epsg}", "EPSG:3857", left, bottom, right, top)
    tile_m = 2 * WEB_MERCATOR_HALF / 2 ** zoom
    x0 = int(math.floor((mx0 + WEB_MERCATOR_HALF) / tile_m))
    x1 = int(math.floor((mx1 + WEB_MERCATOR_HALF) / tile_m))
    y0 = int(math.floor((WEB_MERCATOR_HALF - my1) / tile_m))
    y1 = int(math.floor((WEB_MERCATOR_HALF - my0) / tile_m))
    px = tile_m / TILE_PX
    dst_transform = Affine(px, 0, -WEB_MERCATOR_HALF + x0 * tile_m, 0, -px, WEB_MERCATOR_HALF - y0 * tile_m)
    canvas = np.zeros((4, (y1 - y0 + 1) * TILE_PX, (x1 - x0 + 1) * TILE_PX), np.uint8)
    quiet_rasterio_warnings()     # beside other export threads (hdmap.vectorize.areas)
    reproject(np.moveaxis(rgba, 2, 0), canvas, src_transform=src_transform, src_crs=f"EPSG:{georef.epsg}",
              dst_transform=dst_transform, dst_crs="EPSG:3857", resampling=Resampling.nearest)
    return np.moveaxis(canvas, 0, 2), x0, y0


def web_zoom_for(resolution_m: float, lat_deg: float) -> int:
    """The XYZ zoom whose ground pixel size is closest to (not much coarser than) `resolution_m`."""
    ground = 2 * WEB_MERCATOR_HALF / TILE_PX * math.cos(math.radians(lat_deg))
    return int(math.ceil(math.log2(ground / resolution_m) - 0.5))


def write_tiles(raster: MapRaster, folder: Path, georef: GeoReference | None, levels: int = 5,
                vectors: MapVectors | None = None) -> dict:
    """Write the pyramid into `folder` (replacing it) and return the index (the `vectors`
    drawn over the map when given)."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    rgba = colorize(raster)
    if vectors is not None:
        rgba = draw_vectors(rgba, vectors, raster)
    if georef:
        centre = raster.cell_centers_city(raster.shape[0] // 2, raster.shape[1] // 2)[None]
        lat = float(georef.city_to_wgs84(centre)[0, 1])
        z_max = web_zoom_for(raster.resolution_m, lat)
        canvas, x0, y0 = _xyz_canvas(raster, rgba, georef, z_max)
        index = {"scheme": "xyz", "crs": "EPSG:3857", "url": "{z}/{x}/{y}.png"}
    else:
        z_max, x0, y0 = 18, 0, 0
        h, w = raster.shape
        canvas = np.zeros((math.ceil(h / TILE_PX) * TILE_PX, math.ceil(w / TILE_PX) * TILE_PX, 4), np.uint8)
        canvas[:h, :w] = rgba
        index = {"scheme": "local", "crs": None, "url": "{z}/{x}/{y}.png",
                 "origin_city_m": [raster.left_m, raster.top_m],
                 "note": f"zoom {z_max} is the map grid; tile (x, y) at zoom z covers city x from "
                         "origin_x + x * 256 * r_z, y downwards from origin_y, r_z = resolution * 2^(z_max - z)"}
    levels_written = []
    z = z_max
    count = 0
    while True:
        tiles_y, tiles_x = canvas.shape[0] // TILE_PX, canvas.shape[1] // TILE_PX
        for ty in range(tiles_y):
            for tx in range(tiles_x):
                tile = canvas[ty * TILE_PX:(ty + 1) * TILE_PX, tx * TILE_PX:(tx + 1) * TILE_PX]
                if not tile[:, :, 3].any():
                    continue
                path = tmp / str(z) / str(x0 + tx) / f"{y0 + ty}.png"
                path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(path), tile[:, :, [2, 1, 0, 3]])
                count += 1
        levels_written.append(z)
        if len(levels_written) >= levels or (tiles_x == 1 and tiles_y == 1 and x0 % 2 == 0 and y0 % 2 == 0):
            break
        # Next level: pad to whole parent tiles, then halve.
        pad_l, pad_t = (x0 % 2) * TILE_PX, (y0 % 2) * TILE_PX
        h, w = canvas.shape[:2]
        H = math.ceil((h + pad_t) / (2 * TILE_PX)) * 2 * TILE_PX  # noqa: N806
        W = math.ceil((w + pad_l) / (2 * TILE_PX)) * 2 * TILE_PX  # noqa: N806
        padded = np.zeros((H, W, 4), np.uint8)
        padded[pad_t:pad_t + h, pad_l:pad_l + w] = canvas
        canvas = _halve(padded)
        x0, y0, z = x0 // 2, y0 // 2, z - 1
    index.update({"tile_px": TILE_PX, "zoom_min": min(levels_written), "zoom_max": z_max, "tiles": count,
                  "resolution_m": raster.resolution_m, "classes": list(raster.classes),
                  "colors": {c: CLASS_COLORS.get(c, (160, 160, 160)) for c in raster.classes}})
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "index.json").write_text(json.dumps(index, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return index


def _halve(rgba: np.ndarray) -> np.ndarray:
    """2x2 reduction keeping class colours crisp: the most opaque, then first, pixel."""
    h, w = rgba.shape[0] // 2, rgba.shape[1] // 2
    blocks = rgba.reshape(h, 2, w, 2, 4).transpose(0, 2, 1, 3, 4).reshape(h, w, 4, 4)
    pick = np.argmax(blocks[:, :, :, 3], axis=2)
    return np.take_along_axis(blocks, pick[:, :, None, None], axis=2)[:, :, 0]
