"""Crossings (polygons) and road edges (polylines) from raster layers, and the observed
region they are kept inside.

Road edges are the boundary of the drivable mask. Where the drivable area runs out of the
observed cells the mask's outline is the edge of the map, not of the road; both the
extracted edges and the truth (`hdmap.vectorize.truth`) are therefore cut to the observed
region shrunk by `EDGE_MARGIN_M`, which drops those outline parts.
"""

from __future__ import annotations

import numpy as np
import shapely
from rasterio import features
from rasterio.transform import Affine
from shapely.geometry import LineString, shape
from shapely.geometry.polygon import orient

from hdmap.vectorize.elements import Crossing, RoadEdge

EDGE_MARGIN_M = 0.5
MIN_CROSSING_M2 = 2.0
MIN_EDGE_M = 1.0


def mask_regions(mask: np.ndarray, transform: Affine, simplify_m: float = 0.0) -> shapely.Geometry:
    """The union of `mask`'s cells as a valid (multi)polygon in metres (empty if none)."""
    if not mask.any():
        return shapely.Polygon()
    shapes = features.shapes(mask.astype(np.uint8), mask=mask, connectivity=4, transform=transform)
    geom = shapely.make_valid(shapely.unary_union([shape(g) for g, v in shapes if v == 1]))
    if simplify_m:
        geom = shapely.make_valid(geom.simplify(simplify_m, preserve_topology=True))
    return geom


def observed_region(observed: np.ndarray, transform: Affine, margin_m: float = EDGE_MARGIN_M) -> shapely.Geometry:
    """The observed cells as a polygon, shrunk by `margin_m`: where elements are compared."""
    region = mask_regions(observed, transform)
    return shapely.make_valid(region.buffer(-margin_m, join_style="mitre")) if margin_m else region


def polygons_of(geom: shapely.Geometry) -> list[shapely.Polygon]:
    return [g for g in getattr(geom, "geoms", [geom]) if g.geom_type == "Polygon" and not g.is_empty]


def lines_of(geom: shapely.Geometry) -> list[LineString]:
    """The LineStrings inside any geometry (merged where they touch end to end)."""
    if geom.is_empty:
        return []
    if geom.geom_type in ("MultiLineString", "GeometryCollection"):
        parts = [g for g in geom.geoms if g.geom_type in ("LineString", "MultiLineString")]
        if not parts:
            return []
        merged = shapely.line_merge(shapely.union_all(parts))
        return [g for g in getattr(merged, "geoms", [merged]) if g.geom_type == "LineString"]
    return [geom] if geom.geom_type == "LineString" else []


def outline(geom: shapely.Geometry, min_area_m2: float = 2.0) -> list[LineString]:
    """The rings of a (multi)polygon's parts and holes of at least `min_area_m2`."""
    return [LineString(r.coords) for p in polygons_of(geom) if p.area >= min_area_m2
            for r in (p.exterior, *p.interiors) if shapely.Polygon(r).area >= min_area_m2]


def apply(transform: Affine, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`transform` applied to coordinate arrays."""
    t = transform
    return t.a * x + t.b * y + t.c, t.d * x + t.e * y + t.f


def _mean_at(layer: np.ndarray, xy: np.ndarray, transform: Affine) -> np.ndarray:
    cols, rows = apply(~transform, xy[:, 0], xy[:, 1])
    cols, rows = np.floor(cols).astype(int), np.floor(rows).astype(int)
    inside = (rows >= 0) & (rows < layer.shape[0]) & (cols >= 0) & (cols < layer.shape[1])
    out = np.zeros(len(xy))
    out[inside] = np.nan_to_num(layer[rows[inside], cols[inside]], nan=0.0)
    return out


def extract_crossings(prob: np.ndarray, observed: np.ndarray, transform: Affine, threshold: float = 0.5,
                      simplify_m: float = 0.2) -> list[Crossing]:
    """Crossing polygons: connected regions above the threshold (>= 2 m2), simplified,
    counter-clockwise; score = the mean probability inside."""
    mask = observed & (np.nan_to_num(prob, nan=0.0) > threshold)
    out = []
    for poly in polygons_of(mask_regions(mask, transform, simplify_m)):
        if poly.area < MIN_CROSSING_M2:
            continue
        out.append(crossing_of(poly, _score_inside(prob, poly, transform)))
    return out


def crossing_of(poly: shapely.Polygon, score: float = 1.0, min_hole_m2: float = 1.0) -> Crossing:
    """A `Crossing` of a polygon: rings oriented, holes under `min_hole_m2` dropped."""
    poly = orient(poly, 1.0)
    holes = tuple(np.asarray(r.coords)[:-1] for r in poly.interiors if shapely.Polygon(r).area >= min_hole_m2)
    return Crossing(np.asarray(poly.exterior.coords)[:-1], min(max(score, 0.0), 1.0), holes)


def _score_inside(prob: np.ndarray, poly: shapely.Polygon, transform: Affine) -> float:
    """Mean probability over the cells whose centres lie inside `poly`."""
    inv = ~transform
    x0, y0, x1, y1 = poly.bounds
    c0, r0 = apply(inv, np.array([x0]), np.array([y1]))
    c1, r1 = apply(inv, np.array([x1]), np.array([y0]))
    c0, r0, c1, r1 = float(c0[0]), float(r0[0]), float(c1[0]), float(r1[0])
    rows = np.arange(max(int(np.floor(min(r0, r1))), 0), min(int(np.ceil(max(r0, r1))), prob.shape[0]))
    cols = np.arange(max(int(np.floor(min(c0, c1))), 0), min(int(np.ceil(max(c0, c1))), prob.shape[1]))
    if not len(rows) or not len(cols):
        return 0.0
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    x, y = apply(transform, cc.ravel() + 0.5, rr.ravel() + 0.5)
    inside = shapely.contains_xy(poly, x, y)
    values = np.nan_to_num(prob[rr.ravel()[inside], cc.ravel()[inside]], nan=0.0)
    return float(values.mean()) if len(values) else 0.0


def extract_road_edges(prob: np.ndarray, observed: np.ndarray, transform: Affine, threshold: float = 0.5,
                       simplify_m: float = 0.2, region: shapely.Geometry | None = None) -> list[RoadEdge]:
    """Road edges: the outline of the drivable mask inside `region` (default: the observed
    region, `observed_region`); score = the mean drivable contrast across the edge
    (|p inside - p outside| 0.4 m either side)."""
    mask = observed & (np.nan_to_num(prob, nan=0.0) > threshold)
    drivable = mask_regions(mask, transform, simplify_m)
    region = observed_region(observed, transform) if region is None else region
    rings = outline(drivable)
    if not rings or region.is_empty:
        return []
    out = []
    for line in lines_of(shapely.intersection(shapely.union_all(rings), region)):
        if line.length < MIN_EDGE_M:
            continue
        xy = np.asarray(line.coords)
        pts = np.asarray([line.interpolate(s).coords[0] for s in np.arange(0.0, line.length, 1.0)])
        t = np.gradient(xy, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        normals = np.column_stack([-t[:, 1], t[:, 0]])
        idx = np.argmin(np.linalg.norm(xy[None] - pts[:, None], axis=2), axis=1)
        a = _mean_at(prob, pts + 0.4 * normals[idx], transform)
        b = _mean_at(prob, pts - 0.4 * normals[idx], transform)
        out.append(RoadEdge(xy, float(np.clip(np.mean(np.abs(a - b)), 0.0, 1.0))))
    return out
