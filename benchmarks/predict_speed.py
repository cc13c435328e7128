"""Network speed on this machine: ms per frame at batch 1, preprocessing included, for
each backend (eager torch, ONNX Runtime) at each thread count, idle and under load.

    python benchmarks/predict_speed.py [--weights W] [--frames 20] [--rounds 3] [--threads 1,2]
        [--backends torch,onnx] [--streams 2] [--load] [--omp-default] [--paper-frames 0]
        [--against W2]

The configurations are timed interleaved (round after round, each round every
configuration in turn), so that a change in the machine's load touches all of them;
each figure is the median over all rounds. `--load` adds rounds with one competing busy
process (a single-threaded numpy loop) started by the benchmark. `--omp-default` imports
torch before hdmap, so that libgomp keeps its default (spinning) wait policy instead of
the PASSIVE one that `import hdmap` sets: compare two runs to see what the policy does.
`--streams N` adds ONNX Runtime with N frames in flight at once, each run on one thread
(`hdmap.pipeline.ordered_map`, as the build runs it; "onnx/Nx1t"): its figure is wall time
over frames (throughput), not one frame's latency. `--against W2` times a second network
the same way, interleaved with the first ("against/..." keys), e.g. a variant of the
architecture against the shipped weights. Prints JSON with ratios (onnx / torch, streams /
the same threads in one run, load / idle, against / weights).
"""

from __future__ import annotations

import sys

if "--omp-default" in sys.argv:
    import torch  # noqa: F401 - loaded before hdmap on purpose: libgomp's default policy
else:
    import hdmap  # noqa: F401 - before torch, so that its PASSIVE wait policy reaches libgomp

import argparse
import contextlib
import json
import os
import platform
import time

import numpy as np
import torch
from busy import busy_processes

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.model import FTVP, load_model_config
from hdmap.pipeline import ordered_map
from hdmap.predict import InputWarp, Predictor, images_to_tensor
from hdmap.threads import configure_threads


def time_frames(predictor: Predictor, threads: int, frames: int, warmup: int = 2) -> list[float]:
    """Seconds per frame (warp + network + probabilities) of `frames` timed frames."""
    configure_threads(threads)
    camera = AV2_RING_FRONT_CENTER.scaled(0.25)
    image = np.random.default_rng(0).integers(0, 255, (camera.height_px, camera.width_px, 3), dtype=np.uint8)
    times = []
    for i in range(frames + warmup):
        t = time.perf_counter()
        predictor.probabilities([predictor.warp(image, camera)])
        if i >= warmup:
            times.append(time.perf_counter() - t)
    return times


def time_streams(predictor: Predictor, frames: int, warmup: int = 2) -> list[float]:
    """Seconds per frame of `frames` frames run `predictor.streams` at a time: the whole
    wall time over the frames, once per call (a throughput, the same value `frames` times)."""
    configure_threads(predictor.streams)
    camera = AV2_RING_FRONT_CENTER.scaled(0.25)
    image = np.random.default_rng(0).integers(0, 255, (camera.height_px, camera.width_px, 3), dtype=np.uint8)

    def one(_: int) -> np.ndarray:
        return predictor.probabilities([predictor.warp(image, camera)])

    list(ordered_map(one, range(warmup * predictor.streams), predictor.streams))
    t = time.perf_counter()
    list(ordered_map(one, range(frames), predictor.streams))
    return [(time.perf_counter() - t) / frames] * frames


def summary(times: list[float]) -> dict:
    ms = np.array(times) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "frames_per_s": round(1e3 / float(np.median(ms)), 1), "frames": len(ms)}


def time_paper(frames: int, threads: int) -> dict:
    """The paper config with random weights, eager (speed does not depend on the weights)."""
    configure_threads(threads)
    paper = load_model_config("ftvp_paper")
    torch.manual_seed(0)
    model, warp = FTVP(paper).eval(), InputWarp(paper.input)
    camera = AV2_RING_FRONT_CENTER.scaled(0.25)
    image = np.random.default_rng(0).integers(0, 255, (camera.height_px, camera.width_px, 3), dtype=np.uint8)
    times = []
    with torch.inference_mode():
        for i in range(frames + 1):
            t = time.perf_counter()
            torch.sigmoid(model(images_to_tensor([warp(image, camera)])).logits).numpy()
            if i >= 1:
                times.append(time.perf_counter() - t)
    return summary(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=None)
    parser.add_argument("--frames", type=int, default=20, help="timed frames per configuration and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    parser.add_argument("--backends", default="torch,onnx")
    parser.add_argument("--streams", type=int, default=0, help="also time ONNX Runtime, N one-thread runs at once")
    parser.add_argument("--load", action="store_true", help="also time with one competing busy process")
    parser.add_argument("--omp-default", action="store_true", help="libgomp's default wait policy (see above)")
    parser.add_argument("--paper-frames", type=int, default=0, help="also time the paper config (eager)")
    parser.add_argument("--against", default=None, help="also time these weights, interleaved")
    args = parser.parse_args()
    counts = [int(t) for t in args.threads.split(",")]
    backends = args.backends.split(",")
    predictors = {(b, f"{n}t"): Predictor(args.weights, backend=b, threads=n) for b in backends for n in counts}
    if args.against:
        predictors |= {(f"against/{b}", f"{n}t"): Predictor(args.against, backend=b, threads=n)
                       for b in backends for n in counts}
    if args.streams > 1:
        predictors[("onnx", f"{args.streams}x1t")] = Predictor(args.weights, backend="onnx", threads=args.streams,
                                                                streams=args.streams)
    modes = ["idle", "load"] if args.load else ["idle"]
    times: dict[tuple[str, str, str], list[float]] = {(m, b, n): [] for m in modes for b, n in predictors}
    for _ in range(args.rounds):
        for mode in modes:
            with busy_processes() if mode == "load" else contextlib.nullcontext():
                for (b, n), predictor in predictors.items():
                    times[(mode, b, n)] += (time_streams(predictor, args.frames) if "x" in n
                                            else time_frames(predictor, int(n[:-1]), args.frames))
    results = {f"{m}/{b}/{n}": summary(t) for (m, b, n), t in times.items()}
    med = {k: v["median_ms"] for k, v in results.items()}
    ratios = {}
    for m in modes:
        for n in counts:
            if "torch" in backends and "onnx" in backends:
                ratios[f"{m}/{n}t onnx/torch"] = round(med[f"{m}/onnx/{n}t"] / med[f"{m}/torch/{n}t"], 3)
        if args.streams > 1 and f"{m}/onnx/{args.streams}t" in med:
            ratios[f"{m}/onnx {args.streams}x1t/{args.streams}t"] = round(
                med[f"{m}/onnx/{args.streams}x1t"] / med[f"{m}/onnx/{args.streams}t"], 3)
    if args.against:
        for m in modes:
            for b in backends:
                for n in counts:
                    ratios[f"{m}/{b}/{n}t against/weights"] = round(med[f"{m}/against/{b}/{n}t"]
                                                                    / med[f"{m}/{b}/{n}t"], 3)
    if args.load:
        for b, n in predictors:
            ratios[f"{b}/{n} load/idle"] = round(med[f"load/{b}/{n}"] / med[f"idle/{b}/{n}"], 2)
    first = next(iter(predictors.values()))
    result = {"benchmark": "predict_speed", "batch": 1, "rounds": args.rounds, "cpus": os.cpu_count(),
              "affinity": len(os.sched_getaffinity(0)), "loadavg_at_end": os.getloadavg()[0],
              "omp_wait_policy": first.thread_policy.omp_wait_policy,
              "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
              "weights": str(first.weights), "ms_per_frame": results, "ratios": ratios}
    if args.against:
        result["against"] = args.against
    if args.paper_frames:
        result["ftvp_paper_eager"] = time_paper(args.paper_frames, max(counts))
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
