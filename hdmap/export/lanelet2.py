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

from hdmap.errors import OutputError
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.lanegraph import LaneGraph

SUBTYPES = {"solid": "solid", "dashed": "dashed", "double_solid": "solid_solid", "double_dashed": "dashed_dashed",
            "solid_dashed": "solid_dashed", "dashed_solid": "dashed_solid"}


def projector(georef: GeoReference):
    """Lanelet2's UTM projector whose local frame is the city frame of `georef`."""
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    return UtmProjector(Origin(georef.origin_lat_deg, georef.origin_lon_deg))


def lanelet_map(vectors: MapVectors, graph: LaneGraph | None = None):
    """A `lanelet2.core.LaneletMap` of the vector elements (city metres). With a lane graph
    (`hdmap.vectorize.lanegraph`), its pieces of the lane lines and road edges are the line
    strings, and its lanes are lanelets with the lanes' ids (`subtype=road`,
    `location=urban`, `one_way`, `participant:vehicle=yes`, `turn_direction` on junction
    lanelets); the other ids follow them."""
    from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d

    next_id = iter(range(max((lane.id for lane in graph.lanes), default=0) + 1 if graph else 1, 2**62))

    def point(x: float, y: float) -> Point3d:
        return Point3d(next(next_id), float(x), float(y), 0.0)

    def line(points: list, attributes: dict[str, str]) -> LineString3d:
        return LineString3d(next(next_id), points, AttributeMap(attributes))

    out = LaneletMap()
    if graph is None:
        for ln in vectors.lane_lines:
            out.add(line([point(*p) for p in ln.points_m], _line_tags("line_thin", ln.style, ln.color)))
        for e in vectors.road_edges:
            out.add(line([point(*p) for p in e.points_m], {"type": "road_border"}))
    else:
        nodes = [point(*p) for p in graph.nodes_m]
        bounds = [line([nodes[b.start], *[point(*p) for p in b.inner_m], nodes[b.end]],
                       _line_tags(b.kind, b.style, b.color)) for b in graph.boundaries]
        for ls in bounds:
            out.add(ls)
        for lane in graph.lanes:
            left, right = (bounds[i].invert() if reverse else bounds[i] for i, reverse in (lane.left, lane.right))
            tags = {"type": "lanelet", "subtype": "road", "location": "urban",
                    "one_way": "yes" if lane.one_way else "no", "participant:vehicle": "yes"}
            if lane.turn_direction:
                tags["turn_direction"] = lane.turn_direction
            out.add(Lanelet(lane.id, left, right, AttributeMap(tags)))
    for c in vectors.crossings:
        for left, right in c.strips():
            out.add(Lanelet(next(next_id), line([point(*p) for p in left], {"type": "virtual"}),
                            line([point(*p) for p in right], {"type": "virtual"}),
                            AttributeMap({"type": "lanelet", "subtype": "crosswalk", "location": "urban",
                                          "one_way": "no"})))
    return out


def _line_tags(kind: str, style: str, color: str) -> dict[str, str]:
    if kind == "line_thin":
        return {"type": "line_thin", "subtype": SUBTYPES[style], "color": color}
    return {"type": kind}


def write_lanelet2(vectors: MapVectors, path: Path, georef: GeoReference,
                   graph: LaneGraph | None = None) -> dict[str, int]:
    """Write `path` (OSM XML), with the lanes of `graph` where given; returns the element counts.

    Raises:
        OutputError: lanelet2 could not write the file.
    """
    llmap = lanelet_map(vectors, graph)
    write_lanelet_map(llmap, Path(path), georef)
    lanes = len(graph.lanes) if graph else 0
    return {"line_strings": len(llmap.lineStringLayer) - 2 * (len(llmap.laneletLayer) - lanes),
            "lanelets": lanes, "crosswalks": len(llmap.laneletLayer) - lanes}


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
