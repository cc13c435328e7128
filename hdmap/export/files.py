"""Writing the raster exports of a fused map into an output folder."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.data.groundtruth import LANE_CLASSES
from hdmap.export import with_implied
from hdmap.export.geotiff import write_geotiff
from hdmap.export.lanelet2 import write_lanelet2
from hdmap.export.pmtiles_archive import ARCHIVE, write_pmtiles
from hdmap.export.png import write_map_png, write_tiles
from hdmap.export.raster import MapRaster
from hdmap.export.vector import lane_features, write_geojson, write_vectors_geojson
from hdmap.export.web import write_web_page
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.evaluate import lane_graph_of
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.lanegraph import LaneGraph

log = logging.getLogger(__name__)

RASTER_ONLY_FORMATS = ("geotiff", "geojson")  # written from the raster alone, no vector elements


def draws_vectors(raster: MapRaster) -> bool:
    """Whether the pictures of `raster` show its vector elements: maps with lane-line
    layers do (pictures of the other class sets stay as they were)."""
    return bool(set(LANE_CLASSES.values()) & set(raster.classes))


def needs_vectors(raster: MapRaster, formats: tuple[str, ...]) -> bool:
    """Whether `export_raster(raster, ..., formats)` uses the raster's vector elements."""
    return draws_vectors(raster) or bool({"vectors", "osm", "web"} & set(formats))


def export_raster(raster: MapRaster, out: Path, formats: tuple[str, ...],
                  georef: GeoReference | None, vectors: MapVectors | None = None,
                  trajectories: dict[str, np.ndarray] | None = None, title: str = "hdmap",
                  graph: LaneGraph | None = None) -> dict[str, Any]:
    """Write the raster exports (everything but rrd) into `out`; returns what was written.

    `vectors`: `vectorize_raster(raster)` where the caller already has it (extracted here
    when needed and not given); `graph`: their lane graph likewise (`lane_graph_of`, for
    vectors.geojson and map.osm, directions from the `trajectories`). `trajectories` (ego
    positions by log id, city metres) and `title`: for the web page too. `web` and
    `pmtiles` write the tiles they are made of too."""
    formats = with_implied(formats)
    written: dict[str, Any] = {}
    draw = draws_vectors(raster)
    if vectors is None and needs_vectors(raster, formats):
        vectors = vectorize_raster(raster)
    if "png" in formats:
        write_map_png(raster, out / "map.png", vectors=vectors if draw else None)
        written["png"] = "map.png"
    if "tiles" in formats:
        index = write_tiles(raster, out / "tiles", georef, vectors=vectors if draw else None)
        written["tiles"] = {"folder": "tiles", "scheme": index["scheme"], "tiles": index["tiles"],
                            "zoom": [index["zoom_min"], index["zoom_max"]]}
        h, w = raster.shape
        r = raster.resolution_m
        extent = (raster.left_m, raster.top_m - h * r, raster.left_m + w * r, raster.top_m)
        if "pmtiles" in formats:
            written["pmtiles"] = write_pmtiles(out / "tiles", out / ARCHIVE, index, extent, georef, title)
    if "geotiff" in formats:
        write_geotiff(raster, out / "map.tif", georef)
        written["geotiff"] = {"file": "map.tif", "crs": f"EPSG:{georef.epsg}" if georef else None}
    if "geojson" in formats:
        if georef is None:
            log.warning("geojson skipped: the log has no georeference (pass --origin LAT,LON)")
            written["geojson"] = {"skipped": "no georeference; pass --origin LAT,LON"}
        else:
            written["geojson"] = {"file": "map.geojson", "features": write_geojson(raster, out / "map.geojson", georef)}
    if graph is None and georef is not None and {"vectors", "osm"} & set(formats):
        graph = lane_graph_of(raster, vectors, list((trajectories or {}).values()))
    for fmt, name in (("vectors", "vectors.geojson"), ("osm", "map.osm")):
        if fmt not in formats:
            continue
        if georef is None:
            log.warning("%s skipped: the log has no georeference (pass --origin LAT,LON)", fmt)
            written[fmt] = {"skipped": "no georeference; pass --origin LAT,LON"}
        elif fmt == "vectors":
            written[fmt] = {"file": name, "features": write_vectors_geojson(vectors, out / name, georef, graph)}
        else:
            written[fmt] = {"file": name, **write_lanelet2(vectors, out / name, georef, graph)}
    if "web" in formats:
        # Last: the page draws what vectors.geojson holds, lane centerlines included.
        written["web"] = write_web_page(out, index, extent, georef, vectors, trajectories, title,
                                        ARCHIVE if "pmtiles" in formats else None,
                                        lane_features(graph, georef) if graph is not None else None)
    return written


__all__ = ["RASTER_ONLY_FORMATS", "draws_vectors", "export_raster", "needs_vectors"]
