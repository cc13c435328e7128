"""The log's own vector map as `MapVectors`: the truth the extracted vectors are scored on.

- Lane lines: lane-segment boundaries with a painted mark type (`LaneMark`). Two
  neighbouring lanes share a boundary, so each is stored twice (once reversed for
  opposite lanes): duplicates are dropped, then boundaries of one colour and style are
  joined where one ends at the next one's start (lane segments are short pieces of one
  painted line).
- Crossings: the quadrilateral between `edge1` and `edge2`; overlapping ones are united
  into one painted area (what a raster can tell apart).
- Road edges: the outline of the union of the drivable areas (shared borders of
  neighbouring areas are not edges).
`map_elements` builds them for the whole map, once; `hdmap.vectorize.areas.clipped` cuts
them to each region scored (the observed area of a map or frame).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString

from hdmap.data.groundtruth import crossing_polygon
from hdmap.data.records import LaneMark, VectorMap
from hdmap.vectorize.areas import MIN_EDGE_M, crossing_of, outline, polygons_of
from hdmap.vectorize.elements import LaneLine, MapVectors, RoadEdge

DUPLICATE_M = 0.3   # boundaries closer than this everywhere are one line
JOIN_M = 0.3        # end points this close continue one another


def _boundaries(vector_map: VectorMap) -> list[tuple[np.ndarray, LaneMark]]:
    out = []
    for lane in vector_map.lane_segments:
        for line, mark_type in ((lane.left_boundary_m, lane.left_mark_type),
                                (lane.right_boundary_m, lane.right_mark_type)):
            mark = LaneMark.parse(mark_type)
            if mark is not None and len(line) >= 2:
                out.append((np.asarray(line, dtype=np.float64)[:, :2], mark))
    return out


def _dedupe(lines: list[tuple[np.ndarray, LaneMark]]) -> list[tuple[np.ndarray, LaneMark]]:
    """`lines` without those within `DUPLICATE_M` (Hausdorff) of an earlier kept line of
    their colour. Only lines whose boxes come that close can be, so an STRtree of the
    boxes picks the candidates (the pairwise test alone is quadratic in the map's lines)."""
    geoms = [LineString(xy) for xy, _ in lines]
    tree = shapely.STRtree(geoms)
    kept = np.zeros(len(lines), bool)
    for i, (g, (_, mark)) in enumerate(zip(geoms, lines, strict=True)):
        near = tree.query(shapely.box(*g.bounds).buffer(DUPLICATE_M, join_style="mitre"))
        kept[i] = not any(j < i and kept[j] and lines[j][1].color == mark.color
                          and g.hausdorff_distance(geoms[j]) < DUPLICATE_M for j in sorted(near))
    return [line for line, keep in zip(lines, kept, strict=True) if keep]


def _join(lines: list[tuple[np.ndarray, LaneMark]]) -> list[tuple[np.ndarray, LaneMark]]:
    """Boundaries of one mark joined end to start (either may be reversed)."""
    lines = list(lines)
    changed = True
    while changed:
        changed = False
        for i in range(len(lines)):
            for j in range(len(lines)):
                if i == j or lines[i][1] != lines[j][1]:
                    continue
                a, b = lines[i][0], lines[j][0]
                for a2, b2 in ((a, b), (a, b[::-1]), (a[::-1], b)):
                    if np.linalg.norm(a2[-1] - b2[0]) < JOIN_M:
                        lines[i] = (np.vstack([a2, b2[1:]]), lines[i][1])
                        del lines[j]
                        changed = True
                        break
                if changed:
                    break
            if changed:
                break
    return lines


def map_elements(vector_map: VectorMap) -> MapVectors:
    """All of the map's lane lines, crossings and road edges (city metres), unclipped.

    Built once per map and cut to each region scored (`areas.clipped`): building dedupes
    and joins every lane boundary of the map, which costs far more than a clip.
    """
    lanes = [LaneLine(xy, mark.color, mark.style) for xy, mark in _join(_dedupe(_boundaries(vector_map)))
             if len(xy) > 1 and LineString(xy).length >= MIN_EDGE_M]
    crossings = []
    polys = [crossing_polygon(e1, e2) for e1, e2 in vector_map.pedestrian_crossings if len(e1) >= 2 and len(e2) >= 2]
    if polys:
        crossings = [crossing_of(poly) for poly in polygons_of(shapely.union_all(polys)) if poly.area >= 1.0]
    areas = [shapely.make_valid(shapely.Polygon(a[:, :2])) for a in vector_map.drivable_areas if len(a) >= 3]
    edges = []
    if areas:
        edges = [RoadEdge(np.asarray(ring.coords)) for ring in outline(shapely.union_all(areas))
                 if ring.length >= MIN_EDGE_M]
    return MapVectors(lanes, crossings, edges)

