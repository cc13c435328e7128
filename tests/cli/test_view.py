"""`hdmap view`: says what is true about the folder and the viewer."""

from __future__ import annotations

import subprocess

from click.testing import CliRunner

from hdmap.cli.main import cli


def view(path, monkeypatch, display: str | None = None):
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    if display:
        monkeypatch.setenv("DISPLAY", display)
    return CliRunner().invoke(cli, ["view", str(path)])


def test_a_missing_folder_is_said_to_not_exist(tmp_path, monkeypatch):
    result = view(tmp_path / "nope", monkeypatch)
    assert result.exit_code == 1
    assert "nope: does not exist" in result.output and "rrd" not in result.output


def test_a_folder_without_a_recording_says_how_to_make_one(tmp_path, monkeypatch):
    result = view(tmp_path, monkeypatch)
    assert result.exit_code == 1 and "no recording (map.rrd) in this folder" in result.output
    assert "hdmap build sequence" in result.output
    (tmp_path / "map_state").mkdir()                      # a map output without rrd: re-export it
    result = view(tmp_path, monkeypatch)
    assert f"hdmap export {tmp_path} --formats rrd" in result.output


def test_without_a_display_it_explains_how_to_open_the_recording(tmp_path, monkeypatch):
    (tmp_path / "map.rrd").write_bytes(b"")
    monkeypatch.setattr("os.uname", lambda: type("U", (), {"sysname": "Linux"})())
    result = view(tmp_path, monkeypatch)
    assert result.exit_code == 0, result.output
    assert "no display here" in result.output and "needs one" in result.output
    assert "from the installed rerun-sdk" in result.output and "--web-viewer" in result.output
    assert "pip install rerun-sdk" not in result.output.splitlines()[0]   # it is installed here


def test_with_a_display_it_starts_the_viewer(tmp_path, monkeypatch):
    (tmp_path / "map.rrd").write_bytes(b"")
    calls = []
    monkeypatch.setattr(subprocess, "run", lambda args, check: calls.append(args))
    result = view(tmp_path, monkeypatch, display=":0")
    assert result.exit_code == 0, result.output
    assert len(calls) == 1 and calls[0][-1] == str(tmp_path / "map.rrd")
    assert calls[0][0].endswith("rerun") or calls[0][1:3] == ["-m", "rerun"]
