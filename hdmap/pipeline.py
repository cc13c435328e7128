"""Overlapping the stages of a build: a producer thread ahead of the network, a consumer
thread behind it, bounded queues between them.

Reading a JPEG, decoding and resampling it (OpenCV), the network (torch or ONNX Runtime)
and fusing and recording (numpy, OpenCV, Rerun) all release the GIL for most of their
time, so plain threads overlap them. Queues are bounded, so memory stays a few frames
deep whatever the log's length. An exception in a worker thread is raised in the caller's
thread, at the next item (reading) or at `close` (writing), and a caller that stops early
stops the workers. `ordered_map` runs one stage on several threads at once (the network,
one frame per core), its results in the input's order.

No worker thread outlives the interpreter's exit. A daemon thread still inside C++
(OpenCV, torch, ONNX Runtime) when Python finalises is ended by `pthread_exit`, and that
aborts the whole process ("terminate called without an active exception"). So a build
stopped by SIGTERM, its outputs cleaned up, would still die of SIGABRT. Every thread
started here is told to stop and is joined at exit (`_stop_threads_at_exit`), however the
caller left it: a stream never closed, or a signal that landed while the thread started.
"""

from __future__ import annotations

import atexit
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
_EXIT_JOIN_S = 10.0     # at exit, how long to wait for a thread's item in hand

# The threads started here that have not ended yet, each with the call that stops it.
_running: dict[threading.Thread, Callable[[], None]] = {}
_running_lock = threading.Lock()


def _thread(target: Callable[[], None], name: str, stop: Callable[[], None]) -> threading.Thread:
    """A daemon thread running `target`, known to `_stop_threads_at_exit` (with `stop`,
    which makes `target` return soon) from before it starts until `target` returns."""
    def run() -> None:
        try:
            target()
        finally:
            with _running_lock:
                _running.pop(thread, None)

    thread = threading.Thread(target=run, name=name, daemon=True)
    with _running_lock:
        _running[thread] = stop
    return thread


@atexit.register
def _stop_threads_at_exit() -> None:
    """Stop and join every thread still running, while the interpreter is whole: atexit
    runs before Python finalises and starts ending daemon threads."""
    with _running_lock:
        running = list(_running.items())
    for _, stop in running:
        stop()
    for thread, _ in running:
        if thread.is_alive():
            thread.join(_EXIT_JOIN_S)


def _join_if_started(thread: threading.Thread) -> None:
    # A thread whose `start` was interrupted may not count as started yet; it then sees
    # its stop request as soon as it runs.
    if thread.is_alive():
        thread.join()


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
            iterator = iter(items)
            while not stop.is_set():         # a stopped reader reads nothing more
                try:
                    item = next(iterator)
                except StopIteration:
                    put(_DONE)
                    return
                if not put(item):
                    return
        except BaseException as err:  # handed to the consumer, raised there
            put(_Failure(err))

    thread = _thread(produce, name, stop.set)
    try:
        thread.start()
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.error
            yield item
    finally:
        stop.set()
        _join_if_started(thread)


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


def batched_groups(items: Iterable[T], size: int, key: Callable[[T], object]) -> Iterator[list[T]]:
    """`items` in lists of whole groups (runs of consecutive items with the same `key`),
    each list closed at the first group boundary once it holds at least `size` items."""
    batch: list[T] = []
    last = None
    for item in items:
        k = key(item)
        if batch and k != last and len(batch) >= size:
            yield batch
            batch = []
        batch.append(item)
        last = k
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
        self._thread = _thread(self._run, name, self._stop)
        try:
            self._thread.start()
        except BaseException:   # e.g. a signal while `start` waited: no caller can abort us
            self.abort()
            raise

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
        self._stop()
        _join_if_started(self._thread)

    def _stop(self) -> None:
        """Drop what waits and ask the thread to end after the item in hand."""
        self._error = self._error or _Aborted()
        try:
            while True:
                self._queue.get_nowait()
        except queue.Empty:
            pass
        self._queue.put(_DONE)

    def _raise(self) -> None:
        error = self._error
        if isinstance(error, _Aborted) or error is None:
            raise RuntimeError("the worker was aborted")
        raise error


class _Aborted(Exception):
    pass


__all__ = ["Worker", "prefetch"]
