"""`build sequence` end to end with the shipped model and the defaults, idle and beside a
competing busy process, interleaved in one run.

    python benchmarks/build_speed.py [--log LOG] [--weights W] [--rounds 3] [--batch-size 1]
        [--threads N] [--backend auto|torch|onnx] [--no-load] [--image-paint on|off|both]

The log defaults to the shipped example (examples/sim-0042, 100 frames). Each round builds
the map twice, once with the machine as it is and once with one busy process started by
the benchmark (a pure-Python spin loop, as another user's job would be), so the two
conditions share the machine's drift. End to end is frames / the whole `build_sequence`
(opening the log and the model, the pipelined loop, all exports); the interpreter's start
is not in it. Prints JSON: medians, their ratio, per-stage milliseconds per frame.

`--image-paint both` (for weights with lane lines, e.g. `--weights cpu_hdmap`) builds each
round with and without the image paint layer (`hdmap.mapping.paint`), interleaved, and
reports both and their ratio.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from hdmap.build import BuildOptions, build_sequence
from hdmap.threads import available_cores

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sim-0042"


def spin(stop) -> None:
    while not stop.is_set():
        for _ in range(100_000):
            pass


def one_build(log: Path, options: BuildOptions) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        summary = build_sequence(log, Path(tmp) / "map", options, progress=False)
        summary["wall_s"] = time.perf_counter() - started
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=EXAMPLE)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="[the cores this process may use]")
    parser.add_argument("--backend", default="auto", choices=["auto", "torch", "onnx"])
    parser.add_argument("--streams", type=int, default=None, help="[one per thread on ONNX Runtime]")
    parser.add_argument("--no-load", action="store_true", help="Skip the rounds beside a busy process.")
    parser.add_argument("--weights", default=None, help="[the shipped default]")
    parser.add_argument("--image-paint", default="on", choices=["on", "off", "both"])
    args = parser.parse_args()
    variants = {"on": (True,), "off": (False,), "both": (True, False)}[args.image_paint]
    options = {paint: BuildOptions(weights=args.weights, batch_size=args.batch_size, origin=(40.44, -79.99),
                                   threads=args.threads, backend=args.backend, streams=args.streams,
                                   image_paint=paint) for paint in variants}
    one_build(args.log, options[variants[0]])  # warm-up: the ONNX export cache, page cache, lazy imports
    runs: dict[tuple[bool, str], list[dict]] = {(p, c): [] for p in variants for c in ("idle", "loaded")}
    for _ in range(args.rounds):
        for paint in variants:
            for condition in ("idle", "loaded"):
                if condition == "loaded" and args.no_load:
                    continue
                stop = multiprocessing.Event()
                busy = (multiprocessing.Process(target=spin, args=(stop,), daemon=True) if condition == "loaded"
                        else None)
                if busy:
                    busy.start()
                    time.sleep(0.5)
                try:
                    runs[paint, condition].append(one_build(args.log, options[paint]))
                finally:
                    if busy:
                        stop.set()
                        busy.join()

    def report(summaries: list[dict]) -> dict | None:
        if not summaries:
            return None
        used = summaries[0]["frames"]["used"]
        stages = summaries[0]["timings_s"].keys() - {"total", "export", "loop"}
        return {
            "end_to_end_frames_per_s": round(statistics.median(used / s["wall_s"] for s in summaries), 1),
            "loop_frames_per_s": round(statistics.median(s["frames_per_s"] for s in summaries), 1),
            "runs_end_to_end_frames_per_s": [round(used / s["wall_s"], 1) for s in summaries],
            "ms_per_frame": {k: round(1e3 * statistics.median(s["timings_s"][k] for s in summaries) / used, 2)
                             for k in sorted(stages)},
            "export_s": round(statistics.median(s["timings_s"]["export"] for s in summaries), 2)}

    def variant(paint: bool) -> dict:
        idle, loaded = report(runs[paint, "idle"]), report(runs[paint, "loaded"])
        first = runs[paint, "idle"][0]
        return {"idle": idle, "with_one_busy_process": loaded,
                "loaded_over_idle": round(loaded["end_to_end_frames_per_s"] / idle["end_to_end_frames_per_s"], 2)
                if loaded else None,
                "image_paint_layer": "image_paint" in first["map"]["class_area_m2"],
                "drivable_iou_fused": first.get("accuracy", {}).get("drivable_iou"),
                "drivable_iou_per_frame_mean": first.get("per_frame", {}).get("drivable_iou_mean"),
                "lane_style_accuracy": first.get("vector_ap", {}).get("lane_attributes", {}).get("style_accuracy")}

    first = runs[variants[0], "idle"][0]
    result = {"benchmark": "build_speed", "log": str(args.log), "weights": args.weights,
              "frames": first["frames"]["used"], "rounds": args.rounds, "batch_size": args.batch_size,
              "threads": args.threads or available_cores(),
              "backend": args.backend}
    if len(variants) == 1:
        result.update(variant(variants[0]))
    else:
        with_paint, without = variant(True), variant(False)
        result.update({"image_paint": with_paint, "no_image_paint": without,
                       "image_paint_over_none_idle": round(with_paint["idle"]["end_to_end_frames_per_s"]
                                                           / without["idle"]["end_to_end_frames_per_s"], 2)})
    result.update({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                   "load_average_at_end": os.getloadavg()[0]})
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
