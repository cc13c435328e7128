"""Time of the lane graph (`hdmap.vectorize.lanegraph.build_lane_graph`, as a build or
`hdmap merge` makes it: observed area and drivable side from the map) of saved maps, the
vectorisation left out. Prints JSON on stdout: per map its lines, lanelets and the seconds
of each round, and their median.

    python benchmarks/lane_graph_speed.py MAP [MAP ...] [--rounds 3]

MAP: an output folder of `hdmap build sequence` or `hdmap merge` (its map_state/); a merge
of several logs of one city is a city map, whose lanes run on across the logs' seams.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from hdmap.build import georef_from_dict, load_state
from hdmap.config import from_dict
from hdmap.export.raster import MapRaster
from hdmap.mapping.fusion import FusionConfig
from hdmap.vectorize.evaluate import lane_graph_of
from hdmap.vectorize.extract import vectorize_raster


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("maps", nargs="+", type=Path)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    report = []
    for folder in args.maps:
        print(f"{folder}: vectorising", file=sys.stderr)
        tiled, meta = load_state(folder)
        raster = MapRaster.from_map(tiled, from_dict(FusionConfig, meta.get("fusion") or {}, f"{folder} (fusion)"))
        vectors = vectorize_raster(raster)
        seconds, graph = [], None
        for k in range(args.rounds):
            print(f"{folder}: round {k + 1}", file=sys.stderr)
            t = time.perf_counter()
            graph = lane_graph_of(raster, vectors)
            seconds.append(time.perf_counter() - t)
        report.append({"map": str(folder), "logs": list(tiled.logs), "georeferenced": georef_from_dict(
                           meta.get("georeference")) is not None,
                       "lane_lines": len(vectors.lane_lines), "road_edges": len(vectors.road_edges),
                       "lanelets": len(graph.lanes) if graph else 0,
                       "junction_lanelets": sum(x.turn_direction is not None for x in graph.lanes) if graph else 0,
                       "seconds": [round(s, 3) for s in seconds], "median_s": round(float(np.median(seconds)), 3)})
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
