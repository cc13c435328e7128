"""Cost of scoring validation frames (`hdmap.metrics.SegmentationMetrics`), by where the
counting runs: numpy on the host, frame by frame (`update`, what `hdmap eval` and CPU
training use), or torch on the tensors' device, a batch at once (`update_batch`, what
training uses on CUDA, where only the counts come back to the host).

    python benchmarks/scoring_speed.py [--batches 6] [--batch-size 8] [--rounds 3]
                                       [--device cpu|cuda] [--no-load]

Random batches at cpu_hdmap's output (5 classes on the 256 x 256 grid), a class without
foreground among them. Both paths score the same batches; `same_summary` says whether
their summaries are equal to the last digit. Medians over all batches of `--rounds`
rounds, in ms a frame, at the process's thread count; once idle and once beside one busy
process (`--no-load` skips it). On CUDA, `torch_ms` includes the copy of the masks to the
device and of the counts back, and `numpy_ms` the copy of the probabilities to the host.
Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from busy import busy_processes

from hdmap.metrics import SegmentationMetrics


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def score(batches, rounds: int, device: torch.device) -> dict:
    classes = tuple(f"class{c}" for c in range(batches[0][0].shape[1]))
    frames = batches[0][0].shape[0]
    times: dict[str, list[float]] = {"numpy_ms": [], "torch_ms": []}
    same = True
    for _ in range(rounds):
        by_numpy, by_torch = SegmentationMetrics(classes), SegmentationMetrics(classes)
        for probs, masks, visible in batches:
            on_device = probs.to(device)
            _sync(device)
            t = time.perf_counter()
            for p, m, v in zip(on_device.cpu().numpy(), masks.numpy().astype(bool), visible.numpy(), strict=True):
                by_numpy.update(p, m, v)
            times["numpy_ms"].append((time.perf_counter() - t) / frames * 1e3)
            t = time.perf_counter()
            by_torch.update_batch(on_device, masks.to(device), visible.to(device))
            times["torch_ms"].append((time.perf_counter() - t) / frames * 1e3)
        same &= json.dumps(by_numpy.summary(), sort_keys=True) == json.dumps(by_torch.summary(), sort_keys=True)
    return {**{k: round(float(np.median(v)), 3) for k, v in times.items()}, "same_summary": same}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--no-load", action="store_true", help="Skip the rounds beside a busy process.")
    args = parser.parse_args()
    device = torch.device(args.device)
    rng = np.random.default_rng(0)
    batches = []
    for _ in range(args.batches):
        probs = rng.random((args.batch_size, 5, 256, 256), dtype=np.float32) ** 3
        masks = rng.random(probs.shape) < 0.1 + 0.3 * probs     # truth that agrees in part
        masks[:, -1] = False                                     # a class without foreground
        visible = rng.random((args.batch_size, 256, 256)) < 0.7
        batches.append((torch.from_numpy(probs), torch.from_numpy(masks.astype(np.uint8)),
                        torch.from_numpy(visible)))
    result = {"device": args.device, "threads": torch.get_num_threads(), "batch_size": args.batch_size,
              "idle": score(batches, args.rounds, device)}
    if not args.no_load:
        with busy_processes():
            result["with_one_busy_process"] = score(batches, args.rounds, device)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
