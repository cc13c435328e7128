"""`hdmap eval`: its pictures only in its output folder, under names it owns; the vector AP
of the fused map and of single frames."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.errors import ConfigError
from hdmap.evaluate import evaluate, evaluate_with_parts, picture_name
from hdmap.intervals import figures
from hdmap.predict import Predictor
from tests.conftest import PROJECT_ROOT

EXAMPLE = PROJECT_ROOT / "examples" / "sim-0042"


def test_pictures_go_to_the_output_folder_and_leave_other_files_alone(tmp_path):
    out = tmp_path / "eval"
    out.mkdir()
    # A user's file under the name eval used to give its first picture.
    theirs = out / "sim-0042_00000.png"
    theirs.write_bytes(b"not ours")
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), "--every", "50", "--out", str(out), "--pictures", "2"])
    assert result.exit_code == 0, result.output
    assert theirs.read_bytes() == b"not ours"
    ours = sorted(p.name for p in out.iterdir() if p != theirs)
    assert ours == [picture_name("sim-0042", 0), picture_name("sim-0042", 50)]
    assert f"2 pictures written to {out.resolve()}/" in result.output
    assert "cells wrong by side of the ego:" in result.output


def test_default_folder_is_reported_and_json_lists_the_pictures(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), "--every", "50", "--pictures", "1", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["pictures_dir"] == str(tmp_path / "hdmap-eval")
    for v in summary["classes"].values():  # the grid's 256 columns split evenly: the sides add up
        assert v["by_side"]["left"]["fp"] + v["by_side"]["right"]["fp"] == v["fp"]
        assert v["by_side"]["left"]["fn"] + v["by_side"]["right"]["fn"] == v["fn"]
    assert [p.name for p in (tmp_path / "hdmap-eval").iterdir()] == [picture_name("sim-0042", 0)]
    assert list(tmp_path.iterdir()) == [tmp_path / "hdmap-eval"]          # nothing else in the cwd


def test_an_out_that_is_a_file_is_refused_untouched(tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), "--every", "50", "--out", str(target)])
    assert result.exit_code == 1 and "exists and is not a folder" in result.output
    assert target.read_text() == "keep me"
    with pytest.raises(ConfigError, match="expected 0 or more"):
        evaluate([EXAMPLE], Predictor(None), every=50, pictures=-1, out=tmp_path / "e")


def test_no_pictures_no_folder(tmp_path):
    summary = evaluate([EXAMPLE], Predictor(None), every=50, pictures=0, out=tmp_path / "e")
    assert summary["pictures"] == [] and summary["pictures_dir"] is None
    assert not (tmp_path / "e").exists()
    assert summary["intervals"] is None                                 # one log: nothing to draw


@pytest.mark.usefixtures("each_backend")
def test_per_log_iou_adds_up_to_the_pooled_counts(sim_log):
    summary = evaluate([EXAMPLE, sim_log], Predictor(None), every=25, pictures=0)
    per_log = summary["per_log"]
    assert [v["log_id"] for v in per_log.values()] == ["sim-0042", sim_log.name]
    assert sum(v["frames"] for v in per_log.values()) == summary["frames"]
    for name, pooled in summary["classes"].items():
        for count in ("tp", "fp", "fn"):
            assert sum(v["classes"][name][count] for v in per_log.values()) == pooled[count]
        for log in per_log.values():
            c = log["classes"][name]
            assert c["iou"] == pytest.approx(c["tp"] / (c["tp"] + c["fp"] + c["fn"]))


@pytest.mark.usefixtures("each_backend")
def test_vector_ap_of_the_fused_map_and_of_single_frames_per_log_and_pooled(sim_log):
    summary, parts = evaluate_with_parts([EXAMPLE, sim_log], Predictor(None), every=10, pictures=0)
    vector_ap = summary["vector_ap"]
    logs = vector_ap["logs"]
    assert set(logs) == {str(EXAMPLE), str(sim_log)}
    example = logs[str(EXAMPLE)]
    assert example["log_id"] == "sim-0042"
    assert example["per_frame"]["frames"] == {"count": 10, "indices": list(range(0, 100, 10))}
    for log in logs.values():
        for kind in ("whole_map", "per_frame"):
            assert set(log[kind]["classes"]) == {"road_edge"}          # the shipped weights: drivable, vehicle
            assert log[kind]["classes"]["road_edge"]["truth"] > 0 and 0.0 <= log[kind]["mean_ap"] <= 1.0
    # Over the logs: the mean of their mean AP, and their pairs pooled (truth of all logs).
    for kind in ("whole_map", "per_frame"):
        assert vector_ap["mean_ap"][kind] == pytest.approx(np.mean([v[kind]["mean_ap"] for v in logs.values()]))
        pooled = vector_ap["pooled"][kind]["classes"]["road_edge"]
        assert pooled["truth"] == sum(v[kind]["classes"]["road_edge"]["truth"] for v in logs.values())
    assert vector_ap["pooled"]["per_frame"]["pairs"] == 10 + 4
    assert summary["classes"] and summary["frames"] == 14              # the segmentation metrics stay
    # Bootstrap intervals over the two logs: a pooled IoU lies between the logs' own, and so
    # does every draw of them.
    intervals = summary["intervals"]
    assert (intervals["logs"], intervals["vector_logs"], intervals["draws"]) == (2, 2, 1000)
    for name, pooled_iou in summary["classes"].items():
        low, high = intervals["iou"][name]
        per_log = [log["classes"][name]["iou"] for log in summary["per_log"].values()]
        assert min(per_log) - 1e-9 <= low <= pooled_iou["iou"] <= high <= max(per_log) + 1e-9
    for kind in ("whole_map_mean_ap", "per_frame_mean_ap"):
        low, high = intervals[kind]
        assert 0.0 <= low <= high <= 1.0
    assert intervals["style_accuracy"] is None                          # no lane layers
    # The parts the intervals are drawn from pool to the figures reported.
    pooled = figures(parts)
    assert [p.log_id for p in parts] == ["sim-0042", sim_log.name]
    for kind in ("whole_map", "per_frame"):
        assert pooled[f"{kind}_mean_ap"] == pytest.approx(vector_ap["pooled"][kind]["mean_ap"])
    for name, c in summary["classes"].items():
        assert pooled[f"iou/{name}"] == pytest.approx(c["iou"])


def test_cli_prints_the_vector_ap_table(tmp_path):
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), "--every", "50", "--pictures", "0",
                                      "--out", str(tmp_path / "e")])
    assert result.exit_code == 0, result.output
    table = [line for line in result.output[result.output.index("vector AP"):].splitlines() if line.strip()]
    assert table[1].split() == ["log", "mAP", "road_edge"]
    assert table[3].split()[0] == "sim-0042" and len(table[3].split()) == 5
    assert table[-1].startswith("  mean of the logs")


def test_cli_prints_the_lane_styles_and_what_they_were_misread_as(capsys):
    from hdmap.cli.evaluate import _echo_lane_attributes

    _echo_lane_attributes({"matched_length_m": 0.0, "color_accuracy": None, "style_accuracy": None,
                           "placement_m": None, "style_confusion_m": {}})
    assert capsys.readouterr().out == ""                                # no lane line matched: no line
    _echo_lane_attributes({"matched_length_m": 45.0, "color_accuracy": 1.0, "style_accuracy": 25.0 / 45.0,
                           "placement_m": 0.1234, "style_confusion_m": {
                               "dashed": {"dashed": 10.0, "solid": 20.0}, "solid": {"dashed": 5.0, "solid": 3.0},
                               "double_solid": {"double_solid": 15.0}}})
    first, second = capsys.readouterr().out.splitlines()
    assert first == ("lane lines, whole map (pooled): 45 m matched, colour right 100.0%, style right 55.6%, "
                     "placed 0.12 m from the truth")
    assert second == "  styles misread: dashed as solid 20 m, solid as dashed 5 m"   # largest first


def test_a_log_without_a_map_has_no_vector_ap(av1_log):
    summary = evaluate([av1_log], Predictor(None), pictures=0)
    assert summary["vector_ap"] is None and summary["frames"] > 0


def test_cli_prints_the_intervals_over_logs(capsys):
    from hdmap.cli.evaluate import _echo_intervals

    _echo_intervals(None)
    assert capsys.readouterr().out == ""                                # one log: no interval
    _echo_intervals({"level": 0.95, "draws": 1000, "logs": 6, "iou": {"drivable": [0.89, 0.921]},
                     "vector_logs": 6, "whole_map_mean_ap": [0.52, 0.66], "per_frame_mean_ap": None,
                     "style_accuracy": [0.84, 0.93]})
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("95% intervals over the 6 logs (bootstrap, 1000 draws")
    assert out[1] == "  IoU drivable 0.890-0.921"
    assert out[2] == "  vector mAP whole map 0.520-0.660, per frame -; lane styles right 84.0%-93.0%"


def test_a_baseline_of_the_same_weights_differs_by_nothing(sim_log):
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), str(sim_log), "--every", "50", "--pictures", "0",
                                      "--weights", "cpu_default", "--baseline", "cpu_default", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["baseline"]["weights"] == summary["weights"]
    diff = summary["difference"]["figures"]
    assert {"iou/drivable", "iou/vehicle", "whole_map_mean_ap", "whole_map_ap/road_edge"} <= set(diff)
    for figure in diff.values():
        assert figure["value"] == 0.0 and figure["interval"] == [0.0, 0.0]


def test_cli_prints_the_difference_and_stars_what_the_logs_agree_on(capsys):
    from hdmap.cli.evaluate import _echo_difference

    _echo_difference({"level": 0.95, "draws": 1000, "figures": {
        "iou/vehicle": {"value": 0.05, "interval": [0.01, 0.09]},
        "style_accuracy": {"value": -0.02, "interval": [-0.06, 0.03]},
        "whole_map_mean_ap": {"value": 0.01, "interval": None}}}, "b.pt")
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("--weights minus --baseline b.pt on the same logs (95% paired bootstrap intervals")
    assert out[1].split() == ["iou/vehicle", "+0.050", "(+0.010", "to", "+0.090)", "*"]
    assert out[2].split() == ["style_accuracy", "-0.020", "(-0.060", "to", "+0.030)"]
    assert out[3].split() == ["whole_map_mean_ap", "+0.010", "(-)"]
