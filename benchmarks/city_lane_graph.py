"""Time and memory of the lane graph of a city map (`hdmap build city`) against its number of logs.

    python benchmarks/city_lane_graph.py [--drives 2 4 8] [--frames 40] [--seed 51] [--rounds 3]

The drives of one simulated world are simulated once and each is built once (`build city`,
ground-truth BEVs, `hdmap` classes, vectors.geojson and map.osm, into one output: the city
of the first N drives reuses the states of the smaller city before it). For each N a fresh
process reads the city's tile store and times, per round, what `build city` does for its
lane graph: the observed region (`StoreRaster.observed_region`), the windowed
vectorisation (`vectorize_windowed`) and the graph (`lane_graph_windowed`, directions from
every log's drive), and reports its peak RSS.
Prints JSON: per N the median seconds of each step, the lanelets (junction lanelets), the
lane lines and road edges, the observed area, and the logs whose drive has a route in the
city's map.osm (from the build's summary).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ORIGIN = (40.44, -79.99)


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM). Not getrusage's ru_maxrss: Linux keeps
    that across exec, so a child started by a large parent reports the parent's size."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return round(int(line.split()[1]) / 1024, 1)
    raise OSError("/proc/self/status has no VmHWM (not Linux?)")


def time_one(city_dir: Path, rounds: int) -> dict:
    """The child's work: `rounds` timings of the lane graph of the city in `city_dir`."""
    from hdmap.config import from_dict
    from hdmap.data import open_sequence
    from hdmap.export import windowed
    from hdmap.mapping.fusion import FusionConfig
    from hdmap.mapping.store import TileStore
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, lane_reading

    before = peak_rss_mb()
    summary = json.loads((city_dir / "summary.json").read_text())
    store = TileStore.open(city_dir / "map_state")
    fusion = from_dict(FusionConfig, store.extra.get("fusion") or {}, f"{city_dir} (fusion)")
    reading = lane_reading(store.extra.get(LINE_SETTINGS_KEY), str(city_dir))
    drives = [open_sequence(Path(p["path"]), require_images=False).trajectory.translations_m
              for p in summary["per_log"]]
    steps: dict[str, list[float]] = {"observed_region_s": [], "vectorize_s": [], "lane_graph_s": []}
    graph = vectors = raster = None
    for k in range(rounds):
        print(f"{len(drives)} logs: round {k + 1}", file=sys.stderr)
        raster = windowed.StoreRaster(store, fusion)     # a cold tile cache each round, as a build has
        t0 = time.perf_counter()
        raster.observed_region    # noqa: B018 - computed (and cached) here, timed apart
        t1 = time.perf_counter()
        vectors = windowed.vectorize_windowed(raster, settings=reading)
        t2 = time.perf_counter()
        graph = windowed.lane_graph_windowed(raster, vectors, drives)
        t3 = time.perf_counter()
        for key, s in zip(steps, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            steps[key].append(s)
    routes = summary["lane_graph"].get("routes", {})
    return {"logs": len(drives), "lanelets": len(graph.lanes),
            "junction_lanelets": sum(x.turn_direction is not None for x in graph.lanes),
            "lane_lines": len(vectors.lane_lines), "road_edges": len(vectors.road_edges),
            "observed_area_m2": round(summary["map"]["observed_area_m2"]), "raster_px": list(raster.shape),
            "tiles": summary["map"]["tiles"], "logs_with_route": sum(r is not None for r in routes.values()),
            **{f"median_{key}": round(statistics.median(v), 3) for key, v in steps.items()},
            "seconds": {key: [round(s, 3) for s in v] for key, v in steps.items()},
            "peak_rss_mb": peak_rss_mb(), "rss_after_import_mb": before}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=51)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--one", type=Path, help=argparse.SUPPRESS)  # child: a city folder
    args = parser.parse_args()
    if args.one:
        print(json.dumps(time_one(args.one, args.rounds)))
        return
    from hdmap.build import BuildOptions
    from hdmap.city import CityOptions, build_city
    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    city = f"SIM-{args.seed}"
    options = CityOptions(build=BuildOptions(bev_source="groundtruth", classes="hdmap", formats=("vectors", "osm"),
                                             origin=ORIGIN))
    with tempfile.TemporaryDirectory(prefix="city-lane-graph-") as tmp:
        root = Path(tmp)
        logs = []
        for k in range(1, max(args.drives) + 1):
            path = root / "logs" / f"drive-{k:02d}"
            print(f"simulating {path.name}", file=sys.stderr)
            simulate_log(path, SimulationConfig(seed=args.seed, drive=k, frames=args.frames, camera_scale=0.1,
                                                traffic=5), preview=False)
            logs.append(path)
        results = []
        out = root / "out"
        for n in sorted(args.drives):
            # One output: each larger city reuses the states of the logs built before it.
            print(f"building the city of {n} logs", file=sys.stderr)
            summary = build_city(logs[:n], out, options, progress=False)["cities"][city]
            done = subprocess.run([sys.executable, __file__, "--one", str(out / city), "--rounds", str(args.rounds)],
                                  check=True, stdout=subprocess.PIPE, text=True)
            row = json.loads(done.stdout.strip().splitlines()[-1])
            row["build_lane_graph_s"] = round(summary["lane_graph"]["seconds"], 3)
            results.append(row)
    print(json.dumps({"benchmark": "city_lane_graph", "seed": args.seed, "frames_per_drive": args.frames,
                      "bev_source": "groundtruth", "classes": "hdmap", "rounds": args.rounds,
                      "results": sorted(results, key=lambda r: r["logs"])}, indent=2))


if __name__ == "__main__":
    main()
