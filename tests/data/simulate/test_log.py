"""Simulated logs round-trip through the Argoverse 2 reader; --from-log keeps the real log."""

from __future__ import annotations

import filecmp
import json

import numpy as np
import pytest

from hdmap.data import open_sequence
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, START_NS, SimulationConfig, render_real_log, simulate_log
from hdmap.data.simulate.world import generate_world, simulated_city
from hdmap.errors import ConfigError, HdmapError, MissingFileError
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.grid import BevGrid
from tests.conftest import AV2_LOG, AV2_LOG_ID, PROJECT_ROOT

SMALL = dict(frames=6, fps=10.0, camera_scale=0.1, traffic=6)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "log_a"
    summary = simulate_log(out, SimulationConfig(seed=7, **SMALL))
    return out, summary


def test_simulated_log_reads_back_as_argoverse2(small_log):
    out, summary = small_log
    seq = open_sequence(out)
    assert seq.format == "argoverse2" and seq.city == "SIM-7" and len(seq) == 6
    assert np.array_equal(seq.timestamps_ns, START_NS + np.arange(6) * 100_000_000)
    expected = AV2_RING_FRONT_CENTER.scaled(0.1)
    assert seq.camera.size == expected.size == (155, 205)
    assert seq.camera.fx_px == pytest.approx(expected.fx_px)
    assert np.allclose(seq.camera.ego_SE3_cam.as_matrix(), expected.ego_SE3_cam.as_matrix())
    frames = list(seq.frames())
    assert len(frames) == 6 and not seq.skipped
    assert frames[0].image.shape == (205, 155, 3)
    # The ego drives forward along the road at about the cruise speed.
    travelled = np.linalg.norm(frames[-1].city_SE3_ego.translation - frames[0].city_SE3_ego.translation)
    assert 2.0 < travelled < 6.0
    assert seq.vector_map is not None and len(seq.vector_map.drivable_areas) > 10
    assert seq.annotations is not None and len(seq.annotations) >= 6
    assert (out / "preview.png").is_file() and (out / "simulation.json").is_file()
    assert summary.frames == 6 and summary.size_bytes > 0


def test_ground_truth_of_a_simulated_frame_has_road_under_the_ego(small_log):
    out, _ = small_log
    seq = open_sequence(out)
    frame = seq.frame(0)
    grid = BevGrid()
    labels = GroundTruthRasterizer(grid, seq.camera, class_set("default"))(
        frame.city_SE3_ego, seq.vector_map, seq.cuboids_at(frame.timestamp_ns, frame.city_SE3_ego))
    # The ego drives in its lane: the cells just ahead of the camera are road.
    assert labels.masks[0][-20:, 120:136].all()
    assert labels.visible[-60:, 126:130].any()


def test_same_seed_gives_identical_logs(tmp_path, small_log):
    out_a, _ = small_log
    out_b = tmp_path / "log_b"
    simulate_log(out_b, SimulationConfig(seed=7, **SMALL), preview=False)
    images_a = sorted((out_a / "sensors/cameras/ring_front_center").iterdir())
    images_b = sorted((out_b / "sensors/cameras/ring_front_center").iterdir())
    assert [p.name for p in images_a] == [p.name for p in images_b]
    assert all(filecmp.cmp(a, b, shallow=False) for a, b in zip(images_a, images_b, strict=True))
    assert filecmp.cmp(out_a / "annotations.feather", out_b / "annotations.feather", shallow=False)


def test_other_seed_gives_another_world(tmp_path, small_log):
    out_a, _ = small_log
    simulate_log(tmp_path / "c", SimulationConfig(seed=8, **SMALL), preview=False)
    assert not filecmp.cmp(out_a / "city_SE3_egovehicle.feather", tmp_path / "c" / "city_SE3_egovehicle.feather",
                           shallow=False)


def test_each_world_has_its_own_city_without_georeference(tmp_path, small_log):
    out_a, _ = small_log
    assert [p.name for p in (out_a / "map").iterdir()] == ["log_map_archive_log_a____SIM-7_city_0.json"]
    simulate_log(tmp_path / "c", SimulationConfig(seed=8, **SMALL), preview=False)
    assert open_sequence(tmp_path / "c").city == simulated_city(8) == "SIM-8"
    assert generate_world(5).city == "SIM-5"
    # Simulated logs are georeferenced only with an explicit origin.
    assert open_sequence(out_a).georeference is None and GeoReference.for_city("SIM-42") is None


def test_the_shipped_example_is_named_for_its_seed():
    example = PROJECT_ROOT / "examples" / "sim-0042"
    seed = json.loads((example / "simulation.json").read_text())["simulator"]["seed"]
    seq = open_sequence(example)
    assert seq.city == simulated_city(seed) == "SIM-42" and seq.log_id == "sim-0042"


def test_refuses_to_write_into_a_non_empty_folder(tmp_path):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("mine")
    with pytest.raises(HdmapError, match="not empty"):
        simulate_log(tmp_path / "x", SimulationConfig(seed=1, **SMALL))
    assert (tmp_path / "x" / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("bad", [dict(frames=0), dict(fps=0.0), dict(camera_scale=3.0), dict(jpeg_quality=101)])
def test_bad_simulation_config(bad):
    with pytest.raises(ConfigError):
        SimulationConfig(**bad)


def test_from_log_keeps_poses_map_and_annotations(tmp_path):
    out = tmp_path / "rendered"
    summary = render_real_log(AV2_LOG, out, camera_scale=0.1, max_frames=4, preview=False)
    assert summary.frames == 4
    for name in ("city_SE3_egovehicle.feather", "annotations.feather"):
        assert filecmp.cmp(AV2_LOG / name, out / name, shallow=False)
    seq = open_sequence(out)
    assert seq.log_id == AV2_LOG_ID and seq.city == "PIT" and len(seq) == 4
    assert seq.camera.size == (155, 205) and not seq.camera.is_distorted
    assert len(seq.vector_map.drivable_areas) == 13
    assert seq.frame(3).image.shape == (205, 155, 3)


def test_from_log_errors(tmp_path):
    with pytest.raises(MissingFileError, match="no such log folder"):
        render_real_log(tmp_path / "missing", tmp_path / "out")
    bare = tmp_path / "bare"
    bare.mkdir()
    with pytest.raises(MissingFileError, match="city_SE3_egovehicle.feather"):
        render_real_log(bare, tmp_path / "out")
    assert not (tmp_path / "out").exists() and not (tmp_path / ".out.partial").exists()
