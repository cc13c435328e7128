"""The on-disk frame cache: same frames as the in-memory set, rebuilt on a key change or
damage, read through the DataLoader exactly like the in-memory path."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil

import numpy as np
import pytest
import torch

from hdmap.data.cache import CachedFrames, cached_log, open_cache
from hdmap.data.groundtruth import class_set
from hdmap.geometry.grid import BevGrid
from hdmap.model.checkpoint import load_checkpoint
from hdmap.predict import images_to_tensor
from hdmap.train import TrainConfig, batch_loader, build_frameset, cache_frames, network_input, train


@pytest.fixture(scope="module")
def frames(sim_log, tiny_model_config):
    return build_frameset([sim_log], tiny_model_config, every=4)


def _entry(log, config, root, every=4):
    return cached_log(log, config.input, class_set(config.classes), BevGrid(), every, root)


def test_cached_frames_equal_the_in_memory_set(sim_log, tiny_model_config, frames, tmp_path):
    cached = cache_frames([sim_log], tiny_model_config, 4, tmp_path / "cache")
    assert isinstance(cached, CachedFrames) and len(cached) == len(frames) and cached.classes == frames.classes
    index = np.random.default_rng(0).permutation(len(frames))
    for got, want in zip(cached.read(index), frames.read(index), strict=True):
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    # The loss weights come from the manifests' counts, not from reading the frames.
    np.testing.assert_array_equal(cached.class_frequencies(), frames.class_frequencies())


def test_the_dataloader_path_equals_the_in_memory_path(sim_log, tiny_model_config, frames, tmp_path):
    cached = cache_frames([sim_log], tiny_model_config, 4, tmp_path / "cache")
    order = torch.randperm(len(frames), generator=torch.Generator().manual_seed(3)).numpy()
    batches = [order[i:i + 3] for i in range(0, len(order), 3)]
    for workers in (0, 2):
        loaded = list(batch_loader(cached, batches, workers))
        assert len(loaded) == len(batches)
        for got, index in zip(loaded, batches, strict=True):
            assert [t.dtype for t in got] == [torch.uint8, torch.uint8, torch.bool]    # floats are made on the device
            for a, b in zip(network_input(*got), frames.batch(index), strict=True):
                assert a.dtype == b.dtype and torch.equal(a, b)
            # The network's training input is its inference input, bit for bit.
            assert torch.equal(network_input(*got)[0], images_to_tensor(list(frames.read(index)[0])))


def test_a_set_of_two_logs_reads_across_them(sim_log, tiny_model_config, tmp_path):
    other = tmp_path / "copy"
    shutil.copytree(sim_log, other)
    cached = cache_frames([sim_log, other], tiny_model_config, 8, tmp_path / "cache")
    single = build_frameset([sim_log, other], tiny_model_config, every=8)
    index = np.array([9, 0, 5, 4])
    for got, want in zip(cached.read(index), single.read(index), strict=True):
        np.testing.assert_array_equal(got, want)


def test_a_key_change_builds_a_new_entry(sim_log, tiny_model_config, tmp_path):
    log = tmp_path / "log"
    shutil.copytree(sim_log, log)
    root = tmp_path / "cache"
    first = _entry(log, tiny_model_config, root)
    assert _entry(log, tiny_model_config, root).folder == first.folder          # a hit
    assert _entry(log, tiny_model_config, root, every=8).folder != first.folder  # every is in the key
    wider = dataclasses.replace(tiny_model_config, input=dataclasses.replace(tiny_model_config.input, cx_px=60.0))
    assert _entry(log, wider, root).folder != first.folder                      # so is the camera
    level = dataclasses.replace(tiny_model_config, input=dataclasses.replace(tiny_model_config.input, rectify=True))
    assert _entry(log, level, root).folder not in (first.folder, _entry(log, wider, root).folder)  # and rectify
    # A changed file of the log makes a new identity; the entries of the old one go.
    poses = log / "city_SE3_egovehicle.feather"
    os.utime(poses, ns=(poses.stat().st_atime_ns, poses.stat().st_mtime_ns + 10**9))
    rebuilt = _entry(log, tiny_model_config, root)
    assert rebuilt.folder != first.folder and not first.folder.exists()
    assert [p.name for p in rebuilt.folder.parent.iterdir()] == [rebuilt.folder.name]


@pytest.mark.parametrize("damage", ["truncate", "overwrite", "manifest", "delete"])
def test_a_damaged_entry_is_detected_and_rebuilt(sim_log, tiny_model_config, frames, tmp_path, caplog, damage):
    root = tmp_path / "cache"
    entry = _entry(sim_log, tiny_model_config, root)
    images = entry.folder / "images.npy"
    if damage == "truncate":
        with open(images, "r+b") as f:
            f.truncate(images.stat().st_size - 100)
    elif damage == "overwrite":   # same size: found by its CRC32 (its mtime moved)
        with open(images, "r+b") as f:
            f.seek(images.stat().st_size - 5000)
            f.write(b"\x7f" * 100)
        # Filesystem timestamps are coarse: make sure the mtime visibly moved.
        os.utime(images, ns=(images.stat().st_atime_ns, images.stat().st_mtime_ns + 10**9))
    elif damage == "manifest":
        (entry.folder / "manifest.json").write_text("{not json")
    else:
        (entry.folder / "masks.npy").unlink()
    with caplog.at_level(logging.WARNING):
        again = _entry(sim_log, tiny_model_config, root)
    assert "damaged frame cache entry" in caplog.text and again.folder == entry.folder
    np.testing.assert_array_equal(again.read(np.arange(len(frames)))[0], frames.images)


def test_manifest_records_sizes_checksums_and_key_parts(sim_log, tiny_model_config, tmp_path):
    entry = _entry(sim_log, tiny_model_config, tmp_path / "cache")
    manifest = json.loads((entry.folder / "manifest.json").read_text())
    assert manifest["frames"] == 10 and manifest["config"]["every"] == 4
    assert manifest["config"]["input"]["width_px"] == 128 and manifest["config"]["grid"]["rows"] == 256
    assert set(manifest["files"]) == {"images", "masks", "visible", "visible_index"}
    assert all({"bytes", "crc32", "shape"} <= set(f) for f in manifest["files"].values())
    # Masks are bit-packed: 256 cells a row in 32 bytes.
    assert manifest["files"]["masks"]["shape"] == [10, 2, 256, 32]


def test_a_log_with_a_corrupt_frame_is_cached_without_it(sim_log, tiny_model_config, frames, tmp_path):
    log = tmp_path / "sim-5"
    shutil.copytree(sim_log, log)
    sorted(log.glob("sensors/cameras/*/*.jpg"))[0].write_bytes(b"not a jpeg")
    cached = open_cache([log], tiny_model_config.input, class_set("default"), BevGrid(), 4, tmp_path / "cache")
    assert len(cached) == len(frames) - 1
    np.testing.assert_array_equal(cached.read(np.arange(len(cached)))[0], frames.images[1:])


def test_training_does_not_depend_on_the_worker_count(sim_log, tiny_model_config, tmp_path):
    weights = []
    for workers in (0, 2):
        cfg = TrainConfig(epochs=1, batch_size=2, lr=1e-3, every=8, threads=1, workers=workers, device="cpu")
        train([sim_log], [sim_log], tmp_path / f"w{workers}", tiny_model_config, cfg, max_steps=2,
              cache=tmp_path / "cache")
        weights.append(load_checkpoint(tmp_path / f"w{workers}" / "last.pt")["model"])
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
