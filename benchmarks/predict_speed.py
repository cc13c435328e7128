"""Network speed on this machine: frames/s at batch 1, preprocessing included.

    python benchmarks/predict_speed.py [--weights W] [--frames 60] [--threads 2]

Prints JSON for the CPU default (shipped weights) and the paper config (random
weights: speed does not depend on them), each the median of timed single frames.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.model import FTVP, load_model_config
from hdmap.predict import InputWarp, Predictor, images_to_tensor


def time_model(model, warp: InputWarp, frames: int) -> dict:
    camera = AV2_RING_FRONT_CENTER.scaled(0.25)
    image = np.random.default_rng(0).integers(0, 255, (camera.height_px, camera.width_px, 3), dtype=np.uint8)
    times = []
    with torch.inference_mode():
        for i in range(frames + 3):
            t = time.perf_counter()
            batch = images_to_tensor([warp(image, camera)])
            torch.sigmoid(model(batch).logits).numpy()
            if i >= 3:                                   # warm-up
                times.append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "frames_per_s": round(1e3 / float(np.median(ms)), 1), "frames": frames}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--paper-frames", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    predictor = Predictor(args.weights)
    result = {"benchmark": "predict_speed", "threads": args.threads, "batch": 1, "cpus": os.cpu_count(),
              "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
              "cpu_default": {"weights": str(predictor.weights),
                              **time_model(predictor.model, predictor.warp, args.frames)}}
    paper = load_model_config("ftvp_paper")
    torch.manual_seed(0)
    result["ftvp_paper"] = time_model(FTVP(paper).eval(), InputWarp(paper.input), args.paper_frames)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
