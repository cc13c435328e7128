"""An on-disk cache of labelled training frames, one folder per log and configuration.

Training resamples every frame into the network's input camera and rasterises its ground
truth; for a dataset of hundreds of logs that is hours of work and far more data than
memory holds. It is done once per log into `.npy` files:

```
<root>/<log folder name>-<hash of the log's path>/<key[:16]>/
    manifest.json      key and its parts, frame count, shapes, per-file sizes and CRC32,
                       class counts on visible cells (for the loss weights)
    images.npy         (N, H, W, 3) uint8, resampled to the input camera
    masks.npy          (N, C, S, ceil(S / 8)) uint8, masks bit-packed along the last axis
    visible.npy        (K, S, ceil(S / 8)) uint8, the distinct visibility masks, packed
    visible_index.npy  (N,) int64, the visibility mask of each frame
```

The key hashes the cache format, the input camera, the BevGrid, the class set (names and
categories), `every` and the log's identity (its path and the size and mtime of every file
in it), so any change of these builds a new entry; entries of the same log with another
identity are deleted then, as no configuration can use them again. An entry is built in a
staging folder and renamed into place, so a killed build leaves nothing that looks
complete. On open, file sizes and `.npy` headers are checked; a file whose mtime differs
from the one recorded is checked against its CRC32 (all files are with `verify=True`). A
bad entry is rebuilt with a warning.

Readers fetch rows with `pread` instead of mapping the files, so a process keeps no pages
of the set: its memory does not grow with the number of logs (the kernel's page cache
still serves repeated epochs). The default root is `$XDG_CACHE_HOME/hdmap/frames`: the
frames depend on the log and the configuration, not on the run, so every run on the same
logs (fine-tuning steps, ablations, resumed stretches) shares them; `--cache DIR` moves it
to a disk large enough (about 0.2 MB a frame at the CPU default's 256x256 input).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.errors import CorruptFileError, FormatError
from hdmap.geometry.grid import BevGrid

log = logging.getLogger(__name__)

# Bump when what is stored changes meaning (the warp, the rasteriser, the layout).
# 2: labels drawn in the BEV of the network's input camera (level when rectified).
CACHE_FORMAT = 2
MANIFEST = "manifest.json"
ARRAYS = ("images", "masks", "visible", "visible_index")
_CHUNK = 16 << 20


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/hdmap/frames, or ~/.cache/hdmap/frames."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hdmap" / "frames"


def log_identity(path: Path) -> str:
    """A digest of the log's resolved path and of the relative path, size and mtime of
    every file in it: editing, adding or removing any file changes it."""
    root = Path(path).resolve()
    h = hashlib.sha256(str(root).encode())
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        for name in sorted(files):
            st = os.stat(os.path.join(folder, name))
            rel = os.path.relpath(os.path.join(folder, name), root)
            h.update(f"\0{rel}\0{st.st_size}\0{st.st_mtime_ns}".encode())
    return h.hexdigest()


def config_key(input_config: Any, grid: BevGrid, classes: tuple[Any, ...], every: int,
               cameras: str | None = None) -> dict[str, Any]:
    """The configuration part of the key, as plain data (stored in the manifest). The front
    camera keeps the key it had before other cameras could be chosen ("default")."""
    camera = "default" if cameras in (None, "", "front") else cameras
    return {"format": CACHE_FORMAT, "input": asdict(input_config), "grid": asdict(grid),
            "classes": [[c.name, sorted(c.categories)] for c in classes], "every": int(every), "camera": camera}


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _crc32(path: Path) -> int:
    crc = 0
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            crc = zlib.crc32(chunk, crc)
    return crc


@dataclass
class _Rows:
    """Row reader of one `.npy` file: `read(indices)` preads the rows it needs."""

    path: Path
    offset: int
    shape: tuple[int, ...]
    dtype: str
    _fd: int | None = field(default=None, repr=False)
    _pid: int = field(default=-1, repr=False)

    @classmethod
    def open(cls, path: Path) -> _Rows:
        with open(path, "rb") as f:
            try:
                version = np.lib.format.read_magic(f)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
            except ValueError as err:
                raise CorruptFileError(f"{path}: not a .npy file ({err})") from err
            if fortran:
                raise CorruptFileError(f"{path}: expected a C-ordered array")
            return cls(path, f.tell(), tuple(shape), dtype.str)

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.shape[1:], dtype=np.int64)) * np.dtype(self.dtype).itemsize

    def read(self, indices: np.ndarray) -> np.ndarray:
        # One descriptor per process: DataLoader workers each open their own.
        if self._fd is None or self._pid != os.getpid():
            self._fd, self._pid = os.open(self.path, os.O_RDONLY), os.getpid()
        out = np.empty((len(indices), *self.shape[1:]), self.dtype)
        size = self.row_bytes
        for j, i in enumerate(indices):
            got = os.preadv(self._fd, [memoryview(out[j:j + 1]).cast("B")], self.offset + int(i) * size)
            if got != size:
                raise CorruptFileError(f"{self.path}: row {i} is truncated; delete the entry to rebuild it")
        return out

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_fd": None, "_pid": -1}

    def __del__(self) -> None:
        if self._fd is not None and self._pid == os.getpid():
            os.close(self._fd)


@dataclass
class CacheEntry:
    """One log's cached frames.

    Attributes:
        folder: the entry's folder.
        manifest: its manifest (key, shapes, counts, files).
        arrays: row readers of images, masks, visible and visible_index.
        visible_index: (N,) int64, loaded (it is small).
    """

    folder: Path
    manifest: dict[str, Any]
    arrays: dict[str, _Rows]
    visible_index: np.ndarray

    def __len__(self) -> int:
        return int(self.manifest["frames"])

    @classmethod
    def open(cls, folder: Path, key: str, verify: bool = False) -> CacheEntry:
        """Open and check the entry in `folder` built for `key`.

        Raises:
            CorruptFileError: no entry (the private subclass `_Absent`), or one that fails
                its checks.
        """
        try:
            manifest = json.loads((folder / MANIFEST).read_text())
        except FileNotFoundError as err:
            raise _Absent(f"{folder}: no cache entry") from err
        except (OSError, ValueError) as err:
            raise CorruptFileError(f"{folder / MANIFEST}: unreadable manifest ({err})") from err
        if not isinstance(manifest, dict) or manifest.get("key") != key:
            raise CorruptFileError(f"{folder / MANIFEST}: manifest of another key")
        arrays = {}
        for name in ARRAYS:
            path = folder / f"{name}.npy"
            want = manifest["files"][name]
            try:
                st = path.stat()
            except FileNotFoundError as err:
                raise CorruptFileError(f"{path}: missing from the cache entry") from err
            if st.st_size != want["bytes"]:
                raise CorruptFileError(f"{path}: {st.st_size} bytes, the manifest says {want['bytes']} "
                                       "(truncated or overwritten)")
            if (verify or st.st_mtime_ns != want["mtime_ns"]) and _crc32(path) != want["crc32"]:
                raise CorruptFileError(f"{path}: contents do not match the manifest's CRC32")
            rows = _Rows.open(path)
            if list(rows.shape) != want["shape"] or rows.dtype != want["dtype"]:
                raise CorruptFileError(f"{path}: array {rows.shape} {rows.dtype}, the manifest says "
                                       f"{want['shape']} {want['dtype']}")
            arrays[name] = rows
        index = np.load(folder / "visible_index.npy")
        if len(index) and (index.min() < 0 or index.max() >= arrays["visible"].shape[0]):
            raise CorruptFileError(f"{folder}: visibility index out of range")
        return cls(folder, manifest, arrays, index)

    def read(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows `indices` -> images (B, H, W, 3) uint8, masks (B, C, S, S) uint8 (0/1),
        valid (B, S, S) bool."""
        s = self.manifest["grid_cols"]
        images = self.arrays["images"].read(indices)
        masks = np.unpackbits(self.arrays["masks"].read(indices), axis=-1, count=s)
        vis = np.unpackbits(self.arrays["visible"].read(self.visible_index[indices]), axis=-1, count=s)
        return images, masks, vis.astype(bool)


class _Absent(CorruptFileError):
    """No entry yet (not a warning: it is simply built)."""


def entry_folder(root: Path, log_path: Path, key: str) -> Path:
    resolved = Path(log_path).resolve()
    name = f"{resolved.name}-{hashlib.sha256(str(resolved).encode()).hexdigest()[:8]}"
    return Path(root) / name / key[:16]


def cached_log(log_path: Path, model_input: Any, classes: tuple[Any, ...], grid: BevGrid, every: int,
               root: Path, verify: bool = False, cameras: str | None = None) -> CacheEntry:
    """The cache entry of one log, built if absent, stale or damaged.

    Args:
        log_path: the log folder.
        model_input: the network's InputConfig.
        classes: LayerClass tuple (hdmap.data.groundtruth.class_set).
        grid: the BevGrid of the labels.
        every: use every n-th frame.
        root: the cache root.
        verify: check every file's CRC32, not only sizes (and CRC where mtimes moved).
        cameras: the log's cameras to cache (`hdmap.data.rig`; None: front).

    Raises:
        FormatError: the log has neither map nor annotations.
        OutputError: the cache root is not writable.
    """
    parts = config_key(model_input, grid, classes, every, cameras)
    identity = log_identity(log_path)
    key = _digest({"config": parts, "log": identity})
    folder = entry_folder(root, log_path, key)
    try:
        return CacheEntry.open(folder, key, verify)
    except _Absent:
        pass
    except (CorruptFileError, KeyError, TypeError) as err:
        log.warning("%s: damaged frame cache entry (%s); rebuilding it", folder, err)
    return _build(log_path, model_input, classes, grid, every, folder, key, parts, identity, cameras)


def _build(log_path: Path, model_input: Any, classes: tuple[Any, ...], grid: BevGrid, every: int,
           folder: Path, key: str, parts: dict[str, Any], identity: str, cameras: str | None = None) -> CacheEntry:
    from hdmap.data import open_rig
    from hdmap.data.groundtruth import labelled_frames
    from hdmap.predict import InputWarp

    sequence = open_rig(log_path, cameras)
    if sequence.vector_map is None and sequence.annotations is None:
        raise FormatError(f"{log_path}: training needs a log with a map and/or annotations")
    folder.parent.mkdir(parents=True, exist_ok=True)
    stage = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        _write(stage, sequence, labelled_frames, InputWarp(model_input), model_input, classes, grid, every,
               key, parts, identity, log_path)
        _publish(stage, folder, key)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    for other in folder.parent.iterdir():
        # Entries of this log made before a file of it changed can never be used again.
        if other != folder and not other.name.startswith(".") and _identity_of(other) not in (None, identity):
            shutil.rmtree(other, ignore_errors=True)
    return CacheEntry.open(folder, key)


def _identity_of(folder: Path) -> str | None:
    try:
        return json.loads((folder / MANIFEST).read_text())["log_identity"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write(stage: Path, sequence: Any, labelled_frames: Any, warp: Any, model_input: Any,
           classes: tuple[Any, ...], grid: BevGrid, every: int, key: str, parts: dict[str, Any],
           identity: str, log_path: Path) -> None:
    capacity = sequence.count(every)
    packed_w = (grid.cols + 7) // 8
    shapes = {"images": (model_input.height_px, model_input.width_px, 3),
              "masks": (len(classes), grid.rows, packed_w)}
    # Written in place row by row: building a log never holds more than one frame.
    files = {name: np.lib.format.open_memmap(stage / f"{name}.npy", mode="w+", dtype=np.uint8,
                                             shape=(max(capacity, 1), *shape))
             for name, shape in shapes.items()}
    visible: list[np.ndarray] = []
    keys: dict[bytes, int] = {}
    vis_index: list[int] = []
    frame_index: list[int] = []
    counts = np.zeros(len(classes), np.int64)
    valid_cells = 0
    n = 0
    for frame, labels in labelled_frames(sequence, classes, grid, every=every, view=warp.camera):
        files["images"][n] = warp(frame.image, frame.camera)
        files["masks"][n] = np.packbits(labels.masks, axis=-1)
        vis = labels.visible & warp.visible(grid, frame.camera)
        packed = np.packbits(vis, axis=-1)
        k = keys.setdefault(packed.tobytes(), len(visible))
        if k == len(visible):
            visible.append(packed)
        vis_index.append(k)
        frame_index.append([frame.camera.name, frame.index] if len(sequence.cameras) > 1 else frame.index)
        counts += labels.masks[:, vis].sum(axis=1)
        valid_cells += int(vis.sum())
        n += 1
    for array in files.values():
        array.flush()
    files.clear()  # unmaps them
    if n < max(capacity, 1):
        for name, shape in shapes.items():
            _shrink(stage / f"{name}.npy", n, shape)
    np.save(stage / "visible.npy", np.stack(visible) if visible else np.zeros((0, grid.rows, packed_w), np.uint8))
    np.save(stage / "visible_index.npy", np.asarray(vis_index, np.int64))
    manifest: dict[str, Any] = {
        "key": key, "config": parts, "log_identity": identity, "log": str(Path(log_path).resolve()),
        "frames": n, "frame_index": frame_index, "skipped": len(sequence.skipped),
        "classes": [c.name for c in classes], "class_counts": counts.tolist(), "valid_cells": valid_cells,
        "grid_cols": grid.cols, "files": {}}
    for name in ARRAYS:
        path = stage / f"{name}.npy"
        rows = _Rows.open(path)
        st = path.stat()
        manifest["files"][name] = {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "crc32": _crc32(path),
                                   "shape": list(rows.shape), "dtype": rows.dtype}
    tmp = stage / f".{MANIFEST}.partial"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, stage / MANIFEST)


def _shrink(path: Path, n: int, shape: tuple[int, ...]) -> None:
    """Rewrite `path` with its first `n` rows (frames were skipped), chunk by chunk."""
    src = np.load(path, mmap_mode="r")
    tmp = path.with_name(f".{path.name}.shrink")
    if n == 0:
        np.save(tmp, np.zeros((0, *shape), np.uint8))
    else:
        dst = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(n, *shape))
        for start in range(0, n, 64):
            dst[start:start + 64] = src[start:min(start + 64, n)]
        dst.flush()
        del dst
    del src
    os.replace(tmp, path)


def _publish(stage: Path, folder: Path, key: str) -> None:
    """Rename the staged entry into place, replacing a damaged one; if another process
    published the same key meanwhile, keep theirs (it may be reading it)."""
    if folder.exists():
        try:
            CacheEntry.open(folder, key)
            return
        except (CorruptFileError, KeyError, TypeError):
            pass
        trash = folder.parent / f".{folder.name}.trash-{os.getpid()}"
        try:
            os.rename(folder, trash)
        except FileNotFoundError:
            pass
        else:
            shutil.rmtree(trash, ignore_errors=True)
    try:
        os.rename(stage, folder)
    except OSError:
        if not (folder / MANIFEST).is_file():
            raise


class CachedFrames:
    """The cached frames of several logs as one indexable set (the interface of
    `hdmap.train.FrameSet`: `len`, `classes`, `class_frequencies`, `read`).

    Args:
        entries: one per log, in order; frame i of the set is frame i - offset of its log.
    """

    def __init__(self, entries: list[CacheEntry]):
        if not entries:
            raise FormatError("no logs to train on")
        classes = {tuple(e.manifest["classes"]) for e in entries}
        if len(classes) != 1:
            raise FormatError(f"cache entries of different class sets: {sorted(classes)}")
        self.entries = entries
        self.classes: tuple[str, ...] = classes.pop()
        self.offsets = np.cumsum([0] + [len(e) for e in entries])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def class_frequencies(self) -> np.ndarray:
        """(C,) fraction of valid cells that are positive, from the manifests' counts."""
        counts = np.sum([np.asarray(e.manifest["class_counts"], np.int64) for e in self.entries], axis=0)
        valid = sum(int(e.manifest["valid_cells"]) for e in self.entries)
        return counts.astype(np.float64) / max(valid, 1)

    def read(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frames `index` (any order) -> images (B, H, W, 3) uint8, masks (B, C, S, S)
        uint8, valid (B, S, S) bool."""
        index = np.asarray(index, np.int64)
        if len(index) and (index.min() < 0 or index.max() >= len(self)):
            raise IndexError(f"frame index out of range 0..{len(self) - 1}")
        which = np.searchsorted(self.offsets, index, side="right") - 1
        parts = []
        for e in np.unique(which):
            sel = np.flatnonzero(which == e)
            parts.append((sel, self.entries[e].read(index[sel] - self.offsets[e])))
        first = parts[0][1] if parts else self.entries[0].read(np.zeros(0, np.int64))
        result = tuple(np.empty((len(index), *a.shape[1:]), a.dtype) for a in first)
        for sel, arrays in parts:
            for r, a in zip(result, arrays, strict=True):
                r[sel] = a
        return result  # type: ignore[return-value]


def open_cache(logs: list[Path], model_input: Any, classes: tuple[Any, ...], grid: BevGrid, every: int,
               root: Path | None = None, verify: bool = False, progress: Any = None,
               cameras: str | None = None) -> CachedFrames:
    """The cached frames of `logs`, building the entries that are missing or stale.

    Raises:
        FormatError: a log lacks map and annotations, or no log has a usable frame.
    """
    root = Path(root) if root is not None else default_cache_dir()
    entries = []
    for path in logs:
        entries.append(cached_log(path, model_input, classes, grid, every, root, verify, cameras))
        if progress is not None:
            progress()
    frames = CachedFrames(entries)
    if len(frames) == 0:
        raise FormatError(f"no usable frames in {[str(p) for p in logs]}")
    return frames


__all__ = ["CACHE_FORMAT", "CacheEntry", "CachedFrames", "cached_log", "default_cache_dir", "log_identity",
           "open_cache"]
