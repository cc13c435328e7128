"""`TileStore`: a merged map kept on disk, one file per tile, and the merge that fills it.

A city merged from a thousand logs need not fit in memory, so its map lives in a folder:

    map.json          the layout (the fields of a `TiledMap` state: classes, dynamic, priors,
                      resolution_m, tile_px, city, logs, tiles) plus `format` and the extra
                      metadata (georeference, fusion), written last: a store without it is
                      incomplete
    tiles/IX_IY.npz   one tile: the arrays of `hdmap.mapping.tiles.Tile`, named as in a
                      saved state (`IX_IY_sums`, ...), written to a temporary name and renamed

A file per tile, not a chunked array store (zarr): the map is sparse and keyed by integer
tile indices, which is exactly a folder of files, with no bounding box to fix in advance and
no extra dependency; each tile is written once, atomically, by whichever task owns it, so
concurrent merge tasks never share a file and a killed merge leaves only whole tiles.

The merge (`merge_block`) reads the per-log states a tile at a time (an npz is read lazily,
member by member) and folds each tile's contributions in one fixed order, the logs sorted by
id. Float sums do not associate, so a fixed order per tile is what makes the result the same
bit for bit whatever the engine, the number of workers or the order in which tasks finish,
and the same as `hdmap merge` (a left fold, `TiledMap.merge`) of the states in that order. The
tasks split the map by space (blocks of tiles), not by logs: a reduction over logs would hold
the whole city in its last step, a block holds a bounded number of tiles.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.mapping.tiles import NPZ_ERRORS, TILE_ARRAYS, Tile, TiledMap, read_state_meta, read_tile_array

STORE_FORMAT = "hdmap-tile-store/1"
TILES_DIR = "tiles"
META = "map.json"
BLOCK_BYTES = 64 * 2**20  # working set of one merge task (its block of tiles)
_LAYOUT_FIELDS = frozenset({"version", "classes", "dynamic", "priors", "resolution_m", "tile_px", "city", "logs",
                            "tiles", "format"})

Key = tuple[int, int]


@dataclass(frozen=True)
class MapLayout:
    """What maps must share to merge (the layout fields of `TiledMap`)."""

    classes: tuple[str, ...]
    dynamic: tuple[str, ...]
    priors: tuple[float, ...]
    resolution_m: float
    tile_px: int
    city: str

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> MapLayout:
        return cls(tuple(meta["classes"]), tuple(meta["dynamic"]), tuple(float(p) for p in meta["priors"]),
                   float(meta["resolution_m"]), int(meta["tile_px"]), meta["city"])

    @property
    def tile_m(self) -> float:
        return self.tile_px * self.resolution_m

    @property
    def tile_bytes(self) -> int:
        n, c, d = self.tile_px, len(self.classes), len(self.dynamic)
        return n * n * (4 * (c + 1 + d) + 4 + 8 + 4 * d)

    def expected(self) -> dict[str, tuple[tuple[int, ...], type]]:
        """Shape and dtype of each tile array."""
        n, c, d = self.tile_px, len(self.classes), len(self.dynamic)
        return {"sums": ((n, n, c + 1 + d), np.float32), "count": ((n, n), np.int32),
                "latest_t": ((n, n), np.int64), "latest": ((n, n, d), np.float32)}

    def empty_map(self, logs: Iterable[str] = ()) -> TiledMap:
        return TiledMap(self.classes, self.dynamic, self.priors, self.resolution_m, self.tile_px, self.city,
                        list(logs))

    def differs(self, other: MapLayout) -> str | None:
        """Why maps of `other`'s layout cannot merge with this one's, or None."""
        for name in ("classes", "dynamic", "priors", "resolution_m", "tile_px", "city"):
            if getattr(self, name) != getattr(other, name):
                return f"{name} differs ({getattr(self, name)!r} vs {getattr(other, name)!r})"
        return None


@dataclass(frozen=True)
class StateIndex:
    """A saved per-log state, known by its `map.json` alone (no tile is read).

    Attributes:
        folder: the `map_state` folder.
        layout: its layout.
        logs: its log ids.
        keys: its tiles.
        extra: the metadata written beside the layout (georeference, fusion).
    """

    folder: Path
    layout: MapLayout
    logs: tuple[str, ...]
    keys: frozenset[Key]
    extra: dict[str, Any]

    @classmethod
    def read(cls, folder: Path) -> StateIndex:
        """Index the state in `folder` (an output folder or its map_state/).

        Raises:
            MissingFileError: no map.json or tiles.npz.
            CorruptFileError: map.json is damaged (the field at fault is named).
        """
        folder = Path(folder)
        if (folder / "map_state").is_dir():
            folder = folder / "map_state"
        for name in (META, "tiles.npz"):
            if not (folder / name).is_file():
                raise MissingFileError(f"{folder / name}: not found; expected a map state written by hdmap build")
        meta = read_state_meta(folder / META)
        return cls(folder, MapLayout.from_meta(meta), tuple(meta["logs"]),
                   frozenset((int(x), int(y)) for x, y in meta["tiles"]),
                   {k: v for k, v in meta.items() if k not in _LAYOUT_FIELDS})

    def read_tiles(self, keys: Iterable[Key]) -> dict[Key, Tile]:
        """The tiles `keys` of this state (each checked as `TiledMap.load` checks it)."""
        path = self.folder / "tiles.npz"
        expected = self.layout.expected()
        try:
            if not zipfile.is_zipfile(path):
                raise zipfile.BadZipFile("not a zip archive (truncated, or not an npz)")
            with np.load(path, allow_pickle=False) as data:
                return {key: Tile(*(read_tile_array(data, path, key, kind, *expected[kind]) for kind in TILE_ARRAYS))
                        for key in keys}
        except CorruptFileError:
            raise
        except NPZ_ERRORS as err:
            raise CorruptFileError(f"{path}: unreadable map state ({type(err).__name__}: {err}); "
                                   "expected the npz archive written by hdmap build") from err


def check_mergeable(states: list[StateIndex]) -> None:
    """Refuse states that cannot merge: another layout or city, or a log in two of them.

    Raises:
        FormatError: naming the state at fault.
    """
    if not states:
        raise FormatError("no map state to merge")
    first = states[0]
    seen: dict[str, Path] = {}
    for state in states:
        reason = first.layout.differs(state.layout)
        if reason:
            raise FormatError(f"{state.folder}: cannot merge with {first.folder}: {reason}")
        for log_id in state.logs:
            if log_id in seen:
                raise FormatError(f"{state.folder}: log {log_id} is also in {seen[log_id]}; "
                                  "its evidence would count twice")
            seen[log_id] = state.folder


def merge_order(states: list[StateIndex]) -> list[StateIndex]:
    """The fixed order of every merge: by log ids (the order `hdmap merge` must be given
    the states in to produce the same bits)."""
    return sorted(states, key=lambda s: s.logs)


def plan_blocks(keys: Iterable[Key], layout: MapLayout, block_bytes: int = BLOCK_BYTES) -> list[list[Key]]:
    """Split tiles into square blocks of about `block_bytes` of tiles: one merge task each.

    Returns:
        the blocks, each a sorted list of keys, in sorted order (deterministic).
    """
    side = max(1, int(np.sqrt(max(1, block_bytes // layout.tile_bytes))))
    blocks: dict[Key, list[Key]] = {}
    for x, y in sorted(set(keys)):
        blocks.setdefault((x // side, y // side), []).append((x, y))
    return [blocks[b] for b in sorted(blocks)]


class TileStore:
    """A map on disk, a file per tile (see the module docstring).

    Args:
        folder: the store's folder.
        layout: the layout of its tiles.
    """

    def __init__(self, folder: Path, layout: MapLayout):
        self.folder = Path(folder)
        self.layout = layout
        self.logs: tuple[str, ...] = ()
        self.keys: frozenset[Key] = frozenset()
        self.extra: dict[str, Any] = {}

    @classmethod
    def create(cls, folder: Path, layout: MapLayout) -> TileStore:
        """A new, empty store (its folder must not hold one already)."""
        folder = Path(folder)
        if (folder / META).exists() or (folder / TILES_DIR).exists():
            raise FormatError(f"{folder}: already holds a tile store; write a new one in a new folder")
        (folder / TILES_DIR).mkdir(parents=True)
        return cls(folder, layout)

    @classmethod
    def open(cls, folder: Path) -> TileStore:
        """Open a finished store.

        Raises:
            MissingFileError: no map.json (not a store, or a merge that did not finish).
            CorruptFileError: map.json is damaged, or names no tile store.
        """
        folder = Path(folder)
        path = folder / META
        if not path.is_file():
            raise MissingFileError(f"{path}: not found; expected a tile store written by hdmap build city")
        meta = read_state_meta(path)
        if meta.get("format") != STORE_FORMAT:
            raise CorruptFileError(f"{path}: field 'format' is {meta.get('format')!r}; expected {STORE_FORMAT!r}")
        store = cls(folder, MapLayout.from_meta(meta))
        store.logs = tuple(meta["logs"])
        store.keys = frozenset((int(x), int(y)) for x, y in meta["tiles"])
        store.extra = {k: v for k, v in meta.items() if k not in _LAYOUT_FIELDS}
        return store

    def tile_path(self, key: Key) -> Path:
        return self.folder / TILES_DIR / f"{key[0]}_{key[1]}.npz"

    def write(self, key: Key, tile: Tile) -> None:
        """Write one tile (to a temporary name, then renamed: readers never see half a tile)."""
        path = self.tile_path(key)
        tmp = path.with_name(f".{path.stem}.partial.npz")
        np.savez(tmp, **{f"{key[0]}_{key[1]}_{name}": array for name, array in tile.arrays().items()})
        os.replace(tmp, path)

    def read(self, key: Key) -> Tile:
        """One tile, checked for shapes, dtypes and values.

        Raises:
            MissingFileError: the store lists the tile but its file is absent.
            CorruptFileError: the file is damaged.
        """
        path = self.tile_path(key)
        if not path.is_file():
            raise MissingFileError(f"{path}: not found; {self.folder / META} lists tile {list(key)}")
        expected = self.layout.expected()
        try:
            with np.load(path, allow_pickle=False) as data:
                return Tile(*(read_tile_array(data, path, key, kind, *expected[kind]) for kind in TILE_ARRAYS))
        except CorruptFileError:
            raise
        except NPZ_ERRORS as err:
            raise CorruptFileError(f"{path}: unreadable tile ({type(err).__name__}: {err})") from err

    def finish(self, logs: Iterable[str], keys: Iterable[Key], extra: dict[str, Any] | None = None) -> None:
        """Write map.json, which makes the store complete; every tile in `keys` must be written."""
        keys = frozenset(keys)
        missing = [k for k in sorted(keys) if not self.tile_path(k).is_file()]
        if missing:
            raise FormatError(f"{self.folder}: tile {list(missing[0])} was not written; the merge is incomplete")
        self.logs, self.keys, self.extra = tuple(sorted(logs)), keys, dict(extra or {})
        meta = self.layout.empty_map(self.logs).meta()
        meta["tiles"] = [list(k) for k in sorted(keys)]
        path = self.folder / META
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_text(json.dumps({**meta, "format": STORE_FORMAT, **self.extra}, indent=1))
        os.replace(tmp, path)

    def bounds_tiles(self) -> tuple[int, int, int, int]:
        """(tx_min, ty_min, tx_max, ty_max) over the stored tiles."""
        if not self.keys:
            raise FormatError(f"{self.folder}: the map is empty: no tile was merged")
        keys = np.array(sorted(self.keys))
        return int(keys[:, 0].min()), int(keys[:, 1].min()), int(keys[:, 0].max()), int(keys[:, 1].max())

    @property
    def nbytes(self) -> int:
        """Bytes of the tile files on disk."""
        return sum(self.tile_path(k).stat().st_size for k in self.keys)

    def to_tiled_map(self) -> TiledMap:
        """The whole store in memory (for maps that fit: tests, small cities)."""
        tiled = self.layout.empty_map(self.logs)
        for key in sorted(self.keys):
            tiled.tiles[key] = self.read(key)
        return tiled


def merge_block(states: list[StateIndex], block: list[Key], store: TileStore) -> list[Key]:
    """Merge the tiles `block` of `states` into `store`: the merge task of one block.

    Each tile is the left fold of its contributions in `merge_order`, as `TiledMap.merge`
    computes it; the working set is the block's tiles.

    Returns:
        the keys written (those of the block that some state has).
    """
    wanted = set(block)
    merged: dict[Key, Tile] = {}
    for state in merge_order(states):
        keys = sorted(wanted & state.keys)
        if not keys:
            continue
        for key, tile in state.read_tiles(keys).items():
            if key in merged:
                merged[key].merge(tile)
            else:
                merged[key] = tile
    for key in sorted(merged):
        store.write(key, merged[key])
    return sorted(merged)


__all__ = ["BLOCK_BYTES", "STORE_FORMAT", "MapLayout", "StateIndex", "TileStore", "check_mergeable", "merge_block",
           "merge_order", "plan_blocks"]
