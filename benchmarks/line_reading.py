"""What the median rule costs: `vectorize_raster` of saved maps read with the line
settings they were built with, and the same with `median_partner_m` off (the one style
rule that looks at the lines beside a line). Medians of interleaved rounds, so a busy
machine slows both alike. Prints JSON.

    python benchmarks/line_reading.py BUILD [BUILD ...] [--rounds 5]

BUILD: an `hdmap build sequence` output folder (its map_state holds the settings).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hdmap.build import load_state
from hdmap.config import from_dict
from hdmap.export.raster import MapRaster
from hdmap.mapping.fusion import FusionConfig
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.lines import LINE_SETTINGS_KEY, LaneReading, lane_reading


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("builds", nargs="+", type=Path)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    rasters, readings = [], []
    for build in args.builds:
        tiled_map, meta = load_state(build)
        rasters.append(MapRaster.from_map(tiled_map, from_dict(FusionConfig, meta.get("fusion") or {}, str(build))))
        readings.append(lane_reading(meta.get(LINE_SETTINGS_KEY), str(build)))
    variants = {
        "as_fitted": readings,
        "median_rule_off": [LaneReading(replace(r.white, median_partner_m=0.0), replace(r.yellow, median_partner_m=0.0))
                            for r in readings],
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    lines: dict[str, int] = {}
    for _ in range(args.rounds):
        for name, reading in variants.items():
            t0 = time.perf_counter()
            found = [vectorize_raster(raster, r) for raster, r in zip(rasters, reading, strict=True)]
            times[name].append(time.perf_counter() - t0)
            lines[name] = sum(len(v.lane_lines) for v in found)
    median = {name: float(np.median(t)) for name, t in times.items()}
    print(json.dumps({"builds": [str(b) for b in args.builds], "rounds": args.rounds,
                      "cells": int(sum(r.count.size for r in rasters)),
                      "median_s": median, "lane_lines": lines,
                      "ratio_as_fitted_to_off": median["as_fitted"] / median["median_rule_off"]}, indent=2))


if __name__ == "__main__":
    main()
