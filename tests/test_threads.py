"""The thread policy (hdmap.threads) and the --threads option."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import pytest
import torch
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.errors import ConfigError
from hdmap.threads import available_cores, check_threads, configure_threads, default_threads, ort_session_options


@pytest.fixture
def restore_threads():
    torch_threads, cv_threads = torch.get_num_threads(), cv2.getNumThreads()
    yield
    torch.set_num_threads(torch_threads)
    cv2.setNumThreads(cv_threads)


def test_default_is_the_cores_the_process_may_use(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert available_cores() == len(os.sched_getaffinity(0))
    assert default_threads() == available_cores()
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert default_threads() == 3                    # the user's explicit choice wins
    monkeypatch.setenv("OMP_NUM_THREADS", "0")
    assert default_threads() == available_cores()


def test_configure_sets_torch_and_opencv(restore_threads):
    policy = configure_threads(1)
    assert policy.threads == 1
    assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
    assert configure_threads(None).threads == default_threads() == torch.get_num_threads()
    assert cv2.getNumThreads() == default_threads()


def test_onnx_runtime_options_do_not_spin():
    options = ort_session_options(3)
    assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.get_session_config_entry("session.inter_op.allow_spinning") == "0"


@pytest.mark.parametrize("bad", [0, -1, True, 1.5])
def test_non_positive_threads_are_refused(bad):
    with pytest.raises(ConfigError, match="positive number of threads"):
        check_threads(bad)
    with pytest.raises(ConfigError):
        configure_threads(bad)


def test_import_hdmap_sets_a_passive_openmp_wait_policy():
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    code = ("import os, hdmap, torch; from hdmap.threads import configure_threads; "
            "print(os.environ['OMP_WAIT_POLICY'], configure_threads().omp_wait_policy)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "PASSIVE"]
    # A policy the user chose is kept.
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["ACTIVE", "ACTIVE"]


@pytest.mark.parametrize("args", [
    ["build", "sequence", "LOG"], ["eval", "LOG"], ["train", "LOG", "--val", "LOG", "--out", "OUT"],
    ["simulate", "OUT"], ["demo", "--out", "OUT"]])
@pytest.mark.parametrize("threads", ["0", "-2"])
def test_cli_refuses_non_positive_threads_in_one_line(tmp_path, args, threads):
    args = [str(tmp_path / a) if a in ("LOG", "OUT") else a for a in args]
    result = CliRunner().invoke(cli, [*args, "--threads", threads])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert lines == [f"Error: --threads {threads}: expected a positive number of threads "
                     f"(default: the {available_cores()} cores this process may use)"]
    assert not (tmp_path / "OUT").exists()
