"""City build speed on Ray: 2 workers against 1, on 8 simulated drives of one world.

    python benchmarks/city_speed.py [--drives 8] [--frames 40] [--repeats 3] [--bev-source model]
                                    [--busy K] [--ray-worker-niceness N]

One Ray instance (as many CPUs as this process may use) serves every run, so its start-up
is measured once and reported apart (`ray_init_s`), as is each run's worker warm-up (start
the worker processes and import hdmap in them). A run is `build city --engine ray
--workers W` from scratch (a new output folder), W = 1 then 2, alternating, `--repeats`
times; a task gets cores / W network threads. Speed-up = median build time with 1 worker /
median with 2 (the build phase: the logs' maps; the merge and exports, the same for both,
are reported apart). `--busy K` runs everything beside K busy processes (the shared machine);
`--ray-worker-niceness N` starts Ray's workers at nice N instead of hdmap's 0 (Ray's own
default is 15). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drives", type=int, default=8)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=41)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--bev-source", default="model", choices=["model", "groundtruth"])
    parser.add_argument("--busy", type=int, default=0, help="busy processes beside the runs")
    parser.add_argument("--ray-worker-niceness", type=int, default=None, help="[hdmap's: 0]")
    args = parser.parse_args()

    import ray
    from busy import busy_processes

    import hdmap.city
    from hdmap.build import BuildOptions
    from hdmap.city import CityOptions, build_city, start_ray
    from hdmap.data.simulate.log import SimulationConfig, simulate_log
    from hdmap.threads import available_cores

    with tempfile.TemporaryDirectory(prefix="city-speed-") as tmp:
        root = Path(tmp)
        for k in range(1, args.drives + 1):
            simulate_log(root / "logs" / f"drive-{k:02d}",
                         SimulationConfig(seed=args.seed, drive=k, frames=args.frames), preview=False)
        if args.ray_worker_niceness is not None:
            hdmap.city.RAY_LOCAL_SYSTEM_CONFIG = {"worker_niceness": args.ray_worker_niceness}
        t0 = time.perf_counter()
        start_ray()
        ray_init_s = time.perf_counter() - t0
        runs: dict[int, list[dict]] = {1: [], 2: []}
        try:
            with busy_processes(args.busy):
                for r in range(args.repeats):
                    for workers in (1, 2):
                        options = CityOptions(build=BuildOptions(bev_source=args.bev_source, formats=("geotiff",),
                                                                 origin=(40.44, -79.99)),
                                              engine="ray", workers=workers)
                        report = build_city([root / "logs"], root / f"out-{workers}-{r}", options, progress=False)
                        (s,) = report["cities"].values()
                        t = s["timings_s"]
                        runs[workers].append({"build_s": t["build"], "merge_s": t["merge"], "export_s": t["export"],
                                              "warm_up_s": s["startup_s"], "frames": s["frames"]["built"],
                                              "threads_per_worker": s["threads_per_worker"]})
        finally:
            ray.shutdown()
    med = {w: {k: statistics.median(x[k] for x in rs) for k in ("build_s", "merge_s", "export_s", "warm_up_s")}
           for w, rs in runs.items()}
    result = {"benchmark": "city_speed", "cores": available_cores(), "drives": args.drives,
              "frames_per_drive": args.frames, "bev_source": args.bev_source, "repeats": args.repeats,
              "busy_processes": args.busy, "ray_worker_niceness": hdmap.city.RAY_LOCAL_SYSTEM_CONFIG["worker_niceness"],
              "ray_init_s": round(ray_init_s, 2),
              "workers": {str(w): {**{k: round(v, 2) for k, v in med[w].items()},
                                   "frames_per_s": round(runs[w][0]["frames"] / med[w]["build_s"], 1),
                                   "threads_per_worker": runs[w][0]["threads_per_worker"],
                                   "build_s_runs": [round(x["build_s"], 2) for x in runs[w]]} for w in runs},
              "speedup_2_vs_1": round(med[1]["build_s"] / med[2]["build_s"], 2)}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
