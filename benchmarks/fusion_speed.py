"""Fusion speed: 256x256 BEVs with the default classes into the tiled map, one core.

    python benchmarks/fusion_speed.py [--frames 500]

Prints JSON: median and p90 milliseconds per frame and frames/s, for a drive along a
curve (so tiles are entered and left as in a real log). OpenCV and numpy use one thread.
`cpu_median_ms` and `cpu_frames_per_s` count the thread's CPU time instead of wall time:
on a machine shared with other work they leave out the time the process waited for a core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER  # noqa: E402
from hdmap.geometry.grid import BevGrid  # noqa: E402
from hdmap.geometry.se3 import SE3  # noqa: E402
from hdmap.mapping.fusion import Fuser, FusionConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=500)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    grid = BevGrid()
    rng = np.random.default_rng(0)
    visible = grid.visibility_mask(AV2_RING_FRONT_CENTER)
    bevs = [rng.random((2, *grid.shape), dtype=np.float32) for _ in range(16)]
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    times, cpu_times = [], []
    for i in range(args.frames):
        yaw = 0.002 * i                      # a gentle curve, 1 m per frame
        pose = SE3.from_yaw(yaw, [500 * np.sin(yaw), 500 * (1 - np.cos(yaw)), 0.0]).compose(
            AV2_RING_FRONT_CENTER.ego_SE3_cam)
        t, cpu = time.perf_counter(), time.thread_time()
        fuser.add(bevs[i % len(bevs)], visible, pose, i * 10**8)
        times.append(time.perf_counter() - t)
        cpu_times.append(time.thread_time() - cpu)
    ms = np.array(times[10:]) * 1e3
    cpu_ms = float(np.median(cpu_times[10:])) * 1e3
    print(json.dumps({
        "benchmark": "fusion_speed", "frames": args.frames, "classes": 2, "bev": list(grid.shape),
        "median_ms": round(float(np.median(ms)), 3), "p90_ms": round(float(np.percentile(ms, 90)), 3),
        "frames_per_s": round(1e3 / float(np.median(ms)), 1), "cpu_median_ms": round(cpu_ms, 3),
        "cpu_frames_per_s": round(1e3 / cpu_ms, 1), "tiles": len(fuser.map.tiles),
        "map_mb": round(fuser.map.nbytes / 1e6, 1), "threads": 1, "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
