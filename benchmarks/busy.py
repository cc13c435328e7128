"""One competing busy process for the benchmarks' rounds "beside a busy process": the
shared, noisy machine that hdmap's defaults must hold up on (README, Threads)."""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


def busy(stop) -> None:
    """One core's worth of competing work: elementwise numpy (no BLAS threads)."""
    x = np.random.default_rng(0).random(100_000)
    while not stop.is_set():
        x = np.sin(x) + 1.0


@contextmanager
def one_busy_process(settle_s: float = 0.5) -> Iterator[None]:
    """Run the block beside one busy process (spawned, so it holds no copy of the
    benchmark's state), started `settle_s` before the block and stopped after it."""
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    worker = ctx.Process(target=busy, args=(stop,), daemon=True)
    worker.start()
    time.sleep(settle_s)
    try:
        yield
    finally:
        stop.set()
        worker.join()
