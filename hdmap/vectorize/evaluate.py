"""Scoring a fused map's vector elements against the log's own map, inside the observed area."""

from __future__ import annotations

from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString

from hdmap.data.groundtruth import DRIVABLE, LANE_WHITE, LANE_YELLOW, PED_CROSSING
from hdmap.data.records import VectorMap
from hdmap.export.raster import MapRaster
from hdmap.vectorize.areas import MIN_EDGE_M, crossing_of, lines_of, observed_region, polygons_of
from hdmap.vectorize.elements import LaneLine, MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.metric import vector_ap
from hdmap.vectorize.truth import truth_vectors

# Which metric classes a map's layers can produce.
_SOURCES = {"lane_white": LANE_WHITE, "lane_yellow": LANE_YELLOW, "ped_crossing": PED_CROSSING, "road_edge": DRIVABLE}


def map_vector_ap(raster: MapRaster, vector_map: VectorMap, vectors: MapVectors | None = None) -> dict[str, Any]:
    """Whole-map Chamfer AP (`hdmap.vectorize.metric.vector_ap`) of `raster`'s elements
    (`vectors`, extracted when not given) against `vector_map`, both clipped to the
    observed region. Classes the raster has no layer for are left out."""
    region = observed_region(raster.observed, raster.city_transform())
    vectors = vectors if vectors is not None else vectorize_raster(raster)
    clipped = _clip(vectors, region)
    truth = truth_vectors(vector_map, region)
    keep = {cls for cls, layer in _SOURCES.items() if layer in raster.classes}
    if "lane_white" not in keep and "lane_yellow" not in keep:
        truth = MapVectors([], truth.crossings, truth.road_edges)
    if "ped_crossing" not in keep:
        truth = MapVectors(truth.lane_lines, [], truth.road_edges)
    result = vector_ap(clipped, truth)
    result["classes"] = {k: v for k, v in result["classes"].items() if k in keep}
    means = [v["mean_ap"] for v in result["classes"].values() if v["mean_ap"] is not None]
    result["mean_ap"] = sum(means) / len(means) if means else None
    result["observed_area_m2"] = round(region.area, 1)
    return result


def _clip(vectors: MapVectors, region: shapely.Geometry) -> MapVectors:
    """Elements cut to `region` (extracted edges already are)."""
    lanes = [LaneLine(np.asarray(p.coords), ln.color, ln.style, ln.score) for ln in vectors.lane_lines
             if len(ln.points_m) > 1
             for p in lines_of(shapely.intersection(LineString(ln.points_m), region)) if p.length >= MIN_EDGE_M]
    crossings = [crossing_of(p, c.score) for c in vectors.crossings
                 for p in polygons_of(shapely.intersection(c.polygon(), region)) if p.area >= 1.0]
    return MapVectors(lanes, crossings, vectors.road_edges)
