"""`hdmap eval` writes its pictures only into its output folder, under names it owns."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.errors import ConfigError
from hdmap.evaluate import evaluate, picture_name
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


def test_default_folder_is_reported_and_json_lists_the_pictures(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(cli, ["eval", str(EXAMPLE), "--every", "50", "--pictures", "1", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    assert summary["pictures_dir"] == str(tmp_path / "hdmap-eval")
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
