"""Merging maps does not depend on order, and refuses what would double-count or mix cities."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, START_NS
from hdmap.data.simulate.world import simulated_city
from hdmap.errors import FormatError
from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.mapping.paint import IMAGE_PAINT, NO_EVIDENCE
from hdmap.mapping.tiles import NEVER, Tile, TiledMap

N, C, D = 4, 2, 1
CLASSES, DYNAMIC, PRIORS = ("drivable", "vehicle"), ("vehicle",), (0.5, 0.5)

# Sums on a 1/64 grid well inside float32's exact range: their additions do not round, so
# they too must agree bit for bit (arbitrary float sums agree only up to rounding).
sums = hnp.arrays(np.int32, (N, N, C + 1 + D), elements=st.integers(-2**12, 2**12)).map(
    lambda a: (a / 64).astype(np.float32))
counts = hnp.arrays(np.int32, (N, N), elements=st.integers(0, 50))
# Few distinct times, so that ties are common (every simulated log starts at START_NS).
times = hnp.arrays(np.int64, (N, N), elements=st.sampled_from([NEVER, START_NS, START_NS + 1]))
latest = hnp.arrays(np.float32, (N, N, D), elements=st.floats(0.0, 1.0, width=32))
tiles = st.builds(Tile, sums, counts, times, latest)
keys = st.sampled_from([(0, 0), (0, 1), (-1, 0)])


def tiled_map(tile_dict: dict, logs: list[str]) -> TiledMap:
    return TiledMap(CLASSES, DYNAMIC, PRIORS, tile_px=N, city="SIM-1", logs=logs,
                    tiles={k: t.copy() for k, t in tile_dict.items()})


def merged(*maps: TiledMap) -> TiledMap:
    """maps[0] + maps[1] + ..., left to right, into a copy (the inputs stay as they are)."""
    first = maps[0]
    out = replace(first, logs=list(first.logs), tiles={k: t.copy() for k, t in first.tiles.items()})
    for m in maps[1:]:
        out.merge(m)
    return out


def assert_bitwise_equal(a: TiledMap, b: TiledMap) -> None:
    assert set(a.tiles) == set(b.tiles)
    for key in a.tiles:
        for name, array in a.tiles[key].arrays().items():
            other = b.tiles[key].arrays()[name]
            assert array.dtype == other.dtype and array.tobytes() == other.tobytes(), (key, name)


@given(st.lists(st.dictionaries(keys, tiles, min_size=1), min_size=3, max_size=3))
@settings(max_examples=60, deadline=None)
def test_merge_is_commutative_and_associative_bit_for_bit(tile_dicts):
    a, b, c = (tiled_map(t, [f"log-{i}"]) for i, t in enumerate(tile_dicts))
    assert_bitwise_equal(merged(a, b), merged(b, a))
    ab_c = merged(merged(a, b), c)
    bc = merged(b, c)
    assert_bitwise_equal(ab_c, merged(a, bc))
    assert_bitwise_equal(ab_c, merged(c, b, a))


@given(tiles, tiles)
@settings(max_examples=60, deadline=None)
def test_latest_keeps_the_later_time_and_on_ties_the_larger_probability(x, y):
    m = x.copy()
    m.merge(y)
    later = np.where(y.latest_t > x.latest_t, y.latest_t, x.latest_t)
    np.testing.assert_array_equal(m.latest_t, later)
    expected = np.where((y.latest_t > x.latest_t)[:, :, None], y.latest,
                        np.where((y.latest_t == x.latest_t)[:, :, None], np.maximum(x.latest, y.latest), x.latest))
    np.testing.assert_array_equal(m.latest, expected)
    np.testing.assert_array_equal(m.count, x.count + y.count)


def fused_log(seed: int, log_id: str, classes: tuple[str, ...] = CLASSES, shift_m: float = 0.0) -> TiledMap:
    """A log fused from random BEVs, starting at START_NS like every simulated log."""
    grid, camera = BevGrid(), AV2_RING_FRONT_CENTER
    rng, extra = np.random.default_rng(seed), np.random.default_rng(seed + 1000)
    fuser = Fuser.new_map(classes, FusionConfig(tile_px=64), city="SIM-1")
    vis = grid.visibility_mask(camera)
    for i in range(3):
        pose = SE3.from_yaw(0.1 * i, [3.0 * i + shift_m, 0.3 * seed, 0.0])  # two drives side by side
        # The first two layers are the same whatever the others (those drawn apart).
        layers = np.concatenate([rng.random((2, *grid.shape), dtype=np.float32),
                                 extra.random((len(classes) - 2, *grid.shape), dtype=np.float32)])
        fuser.add(layers, vis, pose, START_NS + i * 10**8)
    fuser.map.logs.append(log_id)
    return fuser.map


def test_two_fused_logs_with_equal_timestamps_merge_the_same_either_way():
    a, b = fused_log(1, "a"), fused_log(2, "b")
    ties = sum(int(((t.latest_t == b.tiles[k].latest_t) & (t.latest_t != NEVER)).sum())
               for k, t in a.tiles.items() if k in b.tiles)
    assert ties > 1000                                   # the case that used to depend on order
    ab, ba = merged(a, b), merged(b, a)
    for key in ab.tiles:
        for name in ("count", "latest_t", "latest"):
            assert ab.tiles[key].arrays()[name].tobytes() == ba.tiles[key].arrays()[name].tobytes()
        np.testing.assert_array_equal(ab.tiles[key].sums, ba.tiles[key].sums)   # float a + b == b + a
    assert ab.logs == ["a", "b"] and ba.logs == ["b", "a"]


def test_merging_a_map_into_itself_is_refused():
    m = fused_log(1, "a")
    before = {k: t.copy() for k, t in m.tiles.items()}
    with pytest.raises(FormatError, match="into itself"):
        m.merge(m)
    for key, tile in before.items():
        np.testing.assert_array_equal(m.tiles[key].sums, tile.sums)


def test_maps_that_share_a_log_are_refused_naming_it(tmp_path):
    a = fused_log(1, "log-a")
    a.logs.append("log-b")
    a.save(tmp_path / "a")
    copy = TiledMap.load(tmp_path / "a")                # the same state saved twice
    with pytest.raises(FormatError, match="log-a, log-b"):
        a.merge(copy)
    other = fused_log(2, "log-c")
    other.logs.append("log-b")
    with pytest.raises(FormatError, match=r"both contain log\(s\) log-b;") as err:
        a.merge(other)
    assert "log-a" not in str(err.value) and "log-c" not in str(err.value)
    assert a.logs == ["log-a", "log-b"]                   # refused before anything was added
    np.testing.assert_array_equal(TiledMap.load(tmp_path / "a").tiles[next(iter(a.tiles))].sums,
                                  a.tiles[next(iter(a.tiles))].sums)


def test_maps_of_different_simulated_worlds_do_not_merge():
    a = Fuser.new_map(CLASSES, FusionConfig(), city=simulated_city(42)).map
    b = Fuser.new_map(CLASSES, FusionConfig(), city=simulated_city(43)).map
    with pytest.raises(FormatError, match="city differs \\('SIM-42' vs 'SIM-43'\\)"):
        a.merge(b)
    same = Fuser.new_map(CLASSES, FusionConfig(), city=simulated_city(42)).map
    assert a.compatible(same) is None


PAINTED = (*CLASSES, IMAGE_PAINT)


def test_a_map_without_the_camera_paint_merges_with_one_that_has_it_exactly():
    # A build with --no-image-paint (or from before the layer) beside one with it: the map
    # without it takes the layer empty, which is what it holds (no evidence), in either order.
    painted, plain = fused_log(1, "a", PAINTED), fused_log(2, "b", shift_m=200.0)   # apart: no cell in both
    stripped = replace(painted, classes=CLASSES, priors=painted.priors[:2], logs=["a"],
                       tiles={k: Tile(np.delete(t.sums, 2, axis=2), t.count.copy(), t.latest_t.copy(), t.latest.copy())
                              for k, t in painted.tiles.items()})
    alone = merged(stripped, plain)                         # the same maps without the layer
    for ab in (merged(painted, plain), merged(plain, painted)):
        assert ab.classes == PAINTED and ab.priors == painted.priors
        paint = PAINTED.index(IMAGE_PAINT)
        for key, tile in ab.tiles.items():
            own = painted.tiles.get(key)
            expected = own.logodds[:, :, paint] if own is not None else np.zeros((64, 64), np.float32)
            assert tile.logodds[:, :, paint].tobytes() == expected.tobytes()      # the paint is a's alone
        merged_b = merged(painted, plain)
    assert_bitwise_equal(merged(painted, plain), merged(plain, painted))
    # Every other layer is that of the merge without the layer, bit for bit.
    assert set(merged_b.tiles) == set(alone.tiles)
    for key, tile in merged_b.tiles.items():
        assert np.delete(tile.sums, 2, axis=2).tobytes() == alone.tiles[key].sums.tobytes()
        for name in ("count", "latest_t", "latest"):
            assert tile.arrays()[name].tobytes() == alone.tiles[key].arrays()[name].tobytes()
    # Exported, the cells of the plain map read the paint as nothing seen, and only they.
    config = FusionConfig(tile_px=64)
    raster = MapRaster.from_map(merged_b, config)
    paint_layer = raster.probabilities[PAINTED.index(IMAGE_PAINT)]
    nothing_seen = raster.observed & (paint_layer == NO_EVIDENCE)
    plain_cells = MapRaster.from_map(plain, config).observed.sum()
    assert plain_cells > 10_000 and nothing_seen.sum() == plain_cells
    assert raster.observed.sum() == plain_cells + MapRaster.from_map(painted, config).observed.sum()


def test_maps_whose_layers_differ_otherwise_are_still_refused():
    plain = fused_log(2, "b")
    lanes = fused_log(1, "a", (*CLASSES, "lane_white"))    # a network class: its prior would read as absent
    with pytest.raises(FormatError, match="classes differ"):
        plain.merge(lanes)
    with pytest.raises(FormatError, match="classes differ"):
        lanes.merge(plain)
    assert plain.classes == CLASSES and lanes.classes == (*CLASSES, "lane_white")   # neither was changed
    reordered = fused_log(1, "a", (IMAGE_PAINT, "vehicle", "drivable"))
    with pytest.raises(FormatError, match="classes differ"):
        plain.merge(reordered)
    painted = fused_log(1, "a", PAINTED)
    odd_prior = replace(painted, priors=(0.5, 0.5, 0.3))
    with pytest.raises(FormatError, match="classes differ"):
        plain.merge(odd_prior)
    with pytest.raises(FormatError, match="nothing seen only at 0.5"):
        plain.widened(PAINTED, (0.5, 0.5, 0.3))
    with pytest.raises(FormatError, match="both contain log"):     # refused before the map is widened
        fused_log(3, "a").merge(painted)
