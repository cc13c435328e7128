"""`build sequence` end to end with the shipped model: frames/s of the whole loop (read,
predict, fuse, record) and of each stage, on a simulated log.

    python benchmarks/build_speed.py [--log LOG] [--frames 200] [--batch-size 1] [--threads N]
        [--backend auto|torch|onnx]

Without --log it simulates one (seed 3100, not seen in training). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path

from hdmap.build import BuildOptions, build_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="[the cores this process may use]")
    parser.add_argument("--backend", default="auto", choices=["auto", "torch", "onnx"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log
        if log is None:
            from hdmap.data.simulate.log import SimulationConfig, simulate_log

            log = Path(tmp) / "sim-3100"
            simulate_log(log, SimulationConfig(seed=3100, frames=args.frames), preview=False)
        summary = build_sequence(log, Path(tmp) / "map", BuildOptions(batch_size=args.batch_size,
                                                                      origin=(40.44, -79.99), threads=args.threads,
                                                                      backend=args.backend), progress=False)
    t = summary["timings_s"]
    used = summary["frames"]["used"]
    print(json.dumps({
        "benchmark": "build_speed", "log": str(args.log or "simulated seed 3100"), "frames": used,
        "batch_size": args.batch_size, "threads": args.threads, "backend": args.backend,
        "loop_frames_per_s": round(summary["frames_per_s"], 1),
        "end_to_end_frames_per_s": round(used / t["total"], 1),
        "ms_per_frame": {k: round(1e3 * t[k] / used, 2)
                         for k in ("read_and_predict", "fuse", "per_frame_accuracy", "record")},
        "export_s": round(t["export"], 2), "total_s": round(t["total"], 2),
        "drivable_iou_fused": summary.get("accuracy", {}).get("drivable_iou"),
        "drivable_iou_per_frame_mean": summary.get("per_frame", {}).get("drivable_iou_mean"),
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
