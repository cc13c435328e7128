"""All vector elements of a raster of class probabilities, read window by window.

A map too large for memory (a city's, `hdmap.export.windowed`) is vectorised by windows
whose cores partition it, and the elements do not depend on the windows: a map in memory
is the one-window case (`vectorize_raster`).

Pass 1 reads each core with a margin of `MARGIN_M` around it (when there are lane lines):
- lane lines: each paint layer is thinned in the window and the skeleton cells of its core
  kept. Zhang's thinning and the distance transform look only as far as the paint is
  wide, so for paint narrower than the margin these are the cells (and widths) of the
  whole raster's skeleton; the cores' cells are traced, joined and classified together
  (`hdmap.vectorize.lines`), as one raster's are.
- crossings and road edges: each core's cells as polygons in cell coordinates, united over
  the cores into the whole raster's regions (`hdmap.vectorize.areas.region_of`).
- with the paint seen in the images (`image_paint`, `hdmap.mapping.paint`): crossings the
  camera saw are its stripes (`crossings_seen`), and its paint away from the network's
  lines and crossings is thinned like the lane paint into lines of its own
  (`camera_paint`, `hdmap.vectorize.lines.camera_lines`); both look less far than the
  margin, so they too are the whole raster's.
Pass 2 samples the probabilities that the scores need, reading only the windows that hold
them.

The working set is one window; what grows with the map is its elements (skeleton cells,
region outlines).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from rasterio.transform import Affine

from hdmap.data.groundtruth import DRIVABLE, LANE_CLASSES, LANE_DASHED, PED_CROSSING
from hdmap.export.raster import MapRaster
from hdmap.mapping.paint import IMAGE_PAINT, NO_EVIDENCE
from hdmap.vectorize.areas import (
    CROSSING_SNAP_MARGIN_PX,
    SIMPLIFY_M,
    Sampler,
    cell_polygons,
    crossings_in,
    crossings_seen,
    disk,
    region_of,
    road_edges_in,
    shrunk,
)
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.lines import LaneReading, LineSettings, Skeleton, camera_lines, lane_lines

MARGIN_M = 5.0  # paint narrower than this thins in a window as in the whole raster

# (row0, col0, rows, cols) -> ((C, rows, cols) float32 probabilities, NaN where unobserved;
# (rows, cols) bool observed cells).
WindowReader = Callable[[int, int, int, int], tuple[np.ndarray, np.ndarray]]
Window = tuple[int, int, int, int]


@dataclass(frozen=True)
class WindowedRaster:
    """A raster of class probabilities handed out in windows.

    Attributes:
        read: the cells of a window inside the raster (`WindowReader`).
        shape: (rows, cols) of the raster.
        classes: layer names; lane_white / lane_yellow give lane lines (lane_dashed their
            type), ped_crossing crossings, drivable road edges.
        transform: affine from (col, row) pixel corners to city metres.
        resolution_m: cell size.
        threshold: probability above which a cell is the class.
        window_px: side of the cores, a grid from cell (0, 0) (smaller at the right and
            bottom edges).
        cores: (row0, col0, rows, cols) of the grid's cores to read; the others hold no
            observed cell (None: all of them).
    """

    read: WindowReader
    shape: tuple[int, int]
    classes: tuple[str, ...]
    transform: Affine
    resolution_m: float
    threshold: float = 0.5
    window_px: int = 256
    cores: tuple[Window, ...] | None = None

    def grid_windows(self) -> Iterator[Window]:
        """(row0, col0, rows, cols) of all the grid's windows, row by row."""
        h, w, n = *self.shape, self.window_px
        for row0 in range(0, h, n):
            for col0 in range(0, w, n):
                yield row0, col0, min(n, h - row0), min(n, w - col0)

    def sampler(self, layer: str, fill: float = 0.0) -> Sampler:
        """Probabilities of `layer` at given cells, each grid window that holds some read
        once; `fill` where a cell is unobserved (NaN) or outside the raster."""
        index, n = self.classes.index(layer), self.window_px
        per_row = -(-self.shape[1] // n)

        def sample(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
            out = np.full(len(rows), fill, np.float32)
            inside = np.flatnonzero((rows >= 0) & (rows < self.shape[0]) & (cols >= 0) & (cols < self.shape[1]))
            rows, cols = rows[inside], cols[inside]
            windows = (rows // n) * per_row + cols // n
            order = np.argsort(windows, kind="stable")
            ids, starts = np.unique(windows[order], return_index=True)
            for wid, cells in zip(ids, np.split(order, starts[1:]), strict=True):
                if not len(cells):
                    continue
                row0, col0 = int(wid // per_row) * n, int(wid % per_row) * n
                probs, _ = self.read(row0, col0, min(n, self.shape[0] - row0), min(n, self.shape[1] - col0))
                out[inside[cells]] = np.nan_to_num(probs[index, rows[cells] - row0, cols[cells] - col0], nan=fill)
            return out

        return sample


# How far from the network's lane paint and crossings (cells) the image paint may give a
# line of its own (`camera_paint`): 6 cells, 0.94 m (tuning worlds: 4-9 read alike).
CAMERA_LINE_CLEARANCE_PX = 6


def camera_paint(image: np.ndarray, observed: np.ndarray, above: dict[str, np.ndarray],
                 lanes: Iterable[str]) -> np.ndarray:
    """(H, W) bool: image paint (`image` > 0.5) on observed drivable cells, farther than
    `CAMERA_LINE_CLEARANCE_PX` from the network's lane paint (`above[name]` for `lanes`) and
    crossings (`above`: each class's cells above the threshold): lines the camera saw where
    the network drew none (`hdmap.vectorize.lines.camera_lines`)."""
    near = np.zeros(image.shape, np.uint8)
    for name in (*lanes, PED_CROSSING):
        if name in above:
            near |= above[name].astype(np.uint8)
    return (image > 0.5) & observed & above[DRIVABLE] & (cv2.dilate(near, disk(CAMERA_LINE_CLEARANCE_PX)) == 0)


def vectorize_windows(raster: WindowedRaster, settings: LineSettings | LaneReading | None = None,
                      region: shapely.Geometry | None = None) -> MapVectors:
    """Lane lines, crossings and road edges of the classes present among `raster.classes`
    (a class set without them gives none of those), the same whatever the windows; lane
    paint read with `settings` (one `LineSettings` for both colours, or per colour).
    `region`: the raster's `observed_region` where the caller has it (else made from the
    windows)."""
    lanes = {color: name for color, name in LANE_CLASSES.items() if name in raster.classes}
    used = [name for name in (*lanes.values(), LANE_DASHED, PED_CROSSING, DRIVABLE) if name in raster.classes]
    image = IMAGE_PAINT in raster.classes
    margin = math.ceil(MARGIN_M / raster.resolution_m) if lanes else 0
    if image and PED_CROSSING in used:
        margin = max(margin, CROSSING_SNAP_MARGIN_PX)
    skeletons: dict[str, list[Skeleton]] = {color: [] for color in lanes}
    camera_cells: list[Skeleton] = []     # image paint the network has no line or crossing for
    crossing_cells: list[shapely.Polygon] = []
    drivable_cells: list[shapely.Polygon] = []
    observed_cells: list[shapely.Polygon] = []
    h, w = raster.shape
    for row0, col0, rows, cols in raster.cores if raster.cores is not None else raster.grid_windows():
        a0, b0 = max(row0 - margin, 0), max(col0 - margin, 0)
        a1, b1 = min(row0 + rows + margin, h), min(col0 + cols + margin, w)
        probs, observed = raster.read(a0, b0, a1 - a0, b1 - b0)
        p = {name: np.nan_to_num(probs[raster.classes.index(name)], nan=0.0) for name in used}
        above = {name: observed & (layer > raster.threshold) for name, layer in p.items()}
        if image:
            painted = np.nan_to_num(probs[raster.classes.index(IMAGE_PAINT)], nan=NO_EVIDENCE)
            if PED_CROSSING in used:
                above[PED_CROSSING] = observed & crossings_seen(above[PED_CROSSING], painted, NO_EVIDENCE)
            if lanes and DRIVABLE in used:
                camera_cells.append(Skeleton.of(camera_paint(painted, observed, above, lanes.values()), painted, a0, b0)
                                    .inside(row0, col0, rows, cols))
        core = (slice(row0 - a0, row0 - a0 + rows), slice(col0 - b0, col0 - b0 + cols))
        for color, name in lanes.items():
            skeletons[color].append(Skeleton.of(above[name], p[name], a0, b0, p.get(LANE_DASHED))
                                    .inside(row0, col0, rows, cols))
        if PED_CROSSING in used:
            crossing_cells += cell_polygons(above[PED_CROSSING][core], row0, col0)
        if DRIVABLE in used:
            drivable_cells += cell_polygons(above[DRIVABLE][core], row0, col0)
            if region is None:
                observed_cells += cell_polygons(observed[core], row0, col0)
    t, r = raster.transform, raster.resolution_m
    reading = LaneReading.of_settings(settings)
    # The paint the camera saw (`hdmap.mapping.paint`), where the map has it: read along
    # each line for its dashes.
    image_sampler = raster.sampler(IMAGE_PAINT, fill=NO_EVIDENCE) if image else None
    lines = []
    for color in lanes:
        lines += lane_lines(Skeleton.union(skeletons[color]), color, t, r, reading.of(color), image_sampler)
    if camera_cells:
        lines += camera_lines(Skeleton.union(camera_cells), t, r, reading.of("white"), image_sampler)
    crossings = (crossings_in(region_of(crossing_cells, t, SIMPLIFY_M), raster.sampler(PED_CROSSING), t, raster.shape)
                 if PED_CROSSING in used else [])
    if DRIVABLE in used and region is None:
        region = shrunk(region_of(observed_cells, t))
    edges = (road_edges_in(region_of(drivable_cells, t, SIMPLIFY_M), region, raster.sampler(DRIVABLE), t, raster.shape)
             if DRIVABLE in used else [])
    return MapVectors(lines, crossings, edges)


def vectorize_layers(probabilities: np.ndarray, observed: np.ndarray, classes: tuple[str, ...], transform: Affine,
                     resolution_m: float, threshold: float = 0.5, settings: LineSettings | LaneReading | None = None,
                     window_px: int | None = None, region: shapely.Geometry | None = None) -> MapVectors:
    """Lane lines, crossings and road edges of layers in memory.

    Args:
        probabilities: (C, H, W) class probabilities, NaN where unobserved.
        observed: (H, W) bool.
        classes: layer names (see `WindowedRaster.classes`).
        transform: affine from (col, row) pixel corners to city metres.
        resolution_m: cell size.
        threshold: probability above which a cell is the class.
        settings: lane-line tuning.
        window_px: vectorise by windows of this side (None: one window); the same elements.
        region: the observed region (`observed_region`) where the caller has it.
    """
    shape = observed.shape

    def read(row0: int, col0: int, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
        return (probabilities[:, row0:row0 + rows, col0:col0 + cols], observed[row0:row0 + rows, col0:col0 + cols])

    return vectorize_windows(WindowedRaster(read, shape, classes, transform, resolution_m, threshold,
                                            window_px or max(shape)), settings, region)


def vectorize_raster(raster: MapRaster, settings: LineSettings | LaneReading | None = None,
                     window_px: int | None = None) -> MapVectors:
    """The vector elements of an exported map (city metres)."""
    return vectorize_layers(raster.probabilities, raster.observed, raster.classes, raster.city_transform(),
                            raster.resolution_m, raster.threshold, settings, window_px, raster.observed_region)
