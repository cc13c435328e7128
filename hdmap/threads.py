"""Thread policy: one thread count for every pool in the process, and pools that sleep
instead of spinning while they wait for work.

Why: torch's OpenMP pool (libgomp), OpenCV's pthreads pool and ONNX Runtime's pool each
busy-wait ("spin") between parallel regions by default. On a machine with few cores that
is shared with anything else, a spinning worker holds a core while the thread that has the
work waits to be scheduled, and every parallel region ends in a barrier that waits for the
slowest, descheduled thread: on 2 cores with one competing busy process, the CPU-default
network fell from 30-35 ms to 0.7-4 s per frame (benchmarks/predict_speed.py --load). The
cost of PASSIVE: with cores to spare, eager torch at 2 threads takes ~60 ms instead of
30-35 ms (workers wake late); ONNX Runtime, the default backend, does not depend on it.

The policy:

- Count: `--threads N` where given, else `OMP_NUM_THREADS` where the user set it, else the
  number of cores this process may run on (`os.sched_getaffinity(0)`: it honours
  `taskset` and cpusets, unlike `os.cpu_count()`). It is applied to torch
  (`set_num_threads`), OpenCV (`cv2.setNumThreads`) and ONNX Runtime sessions
  (`intra_op_num_threads`).
- No inter-op parallelism: the network is a chain of operators, so torch's inter-op pool
  and ONNX Runtime's `inter_op_num_threads` get one thread.
- No spinning: ONNX Runtime sessions get `session.intra_op.allow_spinning = 0` and
  `session.inter_op.allow_spinning = 0`. libgomp reads `OMP_WAIT_POLICY` once, when it is
  loaded (when torch is imported), so `import hdmap` puts `OMP_WAIT_POLICY=PASSIVE` in the
  environment first (`prefer_passive_wait`) unless the user chose a policy; this is what
  prevents the collapse of torch's pool (setting the thread count alone does not). A
  program that imports torch before hdmap keeps libgomp's default (spinning) policy;
  `ThreadPolicy.omp_wait_policy` says which one is in force.
"""

from __future__ import annotations

import logging
import os
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hdmap.errors import ConfigError

if TYPE_CHECKING:
    import onnxruntime

log = logging.getLogger(__name__)

# What libgomp saw when torch was loaded: set by prefer_passive_wait (run by `import hdmap`).
_wait_policy_at_torch_load: str | None = None
_interop_set = False


@dataclass(frozen=True)
class ThreadPolicy:
    """The thread settings in force.

    Attributes:
        threads: threads of torch, OpenCV and ONNX Runtime sessions.
        interop_threads: torch's inter-op threads (None: torch had started them already,
            so they could not be changed).
        omp_wait_policy: "PASSIVE" (OpenMP workers sleep when idle), or what libgomp
            uses otherwise (e.g. "ACTIVE", or "default (spinning)").
    """

    threads: int
    interop_threads: int | None
    omp_wait_policy: str


def prefer_passive_wait() -> None:
    """Put OMP_WAIT_POLICY=PASSIVE in the environment unless the user set a policy.

    It only takes effect if torch (libgomp) has not been loaded yet, so `hdmap/__init__.py`
    calls it before anything imports torch.
    """
    global _wait_policy_at_torch_load
    if "torch" in sys.modules:
        _wait_policy_at_torch_load = os.environ.get("OMP_WAIT_POLICY", "default (spinning)")
        return
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _wait_policy_at_torch_load = os.environ["OMP_WAIT_POLICY"].upper()


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity on macOS / Windows
        return max(1, os.cpu_count() or 1)


def default_threads() -> int:
    """OMP_NUM_THREADS where the user set a positive count, else `available_cores()`."""
    env = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return available_cores()


def check_threads(threads: int | None, source: str = "threads") -> int | None:
    """`threads` unchanged if None or positive; otherwise a ConfigError naming `source`."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"{source} {threads!r}: expected a positive number of threads "
                          f"(default: the {available_cores()} cores this process may use)")
    return threads


def configure_threads(threads: int | None = None) -> ThreadPolicy:
    """Apply the policy to torch and OpenCV; cheap to call again (e.g. per Predictor).

    Args:
        threads: thread count; None for `default_threads()`.

    Returns:
        The settings in force.

    Raises:
        ConfigError: `threads` is zero or negative.
    """
    global _interop_set
    import cv2
    import torch

    n = check_threads(threads) or default_threads()
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    if not _interop_set:
        try:
            torch.set_num_interop_threads(1)
            _interop_set = True
        except RuntimeError:
            # Allowed once, before any inter-op work: someone (or torch) got there first.
            log.debug("torch inter-op threads already fixed at %d", torch.get_num_interop_threads())
    cv2.setNumThreads(n)
    return ThreadPolicy(threads=n, interop_threads=1 if _interop_set else None,
                        omp_wait_policy=_wait_policy_at_torch_load or "unknown (torch loaded before hdmap)")


def ort_session_options(threads: int | None = None) -> onnxruntime.SessionOptions:
    """ONNX Runtime session options of the policy: `threads` intra-op threads (None:
    `default_threads()`), one inter-op thread, no spinning, all graph optimisations."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = check_threads(threads) or default_threads()
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options
