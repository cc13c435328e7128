"""Forward-pass speed of the paper config (and the CPU default): today's eager network
against its inference form (hdmap.model.inference) and ONNX Runtime, at batch 1.

    python benchmarks/paper_speed.py [--configs ftvp_paper,cpu_default] [--threads 1,2]
        [--rounds 3] [--frames 0] [--variants all] [--no-onnx]

The paper config has random weights (speed does not depend on them; the BN statistics
are randomised so that folding is not trivial); the CPU default runs the shipped weights.
Each figure is the forward pass alone (a prepared (1, 3, H, W) input; probabilities out),
in milliseconds. The variants are timed interleaved: each round runs every thread count,
and for each makes `frames` passes over the variants, one forward of each in turn, so that
a change in the machine's load touches all of them; each figure is the median over all
rounds. Variants:

- eager: `FTVP.eval()` as it runs today (NCHW, unfused batch norm, side heads, cycle loss).
- eager_channels_last: the same module and input in channels_last.
- folded_plain: `fuse_for_inference(model, fused_ops=False)`: BN folded, plain aten ops,
  NCHW (what the ONNX exporter traces).
- fused_no_bands / fused_no_prepack / fused_no_subpixel: the inference form without the
  banded stem, without the prepacked oneDNN weights, or with the decoder's upsampling
  and convolution run as they are written (each change measured by its absence).
- fused: `fuse_for_inference(model)`, what TorchBackend runs.
- onnx: ONNX Runtime on the exported inference form (ORT_ENABLE_ALL), what OnnxBackend runs.

Prints JSON: medians, p90s, ratios against eager, and each variant's largest probability
difference from eager on the timed input.
"""

from __future__ import annotations

import hdmap  # noqa: F401 - before torch, so that its PASSIVE wait policy reaches libgomp

# isort: split
import argparse
import copy
import json
import os
import platform
import sys
import time

import numpy as np
import torch

from hdmap.backends import OnnxBackend, export_onnx
from hdmap.model import FTVP, load_model_config
from hdmap.model.checkpoint import default_weights, load_model
from hdmap.model.inference import FusedConv, _UpBlock, fuse_for_inference, fused_ops_available
from hdmap.threads import configure_threads

VARIANTS = ("eager", "eager_channels_last", "folded_plain", "fused_no_bands", "fused_no_prepack",
            "fused_no_subpixel", "fused", "onnx")


def build_model(name: str) -> FTVP:
    if name == "cpu_default":
        return load_model(default_weights())[0]
    torch.manual_seed(0)
    model = FTVP(load_model_config(name)).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
    return model


def _without_prepack(module: torch.nn.Module) -> torch.nn.Module:
    for m in module.modules():
        if isinstance(m, FusedConv):
            m.packed_weight = lambda shape, padding, m=m: m.weight  # the dense weight, every call
    return module


def runners(model: FTVP, variants: list[str], threads: list[int]) -> dict[str, dict[int, object]]:
    """variant -> threads -> callable(images) -> probabilities (numpy)."""
    out: dict[str, dict[int, object]] = {}
    with torch.inference_mode():
        if "eager" in variants:
            out["eager"] = {n: (lambda x: torch.sigmoid(model(x).logits).numpy()) for n in threads}
        if "eager_channels_last" in variants:
            cl = copy.deepcopy(model).to(memory_format=torch.channels_last)
            out["eager_channels_last"] = {n: (lambda x: torch.sigmoid(
                cl(x.contiguous(memory_format=torch.channels_last)).logits).contiguous().numpy()) for n in threads}
        if "folded_plain" in variants:
            plain = fuse_for_inference(model, fused_ops=False)
            out["folded_plain"] = {n: (lambda x: torch.sigmoid(plain(x)).numpy()) for n in threads}
        if fused_ops_available():
            if "fused_no_bands" in variants:
                nb = fuse_for_inference(model)
                nb.encoder.stem.banded = False
                out["fused_no_bands"] = {n: (lambda x: torch.sigmoid(nb(x)).numpy()) for n in threads}
            if "fused_no_prepack" in variants:
                npk = _without_prepack(fuse_for_inference(model))
                out["fused_no_prepack"] = {n: (lambda x: torch.sigmoid(npk(x)).numpy()) for n in threads}
            if "fused_no_subpixel" in variants:
                _UpBlock.SUBPIXEL = False
                try:
                    nsp = fuse_for_inference(model)
                finally:
                    _UpBlock.SUBPIXEL = True
                out["fused_no_subpixel"] = {n: (lambda x: torch.sigmoid(nsp(x)).numpy()) for n in threads}
            if "fused" in variants:
                fused = fuse_for_inference(model)
                out["fused"] = {n: (lambda x: torch.sigmoid(fused(x)).numpy()) for n in threads}
    if "onnx" in variants:
        t = time.perf_counter()
        data = export_onnx(model)
        print(f"{model.config.name}: ONNX export and check {time.perf_counter() - t:.1f} s",
              file=sys.stderr, flush=True)
        out["onnx"] = {n: OnnxBackend(data, n) for n in threads}
    return out


def summary(times: list[float]) -> dict:
    ms = np.array(times) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "runs": len(ms)}


def bench(name: str, variants: list[str], threads: list[int], rounds: int, frames: int) -> dict:
    model = build_model(name)
    cfg = model.config.input
    images = torch.rand(1, 3, cfg.height_px, cfg.width_px, generator=torch.Generator().manual_seed(1))
    run = runners(model, variants, threads)
    names = [v for v in variants if v in run]
    times: dict[tuple[str, int], list[float]] = {(v, n): [] for v in names for n in threads}
    diffs = {}
    with torch.inference_mode():
        for n in threads:                          # warm-up (and oneDNN's weight packing)
            configure_threads(n)
            reference = run["eager"][n](images) if "eager" in run else None
            for v in names:
                got = run[v][n](images)
                if reference is not None:
                    diffs[v] = max(diffs.get(v, 0.0), float(np.abs(got - reference).max()))
        for _ in range(rounds):
            for n in threads:
                configure_threads(n)
                for _ in range(frames):
                    for v in names:
                        t = time.perf_counter()
                        run[v][n](images)
                        times[(v, n)].append(time.perf_counter() - t)
    ms = {f"{n}t/{v}": summary(t) for (v, n), t in times.items()}
    ratios = {}
    for n in threads:
        base = ms.get(f"{n}t/eager", {}).get("median_ms")
        for v in names:
            if base and v != "eager":
                ratios[f"{n}t eager/{v}"] = round(base / ms[f"{n}t/{v}"]["median_ms"], 3)
    return {"input": [cfg.width_px, cfg.height_px], "frames_per_round": frames, "ms": ms,
            "speedup_vs_eager": ratios, "max_abs_probability_diff_vs_eager": {k: float(f"{v:.3g}")
                                                                               for k, v in diffs.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="ftvp_paper,cpu_default")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--frames", type=int, default=0,
                        help="forwards per variant and round (0: 2 for ftvp_paper, 20 for cpu_default)")
    parser.add_argument("--variants", default="all", help=f"comma-separated subset of {','.join(VARIANTS)}")
    parser.add_argument("--no-onnx", action="store_true")
    args = parser.parse_args()
    variants = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
    if args.no_onnx and "onnx" in variants:
        variants.remove("onnx")
    threads = [int(t) for t in args.threads.split(",")]
    result = {"benchmark": "paper_speed", "batch": 1, "rounds": args.rounds, "cpus": os.cpu_count(),
              "affinity": len(os.sched_getaffinity(0)), "machine": platform.processor() or platform.machine(),
              "torch": torch.__version__, "fused_ops": fused_ops_available(), "configs": {}}
    for name in args.configs.split(","):
        frames = args.frames or (2 if name == "ftvp_paper" else 20)
        result["configs"][name] = bench(name, variants, threads, args.rounds, frames)
    result["loadavg_at_end"] = os.getloadavg()[0]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
