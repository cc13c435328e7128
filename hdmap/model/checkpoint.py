"""Checkpoints: {format, model, config, epoch, metrics, ...} written atomically, read as
untrusted input (weights_only=True, strict loading)."""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from hdmap.config import from_dict, to_dict
from hdmap.errors import ConfigError, CorruptFileError, MissingFileError
from hdmap.model.config import ModelConfig
from hdmap.model.ftvp import FTVP
from hdmap.shipped import default_weights  # noqa: F401 - re-exported

FORMAT = "hdmap-ftvp-1"


def save_checkpoint(path: Path, model: FTVP, *, epoch: int, metrics: dict[str, Any],
                    extra: dict[str, Any] | None = None, half: bool = False) -> None:
    """Write atomically (temporary file, then rename). `half` stores float weights as
    float16 (the shipped weights); they are cast back to float32 on load."""
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().clone()
             for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "model": state, "config": to_dict(model.config), "epoch": int(epoch),
               "metrics": metrics, **(extra or {})}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # Ctrl-C or a full disk mid-save: no half file is left
        raise


def save_with_entry(source: Path, out: Path, key: str, value: Any) -> None:
    """Write checkpoint `source` again as `out`, with its payload's `key` set to `value`
    (what `hdmap model fit-lines` and `calibrate` add): the weights bit for bit, packed
    float16 weights staying packed, every other entry kept."""
    model, payload = load_model(source)
    extra = {k: v for k, v in payload.items() if k not in ("format", "model", "config", "epoch", "metrics")}
    extra[key] = value
    save_checkpoint(out, model, epoch=payload["epoch"], metrics=payload.get("metrics", {}), extra=extra,
                    half=is_packed(payload))


def is_packed(payload: dict[str, Any]) -> bool:
    """Whether a checkpoint's weights are stored in float16 (`hdmap model pack`)."""
    return any(v.dtype == torch.float16 for v in payload["model"].values())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint's payload, checked for its format and for finite weights.

    The file is untrusted input: `weights_only=True` unpickles only tensors and plain
    values, so a pickle that would call code (via `__reduce__`) is refused unrun.

    Raises:
        MissingFileError: no such file.
        CorruptFileError: not a PyTorch checkpoint, one that pickles code or foreign
            objects, not hdmap's format, or a weight tensor holds NaN or infinity.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: weights file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a damaged or foreign file
        reason = _torch_reason(err)
        if "Unsupported global" in reason:
            raise CorruptFileError(
                f"{path}: refused to unpickle it ({reason}); an hdmap checkpoint holds only tensors "
                "and plain values, and this one would create objects or run code") from err
        raise CorruptFileError(f"{path}: not a readable PyTorch checkpoint ({reason})") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CorruptFileError(f"{path}: not an hdmap FTVP checkpoint (expected format {FORMAT!r})")
    for key in ("model", "config", "epoch"):
        if key not in payload:
            raise CorruptFileError(f"{path}: checkpoint lacks {key!r}")
    state = payload["model"]
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise CorruptFileError(f"{path}: 'model' must map parameter names to tensors")
    if not isinstance(payload["config"], dict):
        raise CorruptFileError(f"{path}: 'config' must be a table of model settings")
    for name, tensor in state.items():
        # One NaN weight turns every prediction into NaN, which fusion would then spread.
        if (tensor.is_floating_point() or tensor.is_complex()) and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise CorruptFileError(f"{path}: tensor {name!r} has {bad} NaN or infinite values; "
                                   "expected finite weights")
    return payload


def _torch_reason(err: Exception) -> str:
    """The useful line of a torch.load error (its weights-only messages run to a page)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err))
    found = re.search(r"WeightsUnpickler error:(.*?)(?:\. Please|Check the documentation|$)", text, re.S)
    detail = " ".join((found.group(1) if found else text).split())
    if isinstance(err, EOFError) and not detail:
        detail = "the file ends early (empty or truncated)"
    return f"{type(err).__name__}: {detail}" if detail else type(err).__name__


def checkpoint_config(payload: dict[str, Any], path: Path) -> ModelConfig:
    return from_dict(ModelConfig, payload["config"], f"{path} (config)")


def load_model(path: Path, expected: ModelConfig | None = None, *,
               input_may_differ: bool = False) -> tuple[FTVP, dict[str, Any]]:
    """Build the network of the checkpoint's config and load its weights strictly.

    With `expected`, a checkpoint trained for another config is an error that names both.
    `input_may_differ` accepts another input camera (fine-tuning onto new input images,
    e.g. rectified ones): the network itself must still be the same.
    """
    payload = load_checkpoint(path)
    config = checkpoint_config(payload, path)
    if expected is not None and input_may_differ:
        expected = replace(expected, input=config.input)
    if expected is not None and expected != config:
        diff = {k: (v, getattr(config, k)) for k, v in to_dict(expected).items() if to_dict(config)[k] != v}
        raise ConfigError(f"{path}: checkpoint was trained with config {config.name!r}, not {expected.name!r}; "
                          f"differences (expected, checkpoint): {diff}")
    model = FTVP(config)
    try:
        model.load_state_dict(payload["model"], strict=True)
    except RuntimeError as err:
        raise ConfigError(f"{path}: weights do not fit config {config.name!r}: {err}") from err
    return model.eval(), payload
