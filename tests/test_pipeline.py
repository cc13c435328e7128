"""The build's threads: order kept, errors raised in the caller, early stops stop the workers."""

from __future__ import annotations

import threading
import time

import pytest

from hdmap.pipeline import Worker, prefetch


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
