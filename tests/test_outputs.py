"""Output folders: hdmap replaces only what it wrote, by renames, one run at a time, and
recovers what a killed run left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from hdmap.build import BuildOptions, build_sequence
from hdmap.cli.main import cli
from hdmap.errors import ConfigError, OutputError
from hdmap.outputs import OUTPUT_FORMAT, OutputFolder, is_hdmap_output

FAST = BuildOptions(bev_source="groundtruth", every=4, formats=("png",))


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def hidden_siblings(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}."))


def invoke(*args: str):
    return CliRunner().invoke(cli, list(args))


@pytest.fixture
def user_folder(tmp_path) -> Path:
    folder = tmp_path / "thesis"
    folder.mkdir()
    (folder / "chapter1.tex").write_text("months of work")
    return folder


# -- what --out may be --------------------------------------------------------------------
def test_a_foreign_folder_is_refused_and_kept(sim_log, user_folder):
    before = tree(user_folder)
    result = invoke("build", "sequence", str(sim_log), "--bev-source", "groundtruth", "--out", str(user_folder))
    assert result.exit_code == 1
    assert "did not write" in result.output and str(user_folder) in result.output
    assert "Traceback" not in result.output
    assert tree(user_folder) == before and hidden_siblings(user_folder) == []


def test_the_input_log_and_its_parents_are_refused(sim_log):
    before = tree(sim_log)
    for out in (sim_log, sim_log.parent, sim_log.parent.parent):
        with pytest.raises(OutputError, match="an input of this run"):
            build_sequence(sim_log, out, FAST, progress=False)
    assert tree(sim_log) == before


def test_a_folder_inside_the_input_log_is_refused(sim_log):
    before = tree(sim_log)
    result = invoke("build", "sequence", str(sim_log), "--bev-source", "groundtruth", "--out", str(sim_log / "maps"))
    assert result.exit_code == 1 and "inside an input of this run" in result.output, result.output
    city = invoke("build", "city", str(sim_log), "--bev-source", "groundtruth", "--out", str(sim_log / "maps"))
    assert city.exit_code == 1 and "inside an input of this run" in city.output, city.output
    assert tree(sim_log) == before and not (sim_log / "maps").exists()


def test_a_file_is_refused(sim_log, tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    result = invoke("build", "sequence", str(sim_log), "--out", str(target))
    assert result.exit_code == 1 and "is a file" in result.output
    assert target.read_text() == "keep me"


def test_a_folder_under_a_file_is_refused(sim_log, tmp_path):
    target = tmp_path / "notes.txt"
    target.write_text("keep me")
    with pytest.raises(OutputError, match="is a file"):
        build_sequence(sim_log, target / "map", FAST, progress=False)


def test_export_and_merge_refuse_their_inputs_and_foreign_folders(sim_log, tmp_path, user_folder):
    out = tmp_path / "map"
    build_sequence(sim_log, out, FAST, progress=False)
    before = tree(out)
    for args in (["export", str(out), "--out", str(out)], ["export", str(out / "map_state"), "--out", str(out)],
                 ["merge", str(out), "--out", str(tmp_path)], ["export", str(out), "--out", str(user_folder)]):
        result = invoke(*args, "--formats", "png")
        assert result.exit_code == 1, args
        assert "Traceback" not in result.output
    assert tree(out) == before


def test_an_earlier_output_is_replaced_and_recognised(sim_log, tmp_path):
    out = tmp_path / "map"
    first = build_sequence(sim_log, out, FAST, progress=False)
    assert is_hdmap_output(out)
    assert json.loads((out / "summary.json").read_text())["output_format"] == OUTPUT_FORMAT
    (out / "map.png").write_bytes(b"stale")
    second = build_sequence(sim_log, out, FAST, progress=False)
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert second["map"] == first["map"]
    assert hidden_siblings(out) == []


def test_an_empty_folder_may_be_used(sim_log, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    build_sequence(sim_log, out, FAST, progress=False)
    assert (out / "map.png").is_file()


def test_outputs_from_before_the_format_tag_are_recognised(tmp_path):
    old = tmp_path / "old"
    (old / "map_state").mkdir(parents=True)
    (old / "map_state" / "map.json").write_text("{}")
    (old / "summary.json").write_text(json.dumps({"outputs": {}, "map": {}}))
    assert is_hdmap_output(old)
    (old / "summary.json").write_text(json.dumps({"outputs": {}}))
    assert not is_hdmap_output(old)


# -- bad options fail before any work -----------------------------------------------------
@pytest.mark.parametrize("option, value", [("--every", "0"), ("--every", "-3"), ("--batch-size", "0")])
def test_bad_counts_fail_before_the_work(sim_log, tmp_path, option, value):
    out = tmp_path / "map"
    result = invoke("build", "sequence", str(sim_log), "--out", str(out), option, value)
    assert result.exit_code == 1 and option in result.output and "Traceback" not in result.output
    assert not out.exists() and hidden_siblings(out) == []


def test_build_options_validate_themselves():
    with pytest.raises(ConfigError, match="every"):
        BuildOptions(every=0)
    with pytest.raises(ConfigError, match="formats"):
        BuildOptions(formats=("png", "jpeg2000"))


# -- replacing by renames, recovery ---------------------------------------------------------
def test_a_run_that_died_between_the_renames_gets_its_old_output_back(sim_log, tmp_path):
    out = tmp_path / "map"
    build_sequence(sim_log, out, FAST, progress=False)
    before = tree(out)
    os.replace(out, out.with_name(".map.old"))          # as if killed right after moving it aside
    output = OutputFolder(out)
    output.open()
    try:
        assert tree(out) == before                      # restored before anything else
    finally:
        output.close()
    assert hidden_siblings(out) == []


def test_an_old_output_left_after_the_new_one_was_renamed_in_is_deleted(sim_log, tmp_path):
    out = tmp_path / "map"
    build_sequence(sim_log, out, FAST, progress=False)
    before = tree(out)
    (out.with_name(".map.old")).mkdir()
    with OutputFolder(out):
        assert tree(out) == before
    assert hidden_siblings(out) == []


def test_a_stale_staging_folder_is_removed_and_reported(sim_log, tmp_path, caplog):
    out = tmp_path / "map"
    stale = out.with_name(".map.partial")
    stale.mkdir()
    (stale / "map.rrd").write_bytes(b"x" * 1000)
    build_sequence(sim_log, out, FAST, progress=False)
    assert not stale.exists()
    assert "left by a run that was killed" in caplog.text


def test_tidy_removes_what_a_run_killed_after_publishing_left_and_keeps_the_output(tmp_path):
    out = tmp_path / "map"
    with OutputFolder(out) as run:
        (run.staging / "map.png").write_bytes(b"kept")
        run.publish({"map": {}})
    before = tree(out)
    # As if killed after the renames: its lock file (the kernel released the lock) and the
    # previous output it had moved aside are still there.
    out.with_name(".map.lock").write_text("12345")
    out.with_name(".map.old").mkdir()
    OutputFolder(out).tidy()
    assert tree(out) == before and hidden_siblings(out) == []
    # A run that holds the lock is never tidied away.
    with OutputFolder(out):
        with pytest.raises(OutputError, match="another hdmap run is writing it"):
            OutputFolder(out).tidy()
        assert out.with_name(".map.lock").exists()


def test_a_second_run_into_the_same_output_is_refused_at_once(sim_log, tmp_path):
    out = tmp_path / "map"
    with OutputFolder(out) as first:
        started = time.perf_counter()
        with pytest.raises(OutputError, match=f"another hdmap run is writing it \\(pid {os.getpid()}\\)"):
            build_sequence(sim_log, out, FAST, progress=False)
        assert time.perf_counter() - started < 30
        assert first.staging.is_dir()                    # the first run's staging is untouched
    assert hidden_siblings(out) == []


def test_the_space_check_refuses_a_build_that_cannot_fit(sim_log, tmp_path, monkeypatch):
    import hdmap.outputs

    monkeypatch.setattr(hdmap.outputs, "free_bytes", lambda folder: 1000)
    out = tmp_path / "map"
    with pytest.raises(OutputError, match="MB free, the output needs about"):
        build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", every=4), progress=False)
    assert not out.exists() and hidden_siblings(out) == []


# -- file systems that fail: a small tmpfs where this test may mount one ----------------------
def _mount_tmpfs(path: Path, options: str) -> None:
    path.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    _mount_tmpfs(disk, "size=400k")
    yield disk
    subprocess.run(["umount", str(disk)], check=False)


@pytest.fixture
def read_only_disk(tmp_path):
    disk = tmp_path / "ro"
    _mount_tmpfs(disk, "size=1m,ro")
    yield disk
    subprocess.run(["umount", str(disk)], check=False)


@pytest.mark.parametrize("formats", ["rrd", "png,geotiff"])
def test_a_full_disk_ends_in_one_line_and_leaves_nothing(sim_log, small_disk, monkeypatch, formats):
    import hdmap.outputs

    # Past the up-front estimate (which a disk can still outrun), the writers must fail cleanly.
    monkeypatch.setattr(hdmap.outputs, "free_bytes", lambda folder: 1 << 40)
    out = small_disk / "map"
    started = time.perf_counter()
    result = invoke("build", "sequence", str(sim_log), "--bev-source", "groundtruth", "--out", str(out),
                    "--formats", formats)
    assert result.exit_code == 1, result.output
    assert "no space left" in result.output and "Traceback" not in result.output
    assert time.perf_counter() - started < 120
    assert list(small_disk.iterdir()) == []


def test_a_read_only_target_is_one_line_before_the_work(sim_log, read_only_disk):
    result = invoke("build", "sequence", str(sim_log), "--out", str(read_only_disk / "map"))
    assert result.exit_code == 1 and "read-only" in result.output and "Traceback" not in result.output


# -- signals: a build in a subprocess ---------------------------------------------------------
def _start_build(log: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "from hdmap.cli.main import main; main()", "build", "sequence",
                             str(log), "--out", str(out), "--formats", "rrd,png"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(path: Path, process: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while not (path / "map.rrd").exists() and not path.joinpath(".map.partial.rrd").exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"the build did not start staging in time: {process.communicate()}")
        time.sleep(0.05)


def test_sigterm_cleans_up_like_ctrl_c(sim_log, tmp_path):
    out = tmp_path / "map"
    build = _start_build(sim_log, out)
    _wait_for(out.with_name(".map.partial"), build)
    build.send_signal(signal.SIGTERM)
    _, stderr = build.communicate(timeout=120)
    assert build.returncode == 128 + signal.SIGTERM, stderr
    assert "terminated" in stderr and "Traceback" not in stderr
    assert not out.exists() and hidden_siblings(out) == []


def test_sigterm_that_surfaces_inside_another_error_still_exits_as_terminated(monkeypatch, capsys):
    # Raised inside an extension's callback (Ray's, while it waits for a task), the
    # signal's exception can reach the CLI as the cause of a SystemError.
    import hdmap.cli.main as cli_main

    def waits_in_ray(obj):
        try:
            raise cli_main.Terminated
        except cli_main.Terminated as err:
            raise SystemError("<built-in method __new__> returned a result with an exception set") from err

    monkeypatch.setattr(cli_main, "cli", waits_in_ray)
    with pytest.raises(SystemExit) as exited:
        cli_main.main()
    assert exited.value.code == 128 + signal.SIGTERM and "terminated (SIGTERM)" in capsys.readouterr().err
    monkeypatch.setattr(cli_main, "cli", lambda obj: (_ for _ in ()).throw(SystemError("a real one")))
    with pytest.raises(SystemError, match="a real one"):
        cli_main.main()
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def test_after_kill_9_the_next_run_removes_the_staging_folder_and_says_so(sim_log, tmp_path):
    out = tmp_path / "map"
    build = _start_build(sim_log, out)
    _wait_for(out.with_name(".map.partial"), build)
    build.kill()
    build.wait()
    assert out.with_name(".map.partial").is_dir()        # what kill -9 leaves
    result = subprocess.run([sys.executable, "-c", "from hdmap.cli.main import main; main()", "build", "sequence",
                             str(sim_log), "--out", str(out), "--bev-source", "groundtruth", "--every", "4",
                             "--formats", "png"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "left by a run that was killed" in result.stderr
    assert (out / "map.png").is_file() and hidden_siblings(out) == []


def test_kept_subfolders_live_on_across_replacements_and_a_death_between_the_renames(tmp_path):
    out = tmp_path / "city"
    with OutputFolder(out, kind="city", keep=("logs",)) as first:
        first.publish({"map": {}})
    (out / "logs").mkdir()
    (out / "logs" / "a.txt").write_text("state of log a")
    with OutputFolder(out, kind="city", keep=("logs",)) as second:
        (second.staging / "map.png").write_bytes(b"new")
        second.publish({"map": {}})
    assert (out / "logs" / "a.txt").read_text() == "state of log a" and (out / "map.png").is_file()
    # As if killed right after moving logs/ into staging and the old output aside:
    staging, aside = out.with_name(".city.partial"), out.with_name(".city.old")
    staging.mkdir()
    os.replace(out / "logs", staging / "logs")
    os.replace(out, aside)
    with OutputFolder(out, kind="city", keep=("logs",)):
        assert (out / "logs" / "a.txt").read_text() == "state of log a"
        assert (out / "map.png").read_bytes() == b"new"
    assert hidden_siblings(out) == []
