"""Overlapping the stages of a build: a producer thread ahead of the network, a consumer
thread behind it, bounded queues between them.

Reading a JPEG, decoding and resampling it (OpenCV), the network (torch or ONNX Runtime)
and fusing and recording (numpy, OpenCV, Rerun) all release the GIL for most of their
time, so plain threads overlap them. Queues are bounded, so memory stays a few frames
deep whatever the log's length. An exception in a worker thread is raised in the caller's
thread, at the next item (reading) or at `close` (writing), and a caller that stops early
stops the workers. `ordered_map` runs one stage on several threads at once (the network,
one frame per core), its results in the input's order.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_DONE = object()
_POLL_S = 0.1


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


def prefetch(items: Iterable[T], depth: int = 4, name: str = "hdmap-reader") -> Iterator[T]:
    """`items`, produced by a background thread at most `depth` items ahead.

    Args:
        items: any iterable; it is consumed in the background thread only.
        depth: how many items may wait in the queue.
        name: the thread's name (shown by debuggers and profilers).
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as err:  # handed to the consumer, raised there
            put(_Failure(err))
            return
        put(_DONE)

    thread = threading.Thread(target=produce, name=name, daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.error
            yield item
    finally:
        stop.set()
        thread.join()


def batched(items: Iterable[T], size: int) -> Iterator[list[T]]:
    """`items` in lists of `size` (the last one shorter)."""
    batch: list[T] = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def ordered_map(fn: Callable[[T], R], items: Iterable[T], workers: int,
                name: str = "hdmap-network") -> Iterator[tuple[T, R]]:
    """(item, fn(item)) for each of `items`, in their order, with up to `workers` calls
    of `fn` running at once on a thread pool (`workers` <= 1: in the caller's thread).

    `items` is consumed in the caller's thread, `workers` items ahead of what has been
    yielded. An exception of `fn` is raised here, at its item; stopping early cancels the
    calls not started and waits for those running.
    """
    if workers <= 1:
        for item in items:
            yield item, fn(item)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)
    pending: deque[tuple[T, Future]] = deque()
    try:
        for item in items:
            pending.append((item, pool.submit(fn, item)))
            if len(pending) >= workers:
                first, future = pending.popleft()
                yield first, future.result()
        while pending:
            first, future = pending.popleft()
            yield first, future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class Worker(Generic[T]):
    """Runs `handle(item)` for each submitted item in a background thread, in order.

    `submit` blocks while `depth` items wait (back-pressure); `close` waits for the
    queue to drain and raises the first error `handle` raised, if any (after an error,
    later items are dropped and `submit` raises at once).
    """

    def __init__(self, handle: Callable[[T], None], depth: int = 4, name: str = "hdmap-writer"):
        self._handle = handle
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            if self._error is None:
                try:
                    self._handle(item)
                except BaseException as err:  # raised in the caller's thread by submit/close
                    self._error = err

    def submit(self, item: T) -> None:
        if self._error is not None:
            self._raise()
        while True:
            try:
                self._queue.put(item, timeout=_POLL_S)
                return
            except queue.Full:
                if self._error is not None or not self._thread.is_alive():
                    self._raise()

    def close(self) -> None:
        """Wait until every submitted item is handled; raise the first error."""
        if self._thread.is_alive():
            self._queue.put(_DONE)
            self._thread.join()
        if self._error is not None:
            self._raise()

    def abort(self) -> None:
        """Stop without handling what still waits (after an error in the caller)."""
        self._error = self._error or _Aborted()
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass
        if self._thread.is_alive():
            self._queue.put(_DONE)
            self._thread.join()

    def _raise(self) -> None:
        error = self._error
        if isinstance(error, _Aborted) or error is None:
            raise RuntimeError("the worker was aborted")
        raise error


class _Aborted(Exception):
    pass


__all__ = ["Worker", "prefetch"]
