"""Rendering speed of the simulator's cameras, on one core.

    python benchmarks/render_speed.py [--frames 100] [--scale 0.25] [--cameras front|ring|NAME,...]

Prints JSON: median and percentile milliseconds per frame (one image of every camera) for
rendering alone and with JPEG encoding, the frames/s they give, and the median
milliseconds of each camera's render. OpenCV is limited to one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import cv2
import numpy as np

from hdmap.data.simulate.cameras import AV2_RING, select_cameras
from hdmap.data.simulate.log import START_NS, _actor_cuboids
from hdmap.data.simulate.motion import add_traffic, drive, ego_trajectory, random_route
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.data.simulate.world import generate_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--scale", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cameras", default="front")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(args.seed)
    world = generate_world(args.seed)
    duration = args.frames / 10.0
    ego = drive(random_route(world, rng, 10.0 * duration + 50), 10.0)
    trajectory = ego_trajectory(ego, START_NS, duration + 0.2)
    add_traffic(world, rng, ego, duration + 0.2, 25)
    scene = Scene.from_world(world, rng)
    palette = Palette.random(rng)
    names = select_cameras(args.cameras)
    renderers = [Renderer(AV2_RING[name].scaled(args.scale), scene, palette, seed=1) for name in names]
    render_ms, total_ms = [], []
    camera_ms: dict[str, list[float]] = {name: [] for name in names}
    for k in range(args.frames):
        t_ns = START_NS + k * 100_000_000
        pose = trajectory.at(t_ns)
        cuboids = _actor_cuboids(world, k / 10.0, pose, 160.0)
        render_s = total_s = 0.0
        for name, renderer in zip(names, renderers, strict=True):
            t0 = time.perf_counter()
            rgb = renderer.render(pose, cuboids)
            t1 = time.perf_counter()
            cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            t2 = time.perf_counter()
            camera_ms[name].append((t1 - t0) * 1e3)
            render_s += t1 - t0
            total_s += t2 - t0
        render_ms.append(render_s * 1e3)
        total_ms.append(total_s * 1e3)
    result = {
        "benchmark": "render_speed",
        "cameras": list(names),
        "image_size": list(renderers[0].camera.size),
        "frames": args.frames,
        "opencv_threads": cv2.getNumThreads(),
        "cpu": platform.processor() or platform.machine(),
        "cores_visible": os.cpu_count(),
        "render_ms_median": round(float(np.median(render_ms)), 2),
        "render_ms_p90": round(float(np.percentile(render_ms, 90)), 2),
        "render_fps_median": round(1e3 / float(np.median(render_ms)), 1),
        "render_and_jpeg_ms_median": round(float(np.median(total_ms)), 2),
        "render_and_jpeg_fps_median": round(1e3 / float(np.median(total_ms)), 1),
        "camera_render_ms_median": {name: round(float(np.median(ms)), 2) for name, ms in camera_ms.items()},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
