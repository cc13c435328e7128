"""Crossings (polygons) and road edges (polylines) from raster layers, and the observed
region they are kept inside.

Regions are unions of cell polygons (`cell_polygons`, in cell coordinates, so pieces of
neighbouring windows meet exactly), made canonical before they are simplified: the same
cells give the same polygons however they were cut into windows.

Road edges are the boundary of the drivable region. Where the drivable area runs out of the
observed cells the region's outline is the edge of the map, not of the road; both the
extracted edges and the truth (`hdmap.vectorize.truth`) are therefore cut to the observed
region shrunk by `EDGE_MARGIN_M`, which drops those outline parts. Both may run up to
`EDGE_TOLERANCE_M` outside that region where they continue an edge inside it
(`edge_pieces`): a road whose far side was barely observed has its edge right on the
region's boundary, and the boundary's cell steps would otherwise cut one edge into many
short pieces, each a false positive or a miss (the outline parts along the map's edge lie
`EDGE_MARGIN_M` outside, beyond the tolerance).

Crossings are where the network's layer says, except where the camera saw the ground near
(the `image_paint` layer, `hdmap.mapping.paint`): there they are the zebra stripes the
image shows, closed into one area, within reach of the network's crossing
(`crossings_seen`). The network's crossings are larger than their paint and off by most
of a metre; the stripes seen from within 20 m lie where they are.

Scores read the probabilities through a `Sampler`, so the raster they come from may be
read window by window.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable

import cv2
import numpy as np
import shapely
from rasterio import features
from rasterio.errors import NotGeoreferencedWarning
from rasterio.transform import Affine
from shapely.geometry import LineString, shape
from shapely.geometry.polygon import orient

from hdmap.vectorize.elements import Crossing, LaneLine, MapVectors, RoadEdge

EDGE_MARGIN_M = 0.5
EDGE_TOLERANCE_M = EDGE_MARGIN_M / 2  # half way to the map's edge: see the module's docstring
MIN_CROSSING_M2 = 2.0
MIN_EDGE_M = 1.0
SIMPLIFY_M = 0.2  # tolerance of crossing and drivable outlines

# `crossings_seen`, in cells of 0.156 m; fixed on the tuning worlds 6300..6307 (whole-map
# crossing AP 0.691 -> 0.782; 0.74-0.78 for every closing of 3-6 and reach of 4-12 cells
# but one): stripes 0.5 m apart close into one area at 4 cells (0.63 m); the network's
# crossing is searched 8 cells (1.25 m) around; an opening of 2 cells drops lane lines
# that run into it; cells within 2 of what the camera did not see keep the network's.
STRIPE_CLOSING_PX, CROSSING_REACH_PX, LINE_OPENING_PX, SEEN_MARGIN_PX = 4, 8, 2, 2
# How far a cell's result reaches for its inputs: what a window needs around its core.
CROSSING_SNAP_MARGIN_PX = max(2 * STRIPE_CLOSING_PX + 2 * LINE_OPENING_PX, CROSSING_REACH_PX + 2 * LINE_OPENING_PX,
                              SEEN_MARGIN_PX)


# (rows, cols) int arrays of cells -> (N,) the layer's probability there; 0 where
# unobserved (or the fill its maker was given, which also stands for cells outside).
Sampler = Callable[[np.ndarray, np.ndarray], np.ndarray]


def array_sampler(layer: np.ndarray, fill: float) -> Sampler:
    """The `Sampler` of an (H, W) layer in memory (no NaN), `fill` outside it."""
    def sample(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        inside = (rows >= 0) & (rows < layer.shape[0]) & (cols >= 0) & (cols < layer.shape[1])
        out = np.full(len(rows), fill, np.float32)
        out[inside] = layer[rows[inside], cols[inside]]
        return out

    return sample


# rasterio makes an in-memory dataset for each trace, rasterisation and reprojection of an
# array, and silences the NotGeoreferencedWarning of that dataset inside
# `warnings.catch_warnings()`. That block saves and restores the process's filter list, so on
# two threads at once one block's exit can undo the other's silence, and the warning leaks
# from whichever rasterio module made the call (features when tracing, warp when
# reprojecting the PNG beside it): 1 in 120 traces on 3 threads, in 2 of 3 builds of a
# 40-frame log, and from warp once in a test suite. Every result is the same as one thread's.
# So that warning of rasterio's own modules is filtered for good, and with it the one a trace
# in cell coordinates gets (the window at (0, 0) has the identity for its transform, which
# rasterio takes for "no georeference"; the coordinates are right): added to the filters
# where missing, at each call, never set and reset around one (that is the race, and reset
# filters, as pytest's around each test, drop it).
_NOT_GEOREFERENCED = r"(Dataset has no geotransform|The given matrix is equal to Affine\.identity)"
_RASTERIO_FILTER = ("ignore", re.compile(_NOT_GEOREFERENCED, re.I), NotGeoreferencedWarning,
                    re.compile(r"rasterio(\.|$)"), 0)


def quiet_rasterio_warnings() -> None:
    """Filter the NotGeoreferencedWarnings that rasterio's in-memory datasets leak when used
    from several threads, and that traces in cell coordinates get (above); cheap, for each
    call that may run beside another."""
    if _RASTERIO_FILTER not in warnings.filters:
        warnings.filterwarnings("ignore", _NOT_GEOREFERENCED, NotGeoreferencedWarning, r"rasterio(\.|$)")


def mask_polygons(mask: np.ndarray, transform: Affine) -> list[shapely.Polygon]:
    """The outlines of `mask`'s 4-connected regions, in the coordinates of `transform`
    (cell to x, y), unsimplified."""
    if not mask.any():
        return []
    quiet_rasterio_warnings()
    shapes = features.shapes(mask.astype(np.uint8), mask=mask, connectivity=4, transform=transform)
    return [shape(g) for g, v in shapes if v == 1]


# GDAL 3.11 and later warn once a process, on its first trace, that the 'Memory' driver
# rasterio traces into is deprecated; rasterio's handler takes the GIL for that warning while
# GDAL holds its driver lock, so the first traces of two threads at once can deadlock the
# whole process (rasterio issue 3611). One trace at import, on the importing thread (the
# main one: hdmap.build imports this module), spends that warning before any export thread
# traces. Earlier GDALs (3.10 with rasterio 1.4.4 here) do not warn; the trace costs 0.7 ms.
mask_polygons(np.ones((1, 1), bool), Affine.identity())


def cell_polygons(mask: np.ndarray, row0: int = 0, col0: int = 0) -> list[shapely.Polygon]:
    """The outlines of `mask`'s 4-connected regions in cell coordinates (x = column, y =
    row; (row0, col0) is the mask's first cell): pieces for `region_of`."""
    return mask_polygons(mask, Affine.translation(col0, row0))


def region_of(pieces: list[shapely.Polygon], transform: Affine, simplify_m: float = 0.0) -> shapely.Geometry:
    """The union of cell polygons (`cell_polygons`) as a valid (multi)polygon in metres
    (empty if none), simplified by `simplify_m`.

    Before it is simplified the union is made canonical (rings from their least vertex,
    parts in order, collinear vertices dropped): pieces cut at window edges leave vertices
    there, and Douglas-Peucker's result depends on the vertices it starts from.
    """
    if not pieces:
        return shapely.Polygon()
    cells = shapely.normalize(shapely.make_valid(shapely.union_all(pieces)))
    cells = shapely.normalize(shapely.simplify(cells, 0.0, preserve_topology=False))
    geom = shapely.transform(cells, lambda xy: np.column_stack(apply(transform, xy[:, 0], xy[:, 1])))
    if simplify_m:
        geom = shapely.make_valid(geom.simplify(simplify_m, preserve_topology=True))
    return geom


def mask_regions(mask: np.ndarray, transform: Affine, simplify_m: float = 0.0) -> shapely.Geometry:
    """The union of `mask`'s cells as a valid (multi)polygon in metres (empty if none)."""
    return region_of(cell_polygons(mask), transform, simplify_m)


def shrunk(region: shapely.Geometry, margin_m: float = EDGE_MARGIN_M) -> shapely.Geometry:
    """`region` shrunk by `margin_m`."""
    return shapely.make_valid(region.buffer(-margin_m, join_style="mitre")) if margin_m else region


def observed_region(observed: np.ndarray, transform: Affine, margin_m: float = EDGE_MARGIN_M) -> shapely.Geometry:
    """The observed cells as a polygon, shrunk by `margin_m`: where elements are compared."""
    return shrunk(mask_regions(observed, transform), margin_m)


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


def cells_at(xy: np.ndarray, transform: Affine, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, inside) of the cells under points `xy` ((N, 2) metres); `inside`: the
    points over the raster of `shape`."""
    cols, rows = apply(~transform, xy[:, 0], xy[:, 1])
    cols, rows = np.floor(cols).astype(int), np.floor(rows).astype(int)
    inside = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    return rows, cols, inside


def cells_inside(poly: shapely.Polygon, transform: Affine, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the raster's cells whose centres lie inside `poly`."""
    inv = ~transform
    x0, y0, x1, y1 = poly.bounds
    c0, r0 = apply(inv, np.array([x0]), np.array([y1]))
    c1, r1 = apply(inv, np.array([x1]), np.array([y0]))
    c0, r0, c1, r1 = float(c0[0]), float(r0[0]), float(c1[0]), float(r1[0])
    rows = np.arange(max(int(np.floor(min(r0, r1))), 0), min(int(np.ceil(max(r0, r1))), shape[0]))
    cols = np.arange(max(int(np.floor(min(c0, c1))), 0), min(int(np.ceil(max(c0, c1))), shape[1]))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    x, y = apply(transform, cc.ravel() + 0.5, rr.ravel() + 0.5)
    inside = shapely.contains_xy(poly, x, y)
    return rr.ravel()[inside], cc.ravel()[inside]


def crossings_in(region: shapely.Geometry, sample: Sampler, transform: Affine,
                 shape: tuple[int, int]) -> list[Crossing]:
    """Crossing polygons: the parts of the crossing region (the cells above the threshold,
    simplified) of at least `MIN_CROSSING_M2`, counter-clockwise; score = the mean
    probability over the cells whose centres lie inside."""
    out = []
    for poly in polygons_of(region):
        if poly.area < MIN_CROSSING_M2:
            continue
        values = sample(*cells_inside(poly, transform, shape))
        out.append(crossing_of(poly, float(values.mean()) if len(values) else 0.0))
    return out


def disk(radius_px: int) -> np.ndarray:
    """A round structuring element of this radius (cells), for OpenCV's morphology."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))


def crossings_seen(crossing: np.ndarray, image_paint: np.ndarray, no_evidence: float = 0.5) -> np.ndarray:
    """(H, W) bool crossing cells: the network's `crossing` mask ((H, W) bool) where the
    camera did not see the ground, and where it did, the paint of `image_paint` ((H, W)
    probabilities, `no_evidence` where unseen) closed into areas, within reach of the
    network's crossings and with thin lines opened away (see the module docstring)."""
    network = crossing.astype(np.uint8)
    stripes = cv2.morphologyEx((image_paint > 0.5).astype(np.uint8), cv2.MORPH_CLOSE, disk(STRIPE_CLOSING_PX))
    seen = stripes & cv2.dilate(network, disk(CROSSING_REACH_PX))
    seen = cv2.morphologyEx(seen, cv2.MORPH_OPEN, disk(LINE_OPENING_PX))
    looked = cv2.erode((image_paint != no_evidence).astype(np.uint8), disk(SEEN_MARGIN_PX))
    return np.where(looked > 0, seen, network).astype(bool)


def crossing_of(poly: shapely.Polygon, score: float = 1.0, min_hole_m2: float = 1.0) -> Crossing:
    """A `Crossing` of a polygon: rings oriented, holes under `min_hole_m2` dropped."""
    poly = orient(poly, 1.0)
    holes = tuple(np.asarray(r.coords)[:-1] for r in poly.interiors if shapely.Polygon(r).area >= min_hole_m2)
    return Crossing(np.asarray(poly.exterior.coords)[:-1], min(max(score, 0.0), 1.0), holes)


def edge_pieces(network: shapely.Geometry, region: shapely.Geometry) -> list[LineString]:
    """The lines of `network` (road edges, merged where they meet) inside `region`, each
    continued up to `EDGE_TOLERANCE_M` outside it; pieces with less than `MIN_EDGE_M`
    inside are dropped."""
    near = region.buffer(EDGE_TOLERANCE_M, join_style="mitre")
    return [line for line in lines_of(shapely.intersection(network, near))
            if line.length >= MIN_EDGE_M and shapely.intersection(line, region).length >= MIN_EDGE_M]


def road_edges_in(drivable: shapely.Geometry, region: shapely.Geometry, sample: Sampler, transform: Affine,
                  shape: tuple[int, int]) -> list[RoadEdge]:
    """Road edges: the outline of the drivable region inside `region` (the observed region,
    `observed_region`), pieces continued up to `EDGE_TOLERANCE_M` outside it; score = the
    mean drivable contrast across the edge (|p inside - p outside| 0.4 m either side), the
    probabilities of all edges sampled at once."""
    rings = outline(drivable)
    if not rings or region.is_empty:
        return []
    lines = edge_pieces(shapely.union_all(rings), region)
    if not lines:
        return []
    inner, outer = [], []
    for line in lines:
        xy = np.asarray(line.coords)
        pts = np.asarray([line.interpolate(s).coords[0] for s in np.arange(0.0, line.length, 1.0)])
        t = np.gradient(xy, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        normals = np.column_stack([-t[:, 1], t[:, 0]])
        idx = np.argmin(np.linalg.norm(xy[None] - pts[:, None], axis=2), axis=1)
        inner.append(pts + 0.4 * normals[idx])
        outer.append(pts - 0.4 * normals[idx])
    points = np.concatenate(inner + outer)
    rows, cols, inside = cells_at(points, transform, shape)
    values = np.zeros(len(points))
    values[inside] = sample(rows[inside], cols[inside])
    half = len(points) // 2
    split = np.cumsum([len(a) for a in inner])[:-1]
    return [RoadEdge(np.asarray(line.coords), float(np.clip(np.mean(np.abs(a - b)), 0.0, 1.0)))
            for line, a, b in zip(lines, np.split(values[:half], split), np.split(values[half:], split), strict=True)]


def clipped(vectors: MapVectors, region: shapely.Geometry, edges: bool = False) -> MapVectors:
    """Elements cut to `region`; road edges only with `edges` (extracted ones already are,
    by `edge_pieces`), for the truth (`hdmap.vectorize.truth.map_elements`): its drivable outline cut as one
    network, so their scores (truth has none) are not kept."""
    lanes = [LaneLine(np.asarray(p.coords), ln.color, ln.style, ln.score) for ln in vectors.lane_lines
             if len(ln.points_m) > 1
             for p in lines_of(shapely.intersection(LineString(ln.points_m), region)) if p.length >= MIN_EDGE_M]
    crossings = [crossing_of(p, c.score) for c in vectors.crossings
                 for p in polygons_of(shapely.intersection(c.polygon(), region)) if p.area >= 1.0]
    road_edges = vectors.road_edges
    if edges:
        network = shapely.union_all([LineString(e.points_m) for e in vectors.road_edges if len(e.points_m) > 1])
        road_edges = [RoadEdge(np.asarray(p.coords)) for p in edge_pieces(network, region)]
    return MapVectors(lanes, crossings, road_edges)
