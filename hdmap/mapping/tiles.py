"""`TiledMap`: sparse square tiles in the city frame, allocated on demand.

Each tile keeps, for its N x N cells (north-up, see `hdmap.mapping.warp`):
- `logodds` (N, N, C) float32: unclamped sums of weighted log-odds evidence per class;
- `weight` (N, N) float32: the sum of confidence weights (both views into `Tile.sums`);
- `count` (N, N) int32: frames that observed the cell;
- `latest_t` (N, N) int64 and `latest` (N, N, D) float32: time and probability of the
  latest confident observation, for the dynamic classes (vehicles, see fusion.py).
Class layers are the last axis, the layout the warp produces, so fusing a frame adds
contiguous blocks.
Sums merge by addition and `latest` by the later time, so maps of several logs or of
parts of one log combine in any order. Memory grows with the visited area only.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.errors import CorruptFileError, FormatError, MissingFileError

STATE_VERSION = 2
NEVER = np.iinfo(np.int64).min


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

    def merge(self, other: Tile) -> None:
        self.sums += other.sums
        self.count += other.count
        newer = other.latest_t > self.latest_t
        self.latest_t = np.where(newer, other.latest_t, self.latest_t)
        self.latest = np.where(newer[:, :, None], other.latest, self.latest)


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

    def merge(self, other: TiledMap) -> None:
        """Add `other` into this map (tile-wise sums, latest-wins by time)."""
        reason = self.compatible(other)
        if reason:
            raise FormatError(f"cannot merge maps: {reason}")
        for key, tile in other.tiles.items():
            if key in self.tiles:
                self.tiles[key].merge(tile)
            else:
                self.tiles[key] = tile.copy()
        self.logs.extend(x for x in other.logs if x not in self.logs)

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
        folder = Path(folder)
        meta_path, tiles_path = folder / "map.json", folder / "tiles.npz"
        for p in (meta_path, tiles_path):
            if not p.is_file():
                raise MissingFileError(f"{p}: not found; expected a map state folder written by hdmap build")
        try:
            meta = json.loads(meta_path.read_text())
            m = cls(tuple(meta["classes"]), tuple(meta["dynamic"]), tuple(meta["priors"]),
                    float(meta["resolution_m"]), int(meta["tile_px"]), meta["city"], list(meta["logs"]))
            if meta.get("version") != STATE_VERSION:
                raise CorruptFileError(f"{meta_path}: state version {meta.get('version')}, expected {STATE_VERSION}")
            with np.load(tiles_path, allow_pickle=False) as data:
                for tx, ty in meta["tiles"]:
                    parts = [data[f"{tx}_{ty}_{name}"] for name in ("sums", "count", "latest_t", "latest")]
                    m.tiles[(int(tx), int(ty))] = Tile(*parts)
        except (KeyError, ValueError, OSError, json.JSONDecodeError) as err:
            raise CorruptFileError(f"{folder}: unreadable map state ({type(err).__name__}: {err})") from err
        return m
