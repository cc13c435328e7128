"""The `hdmap` command line: summaries, JSON, one-line errors with exit code 1."""

from __future__ import annotations

import json

from click.testing import CliRunner

from hdmap.cli.main import cli
from tests.conftest import AV1_LOG, AV2_LOG


def run(*args: str):
    return CliRunner().invoke(cli, list(args), obj={})


def test_inspect_prints_the_summary():
    result = run("inspect", str(AV1_LOG))
    assert result.exit_code == 0, result.output
    assert "argoverse1" in result.output and "PIT" in result.output and "ring_front_center" in result.output


def test_inspect_json_is_machine_readable():
    result = run("inspect", str(AV1_LOG), "--camera", "stereo_front_left", "--json")
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["format"] == "argoverse1" and info["camera"] == "stereo_front_left"
    assert info["num_frames"] == 4 and info["path_length_m"] > 0


def test_bad_log_is_a_one_line_error(tmp_path):
    result = run("inspect", str(tmp_path))
    assert result.exit_code == 1
    assert "not a log folder" in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_unknown_camera_names_the_calibration_file():
    result = run("inspect", str(AV1_LOG), "--camera", "fisheye")
    assert result.exit_code == 1 and "vehicle_calibration_info.json" in result.output


def test_simulate_then_inspect(tmp_path):
    out = tmp_path / "sim"
    result = run("simulate", str(out), "--seed", "3", "--frames", "4", "--scale", "0.1", "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["frames"] == 4 and summary["preview"].endswith("preview.png")
    info = json.loads(run("inspect", str(out), "--json").output)
    assert info["format"] == "argoverse2" and info["num_frames"] == 4 and info["has_map"]


def test_simulate_from_log(tmp_path):
    out = tmp_path / "rendered"
    result = run("simulate", str(out), "--from-log", str(AV2_LOG), "--frames", "3", "--scale", "0.1")
    assert result.exit_code == 0, result.output
    assert len(list((out / "sensors/cameras/ring_front_center").glob("*.jpg"))) == 3


def test_simulate_into_non_empty_folder_fails_cleanly(tmp_path):
    (tmp_path / "taken.txt").write_text("x")
    result = run("simulate", str(tmp_path), "--frames", "2", "--scale", "0.1")
    assert result.exit_code == 1 and "not empty" in result.output


def test_help_and_argument_errors_load_no_heavy_library():
    # Startup time is measured by benchmarks; what keeps it short is testable: `--help`
    # and early argument errors import neither torch nor rasterio, Rerun or OpenCV.
    import subprocess
    import sys

    script = ("import sys\n"
              "from click.testing import CliRunner\n"
              "from hdmap.cli.main import cli\n"
              "for args in (['--help'], ['build', 'sequence', '--help'], ['build', 'sequence', '/no/such/log'],\n"
              "             ['eval', '--help'], ['train', '--help'], ['model', 'info', '--help']):\n"
              "    CliRunner().invoke(cli, args)\n"
              "heavy = sorted(m for m in ('torch', 'rasterio', 'rerun', 'cv2', 'onnxruntime') if m in sys.modules)\n"
              "print(','.join(heavy))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == ""
