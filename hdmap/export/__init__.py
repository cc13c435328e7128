"""Exports of a fused map: Rerun, PNG (+ tile pyramid), GeoTIFF (COG), GeoJSON, the
HD-map vector elements as GeoJSON (`vectors`: vectors.geojson) and Lanelet2 (`osm`: map.osm),
and a web page over the tiles (`web`: map.html) and the tiles in one file (`pmtiles`).

This module stays light (the command line imports it for the format names before any
work); the writers load rasterio, Rerun and OpenCV when first used.
"""

from __future__ import annotations

from typing import Any

FORMATS = ("rrd", "png", "tiles", "geotiff", "geojson", "vectors", "osm", "web", "pmtiles")
# What a build writes unless told: the web page and the PMTiles archive on request.
DEFAULT_FORMATS = FORMATS[:7]
# Formats made from another's output: the page shows the tile pyramid, the archive packs it.
IMPLIES = {"web": "tiles", "pmtiles": "tiles"}


def with_implied(formats: tuple[str, ...]) -> tuple[str, ...]:
    """`formats` and the formats they are made from (`IMPLIES`), in the order given."""
    return tuple(dict.fromkeys([*formats, *(IMPLIES[f] for f in formats if f in IMPLIES)]))


def parse_formats(text: str) -> tuple[str, ...]:
    from hdmap.errors import ConfigError

    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    unknown = [n for n in names if n not in FORMATS]
    if unknown or not names:
        raise ConfigError(f"unknown formats {unknown or text!r}; expected a comma-separated subset of {FORMATS}")
    return with_implied(names)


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


__all__ = ["DEFAULT_FORMATS", "FORMATS", "IMPLIES", "MapRaster", "export_raster", "parse_formats", "with_implied"]
