"""Cost per training frame of the input path, by where the conversion to float, the colour
jitter and the mirroring run: on the host (as before) or on the training device (`hdmap train`).

    python benchmarks/train_input_speed.py [--frames 80] [--batch-size 8 32] [--rounds 5]
                                           [--device cpu|cuda] [--no-load]

Simulates one log into a temporary folder and caches it at cpu_hdmap's input (256 x 256, 5
classes on the 256 x 256 grid). Then, on one thread, for each batch size, medians over all
batches of `--rounds` epochs, in ms a frame:
- `read`: the cache's memmap gather of a batch (a loader worker's);
- host placement: `to_tensors` (float) in the worker; jitter and mirror in the main process;
  then the floats' copy to the device;
- device placement: `raw_tensors` (uint8) in the worker; the main process copies uint8 to
  the device, where `network_input`, the jitter and the mirroring run.
`main_host_ms` is what the main process spends on the host for a frame: with a GPU it
bounds the training steps (the rest is asynchronous there). On a CPU-only machine the
device is the CPU, so the device placement's device work is host work too (`device_ms`).
`sent_bytes` is a frame's bytes through the workers' shared memory and onto the device.
Runs once idle and once beside one busy process (`--no-load` skips it). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from busy import busy_processes


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_placements(frames, batch: int, rounds: int, device: torch.device) -> dict:
    from hdmap.train import TrainConfig, colour_jitter, mirror_batch, network_input, raw_tensors, to_tensors

    cfg = TrainConfig(epochs=1, batch_size=batch, lr=1e-4, every=1, threads=1, workers=0, device=device.type)
    generator = torch.Generator().manual_seed(0)
    times: dict[str, list[float]] = {k: [] for k in ("read", "host_worker", "host_main", "device_worker",
                                                       "device_main_host", "device_device")}
    sent = {}
    for r in range(rounds):
        order = torch.randperm(len(frames), generator=torch.Generator().manual_seed(r)).numpy()
        for s in range(0, len(order) - batch + 1, batch):
            t0 = time.perf_counter()
            raw = frames.read(order[s:s + batch])
            t1 = time.perf_counter()
            # Host placement: floats from the worker, jitter and mirror here, then the copy.
            images, masks, valid = to_tensors(*raw)
            t2 = time.perf_counter()
            images = colour_jitter(images, generator, cfg)
            images, masks, valid = mirror_batch(images, masks, valid, generator, 0.5)
            host_sent = [t.to(device, non_blocking=True) for t in (images, masks, valid)]
            _sync(device)
            t3 = time.perf_counter()
            # Device placement: uint8 from the worker, everything after the copy on the device.
            packed = raw_tensors(*raw)
            t4 = time.perf_counter()
            on_device = [t.to(device, non_blocking=True) for t in packed]
            t5 = time.perf_counter()
            images, masks, valid = network_input(*on_device)
            images = colour_jitter(images, generator, cfg)
            images, masks, valid = mirror_batch(images, masks, valid, generator, 0.5)
            _sync(device)
            t6 = time.perf_counter()
            for key, seconds in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5), strict=True):
                times[key].append(seconds / batch)
            sent = {"host": sum(t.nbytes for t in host_sent) // batch, "device": sum(t.nbytes for t in packed) // batch}
    ms = {k: round(float(np.median(v)) * 1e3, 3) for k, v in times.items()}
    return {"batch_size": batch, "batches": len(times["read"]), "read_ms": ms["read"],
            "host_placement": {"worker_ms": ms["host_worker"], "main_host_ms": ms["host_main"],
                               "sent_bytes": sent["host"]},
            "device_placement": {"worker_ms": ms["device_worker"], "main_host_ms": ms["device_main_host"],
                                 "device_ms": ms["device_device"], "sent_bytes": sent["device"]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=80, help="frames of the simulated log")
    parser.add_argument("--batch-size", type=int, nargs="+", default=[8, 32])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--no-load", action="store_true", help="Skip the rounds beside a busy process.")
    args = parser.parse_args()

    from hdmap.data.simulate.log import SimulationConfig, simulate_log
    from hdmap.model.config import load_model_config
    from hdmap.train import cache_frames

    torch.set_num_threads(1)
    device = torch.device(args.device)
    with tempfile.TemporaryDirectory(prefix="hdmap-train-input-") as tmp:
        log = Path(tmp) / "sim-4100"
        simulate_log(log, SimulationConfig(seed=4100, frames=args.frames), preview=False)
        frames = cache_frames([log], load_model_config("cpu_hdmap"), 1, Path(tmp) / "cache")
        time_placements(frames, args.batch_size[0], 1, device)     # warm-up
        result: dict = {"frames": len(frames), "device": str(device), "threads": 1,
                        "idle": [time_placements(frames, b, args.rounds, device) for b in args.batch_size]}
        if not args.no_load:
            with busy_processes():
                result["with_one_busy_process"] = [time_placements(frames, b, args.rounds, device)
                                                   for b in args.batch_size]
    json.dump(result, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
