"""Inference backends of the Predictor: eager torch, or ONNX Runtime.

Both take the (B, 3, H, W) float input batch, and optionally (B, C) logit offsets per
view (the extra offsets of each view's camera, hdmap.model.calibration.view_offsets:
subtracted from the final logits before the sigmoid, in the graph), and return
(B, C, S, S) float32 probabilities. The ONNX model is exported from the loaded checkpoint on first use and
cached in a user cache folder, not beside the checkpoint: the shipped weights live inside
the installed package, which may be read-only. The cache file is keyed by the checkpoint's
content hash, the torch/onnx versions, the opset and the model config, written atomically
(temporary file, then os.replace) with a digest beside it; a stale key misses, and a file
that fails its digest or does not load is exported again. Where the cache folder cannot be
written, the model is exported in memory for the process alone.

Export uses torch's TorchScript-based exporter (`dynamo=False`): it needs only the `onnx`
package, where the default torch.export-based exporter also needs `onnxscript` and its
dependencies. Every fresh export is checked against eager torch on one random batch.

Both run the inference form of the network (hdmap.model.inference.fuse_for_inference):
batch norm folded into the convolutions, no deep-supervision heads or cycle loss; eager
torch also runs it in channels_last with oneDNN's fused convolution ops. The outputs are
those of the plain eval FTVP within 1e-4 (the export check holds the ONNX model to it).

"auto" picks ONNX Runtime (CPU default, 2 cores: 23.6 ms per frame against 39.3 ms for
the eager inference form, 62.8 ms for the plain eager model before it, which also took
63 ms against ONNX's 31 ms with one competing busy process: benchmarks/predict_speed.py;
ftvp_paper at 1024 x 1024: 322 ms against 422 and 684 ms, benchmarks/paper_speed.py) and
falls back to torch, with a warning, where onnxruntime/onnx are missing or the export fails.
The environment variable HDMAP_BACKEND (torch or onnx) sets what "auto" means, e.g. to run
the whole test suite on one backend: `HDMAP_BACKEND=torch python -m pytest`.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
import logging
import os
import uuid
import warnings
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from hdmap.config import to_dict
from hdmap.errors import ConfigError
from hdmap.model.ftvp import FTVP
from hdmap.model.inference import InferenceFTVP, fuse_for_inference
from hdmap.threads import default_threads, ort_session_options

log = logging.getLogger(__name__)

BACKENDS = ("auto", "torch", "onnx")
BACKEND_ENV = "HDMAP_BACKEND"
OPSET = 18
# Bump when _ProbabilityModel, the exported inference module (hdmap.model.inference) or the
# export arguments change: it is part of the cache key. 2: the BN-folded inference module;
# 3: the per-view offsets input.
EXPORT_REVISION = 3
CACHE_ENTRIES = 8                          # newest exported models kept in the cache folder
_ATOL = 1e-4                                # export check: largest probability difference


class Backend(Protocol):
    name: str
    streams: int  # calls that may run at once, from as many threads (`ordered_map`), to advantage

    def __call__(self, images: torch.Tensor, offsets: np.ndarray | None = None) -> np.ndarray:
        """(B, 3, H, W) float in [0, 1], (B, C) logit offsets or None (none) -> (B, C, S, S)
        float32 probabilities."""
        ...


def _shifted(logits: torch.Tensor, offsets: np.ndarray | None) -> torch.Tensor:
    """(B, C, S, S) logits less each view's (B, C) offsets (as they are where None)."""
    if offsets is None:
        return logits
    return logits - torch.from_numpy(offsets).to(logits.device, logits.dtype)[:, :, None, None]


class TorchBackend:
    """Eager torch, under inference_mode, running `fuse_for_inference(model)`: a snapshot
    of the model's weights taken here (later changes to `model` do not reach it).

    Args:
        model: the network.
        optimize: False runs `model` itself (the reference the optimised form is held to).
    """

    name = "torch"
    streams = 1  # torch's intra-op pool is the process's: one call at a time uses it all

    def __init__(self, model: FTVP, optimize: bool = True):
        self.model = model
        self.inference: InferenceFTVP | None = None
        if optimize:
            try:
                self.inference = fuse_for_inference(model)
            except (ValueError, RuntimeError) as err:   # an unsupported layer: the plain model
                log.warning("config %r: no inference form of the network (%s); running it as is",
                            model.config.name, err)

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor, offsets: np.ndarray | None = None) -> np.ndarray:
        logits = self.inference(images) if self.inference is not None else self.model(images).logits
        return torch.sigmoid(_shifted(logits, offsets)).numpy()


class CudaBackend:
    """Eager torch on a CUDA device: the plain eval model (the inference form's fused ops
    are oneDNN's, CPU only) in float32, so GPU maps equal CPU maps to rounding."""

    name = "torch-cuda"
    streams = 1

    def __init__(self, model: FTVP, device: torch.device):
        self.device = device
        self.model = model.to(device).eval()

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor, offsets: np.ndarray | None = None) -> np.ndarray:
        logits = self.model(images.to(self.device, non_blocking=True)).logits
        return torch.sigmoid(_shifted(logits, offsets)).float().cpu().numpy()


class OnnxBackend:
    """ONNX Runtime on the CPU, with the thread policy's session options.

    Args:
        model_bytes: the ONNX model.
        threads: threads in all (None: the policy's default).
        source: where the model came from (for messages).
        streams: calls meant to run at once from as many threads (a session may be run
            concurrently); each gets `threads // streams` intra-op threads. On 2 cores two
            one-thread calls give 1.35x the frames/s of one two-thread call: a run of the
            CPU default's small layers leaves its second thread idle much of the time
            (benchmarks/predict_speed.py, "streams").
    """

    name = "onnx"

    def __init__(self, model_bytes: bytes, threads: int | None, source: str = "model", streams: int = 1):
        import onnxruntime as ort

        self.streams = max(1, int(streams))
        per_call = max(1, (threads or default_threads()) // self.streams)
        self.session = ort.InferenceSession(model_bytes, ort_session_options(per_call),
                                            providers=["CPUExecutionProvider"])
        self.input_name, self.offsets_name = (i.name for i in self.session.get_inputs())
        self.classes = self.session.get_inputs()[1].shape[1]
        self.source = source

    def __call__(self, images: torch.Tensor, offsets: np.ndarray | None = None) -> np.ndarray:
        batch = np.ascontiguousarray(images.detach().numpy(), dtype=np.float32)
        shift = (np.zeros((len(batch), self.classes), np.float32) if offsets is None
                 else np.ascontiguousarray(offsets, dtype=np.float32))
        return self.session.run(None, {self.input_name: batch, self.offsets_name: shift})[0]


class _ProbabilityModel(torch.nn.Module):
    """The exported graph: (images, per-view offsets) -> sigmoid of the final logits of the
    BN-folded inference form in plain aten ops (no side heads or cycle loss), less the offsets."""

    def __init__(self, model: FTVP):
        super().__init__()
        self.model = fuse_for_inference(model, fused_ops=False)

    def forward(self, images: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.model(images) - offsets[:, :, None, None])


def cache_dir() -> Path:
    """$XDG_CACHE_HOME/hdmap, or ~/.cache/hdmap."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hdmap"


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_key(weights: Path, model: FTVP) -> dict[str, Any]:
    """What the exported file depends on; its hash names the cache entry."""
    from importlib.metadata import version  # the onnx version without importing onnx (a second)

    return {"checkpoint_sha256": _file_sha256(weights), "torch": torch.__version__, "onnx": version("onnx"),
            "opset": OPSET, "revision": EXPORT_REVISION, "config": to_dict(model.config)}


def export_onnx(model: FTVP) -> bytes:
    """The ONNX model (opset 18, dynamic batch) of `model`'s inference form, inputs
    "images" (B, 3, H, W) and "offsets" (B, C), checked against the plain eval model in
    eager torch.

    Raises:
        ConfigError: the export fails or disagrees with eager torch.
    """
    cfg = model.config.input
    generator = torch.Generator().manual_seed(0)
    sample = torch.rand(2, 3, cfg.height_px, cfg.width_px, generator=generator)
    offsets = torch.rand(2, len(model.classes), generator=generator) * 4 - 2
    model.eval()
    try:
        wrapper = _ProbabilityModel(model).eval()
    except ValueError as err:   # a layer the inference form does not know
        raise ConfigError(f"config {model.config.name!r}: ONNX export failed ({err})") from err
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter announces its deprecation on every call.
        warnings.simplefilter("ignore", category=DeprecationWarning)
        warnings.simplefilter("ignore", category=FutureWarning)
        try:
            torch.onnx.export(wrapper, (sample, offsets), buffer, dynamo=False, opset_version=OPSET,
                              input_names=["images", "offsets"], output_names=["probabilities"],
                              dynamic_axes={"images": {0: "batch"}, "offsets": {0: "batch"},
                                            "probabilities": {0: "batch"}})
        except Exception as err:  # the exporter raises many types for an unsupported graph
            # The first line says why; the rest is a dump of the traced graph.
            reason = str(err).strip().splitlines()[0][:300] if str(err).strip() else ""
            raise ConfigError(f"config {model.config.name!r}: ONNX export failed "
                              f"({type(err).__name__}: {reason})") from err
    data = buffer.getvalue()
    with torch.inference_mode():
        expected = torch.sigmoid(model(sample).logits - offsets[:, :, None, None]).numpy()
    try:
        got = OnnxBackend(data, threads=None)(sample, offsets.numpy())
    except Exception as err:  # onnxruntime's errors derive from Exception only
        raise ConfigError(f"config {model.config.name!r}: ONNX Runtime cannot run the export "
                          f"({type(err).__name__}: {err})") from err
    error = float(np.abs(got - expected).max())
    if got.shape != expected.shape or not error <= _ATOL:
        raise ConfigError(f"config {model.config.name!r}: the ONNX export differs from torch by {error:.2g}")
    return data


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _prune(folder: Path, keep: int) -> None:
    entries = sorted(folder.glob("ftvp-*.onnx"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[keep:]:
        for path in (old, old.with_suffix(".json")):
            path.unlink(missing_ok=True)


def cached_onnx(weights: Path, model: FTVP, folder: Path | None = None,
                force: bool = False) -> tuple[bytes, Path | None]:
    """The ONNX model of the checkpoint `weights` (loaded as `model`), from the cache or
    freshly exported into it.

    Args:
        weights: the checkpoint file (its bytes key the cache entry).
        model: the network loaded from it.
        folder: cache folder (default `cache_dir()`).
        force: export again even if the cache holds an intact entry.

    Returns:
        (model bytes, cache file or None where the cache could not be written).
    """
    folder = Path(folder) if folder is not None else cache_dir()
    key = cache_key(Path(weights), model)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:32]
    path = folder / f"ftvp-{digest}.onnx"
    meta = path.with_suffix(".json")
    try:
        data = path.read_bytes()
        recorded = json.loads(meta.read_text())
        if not force and recorded.get("sha256") == hashlib.sha256(data).hexdigest():
            os.utime(path)                                   # recently used: pruned last
            return data, path
        if not force:
            log.warning("%s: cached ONNX model does not match its digest; exporting it again", path)
    except FileNotFoundError:
        pass
    except (OSError, ValueError) as err:
        log.warning("%s: unreadable ONNX cache entry (%s); exporting it again", path, err)
    data = export_onnx(model)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, data)
        _write_atomic(meta, json.dumps({"sha256": hashlib.sha256(data).hexdigest(), "key": key,
                                        "weights": str(weights)}, indent=2, default=str).encode())
        _prune(folder, CACHE_ENTRIES)
    except OSError as err:
        log.warning("%s: cannot write the ONNX cache (%s); using the export in memory", folder, err)
        return data, None
    return data, path


def auto_backend() -> str:
    """What "auto" stands for: HDMAP_BACKEND where set, else "auto" (ONNX Runtime, or torch
    where it cannot run the model)."""
    value = os.environ.get(BACKEND_ENV, "").strip()
    if not value:
        return "auto"
    if value not in BACKENDS:
        raise ConfigError(f"{BACKEND_ENV}={value!r}; expected one of {list(BACKENDS)}")
    return value


def make_backend(name: str, model: FTVP, weights: Path, threads: int | None,
                 device: torch.device | None = None, streams: int = 1) -> Backend:
    """The backend `name` ("auto", "torch" or "onnx") for `model`, loaded from `weights`,
    on `device` (the CPU by default; on CUDA the network runs in torch). `streams`: calls
    the caller will run at once (ONNX Runtime splits `threads` among them; torch backends
    run one at a time, their `streams` is 1).

    Raises:
        ConfigError: an unknown name; "onnx" without onnxruntime/onnx, when the model
            cannot be exported, or on CUDA (hdmap installs ONNX Runtime's CPU build).
    """
    if name not in BACKENDS:
        raise ConfigError(f"backend {name!r}; expected one of {list(BACKENDS)}")
    if name == "auto":
        name = auto_backend()
    if device is not None and device.type == "cuda":
        if name == "onnx":
            raise ConfigError("backend 'onnx' runs on the CPU only here; use --backend torch (or auto) on CUDA")
        return CudaBackend(model, device)
    if name == "torch":
        return TorchBackend(model)
    # Looked up, not imported: `import onnx` alone costs a second, and only an export (a
    # cache miss) needs it.
    missing = [m for m in ("onnxruntime", "onnx") if importlib.util.find_spec(m) is None]
    if missing:
        if name == "onnx":
            raise ConfigError(f"backend 'onnx' needs the onnxruntime and onnx packages (missing: {missing})")
        log.warning("%s not installed; running the network in torch", " and ".join(missing))
        return TorchBackend(model)
    try:
        data, path = cached_onnx(weights, model)
        try:
            return OnnxBackend(data, threads, source=str(path) if path else "memory", streams=streams)
        except Exception as err:  # onnxruntime's errors derive from Exception only
            # An entry that passed its digest but does not load (e.g. another onnxruntime).
            log.warning("%s: cached ONNX model does not load (%s); exporting it again", path, err)
            data, path = cached_onnx(weights, model, force=True)
            return OnnxBackend(data, threads, source=str(path) if path else "memory", streams=streams)
    except ConfigError as err:
        if name == "onnx":
            raise ConfigError(f"{weights}: {err}") from err
        log.warning("%s: %s; running the network in torch", weights, err)
        return TorchBackend(model)
