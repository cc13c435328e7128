"""`build sequence` of one log with the front camera and with every ring camera,
interleaved in one run: frames (moments) per second, views (images) per second, and the
peak memory of each build.

    python benchmarks/ring_speed.py LOG [--weights W] [--rounds 3] [--busy K] [--every N]

LOG must have ring images (`hdmap simulate OUT --cameras ring`, or `--from-log LOG
--cameras ring`). Each build runs in a fresh process (spawned), so its peak resident memory
(`ru_maxrss`) is its own; end to end is the whole `build_sequence` (opening the log and the
model, the loop, the exports). `--busy K` runs every build beside K busy processes. Prints
JSON on stdout (medians over the rounds and the ratio ring / front of the same rounds);
progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from busy import busy_processes  # noqa: E402


def one_build(log: str, cameras: str, weights: str | None, every: int, formats: tuple[str, ...]) -> dict:
    from hdmap.build import BuildOptions, build_sequence

    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        summary = build_sequence(Path(log), Path(tmp) / "map", BuildOptions(
            weights=Path(weights) if weights else None, cameras=cameras, every=every, formats=formats), progress=False)
        wall = time.perf_counter() - started
    return {"wall_s": wall, "moments": summary["moments"], "views": summary["frames"]["used"],
            "loop_frames_per_s": summary["frames_per_s"], "loop_views_per_s": summary["views_per_s"],
            "drivable_iou": (summary.get("accuracy") or {}).get("drivable_iou"),
            "observed_area_m2": summary["map"]["observed_area_m2"],
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def in_process(*args) -> dict:
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        return pool.apply(one_build, args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log")
    parser.add_argument("--weights", default=None, help="[the shipped default]")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--busy", type=int, default=0, help="busy processes beside every build")
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--formats", default="png", help="[png: the map, not every export]")
    args = parser.parse_args()
    formats = tuple(args.formats.split(","))
    runs: dict[str, list[dict]] = {"front": [], "ring": []}
    with busy_processes(args.busy):
        for k in range(args.rounds):
            for cameras in runs:
                run = in_process(args.log, cameras, args.weights, args.every, formats)
                print(f"round {k + 1} {cameras}: {run['moments']} frames, {run['views']} views in "
                      f"{run['wall_s']:.1f} s", file=sys.stderr)
                runs[cameras].append(run)

    def median(cameras: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[cameras])

    out = {"log": args.log, "weights": args.weights, "rounds": args.rounds, "busy_processes": args.busy,
           "every": args.every, "formats": list(formats), "machine": platform.processor() or platform.machine()}
    for cameras in runs:
        out[cameras] = {
            "end_to_end_frames_per_s": statistics.median(r["moments"] / r["wall_s"] for r in runs[cameras]),
            "end_to_end_views_per_s": statistics.median(r["views"] / r["wall_s"] for r in runs[cameras]),
            "loop_frames_per_s": median(cameras, "loop_frames_per_s"),
            "loop_views_per_s": median(cameras, "loop_views_per_s"),
            "peak_rss_mb": median(cameras, "peak_rss_mb"),
            "drivable_iou": runs[cameras][0]["drivable_iou"],
            "observed_area_m2": runs[cameras][0]["observed_area_m2"],
            "runs": runs[cameras],
        }
    out["ring_over_front_frames_per_s"] = statistics.median(
        (r["moments"] / r["wall_s"]) / (f["moments"] / f["wall_s"]) for r, f in zip(runs["ring"], runs["front"],
                                                                                   strict=True))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
