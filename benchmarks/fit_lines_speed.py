"""Time of `fit-lines`' search (`fit_line_settings`) on maps that WEIGHTS builds of LOGS,
the builds (`lane_maps`) left out. Prints JSON: the seconds of each round, their median,
the candidates tried and the style accuracy found (equal figures across code versions
mean the same fit).

    python benchmarks/fit_lines_speed.py [LOG ...] [--weights cpu_hdmap] [--every 8] [--rounds 1]

LOG: logs with a map (default: the shipped example, examples/sim-0042). To compare with
another version of the code, run the same command with that version first on PYTHONPATH
(a `git worktree` of it), in the same session: the `root` field says which one ran.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import hdmap
from hdmap.shipped import resolve_weights
from hdmap.vectorize.fit import fit_line_settings, lane_maps

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sim-0042"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="*", type=Path, default=[EXAMPLE])
    parser.add_argument("--weights", default="cpu_hdmap")
    parser.add_argument("--every", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    maps = lane_maps(resolve_weights(args.weights), args.logs, every=args.every, progress=False)
    seconds, report = [], {}
    for _ in range(args.rounds):
        fresh = lane_maps(resolve_weights(args.weights), args.logs, every=args.every, progress=False) \
            if seconds else maps      # each round on maps with empty caches
        t = time.perf_counter()
        _, report = fit_line_settings(fresh)
        seconds.append(time.perf_counter() - t)
    print(json.dumps({"root": str(Path(hdmap.__file__).resolve().parents[1]), "maps": len(maps),
                      "weights": args.weights, "every": args.every, "fit_s": [round(s, 2) for s in seconds],
                      "median_s": round(float(np.median(seconds)), 2), "candidates": report["candidates"],
                      "style_accuracy": report["after"]["style_accuracy"]}, indent=1))


if __name__ == "__main__":
    main()
