"""GeoJSON export (RFC 7946: WGS84 longitude/latitude, counter-clockwise exteriors):
drivable-area polygons and vehicle footprints vectorised from the fused map; and the
HD-map elements (lane lines, crossings, road edges) of `hdmap.vectorize`."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, mapping
from shapely.geometry.polygon import orient

from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.mapping.fusion import DYNAMIC_CLASSES
from hdmap.vectorize.areas import mask_polygons
from hdmap.vectorize.elements import ROAD_EDGE, MapVectors
from hdmap.vectorize.lanegraph import LANE_CENTERLINE, LaneGraph

PRECISION_DEG = 8  # ~1 mm of latitude


def polygons_city(mask: np.ndarray, raster: MapRaster, simplify_m: float, min_area_m2: float) -> list[shapely.Geometry]:
    """Connected regions of `mask` as valid, simplified polygons in city metres."""
    if not mask.any():
        return []
    return clean_regions(mask_polygons(mask, raster.city_transform()), simplify_m, min_area_m2)


def clean_regions(polys: list[shapely.Geometry], simplify_m: float, min_area_m2: float) -> list[shapely.Geometry]:
    """Polygons united, made valid, simplified and filtered by area."""
    if not polys:
        return []
    merged = shapely.make_valid(shapely.unary_union(polys))
    simplified = shapely.make_valid(merged.simplify(simplify_m, preserve_topology=True))
    parts = [g for g in getattr(simplified, "geoms", [simplified]) if g.geom_type == "Polygon"]
    return [p for p in parts if p.area >= min_area_m2]


def _to_output(geom: shapely.Geometry, georef: GeoReference | None) -> shapely.Geometry:
    """`geom` (city metres) in WGS84 lon/lat; with no georeference, in city metres to the
    millimetre (the web page of a map that is not on the Earth draws it so)."""
    if georef is None:
        out = shapely.set_precision(geom, 1e-3)
    else:
        out = shapely.set_precision(shapely.transform(geom, lambda xy: georef.city_to_wgs84(xy)),
                                    10 ** -PRECISION_DEG)
    return orient(out, sign=1.0) if out.geom_type == "Polygon" else out


def region_settings(name: str, simplify_m: float = 0.2) -> tuple[float, float]:
    """(simplify_m, min_area_m2) of class `name`'s regions: vehicles finer and smaller."""
    return (0.05, 1.0) if name in DYNAMIC_CLASSES else (simplify_m, 2.0)


def region_features(name: str, regions: list[shapely.Geometry], georef: GeoReference) -> list[dict[str, Any]]:
    """GeoJSON features of class `name`'s regions (city metres): footprints (oriented
    boxes) for the dynamic classes, areas for the others."""
    feats = []
    for region in regions:
        if name in DYNAMIC_CLASSES:
            box = region.minimum_rotated_rectangle
            xy = np.asarray(box.exterior.coords)[:4]
            sides = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
            feats.append({"type": "Feature", "geometry": mapping(_to_output(box, georef)),
                          "properties": {"class": name, "kind": "footprint", "area_m2": round(region.area, 2),
                                         "length_m": round(float(sides.max()), 2),
                                         "width_m": round(float(sides.min()), 2)}})
        else:
            feats.append({"type": "Feature", "geometry": mapping(_to_output(region, georef)),
                          "properties": {"class": name, "kind": "area", "area_m2": round(region.area, 2)}})
    return feats


def feature_collection(raster: MapRaster, georef: GeoReference, simplify_m: float = 0.2) -> dict[str, Any]:
    feats = []
    for name in raster.classes:
        simplify, min_area = region_settings(name, simplify_m)
        feats += region_features(name, polygons_city(raster.mask(name), raster, simplify, min_area), georef)
    return {"type": "FeatureCollection", "features": feats}


def write_geojson(raster: MapRaster, path: Path, georef: GeoReference) -> int:
    """Write `path`; returns the number of features."""
    collection = feature_collection(raster, georef)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(collection))
    os.replace(tmp, path)
    return len(collection["features"])


# HD-map vector elements (hdmap.vectorize): lane lines and road edges as LineStrings,
# crossings as Polygons, with the attributes DESIGN.md fixes ("class", and for lane lines
# "color" and "style").

def vector_features(vectors: MapVectors, georef: GeoReference | None) -> list[dict[str, Any]]:
    """GeoJSON features (WGS84; city metres where `georef` is None) of lane lines,
    crossings and road edges (city metres)."""
    feats = []
    for ln in vectors.lane_lines:
        line = LineString(ln.points_m)
        feats.append({"type": "Feature", "geometry": mapping(_to_output(line, georef)),
                      "properties": {"class": ln.cls, "color": ln.color, "style": ln.style,
                                     "score": round(ln.score, 3), "length_m": round(line.length, 2)}})
    for c in vectors.crossings:
        poly = c.polygon()
        feats.append({"type": "Feature", "geometry": mapping(_to_output(poly, georef)),
                      "properties": {"class": "ped_crossing", "score": round(c.score, 3),
                                     "area_m2": round(poly.area, 2)}})
    for e in vectors.road_edges:
        line = LineString(e.points_m)
        feats.append({"type": "Feature", "geometry": mapping(_to_output(line, georef)),
                      "properties": {"class": ROAD_EDGE, "score": round(e.score, 3),
                                     "length_m": round(line.length, 2)}})
    return feats


def lane_features(graph: LaneGraph, georef: GeoReference | None) -> list[dict[str, Any]]:
    """GeoJSON LineStrings of the lane graph's centerlines (`class: lane_centerline`), in
    driving direction, with their lanelet id (the one in map.osm), successors, the lanelets
    beside them, turn direction (junction lanelets), width and the rule that gave their
    direction (`hdmap.vectorize.lanegraph`)."""
    feats = []
    for lane in graph.lanes:
        left, right = graph.neighbours(lane)
        line = LineString(graph.centerline_m(lane))
        feats.append({"type": "Feature", "geometry": mapping(_to_output(line, georef)),
                      "properties": {"class": LANE_CENTERLINE, "lanelet_id": lane.id,
                                     "successors": list(lane.successors), "left_neighbor": left,
                                     "right_neighbor": right, "turn_direction": lane.turn_direction,
                                     "one_way": lane.one_way, "width_m": round(graph.width_m(lane), 2),
                                     "direction_rule": lane.rule, "length_m": round(line.length, 2)}})
    return feats


def write_vectors_geojson(vectors: MapVectors, path: Path, georef: GeoReference,
                          graph: LaneGraph | None = None) -> int:
    """Write the vector elements (and the lane centerlines of `graph`, where given) as a
    FeatureCollection at `path`; returns the feature count."""
    features = vector_features(vectors, georef) + (lane_features(graph, georef) if graph else [])
    collection = {"type": "FeatureCollection", "features": features}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(collection))
    os.replace(tmp, path)
    return len(collection["features"])
