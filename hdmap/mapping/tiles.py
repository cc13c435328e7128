"""`TiledMap`: sparse square tiles in the city frame, allocated on demand.

Each tile keeps, for its N x N cells (north-up, see `hdmap.mapping.warp`):
- `logodds` (N, N, C) float32: unclamped sums of weighted log-odds evidence per class;
- `weight` (N, N) float32: the sum of confidence weights (both views into `Tile.sums`);
- `count` (N, N) int32: frames that observed the cell;
- `latest_t` (N, N) int64 and `latest` (N, N, D) float32: time and probability of the
  latest confident observation, for the dynamic classes (vehicles, see fusion.py).
Class layers are the last axis, the layout the warp produces, so fusing a frame adds
contiguous blocks.
Sums merge by addition and `latest` by the later time (on equal times, the larger
probability), so maps of several logs or of parts of one log combine in any order.
Memory grows with the visited area only.

A saved state (`map.json` + `tiles.npz`) is validated as a whole on load: a corrupt or
hand-edited state is refused with the file and field at fault, before any of it is used.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.mapping.paint import IMAGE_PAINT, NO_EVIDENCE

STATE_VERSION = 2
# Layers a map may lack and still merge with one that has them: a layer whose prior reads
# as "nothing seen", so the missing layer is exactly its empty one (zero evidence). The
# camera's paint (prior 0.5 = its NO_EVIDENCE) is one; a network class is not, since its
# prior would read as "seen, and absent" wherever the other map looked.
OPTIONAL_LAYERS = (IMAGE_PAINT,)
OPTIONAL_PRIOR = NO_EVIDENCE
NEVER = np.iinfo(np.int64).min
TILE_ARRAYS = ("sums", "count", "latest_t", "latest")
# What reading a damaged npz raises: zip structure, CRC, deflate stream, truncation, header.
# What numpy raises for a damaged npz (read by TiledMap.load and the city tile store).
NPZ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError)


@dataclass(eq=False)
class Tile:
    """One tile's layers. `sums` (N, N, C + 1 + D) holds, along its last axis, the
    log-odds sums of the C classes, the weight sum, and the weighted probability sums of
    the D dynamic classes: one contiguous block, so a frame is added in one operation."""

    sums: np.ndarray
    count: np.ndarray
    latest_t: np.ndarray
    latest: np.ndarray

    @classmethod
    def empty(cls, classes: int, dynamic: int, n: int) -> Tile:
        return cls(np.zeros((n, n, classes + 1 + dynamic), np.float32), np.zeros((n, n), np.int32),
                   np.full((n, n), NEVER, np.int64), np.zeros((n, n, dynamic), np.float32))

    @property
    def classes(self) -> int:
        return self.sums.shape[2] - 1 - self.latest.shape[2]

    @property
    def logodds(self) -> np.ndarray:
        """(N, N, C) view: unclamped log-odds sums."""
        return self.sums[:, :, :self.classes]

    @property
    def weight(self) -> np.ndarray:
        """(N, N) view: sum of confidence weights."""
        return self.sums[:, :, self.classes]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.sums, self.count, self.latest_t, self.latest))

    def arrays(self) -> dict[str, np.ndarray]:
        return {"sums": self.sums, "count": self.count, "latest_t": self.latest_t, "latest": self.latest}

    def copy(self) -> Tile:
        return Tile(*(a.copy() for a in self.arrays().values()))

    def widened(self, index: list[int], classes: int) -> Tile:
        """This tile with `classes` class layers, its own at `index` and the others empty."""
        n, c = self.sums.shape[0], self.classes
        sums = np.zeros((n, n, classes + self.sums.shape[2] - c), np.float32)
        sums[:, :, index] = self.sums[:, :, :c]
        sums[:, :, classes:] = self.sums[:, :, c:]
        return Tile(sums, self.count.copy(), self.latest_t.copy(), self.latest.copy())

    def merge(self, other: Tile) -> None:
        """Add `other` into this tile. `latest` keeps the later observation; on equal
        times (simulated logs all start at the same timestamp) the element-wise larger
        probability, so that merging is commutative and associative, bit for bit, in
        every layer but the float sums (whose additions round)."""
        self.sums += other.sums
        self.count += other.count
        newer = (other.latest_t > self.latest_t)[:, :, None]
        tied = (other.latest_t == self.latest_t)[:, :, None]
        self.latest = np.where(newer, other.latest, np.where(tied, np.maximum(self.latest, other.latest),
                                                             self.latest))
        self.latest_t = np.maximum(self.latest_t, other.latest_t)


@dataclass(eq=False)
class TiledMap:
    """Attributes:
        classes: layer names; `dynamic`: those fused latest-wins (a subset).
        priors: prior probability per class (the log-odds are relative to it).
        resolution_m: cell size; tile_px: cells per tile side.
        city: city code of the logs (maps of different cities do not merge).
        logs: ids of the logs fused in.
    """

    classes: tuple[str, ...]
    dynamic: tuple[str, ...]
    priors: tuple[float, ...]
    resolution_m: float = 0.15625
    tile_px: int = 256
    city: str = ""
    logs: list[str] = field(default_factory=list)
    tiles: dict[tuple[int, int], Tile] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not set(self.dynamic) <= set(self.classes):
            raise FormatError(f"dynamic classes {self.dynamic} are not among {self.classes}")
        if len(self.priors) != len(self.classes):
            raise FormatError(f"{len(self.priors)} priors for {len(self.classes)} classes")
        # The same contract as a loaded state's (see `read_state_meta`), for maps made in memory.
        if not all(_is_number(p) and 0.0 < p < 1.0 for p in self.priors):
            raise FormatError(f"priors {self.priors}: expected probabilities strictly between 0 and 1")
        if not _is_number(self.resolution_m) or not self.resolution_m > 0:
            raise FormatError(f"resolution_m {self.resolution_m}: expected a positive number of metres")
        if not _is_int(self.tile_px) or self.tile_px <= 0:
            raise FormatError(f"tile_px {self.tile_px}: expected a positive integer number of cells")

    @property
    def tile_m(self) -> float:
        return self.tile_px * self.resolution_m

    @property
    def dynamic_index(self) -> list[int]:
        return [self.classes.index(c) for c in self.dynamic]

    def tile(self, key: tuple[int, int]) -> Tile:
        """The tile at `key`, allocated empty on first use."""
        t = self.tiles.get(key)
        if t is None:
            t = Tile.empty(len(self.classes), len(self.dynamic), self.tile_px)
            self.tiles[key] = t
        return t

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for t in self.tiles.values())

    def compatible(self, other: TiledMap) -> str | None:
        """Why `other` cannot merge into this map, or None."""
        for name in ("classes", "dynamic", "priors", "resolution_m", "tile_px", "city"):
            if getattr(self, name) != getattr(other, name):
                return f"{name} differs ({getattr(self, name)!r} vs {getattr(other, name)!r})"
        return None

    def widened(self, classes: tuple[str, ...], priors: tuple[float, ...]) -> TiledMap:
        """This map with the class layers `classes` (a superset of its own, in their order),
        those it lacks empty: only `OPTIONAL_LAYERS` may be missing, so that the empty layer
        reads as what it is, nothing seen.

        Raises:
            FormatError: `classes` drops or reorders one of this map's, adds another
                layer, or gives one of its classes another prior.
        """
        added = [c for c in classes if c not in self.classes]
        if [c for c in classes if c in self.classes] != list(self.classes) or len(set(classes)) != len(classes):
            raise FormatError(f"classes {classes!r} do not hold {self.classes!r} in its order")
        if set(added) - set(OPTIONAL_LAYERS):
            raise FormatError(f"classes {tuple(added)!r} are missing; only {OPTIONAL_LAYERS!r} may be")
        wide_prior = dict(zip(classes, priors, strict=True))
        if any(wide_prior[c] != p for c, p in zip(self.classes, self.priors, strict=True)):
            raise FormatError(f"priors differ ({self.priors!r} vs {priors!r})")
        if any(wide_prior[c] != OPTIONAL_PRIOR for c in added):
            raise FormatError(f"priors {tuple(wide_prior[c] for c in added)!r} of {tuple(added)!r}; "
                              f"an empty layer reads as nothing seen only at {OPTIONAL_PRIOR}")
        index = [classes.index(c) for c in self.classes]
        return TiledMap(tuple(classes), self.dynamic, tuple(priors), self.resolution_m, self.tile_px, self.city,
                        list(self.logs), {key: t.widened(index, len(classes)) for key, t in self.tiles.items()})

    def merge(self, other: TiledMap) -> None:
        """Add `other` into this map (tile-wise sums, latest-wins by time). A map without
        one of the `OPTIONAL_LAYERS` the other has (built with `--no-image-paint`, or before
        the layer existed) takes it empty: exact, since no evidence is what it holds.

        Raises:
            FormatError: the maps differ in layout or city, or share a log (its
                evidence would be counted twice).
        """
        if other is self:
            raise FormatError("cannot merge a map into itself: its evidence would count twice")
        reason, widened = self.compatible(other), None
        if reason and self.classes != other.classes:
            narrow, wide = (self, other) if len(self.classes) < len(other.classes) else (other, self)
            try:
                widened = narrow.widened(wide.classes, wide.priors)
            except FormatError:
                pass
            if widened is not None and widened.compatible(wide) is None:
                reason = None
        if reason:
            raise FormatError(f"cannot merge maps: {reason}")
        shared = sorted(set(self.logs) & set(other.logs))
        if shared:
            raise FormatError(f"cannot merge maps: both contain log(s) {', '.join(shared)}; "
                              "their evidence would count twice")
        if widened is not None and narrow is self:
            self.classes, self.priors, self.tiles = widened.classes, widened.priors, widened.tiles
        elif widened is not None:
            other = widened
        for key, tile in other.tiles.items():
            if key in self.tiles:
                self.tiles[key].merge(tile)
            else:
                self.tiles[key] = tile.copy()
        self.logs.extend(other.logs)

    def observed_cells(self) -> int:
        return int(sum(np.count_nonzero(t.count) for t in self.tiles.values()))

    def bounds_tiles(self) -> tuple[int, int, int, int]:
        """(tx_min, ty_min, tx_max, ty_max) over allocated tiles."""
        if not self.tiles:
            raise FormatError("the map is empty: no frame was fused")
        keys = np.array(list(self.tiles))
        return int(keys[:, 0].min()), int(keys[:, 1].min()), int(keys[:, 0].max()), int(keys[:, 1].max())

    # -- persistence -------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {"version": STATE_VERSION, "classes": list(self.classes), "dynamic": list(self.dynamic),
                "priors": list(self.priors), "resolution_m": self.resolution_m, "tile_px": self.tile_px,
                "city": self.city, "logs": self.logs, "tiles": [list(k) for k in sorted(self.tiles)]}

    def save(self, folder: Path, extra: dict[str, Any] | None = None) -> None:
        """Write `folder/map.json` and `folder/tiles.npz` (staged, then renamed)."""
        folder = Path(folder)
        tmp = folder.with_name(f".{folder.name}.partial")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        arrays = {}
        for (tx, ty), t in self.tiles.items():
            for name, array in t.arrays().items():
                arrays[f"{tx}_{ty}_{name}"] = array
        np.savez(tmp / "tiles.npz", **arrays)
        (tmp / "map.json").write_text(json.dumps({**self.meta(), **(extra or {})}, indent=1))
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)

    @classmethod
    def load(cls, folder: Path) -> TiledMap:
        """Read and validate a state written by `save`.

        Raises:
            MissingFileError: `map.json` or `tiles.npz` is absent.
            CorruptFileError: either file is damaged or inconsistent; the message names
                the file and the field (or array) at fault.
        """
        folder = Path(folder)
        meta_path, tiles_path = folder / "map.json", folder / "tiles.npz"
        for p in (meta_path, tiles_path):
            if not p.is_file():
                raise MissingFileError(f"{p}: not found; expected a map state folder written by hdmap build")
        meta = read_state_meta(meta_path)
        m = cls(tuple(meta["classes"]), tuple(meta["dynamic"]), tuple(float(p) for p in meta["priors"]),
                float(meta["resolution_m"]), meta["tile_px"], meta["city"], list(meta["logs"]))
        keys = [(tx, ty) for tx, ty in meta["tiles"]]
        n, c, d = m.tile_px, len(m.classes), len(m.dynamic)
        expected = {"sums": ((n, n, c + 1 + d), np.float32), "count": ((n, n), np.int32),
                    "latest_t": ((n, n), np.int64), "latest": ((n, n, d), np.float32)}
        try:
            # np.load would hand back a bare array for an .npy file put in its place.
            if not zipfile.is_zipfile(tiles_path):
                raise zipfile.BadZipFile("not a zip archive (truncated, or not an npz)")
            with np.load(tiles_path, allow_pickle=False) as data:
                names = {f"{tx}_{ty}_{name}" for tx, ty in keys for name in TILE_ARRAYS}
                unlisted = sorted(set(data.files) - names)
                if unlisted:
                    raise CorruptFileError(f"{tiles_path}: array {unlisted[0]!r} belongs to no tile listed in "
                                           f"{meta_path} ('tiles'); expected only the listed tiles' arrays")
                for key in keys:
                    m.tiles[key] = Tile(*(read_tile_array(data, tiles_path, key, kind, *expected[kind])
                                          for kind in TILE_ARRAYS))
        except CorruptFileError:
            raise
        except NPZ_ERRORS as err:
            raise CorruptFileError(f"{tiles_path}: unreadable map state ({_error_name(err)}: {err}); "
                                   "expected the npz archive written by hdmap build") from err
        return m


def read_state_meta(path: Path) -> dict[str, Any]:
    """`map.json`, every field checked; raises CorruptFileError naming the field."""
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CorruptFileError(f"{path}: unreadable map state ({type(err).__name__}: {err})") from err
    if not isinstance(meta, dict):
        raise CorruptFileError(f"{path}: holds a {type(meta).__name__}; expected a JSON object")

    def bad(name: str, expected: str) -> CorruptFileError:
        return CorruptFileError(f"{path}: field {name!r} is {meta[name]!r}; expected {expected}")

    for name in ("version", "classes", "dynamic", "priors", "resolution_m", "tile_px", "city", "logs", "tiles"):
        if name not in meta:
            raise CorruptFileError(f"{path}: field {name!r} is missing; expected a map state written by hdmap build")
    # The version first: any other field may legitimately differ between versions.
    if not _is_int(meta["version"]) or meta["version"] != STATE_VERSION:
        raise bad("version", f"{STATE_VERSION} (a state written by this version of hdmap)")
    classes, dynamic, priors = meta["classes"], meta["dynamic"], meta["priors"]
    if not _is_str_list(classes) or not classes or len(set(classes)) != len(classes):
        raise bad("classes", "a non-empty list of distinct class names")
    if not _is_str_list(dynamic) or len(set(dynamic)) != len(dynamic) or not set(dynamic) <= set(classes):
        raise bad("dynamic", f"a list of distinct names among the classes {classes}")
    if not isinstance(priors, list) or len(priors) != len(classes):
        raise bad("priors", f"a list of {len(classes)} probabilities, one per class")
    if not all(_is_number(p) and 0.0 < p < 1.0 for p in priors):
        raise bad("priors", "probabilities strictly between 0 and 1")
    if not _is_number(meta["resolution_m"]) or not meta["resolution_m"] > 0:
        raise bad("resolution_m", "a positive number of metres")
    if not _is_int(meta["tile_px"]) or meta["tile_px"] <= 0:
        raise bad("tile_px", "a positive integer number of cells")
    if not isinstance(meta["city"], str):
        raise bad("city", "a city code string")
    logs = meta["logs"]
    if not _is_str_list(logs) or len(set(logs)) != len(logs):
        raise bad("logs", "a list of distinct log id strings")
    tiles = meta["tiles"]
    if not isinstance(tiles, list) or not all(isinstance(k, list) and len(k) == 2 and all(map(_is_int, k))
                                              for k in tiles):
        raise CorruptFileError(f"{path}: field 'tiles' is not a list of [ix, iy] integer pairs")
    seen: set[tuple[int, int]] = set()
    for k in tiles:
        if tuple(k) in seen:
            raise CorruptFileError(f"{path}: field 'tiles' lists tile {k} twice; expected each tile once")
        seen.add(tuple(k))
    return meta


def read_tile_array(data: Any, path: Path, key: tuple[int, int], kind: str, shape: tuple[int, ...],
                    dtype: type) -> np.ndarray:
    """One array of a tile from the open npz, checked for presence, shape, dtype and values."""
    name = f"{key[0]}_{key[1]}_{kind}"
    if name not in data.files:
        raise CorruptFileError(f"{path}: array {name!r} is missing; map.json lists tile {list(key)}")
    array = data[name]
    if array.shape != shape or array.dtype != dtype:
        raise CorruptFileError(f"{path}: array {name!r} is {array.dtype} {array.shape}; expected "
                               f"{np.dtype(dtype)} {shape} (from map.json's tile_px, classes and dynamic)")
    if kind in ("sums", "latest") and not np.isfinite(array).all():
        raise CorruptFileError(f"{path}: array {name!r} holds NaN or infinite values; expected finite values")
    # Merging takes maxima of `latest`, so a value outside [0, 1] would spread to other maps.
    if kind == "latest" and not ((array >= 0) & (array <= 1)).all():
        raise CorruptFileError(f"{path}: array {name!r} holds values outside [0, 1]; expected probabilities")
    if kind == "count" and (array < 0).any():
        raise CorruptFileError(f"{path}: array {name!r} holds negative counts; expected counts >= 0")
    return array


def _error_name(err: Exception) -> str:
    """`zlib.error`, `zipfile.BadZipFile`, `EOFError`: the bare name of zlib's is just "error"."""
    kind = type(err)
    return kind.__qualname__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__qualname__}"


def _is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float | np.integer | np.floating) and not isinstance(x, bool) and math.isfinite(x)


def _is_str_list(x: Any) -> bool:
    return isinstance(x, list) and all(isinstance(v, str) for v in x)
