"""Competing busy processes for the benchmarks' rounds "beside a busy process": the
shared, noisy machine that hdmap's defaults must hold up on (docs/performance.md)."""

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
def busy_processes(count: int = 1, settle_s: float = 0.5) -> Iterator[None]:
    """Run the block beside `count` busy processes (spawned, so they hold no copy of the
    benchmark's state), started `settle_s` before the block and stopped after it."""
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    workers = [ctx.Process(target=busy, args=(stop,), daemon=True) for _ in range(count)]
    for worker in workers:
        worker.start()
    time.sleep(settle_s if count else 0.0)
    try:
        yield
    finally:
        stop.set()
        for worker in workers:
            worker.join()

