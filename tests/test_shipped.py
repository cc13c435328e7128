"""Shipped weights by name: `--weights cpu_default` is the packaged file, a path stays a
path, and an unknown name lists the shipped ones."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.errors import MissingFileError
from hdmap.shipped import default_weights, resolve_weights, shipped_weights


def test_a_shipped_name_is_its_packaged_file():
    assert "cpu_default" in shipped_weights()
    assert resolve_weights("cpu_default") == default_weights()
    assert resolve_weights(None) == default_weights()


def test_paths_are_kept_as_given(tmp_path):
    assert resolve_weights(tmp_path / "cpu_default") == tmp_path / "cpu_default"   # a path, though missing
    assert resolve_weights("cpu_default.pt") == Path("cpu_default.pt")


def test_a_file_in_the_working_folder_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cpu_default").write_bytes(b"not weights")
    assert resolve_weights("cpu_default") == Path("cpu_default")


def test_an_unknown_name_lists_the_shipped_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MissingFileError, match=r"nosuch: weights file not found.*\['cpu_default'"):
        resolve_weights("nosuch")
    result = CliRunner().invoke(cli, ["build", "sequence", str(tmp_path), "--weights", "nosuch"])
    assert result.exit_code == 2 and "one of ['cpu_default'" in result.output
