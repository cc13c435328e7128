"""Whole-map vector AP with ground-truth BEVs of the "hdmap" class set.

Builds the fused map of a log from its own ground truth (drivable, vehicle, lane lines,
crossings) through the library API, extracts the vector elements and scores them against
the log's map (`hdmap.vectorize.evaluate.map_vector_ap`). Prints JSON.

    python benchmarks/vector_ap.py LOG [LOG ...] [--every N]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.vectorize.evaluate import map_vector_ap
from hdmap.vectorize.extract import vectorize_raster


def groundtruth_raster(log: Path, every: int = 1, classes: str = "hdmap") -> tuple[MapRaster, object]:
    """The fused map of `log` built from its ground-truth BEVs, and the log's vector map."""
    sequence = open_sequence(log)
    config = FusionConfig()
    names = tuple(c.name for c in class_set(classes))
    fuser = Fuser.new_map(names, config, city=sequence.city)
    for frame, labels in labelled_frames(sequence, class_set(classes), BevGrid(), every=every):
        fuser.add(labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam, frame.timestamp_ns)
    return MapRaster.from_map(fuser.map, config), sequence.vector_map


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", type=Path)
    parser.add_argument("--every", type=int, default=1)
    args = parser.parse_args()
    out = {}
    for log in args.logs:
        t0 = time.perf_counter()
        raster, vector_map = groundtruth_raster(log, args.every)
        t1 = time.perf_counter()
        vectors = vectorize_raster(raster)
        t2 = time.perf_counter()
        result = map_vector_ap(raster, vector_map, vectors)
        result["elements"] = {"lane_lines": len(vectors.lane_lines), "crossings": len(vectors.crossings),
                              "road_edges": len(vectors.road_edges)}
        result["timings_s"] = {"build": round(t1 - t0, 1), "vectorize": round(t2 - t1, 1),
                               "score": round(time.perf_counter() - t2, 1)}
        out[str(log)] = result
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
