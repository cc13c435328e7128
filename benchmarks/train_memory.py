"""Peak memory of the training data path against the number of logs (2, 4, 8 by default).

    python benchmarks/train_memory.py [--logs 2 4 8] [--frames 40] [--workers 2]

Simulates the logs once into a temporary folder; then, for each count, a fresh process
builds the frame cache of that many logs (CPU default input, 256 x 256) and iterates one
epoch of batches of 8 through the DataLoader, as `hdmap train` does (no network: the
model's memory does not depend on the log count). For contrast, another fresh process
loads the same logs into the in-memory FrameSet of `build_frameset`. Prints JSON: peak
RSS of the main process and of the DataLoader workers, and the cached bytes.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path


def _mb(kb: int) -> float:
    return round(kb / 1024, 1)


def run_cached(logs: list[Path], cache: Path, workers: int) -> dict:
    import torch

    from hdmap.model.config import load_model_config
    from hdmap.train import batch_loader, cache_frames

    config = load_model_config("cpu_default")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    frames = cache_frames(logs, config, 1, cache)
    after_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    order = torch.randperm(len(frames), generator=torch.Generator().manual_seed(0)).numpy()
    batches = [order[i:i + 8] for i in range(0, len(order) - 7, 8)]
    checksum = 0.0
    for images, _, _ in batch_loader(frames, batches, workers):
        checksum += float(images[:, 0, 0, 0].sum())
    cached_bytes = sum(f.stat().st_size for f in cache.rglob("*.npy"))
    return {"frames": len(frames), "cached_MB": round(cached_bytes / 2**20, 1),
            "rss_before_MB": _mb(before), "rss_peak_after_cache_MB": _mb(after_build),
            "rss_peak_main_MB": _mb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss),
            "rss_peak_worker_MB": _mb(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss),
            "batches": len(batches), "checksum": round(checksum, 3)}


def run_in_memory(logs: list[Path]) -> dict:
    from hdmap.model.config import load_model_config
    from hdmap.train import build_frameset

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    frames = build_frameset(logs, load_model_config("cpu_default"))
    return {"frames": len(frames), "rss_before_MB": _mb(before),
            "rss_peak_MB": _mb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--frames", type=int, default=40, help="frames a simulated log")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, cache, *logs = args.child
        paths = [Path(p) for p in logs]
        result = run_in_memory(paths) if kind == "memory" else run_cached(paths, Path(cache), args.workers)
        print(json.dumps(result))
        return

    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    with tempfile.TemporaryDirectory(prefix="hdmap-train-memory-") as tmp:
        root = Path(tmp)
        logs = []
        for i in range(max(args.logs)):
            path = root / "logs" / f"sim-{4000 + i}"
            simulate_log(path, SimulationConfig(seed=4000 + i, frames=args.frames, fps=5.0), preview=False)
            logs.append(path)
        results = []
        for n in args.logs:
            row: dict = {"logs": n}
            for kind in ("cached", "memory"):
                cache = root / f"cache-{n}"
                done = subprocess.run([sys.executable, __file__, "--workers", str(args.workers), "--child", kind,
                                       str(cache), *map(str, logs[:n])], capture_output=True, text=True, check=True)
                row[kind] = json.loads(done.stdout.strip().splitlines()[-1])
            results.append(row)
            print(json.dumps(row), file=sys.stderr)
        print(json.dumps({"frames_per_log": args.frames, "workers": args.workers, "results": results}, indent=1))


if __name__ == "__main__":
    main()
