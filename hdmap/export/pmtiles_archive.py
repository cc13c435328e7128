"""`map.pmtiles` (`--formats pmtiles`): the PNG tile pyramid in one PMTiles v3 file, for
object storage and static hosting; a web map reads its tiles with HTTP range requests
(the web page does with `map.html?source=pmtiles`, `hdmap.export.web`).

Packed from the folder pyramid (`tiles/`, `hdmap.export.png.write_tiles` or the city's
windowed one) with the `pmtiles` package, the tile bytes unchanged; the archive holds the
same z/x/y keys, also for a map with no georeference (its "local" scheme, see
tiles/index.json, which the metadata repeats).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from pmtiles.tile import Compression, TileType, zxy_to_tileid
from pmtiles.writer import Writer

from hdmap.errors import FormatError
from hdmap.export.web import page_bounds, tile_list
from hdmap.geometry.geo import GeoReference

ARCHIVE = "map.pmtiles"


def write_pmtiles(tiles: Path, path: Path, index: dict[str, Any], extent_m: tuple[float, float, float, float],
                  georef: GeoReference | None, name: str = "hdmap") -> dict[str, Any]:
    """Pack the pyramid in folder `tiles` (index `index`) into the PMTiles file `path`.

    Args:
        tiles: the folder of `{z}/{x}/{y}.png`.
        path: the archive to write (replaced atomically).
        index: the pyramid's index (tiles/index.json).
        extent_m: the map's (left, bottom, right, top) in city metres: the archive's
            bounds in WGS84 where `georef` is given (the whole world otherwise).
        georef: the map's georeference, or None.
        name: the archive's name (metadata).

    Returns:
        {"file", "tiles", "bytes"}.

    Raises:
        FormatError: the folder holds no tile.
    """
    present = tile_list(tiles)
    keys = sorted((zxy_to_tileid(int(z), int(x), y), int(z), int(x), y)
                  for z, columns in present.items() for x, ys in columns.items() for y in ys)
    if not keys:
        raise FormatError(f"{tiles}: no tile to pack into {Path(path).name}")
    header: dict[str, Any] = {"tile_compression": Compression.NONE, "tile_type": TileType.PNG}
    if georef is not None:
        (south, west), (north, east) = page_bounds(extent_m, georef)
        header.update({"min_lon_e7": int(west * 1e7), "min_lat_e7": int(south * 1e7),
                       "max_lon_e7": int(east * 1e7), "max_lat_e7": int(north * 1e7),
                       "center_zoom": index["zoom_min"], "center_lon_e7": int((west + east) / 2 * 1e7),
                       "center_lat_e7": int((south + north) / 2 * 1e7)})
    metadata = {"name": name, "format": "png", "type": "overlay", "hdmap": index}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    with open(tmp, "wb") as f:
        writer = Writer(f)
        for tile_id, z, x, y in keys:  # in tile-id order: a clustered archive
            writer.write_tile(tile_id, (Path(tiles) / str(z) / str(x) / f"{y}.png").read_bytes())
        writer.finalize(header, metadata)
    os.replace(tmp, path)
    return {"file": path.name, "tiles": len(keys), "bytes": path.stat().st_size}


__all__ = ["ARCHIVE", "write_pmtiles"]
