"""`hdmap inspect` on logs with and without images."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from tests.conftest import AV1_LOG, AV2_LOG, copy_tree


def run(*args: str):
    return CliRunner().invoke(cli, list(args), obj={})


@pytest.fixture(autouse=True)
def _shared_data():
    if not (AV2_LOG.exists() and AV1_LOG.exists()):
        pytest.skip("shared test data not found")


def test_log_without_images_is_reported():
    result = run("inspect", str(AV2_LOG))
    assert result.exit_code == 0, result.output
    out = result.output
    assert "argoverse2" in out and "PIT" in out and "Traceback" not in out
    fields = dict(line.split(None, 1) for line in out.splitlines()[1:] if line.startswith("  "))
    assert fields["num_poses"] == "2706" and fields["poses_duration_s"] == "15.95"
    assert float(fields["poses_path_length_m"]) > 50
    assert (fields["map_drivable_areas"], fields["map_lane_segments"], fields["map_pedestrian_crossings"]) == (
        "13", "183", "11")
    assert (fields["annotation_sweeps"], fields["annotation_cuboids"]) == ("156", "11364")
    assert fields["has_images"] == "False" and fields["num_frames"] == "0"
    assert "ring_front_center" in fields["calibrated_cameras"]
    last = out.strip().splitlines()[-1]
    assert last.startswith("no images:") and f"hdmap simulate OUT --from-log {AV2_LOG}" in last


def test_log_without_images_as_json():
    result = run("inspect", str(AV2_LOG), "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["has_images"] is False and info["num_frames"] == 0 and info["image_size"] is None
    assert info["num_poses"] == 2706 and info["map_lane_segments"] == 183
    assert info["annotation_cuboids"] == 11364 and len(info["calibrated_cameras"]) == 9
    assert "--from-log" in info["hint"]


def test_the_hint_can_be_followed(tmp_path):
    out = tmp_path / "rendered"
    hint = json.loads(run("inspect", str(AV2_LOG), "--json").output)["hint"]
    command = hint.split("Render them with: hdmap ")[1].replace("OUT", str(out)).split()
    assert run(*command, "--frames", "2", "--scale", "0.1").exit_code == 0
    info = json.loads(run("inspect", str(out), "--json").output)
    assert info["has_images"] and info["num_frames"] == 2 and "hint" not in info


def test_log_with_images_has_no_hint():
    result = run("inspect", str(AV1_LOG))
    assert result.exit_code == 0, result.output
    assert "no images" not in result.output and "has_images" in result.output


def test_av1_log_without_images_gets_no_simulate_hint(tmp_path):
    root = copy_tree(AV1_LOG, tmp_path / "1")
    for f in (root / "ring_front_center").iterdir():
        f.unlink()
    (root / "ring_front_center").rmdir()
    result = run("inspect", str(root))
    assert result.exit_code == 0, result.output
    assert "no images:" in result.output and "--from-log" not in result.output


def test_unreadable_log_is_still_a_one_line_error(tmp_path):
    root = copy_tree(AV2_LOG, tmp_path / "log")
    poses = root / "city_SE3_egovehicle.feather"
    poses.write_bytes(poses.read_bytes()[:1000])
    result = run("inspect", str(root))
    assert result.exit_code == 1
    assert str(poses) in result.output and len(result.output.strip().splitlines()) == 1
