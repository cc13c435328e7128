"""`build sequence` of one log with the front camera and with every ring camera,
interleaved in one run: frames (moments) per second, views (images) per second, and the
peak memory of each build.

    python benchmarks/ring_speed.py LOG [--weights W] [--rounds 3] [--busy K] [--every N] [--baseline TREE]

LOG must have ring images (`hdmap simulate OUT --cameras ring`, or `--from-log LOG
--cameras ring`). Each build runs in a fresh process (spawned), so its peak resident memory
(`ru_maxrss`) and CPU time (all its threads: `cpu_ms_per_view`, what a build costs whatever
else the machine runs) are its own; end to end is the whole `build_sequence` (opening the log and the
model, the loop, the exports). `--busy K` runs every build beside K busy processes. Prints
JSON on stdout (medians over the rounds and the ratio ring / front of the same rounds);
progress goes to stderr.

`--baseline TREE` also runs every build with the hdmap package of another source tree
(e.g. `git archive COMMIT | tar -x -C TREE`), interleaved with this one's build by build,
and adds `baseline` (its figures) and `speedup` (this tree's end-to-end frames/s over the
baseline's, median of the rounds' ratios): a before/after measured back to back, in the
same conditions.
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


def one_build(log: str, cameras: str, weights: str | None, every: int, formats: tuple[str, ...],
              tree: str | None = None) -> dict:
    if tree is not None:            # a fresh process: its hdmap is the tree's
        sys.path.insert(0, tree)
    from hdmap.build import BuildOptions, build_sequence

    with tempfile.TemporaryDirectory() as tmp:
        started, cpu = time.perf_counter(), time.process_time()
        summary = build_sequence(Path(log), Path(tmp) / "map", BuildOptions(
            weights=Path(weights) if weights else None, cameras=cameras, every=every, formats=formats), progress=False)
        wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    return {"wall_s": wall, "cpu_s": cpu, "moments": summary["moments"], "views": summary["frames"]["used"],
            "loop_frames_per_s": summary["frames_per_s"], "loop_views_per_s": summary["views_per_s"],
            "drivable_iou": (summary.get("accuracy") or {}).get("drivable_iou"),
            "observed_area_m2": summary["map"]["observed_area_m2"],
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "timings_s": {k: round(v, 3) for k, v in summary["timings_s"].items()}}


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
    parser.add_argument("--cameras", default="front,ring", help="[front,ring: the selections built, in turn]")
    parser.add_argument("--baseline", default=None, help="a source tree whose hdmap also runs every build")
    args = parser.parse_args()
    formats = tuple(args.formats.split(","))
    selections = args.cameras.split(",")
    trees = {"this": None, **({"baseline": str(Path(args.baseline).resolve())} if args.baseline else {})}
    runs = {tree: {cameras: [] for cameras in selections} for tree in trees}
    with busy_processes(args.busy):
        for k in range(args.rounds):
            for cameras in selections:
                for tree, path in trees.items():
                    run = in_process(args.log, cameras, args.weights, args.every, formats, path)
                    print(f"round {k + 1} {cameras} ({tree}): {run['moments']} frames, {run['views']} views in "
                          f"{run['wall_s']:.1f} s", file=sys.stderr)
                    runs[tree][cameras].append(run)

    def figures(rounds: list[dict]) -> dict:
        def median(key: str) -> float:
            return statistics.median(r[key] for r in rounds)

        return {"end_to_end_frames_per_s": statistics.median(r["moments"] / r["wall_s"] for r in rounds),
                "end_to_end_views_per_s": statistics.median(r["views"] / r["wall_s"] for r in rounds),
                "loop_frames_per_s": median("loop_frames_per_s"), "loop_views_per_s": median("loop_views_per_s"),
                "peak_rss_mb": median("peak_rss_mb"),
                "cpu_ms_per_view": statistics.median(1000 * r["cpu_s"] / r["views"] for r in rounds),
                "drivable_iou": rounds[0]["drivable_iou"],
                "observed_area_m2": rounds[0]["observed_area_m2"], "runs": rounds}

    def fps(run: dict) -> float:
        return run["moments"] / run["wall_s"]

    out = {"log": args.log, "weights": args.weights, "rounds": args.rounds, "busy_processes": args.busy,
           "every": args.every, "formats": list(formats), "machine": platform.processor() or platform.machine()}
    out.update({cameras: figures(runs["this"][cameras]) for cameras in selections})
    if "front" in selections and "ring" in selections:
        out["ring_over_front_frames_per_s"] = statistics.median(
            fps(r) / fps(f) for r, f in zip(runs["this"]["ring"], runs["this"]["front"], strict=True))
    if args.baseline:
        out["baseline"] = {"tree": trees["baseline"],
                           **{cameras: figures(runs["baseline"][cameras]) for cameras in selections}}
        out["speedup"] = {cameras: statistics.median(fps(a) / fps(b) for a, b in zip(
            runs["this"][cameras], runs["baseline"][cameras], strict=True)) for cameras in selections}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
