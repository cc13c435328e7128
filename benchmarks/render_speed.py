"""Rendering speed of the simulator's front camera, on one core.

    python benchmarks/render_speed.py [--frames 100] [--scale 0.25]

Prints JSON: median and percentile milliseconds per frame for rendering alone and with
JPEG encoding, and the frames/s they give. OpenCV is limited to one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import cv2
import numpy as np

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, START_NS, _actor_cuboids
from hdmap.data.simulate.motion import add_traffic, drive, ego_trajectory, random_route
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import generate_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--scale", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(args.seed)
    world = generate_world(args.seed)
    duration = args.frames / 10.0
    ego = drive(random_route(world, rng, 10.0 * duration + 50), 10.0)
    trajectory = ego_trajectory(ego, START_NS, duration + 0.2)
    add_traffic(world, rng, ego, duration + 0.2, 25)
    camera = AV2_RING_FRONT_CENTER.scaled(args.scale)
    scene = Scene.from_world(world, rng)
    renderer = Renderer(camera, scene, Palette.random(rng), seed=1)
    render_ms, total_ms = [], []
    for k in range(args.frames):
        t_ns = START_NS + k * 100_000_000
        pose = trajectory.at(t_ns)
        cuboids = _actor_cuboids(world, k / 10.0, pose, 160.0)
        t0 = time.perf_counter()
        rgb = renderer.render(pose, cuboids)
        t1 = time.perf_counter()
        cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
        t2 = time.perf_counter()
        render_ms.append((t1 - t0) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
    result = {
        "benchmark": "render_speed",
        "image_size": list(camera.size),
        "frames": args.frames,
        "opencv_threads": cv2.getNumThreads(),
        "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(),
        "render_ms_median": round(float(np.median(render_ms)), 2),
        "render_ms_p90": round(float(np.percentile(render_ms, 90)), 2),
        "render_fps_median": round(1e3 / float(np.median(render_ms)), 1),
        "render_and_jpeg_ms_median": round(float(np.median(total_ms)), 2),
        "render_and_jpeg_fps_median": round(1e3 / float(np.median(total_ms)), 1),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
