"""Lanelet2 export (`map.osm`), written with the lanelet2 package.

Tags as DESIGN.md fixes them: lane lines are line strings `type=line_thin` with
`subtype` solid, dashed, solid_solid, dashed_solid or solid_dashed (Lanelet2's spelling of
Argoverse 2's mark styles; a double dashed line, which Lanelet2's tag list lacks, is
`dashed_dashed`) and `color` white or yellow; road edges `type=road_border`; each
crossing strip a lanelet `subtype=crosswalk` whose left and right bounds are its two
edges (`type=virtual`). Points are the map's city coordinates, which are Lanelet2's local
metric coordinates of a `UtmProjector` at the city origin (UTM = city + UTM(origin)), so
the file carries WGS84 latitude/longitude. Heights are 0 (the map is flat).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hdmap.errors import OutputError
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.elements import MapVectors

SUBTYPES = {"solid": "solid", "dashed": "dashed", "double_solid": "solid_solid", "double_dashed": "dashed_dashed",
            "solid_dashed": "solid_dashed", "dashed_solid": "dashed_solid"}


def projector(georef: GeoReference):
    """Lanelet2's UTM projector whose local frame is the city frame of `georef`."""
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    return UtmProjector(Origin(georef.origin_lat_deg, georef.origin_lon_deg))


def lanelet_map(vectors: MapVectors):
    """A `lanelet2.core.LaneletMap` of the vector elements (city metres)."""
    from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d, getId

    def line(xy: np.ndarray, attributes: dict[str, str]) -> LineString3d:
        return LineString3d(getId(), [Point3d(getId(), float(x), float(y), 0.0) for x, y in xy],
                            AttributeMap(attributes))

    out = LaneletMap()
    for ln in vectors.lane_lines:
        out.add(line(ln.points_m, {"type": "line_thin", "subtype": SUBTYPES[ln.style], "color": ln.color}))
    for e in vectors.road_edges:
        out.add(line(e.points_m, {"type": "road_border"}))
    for c in vectors.crossings:
        for left, right in c.strips():
            out.add(Lanelet(getId(), line(left, {"type": "virtual"}), line(right, {"type": "virtual"}),
                            AttributeMap({"type": "lanelet", "subtype": "crosswalk", "one_way": "no"})))
    return out


def write_lanelet2(vectors: MapVectors, path: Path, georef: GeoReference) -> dict[str, int]:
    """Write `path` (OSM XML); returns the element counts.

    Raises:
        OutputError: lanelet2 could not write the file.
    """
    llmap = lanelet_map(vectors)
    write_lanelet_map(llmap, Path(path), georef)
    return {"line_strings": len(vectors.lane_lines) + len(vectors.road_edges),
            "crosswalks": len(llmap.laneletLayer)}


def write_lanelet_map(llmap, path: Path, georef: GeoReference) -> None:
    """Write a `lanelet2.core.LaneletMap` in city metres to `path` (OSM XML, WGS84), via a
    temporary file renamed into place.

    Raises:
        OutputError: lanelet2 could not write the file.
    """
    from lanelet2.io import write

    tmp = path.with_name(f".{path.stem}.partial.osm")
    try:
        write(str(tmp), llmap, projector(georef))
    except RuntimeError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: lanelet2 could not write the map ({err})") from err
    os.replace(tmp, path)
