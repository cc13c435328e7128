"""Training the FTVP network on logs with maps and annotations (simulated or real).

Frames are resampled into the network's input camera and labelled once per log into an
on-disk cache (hdmap.data.cache), which a DataLoader reads with worker processes, so the
set need not fit in memory. Each epoch draws a seeded permutation, the colour jitter and
the mirroring from one generator in the main process, so a run — and a resumed run — is
deterministic for a given seed whatever the worker count (on CPU; CUDA kernels may not be).

Under `torchrun` (WORLD_SIZE > 1) each rank takes its slice of every global batch
(`batch_size` frames a rank) and DistributedDataParallel averages the gradients; rank 0
alone validates and writes. BatchNorm statistics are per rank, as with DDP's defaults.
`build_frameset` keeps the whole set in memory (small sets, tests).
"""

from __future__ import annotations

import ctypes
import datetime
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from hdmap.config import config_path, from_dict, read_toml, to_dict
from hdmap.data import open_rig
from hdmap.data.cache import CachedFrames, cached_log, default_cache_dir, open_cache
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.devices import DEVICES, select_device
from hdmap.errors import ConfigError, FormatError, MissingFileError, OutputError
from hdmap.geometry.grid import BevGrid
from hdmap.metrics import SegmentationMetrics
from hdmap.model.checkpoint import load_checkpoint, load_model, save_checkpoint
from hdmap.model.config import ModelConfig, load_model_config
from hdmap.model.ftvp import FTVP
from hdmap.model.losses import bce_class_weights, dice_weights, ftvp_loss, positive_weights
from hdmap.outputs import FileLock
from hdmap.predict import InputWarp, images_to_uint8, unit_float
from hdmap.threads import configure_threads
from hdmap.visualize import plot_curves

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Attributes:
        epochs, batch_size: as usual.
        lr, poly_power: Adam learning rate with poly decay lr * (1 - step/steps) ** power.
        seed: seeds the weights, the batch order and the augmentation.
        every: use every n-th frame of each log (of each camera).
        cameras: the cameras of each log that train (`hdmap.data.rig`: front, ring or names).
        brightness, contrast, saturation: colour-jitter ranges (factor in [1 - r, 1 + r]).
        threads: threads of torch and OpenCV (hdmap.threads.configure_threads).
        checkpoint_minutes: `last.pt` is also written inside an epoch this often, so a
            killed run resumes at the step it reached (an epoch over many logs takes hours).
        workers: DataLoader worker processes reading the frame cache (0: in the main process).
        device: "auto" (CUDA where available), "cpu" or "cuda".
        precision: mixed precision on CUDA: "auto" (bfloat16 where supported, else float16
            with a GradScaler), "bfloat16", "float16" or "float32" (off). CPU runs float32.
        mirror: share of training frames mirrored left to right, image and BEV together
            (`mirror_batch`; 0: none, no draws). The simulated cities drive on the right,
            so a network learns from them where road lies beside the ego; mirrored frames
            take that side prior away and keep the geometry. Needs a rectified input
            camera with its principal point on the image's centre column, for which the
            mirror image is the view of the mirrored world.
        class_weights: {class: weight} multiplying those classes' BCE terms (others 1;
            `hdmap.model.losses.bce_class_weights`). A training matter, not the network's:
            a fine-tuning stage may change it and still start from (`--init`) weights of
            the same model config.
        train_only: names of the parts that train (parameter-name prefixes, e.g.
            "decoder.branch" for the thin classes' branch and its head); every other weight
            is frozen and its batch norm keeps its statistics (`frozen_except`). Empty, the
            default: the whole network trains.
    """

    epochs: int = 12
    batch_size: int = 8
    lr: float = 1e-4
    poly_power: float = 0.9
    seed: int = 0
    every: int = 1
    cameras: str = "front"
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    threads: int = 2
    checkpoint_minutes: float = 10.0
    workers: int = 2
    device: str = "auto"
    precision: str = "auto"
    mirror: float = 0.0
    class_weights: dict[str, float] = field(default_factory=dict)
    train_only: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.mirror <= 1.0:
            raise ConfigError(f"train mirror is a share of frames in [0, 1], got {self.mirror}")
        if self.device not in DEVICES:
            raise ConfigError(f"train device {self.device!r}: expected one of {DEVICES}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"train precision {self.precision!r}: expected one of {PRECISIONS}")
        if self.workers < 0:
            raise ConfigError(f"train workers must be >= 0, got {self.workers}")


PRECISIONS = ("auto", "bfloat16", "float16", "float32")
# Rank 0 validates and writes while the other ranks wait in a collective.
_COLLECTIVE_TIMEOUT_S = 4 * 3600


def load_train_config(name_or_path: str | Path, **overrides: Any) -> TrainConfig:
    """The [train] table of a model config file (defaults where absent).

    Raises:
        ConfigError: a bad value, naming the file; `class_weights` are checked against the
            classes of the file's own [model] table here, before any data is read.
    """
    path = config_path(name_or_path)
    config = from_dict(TrainConfig, read_toml(path).get("train", {}), f"{path} [train]", **overrides)
    if config.class_weights:
        classes = tuple(c.name for c in class_set(load_model_config(path).classes))
        try:
            bce_class_weights(classes, config.class_weights)
        except ConfigError as err:
            raise ConfigError(f"{path} [train]: {err}") from err
    return config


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

    def read(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As `CachedFrames.read`: images, masks and valid cells of frames `index`."""
        return self.images[index], self.masks[index], self.visible[self.visible_index[index]]

    def batch(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return to_tensors(*self.read(index))


def to_tensors(images: np.ndarray, masks: np.ndarray, valid: np.ndarray
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, H, W, 3) uint8, (B, C, S, S) uint8, (B, S, S) bool -> network input in [0, 1],
    float masks, bool valid cells."""
    return network_input(*raw_tensors(images, masks, valid))


def raw_tensors(images: np.ndarray, masks: np.ndarray, valid: np.ndarray
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`to_tensors` before the conversion to float: (B, 3, H, W) uint8 images
    (`images_to_uint8`, as inference packs them), (B, C, S, S) uint8 masks, (B, S, S) bool.
    What the loader's workers send, a quarter of the floats' bytes through shared memory
    and onto a GPU."""
    return images_to_uint8(images), torch.from_numpy(masks), torch.from_numpy(valid)


def network_input(images: torch.Tensor, masks: torch.Tensor, valid: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`raw_tensors` -> `to_tensors`, on the tensors' device: images in [0, 1], float masks."""
    return unit_float(images), masks.float(), valid


class BatchDataset(torch.utils.data.Dataset):
    """Whole batches of a frame set (`FrameSet` or `CachedFrames`): item `index` (an
    array of frame indices) is `raw_tensors` of those frames, so a worker reads a batch in
    one request."""

    def __init__(self, frames: FrameSet | CachedFrames):
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return raw_tensors(*self.frames.read(np.asarray(index)))


def batch_loader(frames: FrameSet | CachedFrames, batches: list[np.ndarray], workers: int,
                 pin_memory: bool = False) -> torch.utils.data.DataLoader:
    """A DataLoader yielding `raw_tensors` of each index array of `batches`, in order (the
    conversion to float, the jitter and the mirroring are the caller's, on its device)."""
    return torch.utils.data.DataLoader(BatchDataset(frames), sampler=batches, batch_size=None, num_workers=workers,
                                       pin_memory=pin_memory, prefetch_factor=2 if workers else None,
                                       worker_init_fn=_worker_init if workers else None)


def _worker_init(worker_id: int) -> None:
    # glibc raises its mmap threshold after large frees, so a worker's batch buffers then
    # come from a heap that keeps growing (3 MB a batch of 8 frames at 256x256, measured
    # with benchmarks/train_memory.py); a fixed threshold returns them to the OS at once.
    try:
        ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, 128 << 10)
    except (OSError, AttributeError):  # not glibc
        pass


_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def cache_frames(logs: list[Path], config: ModelConfig, every: int = 1, cache: Path | None = None,
                 desc: str = "caching", verify: bool = False, rank: int = 0, world: int = 1,
                 workers: int = 0, cameras: str | None = None) -> CachedFrames | None:
    """Build (where missing or stale) and open the frame cache of `logs`.

    Args:
        cache: the cache root (default `hdmap.data.cache.default_cache_dir()`).
        verify: check every cached file's CRC32.
        rank, world: under DDP each rank builds its share; only the share is built and
            None returned when `world` > 1 (open the whole set after a barrier).
        workers: build up to this many logs at once in separate processes.
        cameras: each log's cameras (`hdmap.data.rig`; None: front).
    """
    classes = class_set(config.classes)
    root = Path(cache) if cache is not None else default_cache_dir()
    args = (config.input, classes, BevGrid(), every, root, verify, cameras)
    if world > 1 or workers > 1:
        share = logs[rank::world]
        if workers > 1 and len(share) > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # spawn: OpenCV's and torch's thread pools do not survive a fork safely.
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
                for _ in tqdm(pool.map(_cache_one, [(p, *args) for p in share]), total=len(share),
                              desc=desc, unit="log", leave=False):
                    pass
        else:
            for path in tqdm(share, desc=desc, unit="log", leave=False):
                cached_log(path, *args)
        if world > 1:
            return None
    bar = tqdm(total=len(logs), desc=desc, unit="log", leave=False)
    try:
        return open_cache(logs, *args[:-1], progress=bar.update, cameras=cameras)
    finally:
        bar.close()


def _cache_one(args: tuple[Any, ...]) -> None:
    cached_log(*args)


def build_frameset(logs: list[Path], config: ModelConfig, every: int = 1, desc: str = "loading",
                   cameras: str | None = None) -> FrameSet:
    """Load and label every `every`-th frame of each log's `cameras` (`hdmap.data.rig`;
    None: front).

    The arrays are allocated once for the frame count the logs announce and filled in
    place: stacking lists at the end would need twice the memory of the set at its peak
    (9.4 GB of arrays for the 240 worlds of the shipped weights' last step).
    """
    classes = class_set(config.classes)
    grid = BevGrid()
    warp = InputWarp(config.input)
    sequences = [open_rig(path, cameras) for path in logs]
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
        for frame, labels in labelled_frames(sequence, classes, grid, every=every, view=warp.camera):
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


def colour_jitter(images: torch.Tensor, generator: torch.Generator, cfg: TrainConfig,
                  total: int | None = None, offset: int = 0) -> torch.Tensor:
    """Per-image brightness, contrast and saturation factors (B, 3, H, W) in [0, 1].

    `total` factors are drawn for each of the three (default B) and images get rows
    `offset:offset + B`: under DDP each rank draws those of the global batch and takes its
    rows, so the draws do not depend on the number of ranks."""
    b = images.shape[0]
    n = b if total is None else total
    def factor(r: float) -> torch.Tensor:   # drawn on the CPU generator, applied on the images' device
        return (1 + (torch.rand(n, 1, 1, 1, generator=generator) * 2 - 1) * r)[offset:offset + b].to(images.device)
    out = images * factor(cfg.brightness)
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    out = (out - mean) * factor(cfg.contrast) + mean
    grey = out.mean(dim=1, keepdim=True)
    out = (out - grey) * factor(cfg.saturation) + grey
    return out.clamp_(0, 1)


def mirror_batch(images: torch.Tensor, masks: torch.Tensor, valid: torch.Tensor, generator: torch.Generator,
                 share: float, total: int | None = None, offset: int = 0
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mirror a drawn `share` of the frames left to right: the image's columns and the
    BEV's (its lateral axis, `BevGrid`) flip together. `total` and `offset` as for
    `colour_jitter`; nothing is drawn when `share` is 0."""
    if share <= 0.0:
        return images, masks, valid
    b = images.shape[0]
    chosen = (torch.rand(b if total is None else total, generator=generator) < share)[offset:offset + b]
    if not chosen.any():
        return images, masks, valid
    chosen = chosen.to(images.device)
    images, masks, valid = images.clone(), masks.clone(), valid.clone()
    images[chosen] = images[chosen].flip(-1)
    masks[chosen] = masks[chosen].flip(-1)
    valid[chosen] = valid[chosen].flip(-1)
    return images, masks, valid


MIRROR_CX_TOLERANCE_PX = 0.5


def check_mirror(cfg: TrainConfig, model_config: ModelConfig) -> None:
    """A mirrored frame is the view of the mirrored world from a level camera whose
    principal point lies on the centre column ((width - 1) / 2, OpenCV's pixel centres).
    Half a pixel off, as the 256-px inputs' cx 128 is, shifts the mirrored view by 0.5 px:
    7 cm at 40 m with a 293-px focal length, under half a BEV cell; more is refused."""
    inp = model_config.input
    centre = (inp.width_px - 1) / 2
    if cfg.mirror > 0 and not (inp.rectify and abs(inp.cx_px - centre) <= MIRROR_CX_TOLERANCE_PX):
        raise ConfigError(f"train mirror {cfg.mirror} needs a rectified input camera with cx_px within "
                          f"{MIRROR_CX_TOLERANCE_PX} px of the centre column {centre}; model {model_config.name!r} "
                          f"has rectify={inp.rectify}, cx_px={inp.cx_px}")


@torch.inference_mode()
def validate(model: FTVP, frames: FrameSet | CachedFrames, batch_size: int = 8, workers: int = 0,
             device: torch.device | None = None) -> dict[str, Any]:
    model.eval()
    device = device or torch.device("cpu")
    metrics = SegmentationMetrics(frames.classes)
    batches = [np.arange(start, min(start + batch_size, len(frames))) for start in range(0, len(frames), batch_size)]
    for images, masks, valid in batch_loader(frames, batches, workers, device.type == "cuda"):
        logits = model(unit_float(images.to(device, non_blocking=True))).logits.float()
        if logits.shape[-2:] != masks.shape[-2:]:
            logits = torch.nn.functional.interpolate(logits, size=masks.shape[-2:], mode="bilinear",
                                                     align_corners=False)
        probs = torch.sigmoid(logits)
        if device.type == "cuda":   # counted on the GPU: the host gets counts, not probabilities
            metrics.update_batch(probs, masks.to(device, non_blocking=True), valid.to(device, non_blocking=True))
            continue
        # On a CPU numpy counts a frame in 3 ms, torch in 6, and 18 beside a busy process
        # (benchmarks/scoring_speed.py).
        for p, m, v in zip(probs.numpy(), masks.numpy().astype(bool), valid.numpy(), strict=True):
            metrics.update(p, m, v)
    return metrics.summary()


def frozen_except(model: FTVP, prefixes: tuple[str, ...]) -> list[torch.nn.Parameter]:
    """Freeze every parameter of `model` whose name starts with none of `prefixes` (all
    train when empty) and return those that train.

    Raises:
        ConfigError: a prefix names no parameter of the model.
    """
    named = list(model.named_parameters())
    if not prefixes:
        return [p for _, p in named]
    for prefix in prefixes:
        if not any(name.startswith(prefix) for name, _ in named):
            raise ConfigError(f"train_only {prefix!r} names no parameter of the {model.config.name!r} network "
                              f"(its parts: {sorted({name.split('.')[0] for name, _ in named})})")
    for name, p in named:
        p.requires_grad_(name.startswith(prefixes))
    return [p for _, p in named if p.requires_grad]


def hold_frozen_statistics(model: torch.nn.Module, prefixes: tuple[str, ...]) -> None:
    """Put the modules of `model` outside `prefixes` (module-name prefixes, as
    `frozen_except` reads them) back in eval mode after `.train()`, each on its own: a frozen
    part's batch norm keeps its statistics, so what it computes does not drift."""
    if prefixes:
        for name, module in model.named_modules():
            if not name.startswith(prefixes):
                module.training = False


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of `TrainConfig.precision` on `device`; None: float32 (always on CPU)."""
    if device.type != "cuda" or precision == "float32":
        return None
    if precision == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"bfloat16": torch.bfloat16, "float16": torch.float16}[precision]


@dataclass(frozen=True)
class Ranks:
    """This process's place in a torchrun job (rank 0 of 1 outside one)."""

    rank: int = 0
    world: int = 1
    local: int = 0

    @classmethod
    def from_env(cls) -> Ranks:
        return cls(int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")),
                   int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self, device: torch.device) -> None:
        if self.world > 1:
            dist.barrier(device_ids=[device.index] if device.type == "cuda" else None)


RUN_FILES = ("last.pt", "best.pt", "history.json", "curves.png")


def refuse_to_replace_a_run(out: Path) -> None:
    """A fresh run adds its files to `out` and replaces none: the files of an earlier run
    (hours of training) or a user's own files of those names stay, and the run stops first.

    Raises:
        OutputError: `out` holds one of `RUN_FILES`.
    """
    present = [name for name in RUN_FILES if (out / name).exists()]
    if present:
        raise OutputError(f"{out}: holds {', '.join(present)} already; continue that run with --resume, "
                          "or train into a new folder (a fresh run replaces no file)")


def train(train_logs: list[Path], val_logs: list[Path], out: Path, model_config: ModelConfig,
          train_config: TrainConfig, resume: bool = False, max_steps: int | None = None,
          init: Path | None = None, cache: Path | None = None, minutes: float | None = None) -> dict[str, Any]:
    """Train and write `out/last.pt` (resumable), `out/best.pt` (best mean validation
    IoU), `out/history.json` and `out/curves.png`. Returns the final history entry.
    `init` starts from the weights of a checkpoint of the same config (fine-tuning);
    `cache` is the frame cache root (default `hdmap.data.cache.default_cache_dir()`).
    Under torchrun (WORLD_SIZE > 1) it joins the process group (NCCL on CUDA, gloo on CPU);
    ranks other than 0 return {}. Without `resume`, an `out` that holds a run's files is
    refused (`refuse_to_replace_a_run`).

    `minutes`: a stretch of training. Once this many minutes of steps have run, the run
    stops after the step it is in, with `last.pt` at that step (as the checkpoints inside
    an epoch are), and returns {"stopped": {"epoch", "step", "steps"}} (1-based epoch; the
    step it resumes at, of the epoch's steps) on every rank; `resume` continues it with the
    weights an unbroken run has. None: until the last epoch."""
    out = Path(out)
    # On every rank, before the process group: all stop together, none waits on rank 0.
    if minutes is not None and not minutes >= 0:
        raise ConfigError(f"minutes of training: {minutes}; expected a number >= 0")
    if not resume:
        refuse_to_replace_a_run(out)
    elif not (out / "last.pt").is_file():
        raise MissingFileError(f"{out / 'last.pt'}: not found; --resume continues the run in --out, "
                               "and there is none (start it without --resume)")
    ranks = Ranks.from_env()
    device = select_device(train_config.device, ranks.local)
    own_group = ranks.world > 1 and not dist.is_initialized()
    if own_group:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                timeout=datetime.timedelta(seconds=_COLLECTIVE_TIMEOUT_S))
    try:
        if not ranks.main:
            return _train(train_logs, val_logs, out, model_config, train_config, resume, max_steps, init,
                          cache, ranks, device, minutes)
        out.mkdir(parents=True, exist_ok=True)
        # One run per folder: a second one would interleave checkpoints with the first's.
        with FileLock(out / ".train.lock", what=str(out)):
            for stale in sorted(out.glob(".*.partial")):
                stale.unlink()
                log.warning("%s: removed %s, left by a run killed while saving", out, stale.name)
            return _train(train_logs, val_logs, out, model_config, train_config, resume, max_steps, init,
                          cache, ranks, device, minutes)
    finally:
        if own_group:
            dist.destroy_process_group()


def _train(train_logs: list[Path], val_logs: list[Path], out: Path, model_config: ModelConfig,
           train_config: TrainConfig, resume: bool, max_steps: int | None, init: Path | None,
           cache: Path | None = None, ranks: Ranks = Ranks(), device: torch.device | None = None,
           minutes: float | None = None) -> dict[str, Any]:
    cfg = train_config
    check_mirror(cfg, model_config)
    device = device or torch.device("cpu")
    configure_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    model = FTVP(model_config)
    history: list[dict[str, Any]] = []
    first_epoch, first_step, best = 0, 0, -math.inf
    partial: dict[str, Any] = {}  # the interrupted epoch's state, when resuming inside one
    last = out / "last.pt"
    payload: dict[str, Any] = {}
    if init is not None and not resume:
        # Fine-tuning keeps the network and may change its input camera (rectification).
        start, _ = load_model(init, expected=model_config, input_may_differ=True)
        if start.config.input != model_config.input:
            log.warning("%s: its weights saw input %s; fine-tuning them on input %s", init, start.config.input,
                        model_config.input)
        model.load_state_dict(start.state_dict(), strict=True)
    if resume:
        ranks.barrier(device)  # rank 0 has cleaned the folder
        payload = load_checkpoint(last)
        if payload["config"] != to_dict(model_config):
            raise ConfigError(f"{last}: was trained with another model config; cannot resume with "
                              f"{model_config.name!r}")
        model.load_state_dict(payload["model"], strict=True)
        history = list(payload["history"])
        partial = payload.get("partial_epoch") or {}
        first_epoch = partial.get("epoch", payload["epoch"] + 1)
        first_step = partial.get("step", 0)
        best = max((h["val"]["mean"]["iou"] for h in history), default=-math.inf)
        log.info("resuming %s at epoch %d, step %d", last, first_epoch + 1, first_step)
    model.to(device)
    if device.type == "cuda":
        # Training batches all have the same shapes, so cuDNN's search for the fastest convolution
        # algorithm is paid once. (CUDA runs are not bit-reproducible anyway: module docstring.)
        torch.backends.cudnn.benchmark = True
    optimizer = torch.optim.Adam(frozen_except(model, cfg.train_only), lr=cfg.lr)
    amp = autocast_dtype(cfg.precision, device)
    scaler = torch.amp.GradScaler(device.type, enabled=amp is torch.float16)
    if resume:
        optimizer.load_state_dict(payload["optimizer"])
        if payload.get("scaler"):
            scaler.load_state_dict(payload["scaler"])
    net = model
    if ranks.world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    if ranks.world > 1:
        # Each rank builds its share of the missing cache entries, then all open them.
        cache_frames(train_logs + val_logs, model_config, cfg.every, cache, "caching frames", cameras=cfg.cameras,
                     rank=ranks.rank, world=ranks.world)
        ranks.barrier(device)
    train_set = cache_frames(train_logs, model_config, cfg.every, cache, "caching training frames",
                             cameras=cfg.cameras)
    val_set = (cache_frames(val_logs, model_config, cfg.every, cache, "caching validation frames",
                            cameras=cfg.cameras)
               if ranks.main else None)
    freq = train_set.class_frequencies()
    pos_weight = positive_weights(torch.tensor(freq, dtype=torch.float32)).to(device)
    dice = dice_weights(train_set.classes, model_config.thin_classes, model_config.dice_weight)
    dice = dice.to(device) if dice is not None else None
    class_weights = bce_class_weights(train_set.classes, cfg.class_weights)
    class_weights = class_weights.to(device) if class_weights is not None else None
    global_batch = cfg.batch_size * ranks.world
    steps_per_epoch = len(train_set) // global_batch
    if steps_per_epoch == 0:
        raise FormatError(f"{len(train_set)} training frames are fewer than one batch of {global_batch}")
    total_steps = cfg.epochs * steps_per_epoch
    def lr_at(step: int) -> float:
        return cfg.lr * max(0.0, 1 - step / total_steps) ** cfg.poly_power

    extra = {"train_config": to_dict(cfg), "class_frequencies": freq.tolist(),
             "train_logs": [str(p) for p in train_logs], "val_logs": [str(p) for p in val_logs],
             "world_size": ranks.world}
    stretch_end = None if minutes is None else time.perf_counter() + minutes * 60
    for epoch in range(first_epoch, cfg.epochs):
        if epoch > first_epoch and _time_is_up(stretch_end, ranks, device):   # after the last epoch's checkpoint
            return {"stopped": {"epoch": epoch + 1, "step": 0, "steps": steps_per_epoch}}
        net.train()
        hold_frozen_statistics(model, cfg.train_only)
        generator = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        order = torch.randperm(len(train_set), generator=generator).numpy()
        # The running loss sums stay on the device (float64) and are read only to be shown,
        # saved or logged: a read each step would make the host wait for every step's
        # forward pass before it queues the backward pass.
        sums: dict[str, torch.Tensor] = {}
        done_s, start_step = 0.0, 0
        if partial and partial["epoch"] == epoch:
            # The batch order comes from the epoch's seed; the augmentation draws continue
            # from the generator's saved state: the resumed run computes the same steps.
            generator.set_state(partial["generator"])
            sums = {k: torch.tensor(v, dtype=torch.float64, device=device) for k, v in partial["sums"].items()}
            done_s, start_step = partial["seconds"], first_step
        shown_at = 0.0
        started = time.perf_counter() - done_s
        saved_at = time.perf_counter()
        steps = steps_per_epoch if max_steps is None else min(steps_per_epoch, max_steps)
        mine = slice(ranks.rank * cfg.batch_size, (ranks.rank + 1) * cfg.batch_size)
        loader = batch_loader(train_set, [order[s * global_batch:(s + 1) * global_batch][mine]
                                          for s in range(start_step, steps)], cfg.workers, device.type == "cuda")
        bar = tqdm(range(start_step, steps), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="step",
                   initial=start_step, total=steps, disable=not ranks.main)
        for step, raw in zip(bar, loader, strict=True):
            for group in optimizer.param_groups:
                group["lr"] = lr_at(epoch * steps_per_epoch + step)
            # uint8 onto the device, and everything after it there: on a GPU the jitter and
            # mirroring of the main process would bound the steps (1.5-1.9 ms a frame on one
            # core: benchmarks/train_input_speed.py).
            images, masks, valid = network_input(*(t.to(device, non_blocking=True) for t in raw))
            images = colour_jitter(images, generator, cfg, global_batch, mine.start)
            images, masks, valid = mirror_batch(images, masks, valid, generator, cfg.mirror, global_batch,
                                                mine.start)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                loss, parts = ftvp_loss(net(images), masks, valid, pos_weight, model_config.cycle_weight, dice,
                                        class_weights)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(optimizer)
            scaler.update()
            parts = _mean_over_ranks(parts, ranks)
            for k, v in parts.items():
                sums[k] = sums[k] + v if k in sums else v
            if time.perf_counter() - shown_at >= 1.0 or step + 1 == steps:     # a read a second
                rate = (step + 1) * global_batch / (time.perf_counter() - started)
                bar.set_postfix(loss=f"{float(sums['total']) / (step + 1):.4f}", fps=f"{rate:.1f}")
                shown_at = time.perf_counter()
            stop = step + 1 < steps and _time_is_up(stretch_end, ranks, device)
            if (ranks.main and step + 1 < steps
                    and (stop or time.perf_counter() - saved_at >= cfg.checkpoint_minutes * 60)):
                position = {"epoch": epoch, "step": step + 1, "generator": generator.get_state(),
                            "sums": {k: float(v) for k, v in sums.items()},
                            "seconds": time.perf_counter() - started}
                save_checkpoint(last, model, epoch=epoch - 1, metrics={},
                                extra={**extra, "history": history, "optimizer": optimizer.state_dict(),
                                       "scaler": scaler.state_dict(), "partial_epoch": position})
                saved_at = time.perf_counter()
            if stop:
                bar.close()
                ranks.barrier(device)  # the others wait for rank 0's checkpoint
                return {"stopped": {"epoch": epoch + 1, "step": step + 1, "steps": steps}}
        bar.close()
        seconds = time.perf_counter() - started
        if not ranks.main:
            continue
        val = validate(model, val_set, workers=cfg.workers, device=device)
        entry = {"epoch": epoch + 1, "loss": {k: float(v) / steps for k, v in sums.items()}, "val": val,
                 "seconds": seconds, "frames_per_s": steps * global_batch / seconds,
                 "lr": lr_at((epoch + 1) * steps_per_epoch)}
        history.append(entry)
        mean_iou = val["mean"]["iou"]
        metrics = {"val_mean_iou": mean_iou, **{f"val_{c}_iou": v["iou"] for c, v in val["classes"].items()}}
        save_checkpoint(last, model, epoch=epoch, metrics=metrics,
                        extra={**extra, "history": history, "optimizer": optimizer.state_dict(),
                               "scaler": scaler.state_dict()})
        if mean_iou > best:
            best = mean_iou
            save_checkpoint(out / "best.pt", model, epoch=epoch, metrics=metrics, extra={**extra, "history": history})
        _write_history(out, history)
        print(f"epoch {epoch + 1}: loss {entry['loss'].get('total', float('nan')):.4f}, val IoU "
              + ", ".join(f"{c} {v['iou']:.3f}" for c, v in val["classes"].items())
              + f", {entry['frames_per_s']:.1f} frames/s", flush=True)
    ranks.barrier(device)  # the others wait for rank 0's last checkpoint
    return history[-1] if history else {}


def _time_is_up(stretch_end: float | None, ranks: Ranks, device: torch.device) -> bool:
    """Whether the stretch's minutes are spent: rank 0's clock decides for all ranks, so
    that they stop after the same step."""
    if stretch_end is None:
        return False
    up = time.perf_counter() >= stretch_end
    if ranks.world == 1:
        return up
    flag = torch.tensor([1.0 if up and ranks.main else 0.0], device=device)
    dist.all_reduce(flag)
    return bool(flag.item() > 0)


def _mean_over_ranks(parts: dict[str, torch.Tensor], ranks: Ranks) -> dict[str, torch.Tensor]:
    """The loss parts (float64 scalars on the training device) averaged over the ranks (the loss of the
    global batch), so every rank's running sums, and a resumed run's, are the same; on the
    device, without waiting for it."""
    if ranks.world == 1:
        return parts
    keys = sorted(parts)
    values = torch.stack([parts[k] for k in keys])
    dist.all_reduce(values)
    return dict(zip(keys, values / ranks.world, strict=True))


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


__all__ = ["BatchDataset", "FrameSet", "Ranks", "TrainConfig", "autocast_dtype", "batch_loader", "build_frameset",
           "cache_frames", "frozen_except", "hold_frozen_statistics", "load_model_config", "load_train_config",
           "network_input", "raw_tensors", "select_device", "to_tensors", "train"]
