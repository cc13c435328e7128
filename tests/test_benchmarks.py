"""Benchmarks keep stdout to one JSON document (progress goes to stderr), so that their
output can be piped into a file or `json.load` as it is."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


def _writes_to_stdout(call: ast.Call) -> bool:
    """Whether a print(...) or json.dump(...) call writes to stdout."""
    name = ast.unparse(call.func)
    if name == "print":
        target = next((k.value for k in call.keywords if k.arg == "file"), None)
        return target is None or ast.unparse(target) == "sys.stdout"
    if name == "json.dump":
        return len(call.args) > 1 and ast.unparse(call.args[1]) == "sys.stdout"
    return name in ("sys.stdout.write", "click.echo")


def _is_json(call: ast.Call) -> bool:
    """Whether what the call writes is a JSON document: print(json.dumps(...)) or
    json.dump(..., sys.stdout), or print() to end it."""
    name = ast.unparse(call.func)
    if name == "json.dump":
        return True
    if name == "print" and not call.args:
        return True
    return name == "print" and len(call.args) == 1 and isinstance(call.args[0], ast.Call) \
        and ast.unparse(call.args[0].func) == "json.dumps"


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda p: p.name)
def test_a_benchmark_writes_only_json_on_stdout(path):
    calls = [node for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Call)]
    stray = [f"{path.name}:{c.lineno}: {ast.unparse(c)[:80]}" for c in calls
             if _writes_to_stdout(c) and not _is_json(c)]
    assert not stray, "\n".join(stray)


def test_a_benchmark_run_prints_one_json_document():
    # The cheapest benchmark to run (seconds at these sizes).
    done = subprocess.run([sys.executable, "benchmarks/interval_speed.py", "--logs", "2", "--predictions", "10",
                           "--repeats", "1"], cwd=BENCHMARKS[0].parents[1], capture_output=True, text=True,
                          check=True, timeout=120)
    result = json.loads(done.stdout)
    assert result["logs"] == 2 and result["log_intervals"]["median_s"] > 0
