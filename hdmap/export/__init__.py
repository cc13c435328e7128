"""Exports of a fused map: Rerun, PNG (+ tile pyramid), GeoTIFF (COG), GeoJSON, and the
HD-map vector elements as GeoJSON (`vectors`: vectors.geojson) and Lanelet2 (`osm`: map.osm).

This module stays light (the command line imports it for the format names before any
work); the writers load rasterio, Rerun and OpenCV when first used.
"""

from __future__ import annotations

from typing import Any

FORMATS = ("rrd", "png", "tiles", "geotiff", "geojson", "vectors", "osm")


def parse_formats(text: str) -> tuple[str, ...]:
    from hdmap.errors import ConfigError

    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    unknown = [n for n in names if n not in FORMATS]
    if unknown or not names:
        raise ConfigError(f"unknown formats {unknown or text!r}; expected a comma-separated subset of {FORMATS}")
    return names


def __getattr__(name: str) -> Any:
    # Lazy re-exports: `from hdmap.export import export_raster, MapRaster` keeps working
    # without importing the writers with the package.
    if name == "export_raster":
        from hdmap.export.files import export_raster
        return export_raster
    if name == "MapRaster":
        from hdmap.export.raster import MapRaster
        return MapRaster
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["FORMATS", "MapRaster", "export_raster", "parse_formats"]
