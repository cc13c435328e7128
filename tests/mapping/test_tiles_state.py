"""A saved map state round-trips, and a damaged or edited one is refused on load with the
file and the field at fault (`hdmap export` and `hdmap merge` both load through it)."""

from __future__ import annotations

import json
import math
import re
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdmap.build import export_states
from hdmap.cli.main import cli
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.mapping.tiles import NEVER, TiledMap

GRID = BevGrid()
CAMERA = AV2_RING_FRONT_CENTER


def small_map(seed: int = 0, log: str = "log-a") -> TiledMap:
    """A real fused map: three random BEVs in 64-cell tiles (several tiles, some shared)."""
    rng = np.random.default_rng(seed)
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig(tile_px=64), city="PIT")
    vis = GRID.visibility_mask(CAMERA)
    for i in range(3):
        pose = SE3.from_yaw(0.1 * i, [4.0 * i, 1.0 * i, 0.0]).compose(CAMERA.ego_SE3_cam)
        fuser.add(rng.random((2, *GRID.shape), dtype=np.float32), vis, pose, i * 10**8)
    fuser.map.logs.append(log)
    return fuser.map


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[TiledMap, Path]:
    m = small_map()
    folder = tmp_path_factory.mktemp("state") / "map_state"
    m.save(folder, extra={"georeference": None})
    return m, folder


@pytest.fixture
def state(saved, tmp_path) -> Path:
    """A fresh copy of the saved state, to edit."""
    folder = tmp_path / "map_state"
    folder.mkdir()
    for p in saved[1].iterdir():
        (folder / p.name).write_bytes(p.read_bytes())
    return folder


def edit_meta(folder: Path, **changes) -> None:
    meta = json.loads((folder / "map.json").read_text())
    for name, value in changes.items():
        if value is DELETE:
            del meta[name]
        else:
            meta[name] = value
    (folder / "map.json").write_text(json.dumps(meta))


def edit_arrays(folder: Path, edit) -> None:
    with np.load(folder / "tiles.npz") as data:
        arrays = {name: data[name] for name in data.files}
    edit(arrays)
    np.savez(folder / "tiles.npz", **arrays)


def first_tile(folder: Path) -> str:
    tx, ty = json.loads((folder / "map.json").read_text())["tiles"][0]
    return f"{tx}_{ty}"


DELETE = object()


def test_round_trip_keeps_every_array_bit_for_bit(saved):
    original, folder = saved
    loaded = TiledMap.load(folder)
    assert loaded.meta() == original.meta()
    assert len(original.tiles) > 1 and set(loaded.tiles) == set(original.tiles)
    for key, tile in original.tiles.items():
        for name, array in tile.arrays().items():
            got = loaded.tiles[key].arrays()[name]
            assert got.dtype == array.dtype and got.tobytes() == array.tobytes(), (key, name)
    # The loaded map is a working map: it re-saves to the same state.
    loaded.save(folder.parent / "again")
    assert TiledMap.load(folder.parent / "again").meta() == original.meta()


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("resolution_m", -1, "is -1; expected a positive number of metres"),
    ("resolution_m", 0, "expected a positive number of metres"),
    ("resolution_m", math.nan, "expected a positive number of metres"),
    ("resolution_m", math.inf, "expected a positive number of metres"),
    ("resolution_m", "0.15625", "expected a positive number of metres"),
    ("resolution_m", True, "expected a positive number of metres"),
    ("tile_px", 0, "expected a positive integer"),
    ("tile_px", -64, "expected a positive integer"),
    ("tile_px", 64.0, "expected a positive integer"),
    ("tile_px", "64", "expected a positive integer"),
    ("priors", [0.0, 0.5], "strictly between 0 and 1"),
    ("priors", [0.5, 1.0], "strictly between 0 and 1"),
    ("priors", [math.nan, 0.5], "strictly between 0 and 1"),
    ("priors", [0.5, math.inf], "strictly between 0 and 1"),
    ("priors", ["0.5", 0.5], "strictly between 0 and 1"),
    ("priors", [0.5], "a list of 2 probabilities"),
    ("priors", 0.5, "a list of 2 probabilities"),
    ("classes", ["drivable", 3], "a non-empty list of distinct class names"),
    ("classes", ["vehicle", "vehicle"], "a non-empty list of distinct class names"),
    ("classes", [], "a non-empty list of distinct class names"),
    ("classes", "drivable,vehicle", "a non-empty list of distinct class names"),
    ("dynamic", ["bus"], "distinct names among the classes"),
    ("dynamic", "vehicle", "distinct names among the classes"),
    ("dynamic", ["vehicle", "vehicle"], "distinct names among the classes"),
    ("version", 1, "expected 2"),
    ("version", "2", "expected 2"),
    ("version", DELETE, "is missing"),
    ("logs", "log-a", "a list of distinct log id strings"),
    ("logs", [1], "a list of distinct log id strings"),
    ("logs", ["log-a", "log-a"], "a list of distinct log id strings"),
    ("city", 17, "a city code string"),
    ("city", None, "a city code string"),
    ("tiles", [[0]], "integer pairs"),
    ("tiles", [["0", 1]], "integer pairs"),
    ("tiles", {"0": 1}, "integer pairs"),
])
def test_an_edited_field_is_refused_naming_file_and_field(state, field, value, expected):
    edit_meta(state, **{field: value})
    with pytest.raises(CorruptFileError) as err:
        TiledMap.load(state)
    message = str(err.value)
    assert message.startswith(f"{state / 'map.json'}: field {field!r}"), message
    assert expected in message


@pytest.mark.parametrize(("classes", "reported", "expected"), [
    (["drivable"], "dynamic", "a list of distinct names among the classes ['drivable']"),  # no 'vehicle'
    (["drivable", "vehicle", "bus"], "priors", "a list of 3 probabilities, one per class"),
])
def test_classes_inconsistent_with_dynamic_or_priors(state, classes, reported, expected):
    edit_meta(state, classes=classes)
    with pytest.raises(CorruptFileError, match=rf"map.json: field '{reported}' is .*; expected {re.escape(expected)}"):
        TiledMap.load(state)


def test_the_message_says_what_was_found(state):
    edit_meta(state, resolution_m=-1)
    with pytest.raises(CorruptFileError, match=r"map.json: field 'resolution_m' is -1; expected a positive"):
        TiledMap.load(state)


def test_a_duplicated_tile_key_is_refused(state):
    tiles = json.loads((state / "map.json").read_text())["tiles"]
    edit_meta(state, tiles=[*tiles, tiles[0]])
    with pytest.raises(CorruptFileError, match=rf"map.json: field 'tiles' lists tile \[{tiles[0][0]}, "):
        TiledMap.load(state)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", ""])
def test_unparsable_map_json(state, text):
    (state / "map.json").write_text(text)
    with pytest.raises(CorruptFileError, match="map.json"):
        TiledMap.load(state)


def test_a_listed_tile_missing_from_the_npz_is_refused(state):
    name = first_tile(state)
    edit_arrays(state, lambda a: a.pop(f"{name}_latest"))
    with pytest.raises(CorruptFileError, match=rf"tiles.npz: array '{name}_latest' is missing; map.json lists"):
        TiledMap.load(state)


def test_an_unlisted_array_is_refused(state):
    edit_arrays(state, lambda a: a.update({"99_99_sums": a[f"{first_tile(state)}_sums"]}))
    with pytest.raises(CorruptFileError, match="tiles.npz: array '99_99_sums' belongs to no tile listed"):
        TiledMap.load(state)


def test_tile_px_that_does_not_match_the_arrays_is_refused(state):
    edit_meta(state, tile_px=128)
    with pytest.raises(CorruptFileError, match=r"tiles.npz: array '.*_sums' is float32 \(64, 64, 4\); "
                                               r"expected float32 \(128, 128, 4\) \(from map.json's tile_px"):
        TiledMap.load(state)


def test_dynamic_classes_that_do_not_match_the_arrays_are_refused(state):
    edit_meta(state, dynamic=[])
    with pytest.raises(CorruptFileError, match=r"array '.*_sums' is float32 \(64, 64, 4\); expected float32 "
                                               r"\(64, 64, 3\)"):
        TiledMap.load(state)


@pytest.mark.parametrize(("kind", "edit", "expected"), [
    ("sums", lambda x: x.astype(np.float64), r"is float64 \(64, 64, 4\); expected float32 \(64, 64, 4\)"),
    ("sums", lambda x: x[:, :, :3], r"is float32 \(64, 64, 3\); expected float32 \(64, 64, 4\)"),
    ("count", lambda x: x.astype(np.int64), r"is int64 \(64, 64\); expected int32 \(64, 64\)"),
    ("count", lambda x: x.astype(np.float32), r"is float32 \(64, 64\); expected int32"),
    ("latest_t", lambda x: x.astype(np.int32), r"is int32 \(64, 64\); expected int64"),
    ("latest", lambda x: x[:32], r"is float32 \(32, 64, 1\); expected float32 \(64, 64, 1\)"),
    ("latest", lambda x: x[:, :, 0], r"is float32 \(64, 64\); expected float32 \(64, 64, 1\)"),
    ("sums", lambda x: np.where(np.arange(64)[:, None, None] == 3, np.nan, x).astype(np.float32),
     "holds NaN or infinite values"),
    ("sums", lambda x: np.full_like(x, np.inf), "holds NaN or infinite values"),
    ("latest", lambda x: np.full_like(x, np.nan), "holds NaN or infinite values"),
    ("latest", lambda x: np.full_like(x, -np.inf), "holds NaN or infinite values"),
    ("latest", lambda x: x + 1.5, r"holds values outside \[0, 1\]"),
    ("count", lambda x: x - 1, "holds negative counts"),
])
def test_a_damaged_array_is_refused_naming_it(state, kind, edit, expected):
    name = f"{first_tile(state)}_{kind}"
    edit_arrays(state, lambda a: a.update({name: edit(a[name])}))
    with pytest.raises(CorruptFileError) as err:
        TiledMap.load(state)
    message = str(err.value)
    assert message.startswith(f"{state / 'tiles.npz'}: array {name!r}"), message
    assert err.match(expected)


@pytest.mark.parametrize("keep", [0, 10, 0.5, -22, -1])
def test_a_truncated_npz_is_refused(state, keep):
    raw = (state / "tiles.npz").read_bytes()
    cut = int(keep * len(raw)) if isinstance(keep, float) else keep % len(raw)
    (state / "tiles.npz").write_bytes(raw[:cut])
    with pytest.raises(CorruptFileError, match=rf"{state / 'tiles.npz'}: unreadable map state \(zipfile.BadZipFile"):
        TiledMap.load(state)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(0.0, 1.0, exclude_max=True))
def test_any_truncation_is_refused(saved, tmp_path_factory, fraction):
    folder = tmp_path_factory.mktemp("cut")
    raw = (saved[1] / "tiles.npz").read_bytes()
    (folder / "map.json").write_bytes((saved[1] / "map.json").read_bytes())
    (folder / "tiles.npz").write_bytes(raw[:int(fraction * len(raw))])
    with pytest.raises(CorruptFileError, match="tiles.npz"):
        TiledMap.load(folder)


def test_damaged_bytes_inside_the_npz_are_refused(state):
    raw = bytearray((state / "tiles.npz").read_bytes())
    middle = len(raw) // 2
    raw[middle:middle + 64] = bytes(64)        # inside an array's data: the CRC no longer matches
    (state / "tiles.npz").write_bytes(bytes(raw))
    with pytest.raises(CorruptFileError, match=r"tiles.npz: unreadable map state \(zipfile.BadZipFile: Bad CRC-32"):
        TiledMap.load(state)


def test_a_damaged_compressed_npz_is_refused(saved, state):
    # A compressed archive (as a user re-packing the state might write) fails in zlib instead.
    with np.load(state / "tiles.npz") as data:
        arrays = {name: data[name] for name in data.files}
    np.savez_compressed(state / "tiles.npz", **arrays)
    assert TiledMap.load(state).meta() == saved[0].meta()          # compressed is still a valid state
    with zipfile.ZipFile(state / "tiles.npz") as z:
        info = z.infolist()[0]
    raw = bytearray((state / "tiles.npz").read_bytes())
    # The member's data starts after its local header (name and extra lengths at bytes 26, 28).
    name_len, extra_len = struct.unpack_from("<HH", raw, info.header_offset + 26)
    start = info.header_offset + 30 + name_len + extra_len
    raw[start:start + 16] = b"\xff" * 16       # the head of the deflate stream
    (state / "tiles.npz").write_bytes(bytes(raw))
    with pytest.raises(CorruptFileError, match=r"tiles.npz: unreadable map state \(zlib.error: "):
        TiledMap.load(state)


@pytest.mark.parametrize("content", [b"broken", b""])
def test_a_file_that_is_no_npz_is_refused(state, content):
    (state / "tiles.npz").write_bytes(content)
    with pytest.raises(CorruptFileError, match=r"tiles.npz: unreadable map state"):
        TiledMap.load(state)


def test_an_npy_array_in_place_of_the_npz_is_refused(state):
    with (state / "tiles.npz").open("wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(CorruptFileError, match=r"tiles.npz: unreadable map state \(zipfile.BadZipFile: not a zip"):
        TiledMap.load(state)


def test_missing_files(state):
    (state / "tiles.npz").unlink()
    with pytest.raises(MissingFileError, match="tiles.npz: not found"):
        TiledMap.load(state)


def test_an_empty_map_round_trips(tmp_path):
    m = TiledMap(("drivable",), (), (0.5,), city="SIM-3", logs=["x"])
    m.save(tmp_path / "s")
    loaded = TiledMap.load(tmp_path / "s")
    assert loaded.meta() == m.meta() and not loaded.tiles


def test_never_observed_cells_keep_the_sentinel_time(saved):
    loaded = TiledMap.load(saved[1])
    tile = next(iter(loaded.tiles.values()))
    assert (tile.latest_t[tile.count == 0] == NEVER).all()


def test_export_and_merge_refuse_a_corrupt_state(saved, state, tmp_path):
    edit_meta(state, priors=[0.5, 1.5])
    with pytest.raises(CorruptFileError, match="map.json: field 'priors'"):
        export_states([state], tmp_path / "out", ("png",))
    runner = CliRunner()
    for args in (["export", str(state)], ["merge", str(saved[1]), str(state)]):
        result = runner.invoke(cli, [*args, "--out", str(tmp_path / args[0]), "--formats", "png"])
        assert result.exit_code == 1, result.output
        assert "map.json: field 'priors'" in result.output
        assert not (tmp_path / args[0]).exists()


@pytest.mark.parametrize(("changes", "expected"), [
    (dict(resolution_m=-0.1), "resolution_m -0.1: expected a positive number"),
    (dict(resolution_m=math.nan), "resolution_m nan"),
    (dict(tile_px=0), "tile_px 0: expected a positive integer"),
    (dict(tile_px=64.0), "tile_px 64.0"),
    (dict(priors=(0.5, 1.0)), "strictly between 0 and 1"),
])
def test_a_map_made_in_memory_has_the_same_contract(changes, expected):
    args = dict(classes=("drivable", "vehicle"), dynamic=("vehicle",), priors=(0.5, 0.5)) | changes
    with pytest.raises(FormatError, match=re.escape(expected)):
        TiledMap(**args)
