"""Peak memory of a city build against the number of drives (4, 8, 16 of one simulated world).

    python benchmarks/city_memory.py [--drives 4 8 16] [--frames 100] [--seed 31]

The drives are simulated once (`hdmap simulate --seed S --drive K`); each city build runs
in a fresh process (`build city --engine local --bev-source groundtruth`, every export) and
reports its own peak RSS. The per-log builds, the block merge and the windowed exports
each hold a bounded working set, so the peak should stay near flat as drives are added
while the merged state (on disk) grows. Prints JSON: per drive count the peak RSS (median
of --repeats runs), the RSS after importing hdmap, the state size and the map's area.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def run_one(logs: list[str], out: str) -> dict:
    from hdmap.build import BuildOptions
    from hdmap.city import CityOptions, build_city

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    options = CityOptions(build=BuildOptions(bev_source="groundtruth", origin=(40.44, -79.99)))
    report = build_city([Path(p) for p in logs], Path(out), options, progress=False)
    (summary,) = report["cities"].values()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"peak_rss_mb": round(peak / 1024, 1), "rss_after_import_mb": round(before / 1024, 1),
            "state_mb": round(summary["map"]["state_disk_bytes"] / 1e6, 1), "tiles": summary["map"]["tiles"],
            "observed_area_m2": round(summary["map"]["observed_area_m2"]),
            "raster_px": summary["map"]["raster_px"], "seconds": round(summary["timings_s"]["total"], 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--seed", type=int, default=31)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--one", nargs="+", help=argparse.SUPPRESS)  # child: OUT LOG...
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one[1:], args.one[0])))
        return
    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    with tempfile.TemporaryDirectory(prefix="city-memory-") as tmp:
        root = Path(tmp)
        logs = []
        for k in range(1, max(args.drives) + 1):
            path = root / "logs" / f"drive-{k:02d}"
            simulate_log(path, SimulationConfig(seed=args.seed, drive=k, frames=args.frames, camera_scale=0.1,
                                                traffic=5), preview=False)
            logs.append(str(path))
        results = []
        for n in args.drives:
            runs = []
            for r in range(args.repeats):
                out = root / f"city-{n}-{r}"
                done = subprocess.run([sys.executable, __file__, "--one", str(out), *logs[:n]], check=True,
                                      capture_output=True, text=True)
                runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
            row = dict(runs[-1])
            row["peak_rss_mb"] = statistics.median(x["peak_rss_mb"] for x in runs)
            results.append({"drives": n, "frames_per_drive": args.frames, **row})
    print(json.dumps({"benchmark": "city_memory", "engine": "local", "bev_source": "groundtruth",
                      "repeats": args.repeats, "results": results}, indent=2))


if __name__ == "__main__":
    main()
