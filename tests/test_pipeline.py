"""The build's threads: order kept, errors raised in the caller, early stops stop the workers."""

from __future__ import annotations

import threading
import time

import pytest

from hdmap.pipeline import Worker, ordered_map, prefetch


def test_prefetch_keeps_order_and_stays_bounded():
    produced = []

    def items():
        for i in range(50):
            produced.append(i)
            yield i

    stream = prefetch(items(), depth=3)
    assert next(stream) == 0
    time.sleep(0.2)
    assert len(produced) <= 1 + 3 + 1           # the one taken, the queue, the one waiting to go in
    assert list(stream) == list(range(1, 50))


def test_an_error_in_the_reader_is_raised_in_the_caller_after_the_good_items():
    def items():
        yield 1
        yield 2
        raise ValueError("frame 3 is bad")

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for x in prefetch(items()):
            got.append(x)
    assert got == [1, 2]


def test_stopping_early_stops_the_reader_thread():
    def forever():
        i = 0
        while True:
            yield i
            i += 1

    before = threading.active_count()
    stream = prefetch(forever(), depth=2, name="test-reader")
    assert [next(stream) for _ in range(5)] == [0, 1, 2, 3, 4]
    stream.close()
    assert threading.active_count() == before
    assert not any(t.name == "test-reader" for t in threading.enumerate())


def test_the_worker_handles_items_in_order():
    seen = []
    worker = Worker(seen.append, depth=2)
    for i in range(100):
        worker.submit(i)
    worker.close()
    assert seen == list(range(100))


def test_an_error_in_the_worker_reaches_the_caller():
    def handle(x):
        if x == 3:
            raise OSError(28, "No space left on device")

    worker = Worker(handle, depth=1)
    with pytest.raises(OSError, match="No space left"):
        for i in range(1000):
            worker.submit(i)
        worker.close()
    worker.abort()
    assert not any(t.name == "hdmap-writer" and t.is_alive() for t in threading.enumerate())


def test_abort_drops_what_waits():
    seen = []
    gate = threading.Event()

    def handle(x):
        gate.wait()
        seen.append(x)

    worker = Worker(handle, depth=5)
    for i in range(5):
        worker.submit(i)
    gate.set()
    worker.abort()
    assert len(seen) < 5 or seen == list(range(5))
    with pytest.raises(RuntimeError, match="aborted"):
        worker.submit(9)


def test_ordered_map_runs_calls_at_once_and_yields_in_input_order():
    running, most = 0, 0
    lock = threading.Lock()

    def slow_square(x):
        nonlocal running, most
        with lock:
            running += 1
            most = max(most, running)
        time.sleep(0.02 * (5 - x % 5))          # later items finish first
        with lock:
            running -= 1
        return x * x

    got = list(ordered_map(slow_square, range(12), workers=3))
    assert got == [(x, x * x) for x in range(12)]
    assert most == 3                             # three in flight, never more


def test_ordered_map_with_one_worker_stays_in_the_callers_thread():
    caller = threading.get_ident()
    assert [r for _, r in ordered_map(lambda _: threading.get_ident(), range(3), workers=1)] == [caller] * 3


def test_an_error_in_ordered_map_is_raised_at_its_item_and_stops_the_pool():
    def fail_on_three(x):
        if x == 3:
            raise ValueError("frame 3 is bad")
        return x

    got = []
    with pytest.raises(ValueError, match="frame 3"):
        for item, _ in ordered_map(fail_on_three, range(100), workers=2, name="test-net"):
            got.append(item)
    assert got == [0, 1, 2]
    time.sleep(0.05)
    assert not any(t.name.startswith("test-net") for t in threading.enumerate())


def test_stopping_ordered_map_early_consumes_only_what_is_in_flight():
    taken = []

    def items():
        for i in range(1000):
            taken.append(i)
            yield i

    stream = ordered_map(lambda x: x, items(), workers=2, name="test-net")
    assert [next(stream) for _ in range(3)] == [(0, 0), (1, 1), (2, 2)]
    stream.close()
    assert len(taken) <= 3 + 2
    assert not any(t.name.startswith("test-net") for t in threading.enumerate())


# -- a signal or an exit while the threads work --------------------------------------------
def _start_then_interrupt(monkeypatch):
    """Make `Thread.start` raise once the thread runs, as SIGTERM's handler (or Ctrl-C) does
    when it lands while `start` waits for the new thread to come up."""
    start = threading.Thread.start

    def interrupted(self):
        start(self)
        raise KeyboardInterrupt

    monkeypatch.setattr(threading.Thread, "start", interrupted)


def test_a_signal_while_the_reader_starts_still_stops_the_reader(monkeypatch):
    produced = []

    def forever():
        while True:
            produced.append(1)
            yield len(produced)

    _start_then_interrupt(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        next(prefetch(forever(), depth=2, name="test-reader"))
    monkeypatch.undo()
    assert not any(t.name == "test-reader" for t in threading.enumerate())
    taken = len(produced)
    time.sleep(0.2)
    assert len(produced) == taken <= 2 + 1      # the queue, the one waiting to go in; then nothing


def test_a_signal_while_the_writer_starts_still_stops_the_writer(monkeypatch):
    _start_then_interrupt(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        Worker(print, name="test-writer")
    monkeypatch.undo()
    time.sleep(0.1)
    assert not any(t.name == "test-writer" for t in threading.enumerate())


_LEFT_RUNNING = """
import sys
import cv2
import numpy as np
from hdmap.pipeline import Worker, prefetch

cv2.setNumThreads(1)
image = np.random.default_rng(0).random((1500, 1500), dtype=np.float32)

def frames():                      # decoding frames: C++ with the GIL released
    while True:
        yield cv2.GaussianBlur(image, (31, 31), 0)

stream = prefetch(frames(), depth=64)
next(stream)                       # the reader now runs ahead; the stream is never closed
writer = Worker(lambda x: cv2.GaussianBlur(x, (31, 31), 0), depth=64)
for _ in range(8):
    writer.submit(image)           # never closed either
sys.exit(3)
"""


def test_threads_left_running_are_stopped_before_the_interpreter_exits():
    # A daemon thread inside C++ when Python finalises is ended by pthread_exit, which
    # aborts the process ("terminate called without an active exception", exit -6): a
    # build stopped by SIGTERM, its map cleaned up, must still exit with its own code.
    import subprocess
    import sys

    for _ in range(3):
        done = subprocess.run([sys.executable, "-c", _LEFT_RUNNING], capture_output=True, text=True, timeout=120)
        assert done.returncode == 3, done.stderr
