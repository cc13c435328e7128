"""Speed of `hdmap eval`'s bootstrap over logs (hdmap.intervals), on synthetic per-log parts.

    python benchmarks/interval_speed.py [--logs 22] [--predictions 160] [--repeats 3]

Each log holds 5 classes' cells and 4 vector classes' matches of its whole map (8
predictions a class) and of its frames (`--predictions` a class, as 20 frames of 8).
Prints JSON: the median wall and CPU seconds of `log_intervals` (one checkpoint) and of
`differences` (against a baseline), over `--repeats` runs. No per-frame work: the
bootstrap runs once per eval, after the frames.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from hdmap.intervals import LogParts, differences, log_intervals
from hdmap.vectorize.metric import PairMatches

CLASSES = ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")
VECTOR_CLASSES = ("lane_white", "lane_yellow", "ped_crossing", "road_edge")


def synthetic_parts(logs: int, predictions: int, seed: int) -> list[LogParts]:
    rng = np.random.default_rng(seed)

    def matches(n: int) -> PairMatches:
        return PairMatches(np.sort(rng.random(n))[::-1], rng.random((n, 3)) < 0.6, n)

    return [LogParts(f"log{k}", {c: tuple(int(x) for x in rng.integers(100, 10_000, 3)) for c in CLASSES},
                     {c: matches(8) for c in VECTOR_CLASSES}, {c: matches(predictions) for c in VECTOR_CLASSES},
                     (float(rng.uniform(50, 90)), 100.0)) for k in range(logs)]


def timed(fn, repeats: int) -> dict[str, float]:
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"median_s": round(float(np.median(wall)), 3), "cpu_median_s": round(float(np.median(cpu)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=22)
    parser.add_argument("--predictions", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    parts = synthetic_parts(args.logs, args.predictions, 0)
    baseline = synthetic_parts(args.logs, args.predictions, 1)
    print(json.dumps({"logs": args.logs, "frame_predictions_per_class": args.predictions, "repeats": args.repeats,
                      "log_intervals": timed(lambda: log_intervals(parts), args.repeats),
                      "differences": timed(lambda: differences(parts, baseline), args.repeats),
                      "machine": platform.machine()}, indent=2))


if __name__ == "__main__":
    main()
