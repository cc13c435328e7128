"""`hdmap model`, `hdmap train`, `hdmap eval`, `hdmap demo` from the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.model.checkpoint import load_checkpoint
from tests.conftest import TINY_MODEL_TOML

PROJECT_ROOT = Path(__file__).resolve().parents[2]

TINY_TOML = TINY_MODEL_TOML + """
[train]
epochs = 1
batch_size = 4
lr = 1e-3
every = 8
threads = 1
"""


def test_model_info_counts_parameters_and_flops():
    result = CliRunner().invoke(cli, ["model", "info", "--config", "ftvp_paper", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.output)
    assert info["input"] == [1024, 1024] and info["output"] == [256, 256]
    assert 20e6 < info["params"] < 30e6                       # the paper: 24.43 M
    assert info["gmacs"] == pytest.approx(info["torch_flops"] / 2e9)
    assert 30 < info["gmacs"] < 60                            # the paper: 48.04 G
    result = CliRunner().invoke(cli, ["model", "info"])
    assert result.exit_code == 0 and "cpu_default" in result.output


def test_train_eval_and_pack(tmp_path, sim_log):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_TOML)
    runner = CliRunner()
    out = tmp_path / "run"
    result = runner.invoke(cli, ["train", str(sim_log), "--val", str(sim_log), "--out", str(out),
                                 "--config", str(config)])
    assert result.exit_code == 0, result.output
    assert (out / "best.pt").is_file() and (out / "curves.png").is_file()
    packed = tmp_path / "packed.pt"
    result = runner.invoke(cli, ["model", "pack", str(out / "best.pt"), str(packed)])
    assert result.exit_code == 0, result.output
    assert "optimizer" not in load_checkpoint(packed) and packed.stat().st_size < (out / "last.pt").stat().st_size
    pictures = tmp_path / "eval"
    result = runner.invoke(cli, ["eval", str(sim_log), "--weights", str(packed), "--every", "10", "--json",
                                 "--out", str(pictures), "--pictures", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["frames"] == 4
    assert set(summary["classes"]) == {"drivable", "vehicle"}
    for name in ("iou", "ap"):
        assert 0.0 <= summary["classes"]["drivable"][name] <= 1.0
    assert "paper_protocol" in summary["mean"]
    assert len(list(pictures.glob("*.png"))) == 2
    # Neither a second pack onto the packed file nor a fresh run into the run's folder
    # replaces what is there: hours of training, or a user's file of that name.
    before = packed.read_bytes(), (out / "last.pt").read_bytes()
    again = runner.invoke(cli, ["model", "pack", str(out / "last.pt"), str(packed)])
    assert again.exit_code == 1 and f"{packed}: exists" in again.output
    rerun = runner.invoke(cli, ["train", str(sim_log), "--val", str(sim_log), "--out", str(out),
                                "--config", str(config)])
    assert rerun.exit_code == 1 and "--resume" in rerun.output and "last.pt" in rerun.output
    assert (packed.read_bytes(), (out / "last.pt").read_bytes()) == before


def test_train_in_stretches_of_minutes_from_the_command_line(tmp_path, sim_log):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY_TOML)
    runner = CliRunner()
    args = ["train", str(sim_log), "--val", str(sim_log), "--out", str(tmp_path / "run"), "--config", str(config),
            "--epochs", "2", "--lr", "3e-4", "--minutes", "0"]
    first = runner.invoke(cli, args)                      # 5 frames, batches of 4: a step an epoch
    assert first.exit_code == 0, first.output
    assert load_checkpoint(tmp_path / "run" / "last.pt")["train_config"]["lr"] == 3e-4
    assert "stopped after 0 minutes at epoch 2, step 0 of 1" in first.output and "--resume" in first.output
    second = runner.invoke(cli, [*args, "--resume"])
    assert second.exit_code == 0 and "done:" in second.output
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 1
    bad = runner.invoke(cli, [*args[:-1], "-1"])
    assert bad.exit_code == 2 and "--minutes" in bad.output
    no_lr = runner.invoke(cli, [*args[:-4], "--lr", "0"])
    assert no_lr.exit_code == 2 and "--lr" in no_lr.output


def test_eval_of_a_missing_checkpoint_is_one_clear_line(sim_log, tmp_path):
    result = CliRunner().invoke(cli, ["eval", str(sim_log), "--weights", str(tmp_path / "none.pt")])
    assert result.exit_code == 1
    assert "none.pt: weights file not found" in result.output


def test_readme_main_command_runs_on_the_shipped_example(tmp_path):
    example = PROJECT_ROOT / "examples" / "sim-0042"
    out = tmp_path / "example"
    result = CliRunner().invoke(cli, ["build", "sequence", str(example), "--origin", "40.44,-79.99",
                                      "--out", str(out), "--every", "10"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"]["used"] == 10 and summary["config"]["weights"].endswith("cpu_hdmap.pt")
    assert {"rrd", "png", "tiles", "geotiff", "geojson", "vectors", "osm"} <= set(summary["outputs"])


def test_demo(tmp_path):
    result = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "demo"), "--frames", "12"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "demo" / "map" / "map.png").is_file()
    assert "hdmap view" in result.output


def _assert_shipped_weights(payload: dict) -> None:
    """`payload` holds the shipped cpu_hdmap's weights, dtype and values."""
    shipped = load_checkpoint(PROJECT_ROOT / "hdmap" / "weights" / "cpu_hdmap.pt")
    for name, tensor in shipped["model"].items():
        assert payload["model"][name].dtype == tensor.dtype and bool((payload["model"][name] == tensor).all())


def test_fit_lines_writes_the_checkpoint_with_the_widths_that_read_styles_best(tmp_path):
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, lane_reading

    example = PROJECT_ROOT / "examples" / "sim-0042"
    out = tmp_path / "fitted.pt"
    result = CliRunner().invoke(cli, ["model", "fit-lines", "cpu_hdmap", str(example), "--every", "8",
                                      "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    assert report["after"]["style_accuracy"] >= report["before"]["style_accuracy"]
    assert report["after"]["matched_length_m"] > 50.0
    payload = load_checkpoint(out)
    reading = lane_reading(payload[LINE_SETTINGS_KEY], str(out))
    for color in ("white", "yellow"):
        if color in report:
            assert reading.of(color).dashed_width_m == report[color]["settings"]["dashed_width_m"]
    _assert_shipped_weights(payload)      # the weights themselves are untouched
    again = CliRunner().invoke(cli, ["model", "fit-lines", "cpu_hdmap", str(example), "--out", str(out)])
    assert again.exit_code != 0 and "exists" in again.output
    # Without --json: one line naming each colour's rules and the share read right (the
    # one-rule fit of the next test, the same report at a fraction of the full fit's time).
    text = CliRunner().invoke(cli, ["model", "fit-lines", "cpu_hdmap", str(example), "--every", "8",
                                    "--only", "median_partner_m", "--out", str(tmp_path / "text.pt")])
    assert text.exit_code == 0, text.output
    line = text.output.strip().splitlines()[-1]
    assert "white: dashed below" in line and "yellow: dashed below" in line and "style right for" in line
    written = lane_reading(load_checkpoint(tmp_path / "text.pt")[LINE_SETTINGS_KEY], "text.pt")
    for color in ("white", "yellow"):
        rules = line.split(f"{color}:")[1].split(";")[0]
        assert ("firm along less than" in rules) == bool(written.of(color).firm_share)
        assert f"dashed below {written.of(color).solid_coverage:.0%} coverage" in rules


def test_fit_lines_only_fits_the_named_rules_and_keeps_the_others(tmp_path):
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, lane_reading

    example = PROJECT_ROOT / "examples" / "sim-0042"
    shipped = lane_reading(load_checkpoint(PROJECT_ROOT / "hdmap" / "weights" / "cpu_hdmap.pt")[LINE_SETTINGS_KEY],
                           "cpu_hdmap")
    out = tmp_path / "median.pt"
    result = CliRunner().invoke(cli, ["model", "fit-lines", "cpu_hdmap", str(example), "--every", "8",
                                      "--only", "median_partner_m", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    reading = lane_reading(load_checkpoint(out)[LINE_SETTINGS_KEY], str(out))
    for color in ("white", "yellow"):
        kept, got = shipped.of(color), reading.of(color)
        assert (got.solid_coverage, got.dashed_width_m, got.double_width_m, got.firm_margin, got.firm_share) == \
            (kept.solid_coverage, kept.dashed_width_m, kept.double_width_m, kept.firm_margin, kept.firm_share)
    bad = CliRunner().invoke(cli, ["model", "fit-lines", "cpu_hdmap", str(example), "--only", "median,width",
                                   "--out", str(tmp_path / "bad.pt")])
    assert bad.exit_code != 0 and "--only" in bad.output and "median_partner_m" in bad.output
    assert not (tmp_path / "bad.pt").exists()


def test_calibrate_writes_the_checkpoint_with_offsets_that_pack_keeps(tmp_path):
    from hdmap.model.calibration import OFFSETS_KEY

    example = PROJECT_ROOT / "examples" / "sim-0042"
    out = tmp_path / "calibrated.pt"
    result = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(example), "--every", "8",
                                      "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    payload = load_checkpoint(out)
    assert payload[OFFSETS_KEY] == {name: r["offset"] for name, r in report["classes"].items()}
    for name in ("lane_white", "lane_yellow", "ped_crossing"):   # painted: never moved
        assert payload[OFFSETS_KEY][name] == 0.0 and not report["classes"][name]["fitted"]
    for name in ("drivable", "vehicle"):
        r = report["classes"][name]
        assert r["fitted"] and r["iou_after"] >= r["iou_before"]
    _assert_shipped_weights(payload)      # the weights themselves are untouched
    packed = tmp_path / "packed.pt"
    assert CliRunner().invoke(cli, ["model", "pack", str(out), str(packed)]).exit_code == 0
    assert load_checkpoint(packed)[OFFSETS_KEY] == payload[OFFSETS_KEY]
    again = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(example), "--out", str(out)])
    assert again.exit_code != 0 and "exists" in again.output


def test_pack_takes_the_fitted_settings_of_another_checkpoint_of_the_same_class_set(tmp_path):
    import torch

    from hdmap.model.calibration import OFFSETS_KEY
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY

    shipped = load_checkpoint(PROJECT_ROOT / "hdmap" / "weights" / "cpu_hdmap.pt")
    trained = tmp_path / "trained.pt"          # as training writes it: no offsets, no line settings
    torch.save({k: v for k, v in shipped.items() if k not in (OFFSETS_KEY, LINE_SETTINGS_KEY)}, trained)
    runner = CliRunner()
    plain, taken = tmp_path / "plain.pt", tmp_path / "taken.pt"
    assert runner.invoke(cli, ["model", "pack", str(trained), str(plain)]).exit_code == 0
    assert OFFSETS_KEY not in load_checkpoint(plain) and LINE_SETTINGS_KEY not in load_checkpoint(plain)
    result = runner.invoke(cli, ["model", "pack", str(trained), str(taken), "--fitted-from", "cpu_hdmap"])
    assert result.exit_code == 0, result.output
    payload = load_checkpoint(taken)
    assert payload[OFFSETS_KEY] == shipped[OFFSETS_KEY] and payload[LINE_SETTINGS_KEY] == shipped[LINE_SETTINGS_KEY]
    _assert_shipped_weights(payload)
    other = runner.invoke(cli, ["model", "pack", str(trained), str(tmp_path / "x.pt"), "--fitted-from", "cpu_default"])
    assert other.exit_code != 0 and "class set 'default'" in other.output and "cpu_default.pt" in other.output
    assert not (tmp_path / "x.pt").exists()


def test_calibrate_only_refits_the_classes_named_and_refuses_an_unknown_one(tmp_path):
    from hdmap.model.calibration import OFFSETS_KEY

    example = PROJECT_ROOT / "examples" / "sim-0042"
    shipped = load_checkpoint(PROJECT_ROOT / "hdmap" / "weights" / "cpu_hdmap.pt")[OFFSETS_KEY]
    out = tmp_path / "vehicle-only.pt"
    result = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(example), "--every", "8",
                                      "--only", "vehicle", "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output[result.output.index("{"):])
    assert report["classes"]["vehicle"]["fitted"] and not report["classes"]["drivable"]["fitted"]
    assert load_checkpoint(out)[OFFSETS_KEY]["drivable"] == shipped["drivable"]
    text = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(example), "--every", "8",
                                    "--only", "vehicle", "--out", str(tmp_path / "text.pt")])
    assert text.exit_code == 0, text.output
    lines = {line.split()[0]: line for line in text.output.splitlines() if line.startswith("  ")}
    assert "kept: not among --only" in lines["drivable"] and "painted" in lines["lane_white"]
    bad = CliRunner().invoke(cli, ["model", "calibrate", "cpu_hdmap", str(example), "--every", "8",
                                   "--only", "bicycle", "--out", str(tmp_path / "bad.pt")])
    assert bad.exit_code != 0 and "bicycle" in bad.output and "not classes of the network" in bad.output
    assert not (tmp_path / "bad.pt").exists()
