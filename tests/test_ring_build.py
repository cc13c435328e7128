"""Maps of every ring camera: ground-truth views fused into one map, the cameras of a moment
batched through the network, and what a ring build reports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hdmap.build import BuildOptions, build_sequence
from hdmap.data import open_rig
from hdmap.data.rig import RING_CAMERAS


@pytest.fixture(scope="module")
def ring_log(tmp_path_factory):
    """A small simulated log with all seven ring cameras (16 moments at 10 Hz)."""
    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    out = tmp_path_factory.mktemp("ring") / "sim-11"
    simulate_log(out, SimulationConfig(seed=11, frames=16, traffic=10, camera_scale=0.1, cameras="ring"),
                 preview=False)
    return out


@pytest.fixture(scope="module")
def ring_builds(ring_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("ring-build")
    front = build_sequence(ring_log, out / "front", BuildOptions(bev_source="groundtruth", formats=("png",)),
                           progress=False)
    ring = build_sequence(ring_log, out / "ring", BuildOptions(bev_source="groundtruth", cameras="ring",
                                                               formats=("png",)), progress=False)
    return front, ring, out


def test_ground_truth_of_every_ring_camera_fuses_into_the_logs_polygons(ring_builds):
    front, ring, _ = ring_builds
    assert [c["name"] for c in ring["cameras"]] == list(RING_CAMERAS)
    # The cameras firing in the second half of a sweep are nearer the next front frame, and
    # join its moment: 16 sweeps make 17 moments, the first and last of them partial.
    assert ring["frames"]["used"] == 7 * 16 and ring["moments"] == 17
    assert ring["accuracy"]["drivable_iou"] >= 0.99
    # The side and rear cameras see what the front one never does: the map grows.
    assert ring["map"]["observed_area_m2"] >= 1.8 * front["map"]["observed_area_m2"]


def test_a_ring_summary_lists_each_camera(ring_builds):
    _, ring, out = ring_builds
    written = json.loads((out / "ring" / "summary.json").read_text())
    assert written["cameras"] == ring["cameras"]
    for camera in written["cameras"]:
        assert camera["frames"] == camera["considered"] == camera["used"] == 16 and camera["skipped"] == 0
    assert written["skipped_cameras"] == [] and written["config"]["cameras"] == "ring"


def test_a_missing_camera_is_skipped_and_reported(ring_log, tmp_path):
    import shutil

    log = tmp_path / "log"
    shutil.copytree(ring_log, log)
    shutil.rmtree(log / "sensors" / "cameras" / "ring_rear_left")
    summary = build_sequence(log, tmp_path / "map", BuildOptions(bev_source="groundtruth", cameras="ring",
                                                                 formats=("png",)), progress=False)
    assert [c["name"] for c in summary["skipped_cameras"]] == ["ring_rear_left"]
    assert len(summary["cameras"]) == 6 and summary["frames"]["used"] == 6 * 16


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_the_cameras_of_a_moment_batched_equal_one_at_a_time(ring_log, backend):
    """The network on a moment's seven views at once gives what it gives each alone."""
    from hdmap.predict import Predictor

    predictor = Predictor("cpu_default", backend=backend, batch_size=7, threads=1)
    moment = list(open_rig(ring_log, "ring").moments())[1]  # a whole one: the first is partial
    assert len(moment.frames) == 7
    images = [predictor.warp(f.image, f.camera) for f in moment.frames]
    batched = predictor.probabilities(images)
    alone = np.stack([predictor.probabilities([image])[0] for image in images])
    assert batched.shape == alone.shape == (7, len(predictor.classes), 256, 256)
    np.testing.assert_allclose(batched, alone, atol=1e-4)


def test_a_city_build_maps_every_ring_camera_of_its_logs(ring_log, ring_builds, tmp_path):
    from hdmap.city import CityOptions, build_city

    _, ring, _ = ring_builds
    build = BuildOptions(bev_source="groundtruth", cameras="ring", formats=("png",))
    report = build_city([ring_log], tmp_path / "city", CityOptions(build=build), progress=False)
    (city,) = report["cities"].values()
    log_summary = json.loads((tmp_path / "city" / "SIM-11" / "logs" / "sim-11" / "summary.json").read_text())
    assert [c["name"] for c in log_summary["cameras"]] == list(RING_CAMERAS)
    assert city["map"]["observed_area_m2"] == pytest.approx(ring["map"]["observed_area_m2"], rel=1e-6)


def test_each_view_of_a_moment_gets_its_own_cameras_extra_offsets(ring_log, tmp_path):
    """The batched ring path of a build (hdmap.build) shifts the logits of each view by the
    extra offsets of its camera (`calibrate --per-camera`), and no other view."""
    from hdmap.build import _predict
    from hdmap.model.calibration import CAMERA_OFFSETS_KEY
    from hdmap.model.checkpoint import save_with_entry
    from hdmap.predict import Predictor
    from hdmap.shipped import resolve_weights

    shifted = tmp_path / "per-camera.pt"
    save_with_entry(resolve_weights("cpu_default"), shifted, CAMERA_OFFSETS_KEY,
                    {"ring_side_right": {"vehicle": 2.0}, "ring_front_center": {"vehicle": 0.0}})
    plain = Predictor("cpu_default", backend="torch", batch_size=7, threads=1)
    predictor = Predictor(shifted, backend="torch", batch_size=7, threads=1)
    frames = list(open_rig(ring_log, "ring").moments())[1].frames
    batch = [(f, predictor.warp(f.image, f.camera), None, None) for f in frames]
    got = np.stack([p for _, p, _, _ in _predict(batch, predictor)])
    raw = plain.probabilities([image for _, image, _, _ in batch])
    side = [f.camera.name for f in frames].index("ring_side_right")
    vehicle = predictor.classes.index("vehicle")
    others = [k for k in range(len(frames)) if k != side]
    assert np.array_equal(got[others], raw[others])
    assert np.array_equal(np.delete(got[side], vehicle, axis=0), np.delete(raw[side], vehicle, axis=0))
    p = raw[side, vehicle].astype(np.float64)
    np.testing.assert_allclose(got[side, vehicle], 1 / (1 + np.exp(-(np.log(p / (1 - p)) - 2.0))), atol=2e-5)
    assert got[side, vehicle].mean() < raw[side, vehicle].mean()


def test_calibrate_per_camera_writes_each_cameras_extra_and_keeps_the_class_offsets(ring_log, tmp_path):
    from click.testing import CliRunner

    from hdmap.cli.main import cli
    from hdmap.model.calibration import CAMERA_OFFSETS_KEY, OFFSETS_KEY
    from hdmap.model.checkpoint import load_checkpoint
    from hdmap.shipped import resolve_weights

    shipped = load_checkpoint(resolve_weights("cpu_hdmap"))
    out = tmp_path / "per-camera.pt"
    result = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(ring_log), "--cameras", "ring",
                                      "--per-camera", "--every", "8", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    payload = load_checkpoint(out)
    assert payload[OFFSETS_KEY] == shipped[OFFSETS_KEY]
    fitted = {camera: {c: r["offset"] for c, r in fit["classes"].items()} for camera, fit in report["cameras"].items()}
    assert sorted(fitted) == sorted(RING_CAMERAS)
    assert payload[CAMERA_OFFSETS_KEY] == shipped.get(CAMERA_OFFSETS_KEY, {}) | fitted
    for camera in RING_CAMERAS:                   # painted classes keep 0, a fit only where it gains
        assert payload[CAMERA_OFFSETS_KEY][camera]["lane_white"] == shipped.get(CAMERA_OFFSETS_KEY, {}).get(
            camera, {}).get("lane_white", 0.0)
        vehicle = report["cameras"][camera]["classes"]["vehicle"]
        assert vehicle["iou_after"] is None or vehicle["iou_after"] >= vehicle["iou_before"]
    packed = tmp_path / "packed.pt"                # pack keeps them, as it keeps the class offsets
    assert CliRunner().invoke(cli, ["model", "pack", str(out), str(packed)]).exit_code == 0
    assert load_checkpoint(packed)[CAMERA_OFFSETS_KEY] == payload[CAMERA_OFFSETS_KEY]
    # One camera alone: the others keep what the checkpoint has.
    one = tmp_path / "one.pt"
    result = CliRunner().invoke(cli, ["model", "calibrate", str(out), str(ring_log), "--camera", "ring_rear_left",
                                      "--per-camera", "--every", "8", "--out", str(one)])
    assert result.exit_code == 0, result.output
    assert "ring_rear_left (" in result.output
    again = load_checkpoint(one)[CAMERA_OFFSETS_KEY]
    assert {k: v for k, v in again.items() if k != "ring_rear_left"} == {
        k: v for k, v in payload[CAMERA_OFFSETS_KEY].items() if k != "ring_rear_left"}
