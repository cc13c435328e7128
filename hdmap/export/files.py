"""Writing the raster exports of a fused map into an output folder."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from hdmap.export.geotiff import write_geotiff
from hdmap.export.png import write_map_png, write_tiles
from hdmap.export.raster import MapRaster
from hdmap.export.vector import write_geojson
from hdmap.geometry.geo import GeoReference

log = logging.getLogger(__name__)


def export_raster(raster: MapRaster, out: Path, formats: tuple[str, ...],
                  georef: GeoReference | None) -> dict[str, Any]:
    """Write the raster exports (everything but rrd) into `out`; returns what was written."""
    written: dict[str, Any] = {}
    if "png" in formats:
        write_map_png(raster, out / "map.png")
        written["png"] = "map.png"
    if "tiles" in formats:
        index = write_tiles(raster, out / "tiles", georef)
        written["tiles"] = {"folder": "tiles", "scheme": index["scheme"], "tiles": index["tiles"],
                            "zoom": [index["zoom_min"], index["zoom_max"]]}
    if "geotiff" in formats:
        write_geotiff(raster, out / "map.tif", georef)
        written["geotiff"] = {"file": "map.tif", "crs": f"EPSG:{georef.epsg}" if georef else None}
    if "geojson" in formats:
        if georef is None:
            log.warning("geojson skipped: the log has no georeference (pass --origin LAT,LON)")
            written["geojson"] = {"skipped": "no georeference; pass --origin LAT,LON"}
        else:
            written["geojson"] = {"file": "map.geojson", "features": write_geojson(raster, out / "map.geojson", georef)}
    return written


__all__ = ["export_raster"]
