"""Ground-truth BEV layers rasterised from a log's vector map and cuboids.

A cell is labelled when its centre lies inside a polygon (rasterio's rasteriser with
`all_touched=False`), which makes labels exact to the cell: a polygon edge decides each
cell by the cell's centre alone.

Painted lane lines are the lane segments' boundaries whose Argoverse 2 mark type is white
or yellow (`hdmap.data.records.LaneMark`), drawn as the simulator paints them
(`painted_strokes`): 0.15 m wide, double lines 0.24 m apart, dashes 3 m long every 9 m
from the boundary's first point. A 0.15 m stripe is narrower than a 0.15625 m cell, so by
the centre rule alone it would fall between cell centres; each stroke is therefore
labelled as a band `LANE_LABEL_WIDTH_M` = 0.3125 m (two cells) wide around its centre line,
which always holds the paint and gives a line of constant width: two cells across a
single line, about 3.5 across a double one. Pedestrian crossings are the quadrilateral
between their two edges (`edge1`, then `edge2` reversed, as av2-api builds it).

`lane_dashed` marks the lines whose paint is dashed, of either colour, as an unbroken
band along the whole line, gaps included: the line's type, which holds all along it, not
its paint. A network that cannot resolve the gaps of a line it sees from afar can still
tell its type there (`hdmap.vectorize.lines` reads the style from this layer when a class
set has it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import shapely
from rasterio import features
from rasterio.transform import Affine
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon, mapping

from hdmap.data.records import CameraFrame, Cuboids, LaneMark, LaneSegment, VectorMap
from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

if TYPE_CHECKING:
    from hdmap.data.sequence import Sequence

DRIVABLE = "drivable"
LANE_WHITE = "lane_white"
LANE_YELLOW = "lane_yellow"
PED_CROSSING = "ped_crossing"
LANE_DASHED = "lane_dashed"
# Classes drawn from the vector map (the rest come from cuboids).
MAP_CLASSES = (DRIVABLE, LANE_WHITE, LANE_YELLOW, PED_CROSSING, LANE_DASHED)
LANE_CLASSES = {"white": LANE_WHITE, "yellow": LANE_YELLOW}

PAINT_WIDTH_M = 0.15        # US practice (4-6 in); what the simulator paints
DOUBLE_OFFSET_M = 0.12      # each line of a double mark from the boundary
DASH_M, DASH_GAP_M = 3.0, 6.0
LANE_LABEL_WIDTH_M = 0.3125  # two cells of the default BevGrid, see the module docstring


@dataclass(frozen=True)
class LayerClass:
    """One BEV layer: the drivable area (`categories` empty) or a set of cuboid categories."""

    name: str
    categories: frozenset[str] = frozenset()

    @property
    def is_drivable(self) -> bool:
        return self.name == DRIVABLE

    @property
    def from_map(self) -> bool:
        """Drawn from the vector map (drivable, lane lines, crossings), not from cuboids."""
        return self.name in MAP_CLASSES


_VEHICLE = frozenset({"REGULAR_VEHICLE"})
_LARGE_VEHICLE = frozenset({"LARGE_VEHICLE", "BOX_TRUCK", "TRUCK", "TRUCK_CAB"})
_BUS = frozenset({"BUS", "SCHOOL_BUS", "ARTICULATED_BUS"})
_TRAILER = frozenset({"VEHICULAR_TRAILER"})
_MOTORCYCLE = frozenset({"MOTORCYCLE", "MOTORCYCLIST"})
_BICYCLE = frozenset({"BICYCLE", "BICYCLIST", "WHEELED_RIDER"})
_PEDESTRIAN = frozenset({"PEDESTRIAN", "OFFICIAL_SIGNALER", "STROLLER", "WHEELCHAIR"})

# The binary "vehicle" layer covers four-wheeled and larger vehicles (cars, trucks,
# buses, trailers); two-wheelers are not counted as vehicles.
CLASS_SETS: dict[str, tuple[LayerClass, ...]] = {
    "default": (
        LayerClass(DRIVABLE),
        LayerClass("vehicle", _VEHICLE | _LARGE_VEHICLE | _BUS | _TRAILER),
    ),
    # The multi-class Argoverse set of the PON protocol.
    "argoverse": (
        LayerClass(DRIVABLE), LayerClass("vehicle", _VEHICLE),
        LayerClass("pedestrian", _PEDESTRIAN), LayerClass("large_vehicle", _LARGE_VEHICLE),
        LayerClass("bicycle", _BICYCLE), LayerClass("bus", _BUS),
        LayerClass("trailer", _TRAILER), LayerClass("motorcycle", _MOTORCYCLE),
    ),
    # The HD-map set: the default classes plus painted lane lines by colour and crossings.
    "hdmap": (
        LayerClass(DRIVABLE),
        LayerClass("vehicle", _VEHICLE | _LARGE_VEHICLE | _BUS | _TRAILER),
        LayerClass(LANE_WHITE), LayerClass(LANE_YELLOW), LayerClass(PED_CROSSING),
    ),
    # The HD-map set with the lane lines' type: "lane_dashed" covers dashed lines whole.
    "hdmap_dash": (
        LayerClass(DRIVABLE),
        LayerClass("vehicle", _VEHICLE | _LARGE_VEHICLE | _BUS | _TRAILER),
        LayerClass(LANE_WHITE), LayerClass(LANE_YELLOW), LayerClass(PED_CROSSING), LayerClass(LANE_DASHED),
    ),
}


def class_set(name: str) -> tuple[LayerClass, ...]:
    if name not in CLASS_SETS:
        raise ConfigError(f"unknown class set {name!r}; expected one of {sorted(CLASS_SETS)}")
    return CLASS_SETS[name]


def painted_stripes(lane: LaneSegment) -> list[tuple[np.ndarray, str, str]]:
    """The stripes of a lane's two boundaries before dashing: (M, 2) city x/y centre line
    of each (a double mark has two, `DOUBLE_OFFSET_M` to each side), its colour
    ("white"/"yellow") and style ("solid"/"dashed")."""
    out = []
    for line, mark_type in ((lane.left_boundary_m, lane.left_mark_type),
                            (lane.right_boundary_m, lane.right_mark_type)):
        mark = LaneMark.parse(mark_type)
        if mark is None or len(line) < 2:
            continue
        xy = np.asarray(line, dtype=np.float64)[:, :2]
        offsets = (0.0,) if len(mark.lines) == 1 else (DOUBLE_OFFSET_M, -DOUBLE_OFFSET_M)
        for offset, style in zip(offsets, mark.lines, strict=True):
            out.append((offset_polyline(xy, offset) if offset else xy, mark.color, style))
    return out


def painted_strokes(lane: LaneSegment) -> list[tuple[np.ndarray, str, float]]:
    """The paint of a lane's two boundaries: (M, 2) city x/y centre lines of each stripe or
    dash, its colour ("white"/"yellow") and width. The simulator paints exactly these."""
    return [(piece, color, PAINT_WIDTH_M) for stripe, color, style in painted_stripes(lane)
            for piece in (dashes(stripe, DASH_M, DASH_GAP_M) if style == "dashed" else [stripe])]


def offset_polyline(xy: np.ndarray, d: float) -> np.ndarray:
    """(N, 2) polyline moved `d` metres to its left (seen along its direction)."""
    t = np.gradient(xy, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return xy + d * np.column_stack([-t[:, 1], t[:, 0]])


def dashes(xy: np.ndarray, dash_m: float, gap_m: float) -> list[np.ndarray]:
    """Dashes of `dash_m` every `dash_m + gap_m` along a polyline, from its first point
    (a last dash shorter than 0.5 m is not painted)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    out = []
    for a in np.arange(0.0, s[-1], dash_m + gap_m):
        b = min(a + dash_m, s[-1])
        if b - a < 0.5:
            continue
        ss = np.concatenate([[a], s[(s > a) & (s < b)], [b]])
        out.append(np.column_stack([np.interp(ss, s, xy[:, 0]), np.interp(ss, s, xy[:, 1])]))
    return out


def crossing_polygon(edge1: np.ndarray, edge2: np.ndarray) -> Polygon:
    """A pedestrian crossing's area between its two edges (city x/y), made valid."""
    ring = np.vstack([edge1[:, :2], edge2[::-1, :2]])
    poly = Polygon(ring)
    return poly if poly.is_valid else shapely.make_valid(poly).buffer(0)


def map_class_shapes(vector_map: VectorMap, name: str) -> list[shapely.Geometry]:
    """The city-frame areas of map class `name` (lane_white, lane_yellow, ped_crossing,
    lane_dashed)."""
    if name == PED_CROSSING:
        return [crossing_polygon(e1, e2) for e1, e2 in vector_map.pedestrian_crossings
                if len(e1) >= 2 and len(e2) >= 2]
    if name == LANE_DASHED:
        return [LineString(xy).buffer(LANE_LABEL_WIDTH_M / 2, cap_style="flat")
                for lane in vector_map.lane_segments for xy, _, style in painted_stripes(lane) if style == "dashed"]
    color = next(c for c, n in LANE_CLASSES.items() if n == name)
    return [LineString(xy).buffer(LANE_LABEL_WIDTH_M / 2, cap_style="flat")
            for lane in vector_map.lane_segments for xy, c, _ in painted_strokes(lane) if c == color]


def with_map_heights(shapes: list[shapely.Geometry], vector_map: VectorMap) -> list[shapely.Geometry]:
    """`shapes` (city x/y) given the height of the nearest lane-boundary or crossing vertex
    of the map: placed like the drivable areas, whose vertices carry their own heights."""
    points = [lane.left_boundary_m for lane in vector_map.lane_segments]
    points += [lane.right_boundary_m for lane in vector_map.lane_segments]
    points += [e for pair in vector_map.pedestrian_crossings for e in pair]
    points = [p for p in points if len(p) and p.shape[1] == 3]
    if not points or not shapes:
        return [shapely.force_3d(g, 0.0) for g in shapes]
    xyz = np.concatenate(points)
    tree = cKDTree(xyz[:, :2])

    def lift(coords: np.ndarray) -> np.ndarray:
        return np.column_stack([coords[:, :2], xyz[tree.query(coords[:, :2])[1], 2]])

    return [shapely.transform(shapely.force_3d(g, 0.0), lift, include_z=True) for g in shapes]


@dataclass(frozen=True, eq=False)
class BevLabels:
    """Ground truth of one frame on a `BevGrid`.

    Attributes:
        masks: (C, H, W) bool, one layer per class of `classes`.
        visible: (H, W) bool, cells inside the camera's field of view.
        classes: names of the layers.
    """

    masks: np.ndarray
    visible: np.ndarray
    classes: tuple[str, ...]


# rasterio's pixel (col, row) spans [col, col + 1) x [row, row + 1); BevGrid cell centres
# sit at integers, so cell coordinates are shifted by half a cell.
_HALF_CELL = np.array([0.5, 0.5])


class GroundTruthRasterizer:
    """Rasterises map and cuboids into the BEV of one camera; reusable across frames.

    `view`: the camera whose BEV frame the labels are drawn in (None: `camera`). A network
    with a rectified input sees every frame as a level camera at the same place would, so
    its BEV, and the labels it learns from, lie along that camera's heading, not the
    mounted one's (`hdmap.predict.InputWarp.camera`). `visible` is what `camera` sees, in
    that frame."""

    def __init__(self, grid: BevGrid, camera: PinholeCamera, classes: tuple[LayerClass, ...],
                 view: PinholeCamera | None = None):
        self.grid = grid
        self.camera = camera
        self.view = view if view is not None else camera
        self.classes = classes
        self.visible = grid.visibility_mask(camera, self.view)
        self._bev_SE3_ego = grid.ego_SE3_bev(self.view).inverse()
        self._cell_from_bev = grid.cell_from_bev_matrix()
        # Anything further than this from the ego origin cannot touch the grid.
        corners = grid.cell_to_bev(np.array([[-0.5, -0.5], [-0.5, grid.cols - 0.5],
                                             [grid.rows - 0.5, -0.5], [grid.rows - 0.5, grid.cols - 0.5]]))
        ego = grid.ego_SE3_bev(self.view).transform_points(np.column_stack([corners, np.zeros(4)]))
        self._reach_m = float(np.linalg.norm(ego[:, :2], axis=1).max())
        # City-frame shapes of the lane and crossing classes, made once per vector map.
        self._shapes: tuple[int, dict[str, tuple[list[shapely.Geometry], np.ndarray]]] | None = None
        # The drivable areas' (lo, hi) x/y bounding boxes, (N, 2) each, once per vector map
        # (held: an id could be reused by a later map).
        self._area_bounds: tuple[VectorMap, np.ndarray, np.ndarray] | None = None

    def _map_shapes(self, vector_map: VectorMap, name: str) -> tuple[list[shapely.Geometry], np.ndarray]:
        if self._shapes is None or self._shapes[0] != id(vector_map):
            self._shapes = (id(vector_map), {})
        cache = self._shapes[1]
        if name not in cache:
            shapes = [g for g in map_class_shapes(vector_map, name) if not g.is_empty]
            cache[name] = (with_map_heights(shapes, vector_map),
                           shapely.bounds(np.array(shapes, dtype=object)).reshape(-1, 4))
        return cache[name]

    def _rasterize_map_class(self, vector_map: VectorMap, name: str, city_SE3_ego: SE3) -> np.ndarray:  # noqa: N803
        shapes, bounds = self._map_shapes(vector_map, name)
        if not shapes:
            return np.zeros(self.grid.shape, dtype=bool)
        centre = city_SE3_ego.translation[:2]
        gap = np.maximum(bounds[:, :2] - centre, 0) ** 2 + np.maximum(centre - bounds[:, 2:], 0) ** 2
        near = np.flatnonzero(gap.sum(1) <= self._reach_m ** 2)
        if not len(near):
            return np.zeros(self.grid.shape, dtype=bool)
        ego_SE3_city = city_SE3_ego.inverse()

        def to_cells(xyz: np.ndarray) -> np.ndarray:
            cells = self._to_cells(ego_SE3_city.transform_points(xyz)[:, :2])
            return np.column_stack([cells, np.zeros(len(cells))])

        geoms = [(mapping(shapely.force_2d(shapely.transform(shapes[i], to_cells, include_z=True))), 1)
                 for i in near]
        raster = features.rasterize(geoms, out_shape=self.grid.shape, transform=Affine.identity(),
                                    fill=0, all_touched=False, dtype="uint8")
        return raster.astype(bool)

    def _to_cells(self, points_ego_xy: np.ndarray) -> np.ndarray:
        """(N, 2) ego x/y -> (N, 2) rasterio pixel coordinates (col, row)."""
        pts = np.column_stack([points_ego_xy, np.zeros(len(points_ego_xy))])
        bev = self._bev_SE3_ego.transform_points(pts)[:, :2]
        m = self._cell_from_bev
        return bev @ m[:2, :2].T + m[:2, 2] + _HALF_CELL

    def _rasterize(self, polygons_ego_xy: list[np.ndarray]) -> np.ndarray:
        shapes = [({"type": "Polygon", "coordinates": [self._to_cells(p).tolist()]}, 1)
                  for p in polygons_ego_xy if len(p) >= 3]
        if not shapes:
            return np.zeros(self.grid.shape, dtype=bool)
        raster = features.rasterize(shapes, out_shape=self.grid.shape, transform=Affine.identity(),
                                    fill=0, all_touched=False, dtype="uint8")
        return raster.astype(bool)

    def drivable_polygons_ego(self, vector_map: VectorMap, city_SE3_ego: SE3) -> list[np.ndarray]:  # noqa: N803
        """The drivable areas whose bounding box is within reach of the grid, in the ego
        frame (x/y), in the map's order."""
        areas = vector_map.drivable_areas
        if self._area_bounds is None or self._area_bounds[0] is not vector_map:
            # Every frame tests every area of the log: their boxes, once, one array.
            boxes = [(a[:, :2].min(0), a[:, :2].max(0)) if len(a) else (np.full(2, np.inf), np.full(2, -np.inf))
                     for a in areas]
            self._area_bounds = (vector_map, np.array([b[0] for b in boxes]).reshape(-1, 2),
                                 np.array([b[1] for b in boxes]).reshape(-1, 2))
        _, lo, hi = self._area_bounds
        centre = city_SE3_ego.translation[:2]
        gap = (np.maximum(lo - centre, 0) ** 2 + np.maximum(centre - hi, 0) ** 2).sum(axis=1)
        ego_SE3_city = city_SE3_ego.inverse()
        return [ego_SE3_city.transform_points(areas[i])[:, :2] for i in np.flatnonzero(gap <= self._reach_m ** 2)]

    def __call__(self, city_SE3_ego: SE3, vector_map: VectorMap | None,  # noqa: N803
                 cuboids_ego: Cuboids | None) -> BevLabels:
        """Labels of one frame. A class without a source (no map, no cuboids) is all zero."""
        masks = np.zeros((len(self.classes), *self.grid.shape), dtype=bool)
        footprints = cuboids_ego.footprints_xy() if cuboids_ego is not None else np.zeros((0, 4, 2))
        for i, cls in enumerate(self.classes):
            if cls.is_drivable:
                if vector_map is not None:
                    masks[i] = self._rasterize(self.drivable_polygons_ego(vector_map, city_SE3_ego))
            elif cls.from_map:
                if vector_map is not None:
                    masks[i] = self._rasterize_map_class(vector_map, cls.name, city_SE3_ego)
            elif len(footprints):
                keep = np.isin(cuboids_ego.categories, list(cls.categories))
                masks[i] = self._rasterize(list(footprints[keep]))
        return BevLabels(masks, self.visible, tuple(c.name for c in self.classes))


def labelled_frames(sequence: Sequence, classes: tuple[LayerClass, ...], grid: BevGrid | None = None,
                    every: int = 1, view: Callable[[PinholeCamera], PinholeCamera] | None = None,
                    ) -> Iterator[tuple[CameraFrame, BevLabels]]:
    """Frames of `sequence` with their ground truth (bad frames are skipped by the
    sequence, with a warning). `view`: the camera whose BEV the labels are drawn in, from
    the frame's camera (a network's `InputWarp.camera`); None: the frame's camera."""
    grid = grid or BevGrid()
    vector_map = sequence.vector_map
    rasterizers: dict[str, GroundTruthRasterizer] = {}  # one per camera of the log (set up once each)
    for frame in sequence.frames(every=every):
        cam = frame.camera
        rasterizer = rasterizers.get(cam.name)
        if rasterizer is None or not same_camera(rasterizer.camera, cam):
            rasterizer = rasterizers[cam.name] = GroundTruthRasterizer(grid, cam, classes,
                                                                       view(cam) if view is not None else None)
        cuboids = sequence.cuboids_at(frame.timestamp_ns, frame.city_SE3_ego)
        yield frame, rasterizer(frame.city_SE3_ego, vector_map, cuboids)


def same_camera(a: PinholeCamera, b: PinholeCamera) -> bool:
    return (a is b or ((a.fx_px, a.fy_px, a.cx_px, a.cy_px, a.size) == (b.fx_px, b.fy_px, b.cx_px, b.cy_px, b.size)
                       and np.array_equal(a.ego_SE3_cam.as_matrix(), b.ego_SE3_cam.as_matrix())))
