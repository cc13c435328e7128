"""Whole-map and per-frame vector AP with ground-truth BEVs of the "hdmap" class set.

Builds the fused map of a log from its own ground truth (drivable, vehicle, lane lines,
crossings) through the library API, extracts the vector elements and scores them against
the log's map (`hdmap.vectorize.evaluate.map_vector_ap`); scores evenly spaced frames of
the same build alone (`frame_vector_ap`) beside it. Prints JSON (the whole-map result
with `per_frame_vector_ap` added) and, on stderr, a table of both.

    python benchmarks/vector_ap.py LOG [LOG ...] [--every N]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.vectorize.evaluate import BevFrame, frame_vector_ap, map_vector_ap, sampled_frames
from hdmap.vectorize.extract import vectorize_raster


def groundtruth_raster(log: Path, every: int = 1, classes: str = "hdmap") -> tuple[MapRaster, object, list[BevFrame]]:
    """The fused map of `log` built from its ground-truth BEVs, the log's vector map, and
    the frames of the per-frame AP (`sampled_frames`)."""
    sequence = open_sequence(log)
    config = FusionConfig()
    names = tuple(c.name for c in class_set(classes))
    fuser = Fuser.new_map(names, config, city=sequence.city)
    sampled = set(sampled_frames(sequence.count(every), every))
    kept = []
    for frame, labels in labelled_frames(sequence, class_set(classes), BevGrid(), every=every):
        probabilities = labels.masks.astype(np.float32)
        fuser.add(probabilities, labels.visible, frame.city_SE3_cam, frame.timestamp_ns)
        if frame.index in sampled:
            kept.append(BevFrame(frame.index, probabilities, labels.visible, frame.city_SE3_cam, frame.timestamp_ns))
    return MapRaster.from_map(fuser.map, config), sequence.vector_map, kept


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", type=Path)
    parser.add_argument("--every", type=int, default=1)
    args = parser.parse_args()
    out = {}
    for log in args.logs:
        t0 = time.perf_counter()
        raster, vector_map, frames = groundtruth_raster(log, args.every)
        t1 = time.perf_counter()
        vectors = vectorize_raster(raster)
        t2 = time.perf_counter()
        result = map_vector_ap(raster, vector_map, vectors)
        t3 = time.perf_counter()
        result["per_frame_vector_ap"] = frame_vector_ap(frames, raster.classes, vector_map, FusionConfig())
        result["elements"] = {"lane_lines": len(vectors.lane_lines), "crossings": len(vectors.crossings),
                              "road_edges": len(vectors.road_edges)}
        result["timings_s"] = {"build": round(t1 - t0, 1), "vectorize": round(t2 - t1, 1),
                               "score": round(t3 - t2, 1), "per_frame": round(time.perf_counter() - t3, 1)}
        out[str(log)] = result
    print(json.dumps(out, indent=1))
    print(_table(out), file=sys.stderr)


def _table(results: dict) -> str:
    """Mean AP per log and class: whole map / per frame."""
    def ap(value: float | None) -> str:
        return "-" if value is None else f"{value:.3f}"

    lines = ["log: mean AP whole map / per frame (frames scored); per class"]
    for log, whole in results.items():
        frames = whole["per_frame_vector_ap"]
        per_class = ", ".join(f"{c} {ap(v['mean_ap'])} / {ap(frames['classes'][c]['mean_ap'])}"
                              for c, v in whole["classes"].items())
        lines.append(f"{log}: {ap(whole['mean_ap'])} / {ap(frames['mean_ap'])} ({frames['frames']['count']}); "
                     f"{per_class}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
