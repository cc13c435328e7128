"""The web page of a map (`--formats web`): `map.html` beside the PNG tile pyramid, that
opens by double-click from `file://`, with no server and no network.

What the page needs reaches it without `fetch()`, which browsers refuse to file pages:
the vector layers, the trajectory and the tile list are in `map-data.js`, a script that
sets `window.HDMAP_DATA`; tiles are `<img>` URLs relative to the page. The map library
(Leaflet) and the PMTiles reader are vendored in the package (web_assets/, VENDORED.md)
and copied into `web/` beside the page.

Placement, in the page's coordinates:
- georeferenced map (tiles scheme "xyz"): Leaflet's web-mercator CRS, features in WGS84
  lon/lat as vectors.geojson has them;
- map with no georeference (tiles scheme "local", a simulated log without --origin):
  a CRS of plane metres, `L.CRS.Simple` with a transformation that puts the map grid at
  zoom `zoom_max` (`index.json`); features in city metres (x as longitude, y as latitude),
  so the scale bar and every distance are in metres too.

`map.html?source=pmtiles` reads the tiles from `map.pmtiles` when the page is served over
HTTP (`hdmap serve`), and falls back to the tile folder where it cannot.
"""

from __future__ import annotations

import html
import json
import os
import shutil
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from hdmap.errors import FormatError
from hdmap.export.png import BACKGROUND, OBSERVED_GROUND, VECTOR_COLORS
from hdmap.export.vector import vector_features
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.elements import ROAD_EDGE, MapVectors

ASSETS = Path(__file__).with_name("web_assets")
LEAFLET = "leaflet-1.9.4"
PMTILES = "pmtiles-4.5.0"
PAGE = "map.html"
DATA = "map-data.js"
ASSET_DIR = "web"
TRAJECTORY_STEP_M = 0.5  # poses kept at least this far apart: the line, not the 200 Hz samples

# Vector layers, bottom to top, with their colours (RGB): painted lines and crossings as the
# PNG exports draw them; centerlines (where the map has them) and the ego path in their own.
# The path at the bottom: a click on a line beside it finds the line.
VECTOR_LAYERS: dict[str, tuple[int, int, int]] = {
    "trajectory": (0, 255, 120),
    "ped_crossing": VECTOR_COLORS["ped_crossing"],
    ROAD_EDGE: VECTOR_COLORS["road_edge"],
    "lane_white": VECTOR_COLORS["white"],
    "lane_yellow": VECTOR_COLORS["yellow"],
    "lane_centerline": (120, 230, 255),
}


def _hex(rgb: tuple[int, int, int] | list[int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*(int(c) for c in rgb))


def trajectory_features(trajectories: dict[str, np.ndarray], georef: GeoReference | None) -> list[dict[str, Any]]:
    """One LineString feature (class "trajectory") per log: its ego positions (N, 2 or 3,
    city metres), thinned to TRAJECTORY_STEP_M, in the page's coordinates."""
    feats = []
    for log_id, positions in sorted(trajectories.items()):
        xy = np.asarray(positions, np.float64)
        if xy.ndim != 2 or len(xy) < 2:
            continue
        xy = xy[:, :2]
        keep = [0]
        for i in range(1, len(xy)):
            if np.linalg.norm(xy[i] - xy[keep[-1]]) >= TRAJECTORY_STEP_M:
                keep.append(i)
        if keep[-1] != len(xy) - 1:
            keep.append(len(xy) - 1)
        path = xy[keep]
        length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
        coords = georef.city_to_wgs84(path) if georef is not None else path
        digits = 8 if georef is not None else 3
        feats.append({"type": "Feature",
                      "geometry": {"type": "LineString", "coordinates": np.round(coords, digits).tolist()},
                      "properties": {"class": "trajectory", "log_id": log_id, "length_m": round(length, 2),
                                     "poses": int(len(xy))}})
    return feats


def tile_list(folder: Path) -> dict[str, dict[str, list[int]]]:
    """The tiles that exist, {z: {x: [y, ...]}}: the page asks for no other (a missing tile
    would be a failed request and a console error)."""
    tiles: dict[str, dict[str, list[int]]] = {}
    for path in sorted(Path(folder).glob("*/*/*.png")):
        z, x = path.parent.parent.name, path.parent.name
        if z.isdigit() and x.isdigit() and path.stem.isdigit():
            tiles.setdefault(z, {}).setdefault(x, []).append(int(path.stem))
    for columns in tiles.values():
        for ys in columns.values():
            ys.sort()
    return tiles


def page_bounds(extent_m: tuple[float, float, float, float], georef: GeoReference | None) -> list[list[float]]:
    """[[south, west], [north, east]] of the map's extent (left, bottom, right, top, city
    metres) in the page's coordinates (Leaflet's [lat, lng] order)."""
    left, bottom, right, top = extent_m
    if georef is None:
        return [[bottom, left], [top, right]]
    corners = georef.city_to_wgs84(np.array([[left, bottom], [left, top], [right, bottom], [right, top]]))
    return [[float(corners[:, 1].min()), float(corners[:, 0].min())],
            [float(corners[:, 1].max()), float(corners[:, 0].max())]]


def page_data(index: dict[str, Any], tiles: dict[str, dict[str, list[int]]],
              extent_m: tuple[float, float, float, float], georef: GeoReference | None,
              features: list[dict[str, Any]], title: str, pmtiles: str | None) -> dict[str, Any]:
    """What map-data.js hands the page (`window.HDMAP_DATA`)."""
    scheme = index["scheme"]
    if (scheme == "xyz") != (georef is not None):
        raise FormatError(f"tiles/index.json: scheme {scheme!r} does not match the map's georeference "
                          f"({f'EPSG:{georef.epsg}' if georef else 'none'})")
    legend = [{"name": c, "color": _hex(rgb)} for c, rgb in index["colors"].items()]
    legend.append({"name": "observed, no class", "color": _hex(OBSERVED_GROUND)})
    present = {f["properties"]["class"] for f in features}
    return {
        "title": title,
        "crs": "EPSG:3857" if scheme == "xyz" else "local",
        "tiles": {"url": "tiles/" + index["url"], "zoom_min": index["zoom_min"], "zoom_max": index["zoom_max"],
                  "tile_px": index["tile_px"], "resolution_m": index["resolution_m"],
                  "origin_city_m": index.get("origin_city_m"), "present": tiles},
        "pmtiles": pmtiles,
        "bounds": page_bounds(extent_m, georef),
        "background": _hex(BACKGROUND),
        "raster_legend": legend,
        # Known classes in their order; a class this page does not know yet, in grey on top.
        "layers": [{"name": name, "color": _hex(rgb)} for name, rgb in VECTOR_LAYERS.items() if name in present]
        + [{"name": name, "color": "#a0a0a0"} for name in sorted(present - set(VECTOR_LAYERS))],
        "features": {"type": "FeatureCollection", "features": features},
    }


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def copy_assets(out: Path) -> None:
    """The vendored libraries and the page's own script and style into `out/web/`."""
    target = Path(out) / ASSET_DIR
    tmp = target.with_name(f".{target.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in (LEAFLET, PMTILES):
        shutil.copytree(ASSETS / name, tmp / name)
    for name in ("hdmap-map.js", "hdmap-map.css"):
        shutil.copyfile(ASSETS / name, tmp / name)
    if target.exists():
        shutil.rmtree(target)
    os.replace(tmp, target)


def write_web_page(out: Path, index: dict[str, Any], extent_m: tuple[float, float, float, float],
                   georef: GeoReference | None, vectors: MapVectors | None,
                   trajectories: dict[str, np.ndarray] | None = None, title: str = "hdmap",
                   pmtiles: str | None = None, extra_features: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Write map.html, map-data.js and web/ into `out`, beside the tile pyramid `out/tiles/`.

    Args:
        out: the output folder; `out/tiles/` (written already) is the pyramid of `index`.
        index: the pyramid's index (`hdmap.export.png.write_tiles`'s return, tiles/index.json).
        extent_m: the map's (left, bottom, right, top) in city metres.
        georef: the map's georeference; None for a map in plane city metres.
        vectors: the HD-map elements drawn as vector layers (None: none).
        trajectories: ego positions (N, 2 or 3, city metres) of each log, by log id.
        title: the page's title.
        pmtiles: the name of the PMTiles archive beside the page (None: there is none).
        extra_features: more GeoJSON features in the page's coordinates, drawn by their
            `class` (such as the lane centerlines, `lane_centerline`).

    Returns:
        What was written: {"file", "data", "crs", "features", "pmtiles"}.

    Raises:
        FormatError: the pyramid holds no tile, or its scheme does not match `georef`.
    """
    out = Path(out)
    tiles = tile_list(out / "tiles")
    if not tiles:
        raise FormatError(f"{out / 'tiles'}: no tile to show; the web page needs the tile pyramid (--formats tiles)")
    features = (vector_features(vectors, georef) if vectors is not None else []) + list(extra_features or [])
    features += trajectory_features(trajectories or {}, georef)
    data = page_data(index, tiles, extent_m, georef, features, title, pmtiles)
    copy_assets(out)
    # "</" inside a string would end the <script> element of a page that inlined it.
    _atomic_text(out / DATA, "window.HDMAP_DATA = " + json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
                 + ";\n")
    page = Template((ASSETS / "map.html").read_text(encoding="utf-8"))
    _atomic_text(out / PAGE, page.substitute(title=html.escape(title), leaflet=f"{ASSET_DIR}/{LEAFLET}",
                                             pmtiles=f"{ASSET_DIR}/{PMTILES}", assets=ASSET_DIR, data=DATA))
    return {"file": PAGE, "data": DATA, "crs": data["crs"], "features": len(features), "pmtiles": pmtiles}


__all__ = ["PAGE", "VECTOR_LAYERS", "page_bounds", "tile_list", "trajectory_features", "write_web_page"]
