"""The fault matrix: bad inputs, bad options and hostile targets against the command line.

Every case ends in one of two ways, and the test checks the contract for each:
- a clean error: exit code 1, one line naming the problem, no traceback, no output folder
  or staging left behind, and every protected path byte for byte as it was;
- a clean success: exit code 0, a map that is neither empty nor NaN, and each skipped
  frame counted in `summary.json`.
The cases that need a subprocess or a file system of their own (SIGTERM, kill -9, a full
or read-only disk, two concurrent runs) live in tests/test_outputs.py; the readers' fuzzing
in tests/data/test_fuzz_readers.py; malicious and NaN checkpoints also in
tests/model/test_checkpoint.py.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rasterio
import torch
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.model import FTVP
from hdmap.model.checkpoint import save_checkpoint
from tests.conftest import AV1_LOG, AV2_LOG

ORIGIN = "40.44,-79.99"
GT = ("--bev-source", "groundtruth")


@dataclass
class Case:
    """argv to run; `error`: a substring of the one-line error (None: must succeed);
    `protect`: paths that must come out unchanged; `out`: the output folder."""

    argv: list[str]
    error: str | None
    out: Path
    protect: list[Path] = field(default_factory=list)
    check: Callable[[Path], None] | None = None


def snapshot(paths: list[Path]) -> dict[str, bytes | None]:
    state: dict[str, bytes | None] = {}
    for root in paths:
        if root.is_file():
            state[str(root)] = root.read_bytes()
        elif root.is_dir():
            state[str(root)] = None
            for p in sorted(root.rglob("*")):
                state[str(p)] = p.read_bytes() if p.is_file() else None
    return state


def build_state(sim_log: Path, out: Path) -> Path:
    result = CliRunner().invoke(cli, ["build", "sequence", str(sim_log), *GT, "--every", "4", "--out", str(out),
                                      "--formats", "png"])
    assert result.exit_code == 0, result.output
    return out


def edit_state(state: Path, **changes) -> Path:
    meta_path = state / "map_state" / "map.json"
    meta = json.loads(meta_path.read_text())
    meta.update(changes)
    meta_path.write_text(json.dumps(meta))
    return state


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


def nan_checkpoint(path: Path, config) -> Path:
    model = FTVP(config)
    with torch.no_grad():
        next(iter(model.parameters())).fill_(float("nan"))
    save_checkpoint(path, model, epoch=0, metrics={})
    return path


def map_is_real(out: Path) -> None:
    summary = json.loads((out / "summary.json").read_text())
    assert summary["map"]["observed_area_m2"] > 100
    with rasterio.open(out / "map.tif") as src:
        bands = src.read(masked=True)
    assert bands.count() > 0 and np.isfinite(bands.compressed()).all()


# Each case: a function (sim_log, tmp) -> Case. The ids say what is tried.
def c_out_is_a_user_folder(sim_log, tmp):
    folder = tmp / "photos"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(b"holiday")
    return Case(["build", "sequence", str(sim_log), *GT, "--out", str(folder)], "did not write", folder, [folder])


def c_out_is_the_log(sim_log, tmp):
    return Case(["build", "sequence", str(sim_log), *GT, "--out", str(sim_log)], "an input", sim_log, [sim_log])


def c_out_is_the_logs_parent(sim_log, tmp):
    return Case(["build", "sequence", str(sim_log), *GT, "--out", str(sim_log.parent)], "an input",
                sim_log.parent, [sim_log])


def c_out_is_a_file(sim_log, tmp):
    f = tmp / "notes.txt"
    f.write_text("keep")
    return Case(["build", "sequence", str(sim_log), *GT, "--out", str(f)], "is a file", f, [f])


def c_export_out_is_a_user_folder(sim_log, tmp):
    state = build_state(sim_log, tmp / "state")
    folder = tmp / "docs"
    folder.mkdir()
    (folder / "x.txt").write_text("x")
    return Case(["export", str(state), "--out", str(folder)], "did not write", folder, [folder, state])


def c_export_out_is_its_state(sim_log, tmp):
    state = build_state(sim_log, tmp / "state")
    return Case(["export", str(state), "--out", str(state)], "an input", state, [state])


def c_merge_out_contains_a_state(sim_log, tmp):
    state = build_state(sim_log, tmp / "maps" / "a")
    return Case(["merge", str(state), "--out", str(tmp / "maps")], "an input", tmp / "maps", [state])


def c_out_cannot_be_created(sim_log, tmp):
    # /proc accepts no new files: what any unwritable place gives, even to root.
    return Case(["build", "sequence", str(sim_log), *GT, "--out", "/proc/hdmap-map"], "cannot write the output",
                Path("/proc/hdmap-map"))


def c_every_zero(sim_log, tmp):
    return Case(["build", "sequence", str(sim_log), "--every", "0", "--out", str(tmp / "m")], "--every", tmp / "m")


def c_batch_size_zero(sim_log, tmp):
    return Case(["build", "sequence", str(sim_log), "--batch-size", "0", "--out", str(tmp / "m")], "--batch-size",
                tmp / "m")


def c_bad_fusion_value(sim_log, tmp):
    toml = tmp / "fusion.toml"
    toml.write_text("resolution_m = -0.1\n")
    return Case(["build", "sequence", str(sim_log), *GT, "--fusion", str(toml), "--out", str(tmp / "m")],
                "resolution_m", tmp / "m")


def c_unknown_fusion_key(sim_log, tmp):
    toml = tmp / "fusion.toml"
    toml.write_text("resolutoin_m = 0.2\n")
    return Case(["build", "sequence", str(sim_log), *GT, "--fusion", str(toml), "--out", str(tmp / "m")],
                "resolutoin_m", tmp / "m")


def c_unknown_format(sim_log, tmp):
    return Case(["build", "sequence", str(sim_log), "--formats", "png,bmp", "--out", str(tmp / "m")], "formats",
                tmp / "m")


def c_missing_log(sim_log, tmp):
    return Case(["build", "sequence", str(tmp / "nope"), "--out", str(tmp / "m")], "no such log", tmp / "m")


def c_truncated_tiles_npz(sim_log, tmp):
    state = build_state(sim_log, tmp / "state")
    truncate(state / "map_state" / "tiles.npz")
    return Case(["export", str(state), "--out", str(tmp / "e")], "tiles.npz", tmp / "e", [state])


@pytest.mark.parametrize("field_name, value", [("resolution_m", 0), ("resolution_m", -1.0), ("tile_px", 100),
                                               ("priors", [0.0, 0.5]), ("priors", [1.0, 0.5]),
                                               ("classes", ["drivable"]), ("drives", "a drive"),
                                               ("drives", {"sim-5": [[1.0, 2.0, 3.0]]})])
def test_an_edited_map_state_is_refused_by_export_and_merge(sim_log, tmp_path, field_name, value):
    state = edit_state(build_state(sim_log, tmp_path / "state"), **{field_name: value})
    other = build_state(sim_log, tmp_path / "other")
    for argv in (["export", str(state), "--out", str(tmp_path / "e")],
                 ["merge", str(other), str(state), "--out", str(tmp_path / "e")]):
        expect_error(Case(argv, field_name, tmp_path / "e", [state, other]))
    assert "map.json" in CliRunner().invoke(cli, ["export", str(state), "--out", str(tmp_path / "e")]).output


def c_merge_a_state_with_itself(sim_log, tmp):
    state = build_state(sim_log, tmp / "state")
    return Case(["merge", str(state), str(state), "--out", str(tmp / "m")], sim_log.name, tmp / "m", [state])


def c_merge_two_worlds(sim_log, tmp):
    a = build_state(sim_log, tmp / "a")
    b = edit_state(build_state(sim_log, tmp / "b"), city="SIM-999", logs=["sim-999"])
    return Case(["merge", str(a), str(b), "--out", str(tmp / "m")], "city", tmp / "m", [a, b])


def c_nan_checkpoint(sim_log, tmp, grid_model_config):
    weights = nan_checkpoint(tmp / "nan.pt", grid_model_config)
    return Case(["build", "sequence", str(sim_log), "--weights", str(weights), "--out", str(tmp / "m")],
                "nan.pt", tmp / "m", [weights])


def c_not_a_checkpoint(sim_log, tmp):
    weights = tmp / "w.pt"
    weights.write_bytes(b"PK\x03\x04 definitely not torch")
    return Case(["build", "sequence", str(sim_log), "--weights", str(weights), "--out", str(tmp / "m")],
                "w.pt", tmp / "m", [weights])


def c_truncated_annotations(sim_log, tmp):
    log = tmp / "log"
    shutil.copytree(sim_log, log)
    truncate(log / "annotations.feather")
    return Case(["build", "sequence", str(log), *GT, "--out", str(tmp / "m")], "annotations.feather", tmp / "m")


def c_truncated_poses(sim_log, tmp):
    log = tmp / "log"
    shutil.copytree(sim_log, log)
    truncate(log / "city_SE3_egovehicle.feather")
    return Case(["build", "sequence", str(log), *GT, "--out", str(tmp / "m")], "city_SE3_egovehicle", tmp / "m")


def c_no_usable_frame(sim_log, tmp):
    log = tmp / "log"
    shutil.copytree(sim_log, log)
    for jpg in log.glob("sensors/cameras/*/*.jpg"):
        jpg.write_bytes(b"garbage")
    return Case(["build", "sequence", str(log), "--out", str(tmp / "m")], "no frame could be used", tmp / "m")


def c_av1_test_log(sim_log, tmp):
    # Three poses and tiny placeholder images: whatever it maps must not be an all-NaN map
    # reported as a success.
    return Case(["build", "sequence", str(AV1_LOG), "--out", str(tmp / "m")], "", tmp / "m", [AV1_LOG])


def c_av2_log_without_images(sim_log, tmp):
    return Case(["build", "sequence", str(AV2_LOG), "--out", str(tmp / "m")], "no images", tmp / "m", [AV2_LOG])


CASES = [c_out_is_a_user_folder, c_out_is_the_log, c_out_is_the_logs_parent, c_out_is_a_file,
         c_out_cannot_be_created, c_export_out_is_a_user_folder, c_export_out_is_its_state,
         c_merge_out_contains_a_state, c_every_zero, c_batch_size_zero, c_bad_fusion_value, c_unknown_fusion_key,
         c_unknown_format, c_missing_log, c_truncated_tiles_npz, c_merge_a_state_with_itself, c_merge_two_worlds,
         c_not_a_checkpoint, c_truncated_annotations, c_truncated_poses, c_no_usable_frame, c_av2_log_without_images]


def hidden_siblings(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")) \
        if out.parent.is_dir() else []


def expect_error(case: Case) -> None:
    existed = case.out.exists()
    before = snapshot(case.protect)
    result = CliRunner().invoke(cli, case.argv)
    assert result.exit_code == 1, (case.argv, result.output)
    lines = result.output.strip().splitlines()
    assert lines and lines[-1].startswith("Error:") and case.error in lines[-1], (case.argv, result.output)
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert snapshot(case.protect) == before, case.argv
    assert existed or not case.out.exists(), case.argv
    assert hidden_siblings(case.out) == [], case.argv


@pytest.mark.parametrize("make", CASES, ids=[c.__name__[2:] for c in CASES])
def test_a_fault_ends_in_one_clean_line(make, sim_log, tmp_path):
    expect_error(make(sim_log, tmp_path))


def test_a_nan_checkpoint_ends_in_one_clean_line(sim_log, tmp_path, grid_model_config):
    expect_error(c_nan_checkpoint(sim_log, tmp_path, grid_model_config))


def test_the_argoverse1_test_log_is_a_clean_error_or_a_real_map(sim_log, tmp_path):
    case = c_av1_test_log(sim_log, tmp_path)
    result = CliRunner().invoke(cli, case.argv)
    if result.exit_code == 0:
        map_is_real(case.out)
    else:
        expect_error(case)


def test_a_truncated_jpeg_is_skipped_and_counted(sim_log, tmp_path):
    log = tmp_path / "log"
    shutil.copytree(sim_log, log)
    images = sorted(log.glob("sensors/cameras/*/*.jpg"))
    truncate(images[3])
    out = tmp_path / "m"
    result = CliRunner().invoke(cli, ["build", "sequence", str(log), *GT, "--out", str(out), "--formats", "geotiff"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"]["skipped"] == 1 and summary["skipped"][0]["index"] == 3
    assert sum(summary["frames"]["skipped_by_kind"].values()) == 1
    map_is_real(out)


@pytest.mark.parametrize("every", [5, 10])
def test_sparse_frames_still_map(sim_log, tmp_path, every):
    out = tmp_path / "m"
    result = CliRunner().invoke(cli, ["build", "sequence", str(sim_log), *GT, "--every", str(every), "--out",
                                      str(out), "--formats", "geotiff", "--origin", ORIGIN])
    assert result.exit_code == 0, result.output
    map_is_real(out)
    iou = json.loads((out / "summary.json").read_text())["accuracy"]["drivable_iou"]
    assert iou is not None and iou > 0.9
