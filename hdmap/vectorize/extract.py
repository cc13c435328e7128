"""All vector elements of a fused map (or of any raster of class probabilities)."""

from __future__ import annotations

import numpy as np
from rasterio.transform import Affine

from hdmap.data.groundtruth import DRIVABLE, LANE_CLASSES, PED_CROSSING
from hdmap.export.raster import MapRaster
from hdmap.vectorize.areas import extract_crossings, extract_road_edges
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.lines import LineSettings, extract_lines


def vectorize_layers(probabilities: np.ndarray, observed: np.ndarray, classes: tuple[str, ...], transform: Affine,
                     resolution_m: float, threshold: float = 0.5, settings: LineSettings | None = None) -> MapVectors:
    """Lane lines, crossings and road edges of the classes present among `classes`.

    Args:
        probabilities: (C, H, W) class probabilities, NaN where unobserved.
        observed: (H, W) bool.
        classes: layer names; lane_white / lane_yellow give lane lines, ped_crossing
            crossings, drivable road edges (a class set without them gives none of those).
        transform: affine from (col, row) pixel corners to city metres.
        resolution_m: cell size.
        threshold: probability above which a cell is the class.
        settings: lane-line tuning.
    """
    lanes = []
    for color, name in LANE_CLASSES.items():
        if name in classes:
            lanes += extract_lines(probabilities[classes.index(name)], observed, color, transform, resolution_m,
                                   threshold, settings)
    crossings = (extract_crossings(probabilities[classes.index(PED_CROSSING)], observed, transform, threshold)
                 if PED_CROSSING in classes else [])
    edges = (extract_road_edges(probabilities[classes.index(DRIVABLE)], observed, transform, threshold)
             if DRIVABLE in classes else [])
    return MapVectors(lanes, crossings, edges)


def vectorize_raster(raster: MapRaster, settings: LineSettings | None = None) -> MapVectors:
    """The vector elements of an exported map (city metres)."""
    return vectorize_layers(raster.probabilities, raster.observed, raster.classes, raster.city_transform(),
                            raster.resolution_m, raster.threshold, settings)
