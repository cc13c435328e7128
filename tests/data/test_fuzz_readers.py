"""The readers fuzzed: damaged bytes or values of real log files end in an hdmap error or a
skipped frame, never in a raw pyarrow/json/numpy/OpenCV exception.

Each test damages one file of a writable copy of a shared log (copied once per module),
opens the log, reads its frames, cuboids and map, and restores the file afterwards.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pyarrow.feather as feather
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdmap.data import argoverse1, argoverse2, open_sequence
from hdmap.data.sequence import SKIP_KINDS, read_image
from hdmap.errors import HdmapError
from tests.conftest import AV1_LOG, AV2_LOG, AV2_LOG_ID, AV2_SMALL_SIZE, copy_tree, write_jpeg

FUZZ = settings(max_examples=30, suppress_health_check=[HealthCheck.too_slow])

FEATHER_FILES = ["city_SE3_egovehicle.feather", "calibration/intrinsics.feather",
                 "calibration/egovehicle_SE3_sensor.feather", "annotations.feather"]
AV1_JSON_FILES = ["city_info.json", "vehicle_calibration_info.json",
                  "poses/city_SE3_egovehicle_0.json", "poses/city_SE3_egovehicle_1.json",
                  "per_sweep_annotations_amodal/tracked_object_labels_0.json",
                  "per_sweep_annotations_amodal/tracked_object_labels_2.json"]

# --- damage ----------------------------------------------------------------------------

# Where an edit lands: anywhere, or near the start or end, where formats keep their headers
# and footers (Arrow's schema and footer, JPEG's markers).
_position = st.one_of(
    st.tuples(st.just("any"), st.integers(0, 2**32)),
    st.tuples(st.just("head"), st.integers(0, 511)),
    st.tuples(st.just("tail"), st.integers(1, 512)),
)
_edit = st.one_of(
    st.tuples(st.just("set"), _position, st.integers(0, 255)),
    st.tuples(st.just("flip"), _position, st.integers(0, 7)),
    st.tuples(st.just("cut"), _position, st.just(0)),
    st.tuples(st.just("delete"), _position, st.integers(1, 64)),
    st.tuples(st.just("insert"), _position, st.integers(0, 255)),
)
byte_edits = st.lists(_edit, min_size=1, max_size=6)


def damage_bytes(data: bytes, edits: list) -> bytes:
    """Apply (operation, (anchor, offset), value) edits in order."""
    out = bytearray(data)
    for op, (anchor, offset), value in edits:
        if not out:
            break
        n = len(out)
        i = {"any": offset % n, "head": min(offset, n - 1), "tail": max(n - offset, 0)}[anchor]
        if op == "set":
            out[i] = value
        elif op == "flip":
            out[i] ^= 1 << value
        elif op == "cut":
            del out[i:]
        elif op == "delete":
            del out[i:i + value]
        else:
            out.insert(i, value)
    return bytes(out)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=4),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3),
    max_leaves=6)
# A value of the document, reached by descending from the root (each number picks a child,
# modulo the number of children), and what happens to it.
json_edits = st.lists(st.tuples(st.lists(st.integers(0, 2**32), min_size=1, max_size=6),
                                st.sampled_from(["replace", "delete", "empty"]), json_values),
                      min_size=1, max_size=3)


def damage_json(text: str, edits: list) -> str:
    """Replace, delete or empty values of a JSON document: valid JSON, wrong content."""
    doc = json.loads(text)
    for choices, op, value in edits:
        parent, key, node = None, None, doc
        for choice in choices:
            keys = list(node) if isinstance(node, dict) else list(range(len(node))) if isinstance(node, list) else []
            if not keys:
                break
            parent, key = node, keys[choice % len(keys)]
            node = node[key]
        if parent is None:
            doc = value
        elif op == "replace":
            parent[key] = value
        elif op == "delete":
            del parent[key]
        else:
            parent[key] = type(node)() if isinstance(node, dict | list | str) else None
    return json.dumps(doc)  # NaN and Infinity are written as Python's json reads them


class Damaged:
    """Write damaged content to a file of the copy for one example, then restore it."""

    def __init__(self, path: Path, content: bytes):
        self.path, self.content, self.original = path, content, path.read_bytes()

    def __enter__(self) -> Path:
        self.path.write_bytes(self.content)
        return self.path

    def __exit__(self, *exc) -> None:
        self.path.write_bytes(self.original)


def exercise(seq) -> None:
    """Everything a build or inspect asks of an opened log."""
    frames = list(seq.frames())
    for frame in frames:
        assert frame.image.ndim == 3 and frame.image.dtype == np.uint8
        assert frame.image.shape[1::-1] == frame.camera.size
        assert np.isfinite(frame.city_SE3_ego.as_matrix()).all()
        cuboids = seq.cuboids_at(frame.timestamp_ns, frame.city_SE3_ego)
        if cuboids is not None:
            assert np.isfinite(cuboids.centers_m).all() and np.isfinite(cuboids.rotations).all()
    assert len(frames) + len(seq.skipped) == len(seq)
    assert all(s.kind in SKIP_KINDS for s in seq.skipped)
    vector_map = seq.vector_map
    if vector_map is not None:
        assert all(np.isfinite(a).all() for a in vector_map.drivable_areas)
    seq.info()


def open_and_read(root: Path, camera: str | None = None) -> None:
    """Open `root` and read it through; only hdmap's own errors may come out."""
    try:
        exercise(open_sequence(root, camera))
    except HdmapError as err:
        message = str(err)
        assert message and "\n" not in message, message
        assert str(root) in message, f"the error does not name the log's file: {message}"


# --- fixtures --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def av2_root(tmp_path_factory) -> Path:
    """A copy of the AV2 log with three small ring_front_center JPEGs."""
    if not AV2_LOG.exists():
        pytest.skip(f"shared test data not found at {AV2_LOG}")
    root = copy_tree(AV2_LOG, tmp_path_factory.mktemp("fuzz_av2") / AV2_LOG_ID)
    t0 = int(argoverse2.read_trajectory(root).timestamps_ns[100])
    for k in range(3):
        write_jpeg(root / "sensors/cameras/ring_front_center" / f"{t0 + k * 50_000_000}.jpg", *AV2_SMALL_SIZE)
    return root


@pytest.fixture(scope="module")
def av1_root(tmp_path_factory) -> Path:
    if not AV1_LOG.exists():
        pytest.skip(f"shared test data not found at {AV1_LOG}")
    return copy_tree(AV1_LOG, tmp_path_factory.mktemp("fuzz_av1") / "1")


def test_the_copies_read_cleanly(av2_root, av1_root):
    for root in (av2_root, av1_root):
        seq = open_sequence(root)
        exercise(seq)
        assert not seq.skipped and len(seq) >= 3


# --- Argoverse 2: feather tables and the map archive ----------------------------------


class FeatherVariants(dict):
    """(file, compressed) -> bytes, with a short repr for hypothesis' reports."""

    def __repr__(self) -> str:
        return f"<{len(self)} feather tables>"


@pytest.fixture(scope="module")
def feather_variants(av2_root, tmp_path_factory) -> FeatherVariants:
    """The shared log's LZ4-compressed tables, and the same tables uncompressed as the
    simulator writes them (damage then hits values, not the compressed stream)."""
    folder = tmp_path_factory.mktemp("plain")
    out = FeatherVariants()
    for name in FEATHER_FILES:
        path = av2_root / name
        out[name, True] = path.read_bytes()
        plain = folder / path.name
        feather.write_feather(feather.read_table(path), plain, compression="uncompressed")
        out[name, False] = plain.read_bytes()
    return out


@FUZZ
@given(name=st.sampled_from(FEATHER_FILES), compressed=st.booleans(), edits=byte_edits)
def test_damaged_feather(av2_root, feather_variants, name, compressed, edits):
    with Damaged(av2_root / name, damage_bytes(feather_variants[name, compressed], edits)):
        open_and_read(av2_root)


@FUZZ
@given(edits=byte_edits)
def test_damaged_map_archive_bytes(av2_root, edits):
    path = argoverse2.find_map_file(av2_root)
    with Damaged(path, damage_bytes(path.read_bytes(), edits)):
        try:
            argoverse2.read_vector_map(path)
        except HdmapError as err:
            assert str(path) in str(err) and "\n" not in str(err)


@FUZZ
@given(edits=json_edits)
def test_map_archive_with_wrong_values(av2_root, edits):
    path = argoverse2.find_map_file(av2_root)
    with Damaged(path, damage_json(path.read_text(), edits).encode()):
        try:
            argoverse2.read_vector_map(path)
        except HdmapError as err:
            assert str(path) in str(err) and "\n" not in str(err)


# --- Argoverse 1: JSON files -----------------------------------------------------------


@FUZZ
@given(name=st.sampled_from(AV1_JSON_FILES), edits=byte_edits)
def test_damaged_av1_json_bytes(av1_root, name, edits):
    path = av1_root / name
    with Damaged(path, damage_bytes(path.read_bytes(), edits)):
        open_and_read(av1_root)


@FUZZ
@given(name=st.sampled_from(AV1_JSON_FILES), edits=json_edits)
def test_av1_json_with_wrong_values(av1_root, name, edits):
    path = av1_root / name
    with Damaged(path, damage_json(path.read_text(), edits).encode()):
        open_and_read(av1_root)


# --- images ----------------------------------------------------------------------------


@FUZZ
@given(edits=byte_edits)
def test_damaged_jpeg_is_read_or_skipped(av1_root, edits):
    seq = argoverse1.load(av1_root)
    path = seq.image_paths[1]
    original = path.read_bytes()
    damaged = damage_bytes(original, edits)
    with Damaged(path, damaged):
        frames = {f.index: f for f in seq.frames()}
    assert set(frames) - {1} == {0, 2, 3}
    if 1 in frames:
        assert frames[1].image.shape == (125, 200, 3)
    else:
        (skipped,) = seq.skipped
        assert skipped.index == 1 and skipped.path == str(path) and str(path) in skipped.reason
        assert skipped.kind in ("truncated_image", "corrupt_image", "image_size")
    cut_after_header = len(damaged) < len(original) and original.startswith(damaged) and len(damaged) > 700
    if cut_after_header:  # the pixel data was cut off: never decoded as if whole
        assert 1 not in frames and seq.skipped[0].kind == "truncated_image"


@FUZZ
@given(edits=byte_edits)
def test_damaged_png_is_read_or_skipped(tmp_path_factory, edits):
    folder = tmp_path_factory.mktemp("png")
    path = folder / "frame.png"
    rng = np.random.default_rng(0)
    assert cv2.imwrite(str(path), (rng.random((64, 48, 3)) * 255).astype(np.uint8))
    path.write_bytes(damage_bytes(path.read_bytes(), edits))
    try:
        image = read_image(path)
    except HdmapError as err:
        assert str(path) in str(err)
    else:
        assert image.ndim == 3 and image.dtype == np.uint8 and math.prod(image.shape) > 0
