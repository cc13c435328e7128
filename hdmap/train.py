"""Training the FTVP network on logs with maps and annotations (simulated or real).

Frames are resampled into the network's input camera and labelled once, then held in
memory as uint8 (a few thousand frames fit easily). Each epoch draws a seeded
permutation, so a run — and a resumed run — is deterministic for a given seed.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from hdmap.config import config_path, from_dict, read_toml, to_dict
from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.errors import ConfigError, FormatError
from hdmap.geometry.grid import BevGrid
from hdmap.metrics import SegmentationMetrics
from hdmap.model.checkpoint import load_checkpoint, load_model, save_checkpoint
from hdmap.model.config import ModelConfig, load_model_config
from hdmap.model.ftvp import FTVP
from hdmap.model.losses import ftvp_loss, positive_weights
from hdmap.outputs import FileLock
from hdmap.predict import InputWarp, images_to_tensor
from hdmap.threads import configure_threads
from hdmap.visualize import plot_curves

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Attributes:
        epochs, batch_size: as usual.
        lr, poly_power: Adam learning rate with poly decay lr * (1 - step/steps) ** power.
        seed: seeds the weights, the batch order and the augmentation.
        every: use every n-th frame of each log.
        brightness, contrast, saturation: colour-jitter ranges (factor in [1 - r, 1 + r]).
        threads: threads of torch and OpenCV (hdmap.threads.configure_threads).
        checkpoint_minutes: `last.pt` is also written inside an epoch this often, so a
            killed run resumes at the step it reached (an epoch over many logs takes hours).
    """

    epochs: int = 12
    batch_size: int = 8
    lr: float = 1e-4
    poly_power: float = 0.9
    seed: int = 0
    every: int = 1
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    threads: int = 2
    checkpoint_minutes: float = 10.0


def load_train_config(name_or_path: str | Path, **overrides: Any) -> TrainConfig:
    """The [train] table of a model config file (defaults where absent)."""
    path = config_path(name_or_path)
    return from_dict(TrainConfig, read_toml(path).get("train", {}), f"{path} [train]", **overrides)


@dataclass
class FrameSet:
    """Labelled frames in memory.

    images (N, H, W, 3) uint8 at the input size; masks (N, C, S, S) uint8; visible
    (K, S, S) bool with visible_index (N,) choosing one per frame (one per camera model).
    """

    images: np.ndarray
    masks: np.ndarray
    visible: np.ndarray
    visible_index: np.ndarray
    classes: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.images)

    def class_frequencies(self) -> np.ndarray:
        """(C,) fraction of valid cells that are positive."""
        counts = np.zeros(len(self.classes))
        valid = 0
        for k, vis in enumerate(self.visible):
            sel = self.visible_index == k
            for i in np.flatnonzero(sel):
                counts += self.masks[i][:, vis].sum(axis=1)
            valid += int(vis.sum()) * int(sel.sum())
        return counts / max(valid, 1)

    def batch(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        images = images_to_tensor(list(self.images[index]))
        masks = torch.from_numpy(self.masks[index]).float()
        valid = torch.from_numpy(self.visible[self.visible_index[index]])
        return images, masks, valid


def build_frameset(logs: list[Path], config: ModelConfig, every: int = 1, desc: str = "loading") -> FrameSet:
    """Load and label every `every`-th frame of each log.

    The arrays are allocated once for the frame count the logs announce and filled in
    place: stacking lists at the end would need twice the memory of the set at its peak
    (9.4 GB of arrays for the 240 worlds of the shipped weights' last step).
    """
    classes = class_set(config.classes)
    grid = BevGrid()
    warp = InputWarp(config.input)
    sequences = [open_sequence(path) for path in logs]
    for path, sequence in zip(logs, sequences, strict=True):
        if sequence.vector_map is None and sequence.annotations is None:
            raise FormatError(f"{path}: training needs a log with a map and/or annotations")
    capacity = sum(sequence.count(every) for sequence in sequences)
    images = np.empty((capacity, config.input.height_px, config.input.width_px, 3), np.uint8)
    masks = np.empty((capacity, len(classes), *grid.shape), np.uint8)
    vis_index = np.empty(capacity, np.int64)
    visible: list[np.ndarray] = []
    keys: dict[bytes, int] = {}
    n = 0
    bar = tqdm(total=capacity, desc=desc, unit="frame", leave=False)
    for sequence in sequences:
        for frame, labels in labelled_frames(sequence, classes, grid, every=every):
            images[n] = warp(frame.image, frame.camera)
            masks[n] = labels.masks
            vis = labels.visible & warp.visible(grid, frame.camera)
            key = np.packbits(vis).tobytes()
            if key not in keys:
                keys[key] = len(visible)
                visible.append(vis)
            vis_index[n] = keys[key]
            n += 1
            bar.update()
    bar.close()
    if n == 0:
        raise FormatError(f"no usable frames in {[str(p) for p in logs]}")
    return FrameSet(images[:n], masks[:n], np.stack(visible), vis_index[:n],
                    tuple(c.name for c in classes))


def colour_jitter(images: torch.Tensor, generator: torch.Generator, cfg: TrainConfig) -> torch.Tensor:
    """Per-image brightness, contrast and saturation factors (B, 3, H, W) in [0, 1]."""
    b = images.shape[0]
    def factor(r: float) -> torch.Tensor:
        return (1 + (torch.rand(b, 1, 1, 1, generator=generator) * 2 - 1) * r)
    out = images * factor(cfg.brightness)
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    out = (out - mean) * factor(cfg.contrast) + mean
    grey = out.mean(dim=1, keepdim=True)
    out = (out - grey) * factor(cfg.saturation) + grey
    return out.clamp_(0, 1)


@torch.inference_mode()
def validate(model: FTVP, frames: FrameSet, batch_size: int = 8) -> dict[str, Any]:
    model.eval()
    metrics = SegmentationMetrics(frames.classes)
    for start in range(0, len(frames), batch_size):
        index = np.arange(start, min(start + batch_size, len(frames)))
        images, masks, valid = frames.batch(index)
        logits = model(images).logits
        if logits.shape[-2:] != masks.shape[-2:]:
            logits = torch.nn.functional.interpolate(logits, size=masks.shape[-2:], mode="bilinear",
                                                     align_corners=False)
        probs = torch.sigmoid(logits).numpy()
        for p, m, v in zip(probs, masks.numpy().astype(bool), valid.numpy(), strict=True):
            metrics.update(p, m, v)
    return metrics.summary()


def train(train_logs: list[Path], val_logs: list[Path], out: Path, model_config: ModelConfig,
          train_config: TrainConfig, resume: bool = False, max_steps: int | None = None,
          init: Path | None = None) -> dict[str, Any]:
    """Train and write `out/last.pt` (resumable), `out/best.pt` (best mean validation
    IoU), `out/history.json` and `out/curves.png`. Returns the final history entry.
    `init` starts from the weights of a checkpoint of the same config (fine-tuning)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # One run per folder: a second one would interleave checkpoints with the first's.
    with FileLock(out / ".train.lock", what=str(out)):
        for stale in sorted(out.glob(".*.partial")):
            stale.unlink()
            log.warning("%s: removed %s, left by a run killed while saving", out, stale.name)
        return _train(train_logs, val_logs, out, model_config, train_config, resume, max_steps, init)


def _train(train_logs: list[Path], val_logs: list[Path], out: Path, model_config: ModelConfig,
           train_config: TrainConfig, resume: bool, max_steps: int | None, init: Path | None) -> dict[str, Any]:
    cfg = train_config
    configure_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = FTVP(model_config)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[dict[str, Any]] = []
    first_epoch, first_step, best = 0, 0, -math.inf
    partial: dict[str, Any] = {}  # the interrupted epoch's state, when resuming inside one
    last = out / "last.pt"
    if init is not None and not resume:
        model.load_state_dict(load_model(init, expected=model_config)[0].state_dict(), strict=True)
    if resume:
        payload = load_checkpoint(last)
        if payload["config"] != to_dict(model_config):
            raise ConfigError(f"{last}: was trained with another model config; cannot resume with "
                              f"{model_config.name!r}")
        model.load_state_dict(payload["model"], strict=True)
        optimizer.load_state_dict(payload["optimizer"])
        history = list(payload["history"])
        partial = payload.get("partial_epoch") or {}
        first_epoch = partial.get("epoch", payload["epoch"] + 1)
        first_step = partial.get("step", 0)
        best = max((h["val"]["mean"]["iou"] for h in history), default=-math.inf)
        log.info("resuming %s at epoch %d, step %d", last, first_epoch + 1, first_step)

    train_set = build_frameset(train_logs, model_config, cfg.every, "loading training frames")
    val_set = build_frameset(val_logs, model_config, cfg.every, "loading validation frames")
    freq = train_set.class_frequencies()
    pos_weight = positive_weights(torch.tensor(freq, dtype=torch.float32))
    steps_per_epoch = len(train_set) // cfg.batch_size
    if steps_per_epoch == 0:
        raise FormatError(f"{len(train_set)} training frames are fewer than one batch of {cfg.batch_size}")
    total_steps = cfg.epochs * steps_per_epoch
    def lr_at(step: int) -> float:
        return cfg.lr * max(0.0, 1 - step / total_steps) ** cfg.poly_power

    extra = {"train_config": to_dict(cfg), "class_frequencies": freq.tolist(),
             "train_logs": [str(p) for p in train_logs], "val_logs": [str(p) for p in val_logs]}
    for epoch in range(first_epoch, cfg.epochs):
        model.train()
        generator = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        order = torch.randperm(len(train_set), generator=generator).numpy()
        sums: dict[str, float] = {}
        done_s, start_step = 0.0, 0
        if partial and partial["epoch"] == epoch:
            # The batch order comes from the epoch's seed; the augmentation draws continue
            # from the generator's saved state: the resumed run computes the same steps.
            generator.set_state(partial["generator"])
            sums, done_s, start_step = dict(partial["sums"]), partial["seconds"], first_step
        started = time.perf_counter() - done_s
        saved_at = time.perf_counter()
        steps = steps_per_epoch if max_steps is None else min(steps_per_epoch, max_steps)
        bar = tqdm(range(start_step, steps), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step",
                   initial=start_step, total=steps)
        for step in bar:
            for group in optimizer.param_groups:
                group["lr"] = lr_at(epoch * steps_per_epoch + step)
            images, masks, valid = train_set.batch(order[step * cfg.batch_size:(step + 1) * cfg.batch_size])
            images = colour_jitter(images, generator, cfg)
            loss, parts = ftvp_loss(model(images), masks, valid, pos_weight, model_config.cycle_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            rate = (step + 1) * cfg.batch_size / (time.perf_counter() - started)
            bar.set_postfix(loss=f"{sums['total'] / (step + 1):.4f}", fps=f"{rate:.1f}")
            if step + 1 < steps and time.perf_counter() - saved_at >= cfg.checkpoint_minutes * 60:
                position = {"epoch": epoch, "step": step + 1, "generator": generator.get_state(), "sums": sums,
                            "seconds": time.perf_counter() - started}
                save_checkpoint(last, model, epoch=epoch - 1, metrics={},
                                extra={**extra, "history": history, "optimizer": optimizer.state_dict(),
                                       "partial_epoch": position})
                saved_at = time.perf_counter()
        bar.close()
        seconds = time.perf_counter() - started
        val = validate(model, val_set)
        entry = {"epoch": epoch + 1, "loss": {k: v / steps for k, v in sums.items()}, "val": val,
                 "seconds": seconds, "frames_per_s": steps * cfg.batch_size / seconds,
                 "lr": lr_at((epoch + 1) * steps_per_epoch)}
        history.append(entry)
        mean_iou = val["mean"]["iou"]
        metrics = {"val_mean_iou": mean_iou, **{f"val_{c}_iou": v["iou"] for c, v in val["classes"].items()}}
        save_checkpoint(last, model, epoch=epoch, metrics=metrics,
                        extra={**extra, "history": history, "optimizer": optimizer.state_dict()})
        if mean_iou > best:
            best = mean_iou
            save_checkpoint(out / "best.pt", model, epoch=epoch, metrics=metrics, extra={**extra, "history": history})
        _write_history(out, history)
        print(f"epoch {epoch + 1}: loss {entry['loss'].get('total', float('nan')):.4f}, val IoU "
              + ", ".join(f"{c} {v['iou']:.3f}" for c, v in val["classes"].items())
              + f", {entry['frames_per_s']:.1f} frames/s", flush=True)
    return history[-1] if history else {}


def _write_history(out: Path, history: list[dict[str, Any]]) -> None:
    tmp = out / ".history.json.partial"
    tmp.write_text(json.dumps(history, indent=1))
    os.replace(tmp, out / "history.json")
    loss = plot_curves({"train loss": [h["loss"].get("total", float("nan")) for h in history]}, "training loss")
    classes = history[-1]["val"]["classes"]
    iou = plot_curves({f"val IoU {c}": [h["val"]["classes"][c]["iou"] for h in history] for c in classes},
                      "validation IoU (dataset-level, valid cells)")
    image = np.concatenate([loss, iou], axis=0)
    tmp = out / ".curves.partial.png"
    cv2.imwrite(str(tmp), image[:, :, ::-1])
    os.replace(tmp, out / "curves.png")


__all__ = ["FrameSet", "TrainConfig", "build_frameset", "load_model_config", "load_train_config", "train"]
