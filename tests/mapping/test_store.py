"""The on-disk tile store and the block merge: bit-identical to `TiledMap.merge`, bounded
in memory, and the windowed raster equal to `MapRaster.from_map`."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.export.raster import MapRaster
from hdmap.export.windowed import StoreRaster
from hdmap.mapping.fusion import FusionConfig
from hdmap.mapping.store import MapLayout, StateIndex, TileStore, check_mergeable, merge_block, plan_blocks
from hdmap.mapping.tiles import NEVER, Tile, TiledMap

N = 16
CLASSES, DYNAMIC, PRIORS = ("drivable", "vehicle"), ("vehicle",), (0.5, 0.5)
START = 1_000


def random_tile(rng: np.random.Generator, n: int = N) -> Tile:
    count = rng.integers(0, 6, (n, n)).astype(np.int32)
    sums = rng.normal(0, 3, (n, n, 4)).astype(np.float32)   # arbitrary floats: additions round
    sums[:, :, 2] = count * rng.uniform(0.3, 1.0, (n, n)).astype(np.float32)  # weight
    times = rng.choice([NEVER, START, START + 1], (n, n)).astype(np.int64)   # ties are common
    return Tile(sums, count, times, rng.uniform(0, 1, (n, n, 1)).astype(np.float32))


def random_map(rng: np.random.Generator, log: str, keys: list[tuple[int, int]], city: str = "SIM-1",
               n: int = N) -> TiledMap:
    return TiledMap(CLASSES, DYNAMIC, PRIORS, tile_px=n, city=city, logs=[log],
                    tiles={k: random_tile(rng, n) for k in keys})


@pytest.fixture()
def states(tmp_path):
    """Five logs' states over overlapping tiles, saved as `build` saves them."""
    rng = np.random.default_rng(3)
    grid = [(x, y) for x in range(-3, 4) for y in range(-2, 3)]
    out = []
    for i in range(5):
        keys = [grid[j] for j in sorted(rng.choice(len(grid), 20, replace=False))]
        m = random_map(rng, f"log-{i}", keys)
        m.save(tmp_path / f"log-{i}" / "map_state", extra={"fusion": {}})
        out.append(tmp_path / f"log-{i}")
    return out


def left_fold(states) -> TiledMap:
    """What `hdmap merge` computes: TiledMap.merge of the states in log-id order."""
    merged = TiledMap.load(states[0] / "map_state")
    for s in states[1:]:
        merged.merge(TiledMap.load(s / "map_state"))
    return merged


def merge_into_store(states, folder, block_bytes, order=None) -> TileStore:
    index = [StateIndex.read(s) for s in states]
    check_mergeable(index)
    store = TileStore.create(folder, index[0].layout)
    keys = set().union(*(i.keys for i in index))
    blocks = plan_blocks(keys, store.layout, block_bytes)
    for b in (order(blocks) if order else blocks):
        merge_block([i for i in index if i.keys & set(b)], b, store)
    store.finish([i.logs[0] for i in index], keys, {"fusion": {}})
    return TileStore.open(folder)


def assert_maps_equal(a: TiledMap, b: TiledMap) -> None:
    assert sorted(a.tiles) == sorted(b.tiles) and sorted(a.logs) == sorted(b.logs)
    for key, tile in a.tiles.items():
        for name, array in tile.arrays().items():
            assert np.array_equal(array, b.tiles[key].arrays()[name]), (key, name)


def test_block_merge_equals_hdmap_merge_bit_for_bit_whatever_the_blocks_and_their_order(states, tmp_path):
    expected = left_fold(states)
    layout = MapLayout(CLASSES, DYNAMIC, PRIORS, 0.15625, N, "SIM-1")
    for k, (size, order) in enumerate([(layout.tile_bytes, None), (4 * layout.tile_bytes, lambda b: b[::-1]),
                                       (10**9, None)]):
        store = merge_into_store(states[::-1] if k == 1 else states, tmp_path / f"store-{k}", size, order)
        assert_maps_equal(store.to_tiled_map(), expected)
    # The states given in another order still fold in log-id order.
    assert store.logs == tuple(f"log-{i}" for i in range(5))


def test_merge_works_tile_block_by_block_with_a_bounded_working_set(tmp_path):
    """Memory of a merge task is its block, not the map: 8 logs of 48 tiles merged in
    blocks of 4 tiles never hold much more than a block (the whole map is ~50 blocks)."""
    rng = np.random.default_rng(5)
    keys = [(x, y) for x in range(12) for y in range(4)]
    states = []
    for i in range(8):
        random_map(rng, f"log-{i}", keys, n=64).save(tmp_path / f"log-{i}" / "map_state")
        states.append(tmp_path / f"log-{i}")
    index = [StateIndex.read(s) for s in states]
    store = TileStore.create(tmp_path / "store", index[0].layout)
    tile_bytes = index[0].layout.tile_bytes
    blocks = plan_blocks(keys, store.layout, 4 * tile_bytes)
    assert len(blocks) == 12 and all(len(b) == 4 for b in blocks)
    tracemalloc.start()
    try:
        for b in blocks:
            merge_block(index, b, store)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    whole_map = len(keys) * tile_bytes
    assert peak < 3 * 4 * tile_bytes + 2**20 < whole_map / 2
    store.finish([f"log-{i}" for i in range(8)], keys)
    assert TileStore.open(tmp_path / "store").keys == frozenset(keys)


def test_store_round_trip_and_damage_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    layout = MapLayout(CLASSES, DYNAMIC, PRIORS, 0.15625, N, "SIM-1")
    store = TileStore.create(tmp_path / "s", layout)
    tile = random_tile(rng)
    store.write((2, -1), tile)
    with pytest.raises(FormatError, match="was not written"):
        store.finish(["a"], [(2, -1), (0, 0)])
    store.finish(["a"], [(2, -1)], {"georeference": None})
    opened = TileStore.open(tmp_path / "s")
    assert opened.layout == layout and opened.logs == ("a",) and opened.extra == {"georeference": None}
    assert all(np.array_equal(a, b) for a, b in zip(opened.read((2, -1)).arrays().values(),
                                                    tile.arrays().values(), strict=True))
    with pytest.raises(FormatError, match="already holds"):
        TileStore.create(tmp_path / "s", layout)
    opened.tile_path((2, -1)).write_bytes(b"not an npz")
    with pytest.raises(CorruptFileError, match="2_-1.npz"):
        opened.read((2, -1))
    opened.tile_path((2, -1)).unlink()
    with pytest.raises(MissingFileError, match="2_-1.npz"):
        opened.read((2, -1))
    with pytest.raises(MissingFileError, match="map.json"):
        TileStore.open(tmp_path / "nothing")


def test_states_that_cannot_merge_are_refused(tmp_path):
    rng = np.random.default_rng(2)
    for name, city, log in [("a", "SIM-1", "x"), ("b", "SIM-2", "y"), ("c", "SIM-1", "x")]:
        random_map(rng, log, [(0, 0)], city).save(tmp_path / name / "map_state")
    a, b, c = (StateIndex.read(tmp_path / n) for n in "abc")
    with pytest.raises(FormatError, match="city differs"):
        check_mergeable([a, b])
    with pytest.raises(FormatError, match="log x is also in"):
        check_mergeable([a, c])


def test_windowed_raster_equals_the_whole_raster(states, tmp_path):
    fusion = FusionConfig(tile_px=N)
    store = merge_into_store(states, tmp_path / "store", 10**9)
    whole = MapRaster.from_map(store.to_tiled_map(), fusion)
    raster = StoreRaster(store, fusion)
    assert raster.shape == whole.shape
    assert (raster.left_m, raster.top_m) == pytest.approx((whole.left_m, whole.top_m))
    h, w = raster.shape
    win = raster.window(0, 0, h, w)
    assert np.array_equal(win.probabilities, whole.probabilities, equal_nan=True)
    assert np.array_equal(win.count, whole.count)
    part = raster.window(5, 7, 9, 20)
    assert np.array_equal(part.probabilities, whole.probabilities[:, 5:14, 7:27], equal_nan=True)
    assert raster.observed_cells == int(whole.observed.sum())
    assert raster.class_cells == {c: int(whole.mask(c).sum()) for c in CLASSES}
