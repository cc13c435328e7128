"""`build city`: the maps of many logs, grouped by city, built in parallel and merged on disk.

The plan is the same whatever runs it:

1. Find the logs (log folders or folders of logs) and group them by city; `DIR/<city>/` is
   one output per city.
2. Build each log's map state into `DIR/<city>/logs/<log_id>/` (`build_sequence`, one task a
   log). Such a folder is complete when it is a published hdmap output built with the same
   options: a rerun skips it, so a killed run resumes where it stopped. A failing log is
   tried once more, then reported in the city's summary, and the city is mapped from the
   others.
3. Merge the states into a tile store on disk (`hdmap.mapping.store`), one task per block of
   tiles; each tile folds its logs in a fixed order, so the map is the same bit for bit
   whatever the engine, the worker count or the order in which tasks finish, and the same as
   `hdmap merge` of the per-log states given in log-id order.
4. Export from the store by windows (`hdmap.export.windowed`); the lane graph is built over
   the city-wide vector elements and observed region, directions from every log's drive.

Engines: "local" runs the tasks one after the other in this process; "ray" runs them as Ray
tasks (`ray.init(address=...)`: a local instance, or an existing cluster), at most `workers`
at a time (default: the CPUs Ray has). On a cluster of several machines DIR must be on a file
system they all see.

Threads: each task runs the network on one thread (`--threads` to change it), and holds as
many Ray CPUs, so workers never oversubscribe the cores. One, not cores / workers: a city has
many logs, so parallelism across logs costs nothing; and ONNX Runtime's results change in
the last bit with its thread count, so a fixed count is what keeps the map the same bit for
bit whatever the engine and the number of workers (measured: 2 of 8 drives differed by
5e-7 in their log-odds between 1 and 2 threads).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hdmap.build import BuildOptions, build_sequence, georef_dict, georef_from_dict, georeference_for
from hdmap.config import to_dict
from hdmap.data import expand_logs, open_sequence
from hdmap.data.records import LaneSegment, VectorMap
from hdmap.errors import ConfigError, FormatError, HdmapError
from hdmap.export import windowed, with_implied
from hdmap.export.lanelet2 import write_lanelet2
from hdmap.export.pmtiles_archive import ARCHIVE, write_pmtiles
from hdmap.export.rerun import LiveHost, record_city
from hdmap.export.vector import lane_features, write_vectors_geojson
from hdmap.export.web import write_web_page
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.trajectory import Trajectory
from hdmap.mapping.store import StateIndex, TileStore, check_mergeable, merge_block, plan_blocks
from hdmap.outputs import OUTPUT_FORMAT, SUMMARY, OutputFolder, is_hdmap_output, write_json
from hdmap.threads import available_cores, configure_threads
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.lanegraph import LaneGraph
from hdmap.vectorize.lines import LINE_SETTINGS_KEY, LaneReading, lane_reading

log = logging.getLogger(__name__)

ENGINES = ("local", "ray")
LOGS_DIR = "logs"
STATE_DIR = "map_state"
LOG_FORMATS = ("png",)  # a log's own folder: its state, and a picture to look at
# The options a finished log's state must have been built with to be reused.
STATE_OPTIONS = ("cameras", "every", "bev_source", "classes", "origin", "fusion")
RAY_OBJECT_STORE_BYTES = 256 * 2**20  # the tasks pass paths, not arrays: a small store suffices
# Ray starts its workers at nice 15, and they do all of a build's work: beside two busy
# processes on 2 cores each got about 4 % of a core, and a build with 2 workers took 66 s
# against 4.8 s at nice 0 (benchmarks/city_speed.py --busy 2; idle, the same 2 s). A local
# instance's workers share the cores as any process does.
RAY_LOCAL_SYSTEM_CONFIG = {"worker_niceness": 0}
RAY_NO_FAILURE_HANDLER = "RAY_DISABLE_FAILURE_SIGNAL_HANDLER"   # read by ray._raylet when a core worker starts


@dataclass(frozen=True)
class CityOptions:
    """Attributes:
        build: options of each log's build (`formats` are the city's exports).
        engine: "local" or "ray".
        address: Ray cluster address (None: start a local instance).
        workers: tasks at a time (None: the cores, or the cluster's CPUs).
        city: build only this city; logs of others are left out and listed.
        retries: extra attempts for a failing log.
    """

    build: BuildOptions = BuildOptions()
    engine: str = "local"
    address: str | None = None
    workers: int | None = None
    city: str | None = None
    retries: int = 1

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ConfigError(f"--engine {self.engine!r}: expected one of {ENGINES}")
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise ConfigError(f"--workers {self.workers}: expected a whole number >= 1")
        if self.address is not None and self.engine != "ray":
            raise ConfigError("--address needs --engine ray")


@dataclass(frozen=True)
class LogEntry:
    """A log to map: its folder, id and city."""

    path: Path
    log_id: str
    city: str


def find_logs(paths: list[Path]) -> tuple[list[LogEntry], list[dict[str, str]]]:
    """The logs under `paths` (logs or folders of logs) with their cities (from the logs'
    poses, calibration and map: whichever cameras a build maps).

    Returns:
        (entries sorted by city and log id, logs that could not be opened with the error).
    """
    entries, unreadable = [], []
    for path in expand_logs(list(paths)):
        try:
            seq = open_sequence(path, require_images=False)
        except HdmapError as err:
            unreadable.append({"path": str(path), "error": str(err)})
            continue
        entries.append(LogEntry(Path(path).absolute(), seq.log_id, seq.city))
    return sorted(entries, key=lambda e: (e.city, e.log_id)), unreadable


def group_by_city(entries: list[LogEntry], city: str | None = None) -> tuple[dict[str, list[LogEntry]], list[dict]]:
    """Logs by city (only `city` when given) and the logs left out.

    Raises:
        FormatError: two logs of one city share an id (their states would collide).
    """
    groups: dict[str, list[LogEntry]] = {}
    left_out = []
    for e in entries:
        if city is not None and e.city != city:
            left_out.append({"path": str(e.path), "log_id": e.log_id, "city": e.city,
                             "reason": f"of city {e.city}; this run maps only --city {city}"})
            continue
        same = [o for o in groups.get(e.city, []) if o.log_id == e.log_id]
        if same:
            raise FormatError(f"{e.path}: log id {e.log_id} is also {same[0].path}'s; a city holds each log once")
        groups.setdefault(e.city, []).append(e)
    return groups, left_out


# -- tasks (module functions: Ray pickles them by reference) -------------------------------
def build_log_task(log_dir: str, out: str, options: BuildOptions) -> dict[str, Any]:
    """Build one log's state into `out`. A failing log returns its error instead of raising:
    it is reported, and the others carry on."""
    started = time.perf_counter()
    configure_threads(options.threads)
    try:
        summary = build_sequence(Path(log_dir), Path(out), options, progress=False)
    except Exception as err:  # noqa: BLE001 - any failure of one log is that log's, reported
        return {"ok": False, "error": f"{type(err).__name__}: {err}", "seconds": time.perf_counter() - started}
    return {"ok": True, "frames": summary["frames"]["used"], "seconds": time.perf_counter() - started,
            "pid": os.getpid()}


def merge_task(states: list[StateIndex], block: list[tuple[int, int]], store_folder: str) -> list[tuple[int, int]]:
    """Merge one block of tiles into the store (see `hdmap.mapping.store.merge_block`)."""
    store = TileStore(Path(store_folder), states[0].layout)
    return merge_block(states, block, store)


def _warm_task() -> int:
    import hdmap.build  # noqa: F401 - loads torch and the readers once per worker

    return os.getpid()


# -- engines -------------------------------------------------------------------------------
class LocalEngine:
    """Runs tasks one after the other in this process."""

    name = "local"

    def __init__(self, workers: int | None = None, threads: int = 1):
        self.workers = 1
        self.cpus = threads
        self.startup_s = 0.0

    def run(self, fn: Callable[..., Any], jobs: list[tuple]) -> Iterator[tuple[int, Any]]:
        """Yield (job index, result) as jobs finish."""
        for i, args in enumerate(jobs):
            yield i, fn(*args)

    def close(self) -> None:
        pass


class RayEngine:
    """Runs tasks on Ray, at most `workers` at a time, each holding `threads` CPUs.

    Args:
        address: an existing cluster's address; None starts a local instance (or uses the
            one this process already started).
        workers: tasks at a time (None: the CPUs Ray has / threads).
        threads: network threads (and Ray CPUs) of a task.
    """

    name = "ray"

    def __init__(self, address: str | None, workers: int | None, threads: int = 1):
        import ray

        t0 = time.perf_counter()
        self._started = not ray.is_initialized()
        try:
            if self._started:
                start_ray(address)
            total = max(1, int(ray.cluster_resources().get("CPU", 1)))
            self.cpus = min(threads, total)
            self.workers = workers or max(1, total // self.cpus)
            # Start the workers and load hdmap in them: start-up, not build time.
            warm = ray.remote(num_cpus=self.cpus)(_warm_task)
            ray.get([warm.remote() for _ in range(self.workers)])
        except BaseException:     # a SIGTERM held while Ray started lands here too
            self.close()
            raise
        self.startup_s = time.perf_counter() - t0

    def run(self, fn: Callable[..., Any], jobs: list[tuple]) -> Iterator[tuple[int, Any]]:
        """Yield (job index, result) as jobs finish; a task that dies (its worker killed)
        raises HdmapError. Interrupted (Ctrl-C), it cancels the tasks in flight."""
        import ray

        remote = ray.remote(num_cpus=self.cpus, max_retries=0)(fn)
        queue = list(enumerate(jobs))
        pending: dict[Any, int] = {}
        try:
            while queue or pending:
                while queue and len(pending) < self.workers:
                    i, args = queue.pop(0)
                    pending[remote.remote(*args)] = i
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayError as err:
                        raise HdmapError(f"a Ray task of {fn.__name__} failed: {err}") from err
                    yield i, result
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    def close(self) -> None:
        import ray

        if self._started:
            ray.shutdown()


def start_ray(address: str | None = None) -> None:
    """Start Ray as hdmap uses it: a local instance on the cores this process may use, with
    a small object store and its workers at nice 0 (`RAY_LOCAL_SYSTEM_CONFIG`), or, with
    `address`, connect to that cluster (its workers' niceness is the cluster's own: start it
    with `RAY_worker_niceness=0 ray start ...` to have the same). A SIGTERM while Ray
    starts is held and delivered after (`_sigterm_held`)."""
    import ray

    local = {} if address else {"num_cpus": available_cores(), "object_store_memory": RAY_OBJECT_STORE_BYTES,
                                "_system_config": RAY_LOCAL_SYSTEM_CONFIG}
    with _sigterm_held():
        ray.init(address=address, include_dashboard=False, configure_logging=False, **local)


@contextmanager
def _sigterm_held() -> Iterator[None]:
    """Hold SIGTERM for the block (`ray.init`), then give it to the handler from before.

    `ray.init` installs SIGTERM handlers of its own: in Python `sys.exit(15)` (and, for the
    local instance it starts, one that kills it), and in C++ a failure handler that dumps a
    stack and aborts. A SIGTERM while Ray started (by `timeout`, CI, systemd) ended in exit
    15 or 134 with a stack dump, or left Ray's processes running, instead of exiting 143
    with hdmap's clean-up. So for the block SIGTERM only sets a flag: Ray's Python
    handlers are not installed, nor its C++ one in this process (`RAY_NO_FAILURE_HANDLER`
    set to 1; the local instance's processes inherit the setting, so a crashing worker is
    reported by Ray without its C++ stack). After the block the handler from before is
    back and a held SIGTERM is sent again.
    """
    if threading.current_thread() is not threading.main_thread():   # only there can it be set
        yield
        return
    import ray._private.utils as ray_utils

    held: list[int] = []
    before = signal.signal(signal.SIGTERM, lambda signum, frame: held.append(signum))
    set_handler, ray_utils.set_sigterm_handler = ray_utils.set_sigterm_handler, lambda handler: None
    env_before = os.environ.get(RAY_NO_FAILURE_HANDLER)
    os.environ[RAY_NO_FAILURE_HANDLER] = "1"
    try:
        yield
    finally:
        if env_before is None:
            os.environ.pop(RAY_NO_FAILURE_HANDLER, None)
        else:
            os.environ[RAY_NO_FAILURE_HANDLER] = env_before
        ray_utils.set_sigterm_handler = set_handler
        signal.signal(signal.SIGTERM, before if before is not None else signal.SIG_DFL)
        if held:
            os.kill(os.getpid(), signal.SIGTERM)


def make_engine(options: CityOptions) -> LocalEngine | RayEngine:
    threads = options.build.threads or 1
    if options.engine == "ray":
        return RayEngine(options.address, options.workers, threads)
    return LocalEngine(options.workers, threads)


# -- the city's output folder ------------------------------------------------------------
class CityFolder(OutputFolder):
    """`DIR/<city>/`: an `OutputFolder` whose `logs/` lives on across runs.

    Each log's state is its own output inside `logs/`, published when its build ends, so
    it survives a killed run. The merged map is staged and published as any output, with
    `logs/` carried through the renames (`OutputFolder(keep=...)`).
    """

    def prepare(self) -> Path:
        """After `open`: make the folder hdmap's (a placeholder summary until the first
        publish) and return its `logs/`."""
        if not self.out.is_dir() or not any(self.out.iterdir()):
            self.out.mkdir(parents=True, exist_ok=True)
            write_json(self.out / SUMMARY, {"output_format": OUTPUT_FORMAT, "output_kind": "city",
                                            "status": "building: the city map is not merged yet"})
        logs = self.out / LOGS_DIR
        logs.mkdir(exist_ok=True)
        return logs


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def state_is_complete(folder: Path, options: BuildOptions) -> bool:
    """Whether `folder` holds a finished build of a log with these options (reusable)."""
    if not is_hdmap_output(folder) or not (folder / STATE_DIR / "map.json").is_file():
        return False
    try:
        summary = json.loads((folder / SUMMARY).read_text())
    except (OSError, ValueError):
        return False
    config = summary.get("config") or {}
    wanted = _jsonable({k: v for k, v in to_dict(options).items() if k in STATE_OPTIONS})
    if any(config.get(k) != v for k, v in wanted.items()):
        return False
    return options.weights is None or str(options.weights) == config.get("weights")


# -- the build ---------------------------------------------------------------------------
def build_city(paths: list[Path], out: Path, options: CityOptions, progress: bool = True) -> dict[str, Any]:
    """Map the logs under `paths` into `out/<city>/`, one city map per city.

    Args:
        paths: log folders or folders of logs.
        out: the output folder (one subfolder per city).
        options: engine and build options.
        progress: show progress bars.

    Every input log is accounted for in each city's summary: its own logs under "per_log"
    (built, reused or failed, with the error), the logs of other cities under "left_out"
    (with the reason), and the logs that could not be opened (whose city is unknown) under
    "unreadable" (with the error); "inputs" counts them. A city none of whose logs could be
    mapped is reported (its summary says so, its earlier map, if any, is kept) and the
    other cities are mapped.

    Returns:
        {"out", "cities": {city: its summary (also in out/<city>/summary.json)},
        "left_out", "unreadable", "all_mapped": whether every input log was mapped or
        left out by `options.city` (none failed, none unreadable)}.

    Raises:
        MissingFileError: a path is neither a log nor a folder of logs.
        FormatError: no log to map, no log of any city could be mapped, or logs that cannot merge.
    """
    entries, unreadable = find_logs(paths)
    groups, left_out = group_by_city(entries, options.city)
    if not groups:
        which = f"of city {options.city} " if options.city else ""
        raise FormatError(f"{', '.join(map(str, paths))}: no log {which}to map"
                          + (f" ({len(unreadable)} unreadable: {unreadable[0]['error']})" if unreadable else ""))
    # A live viewer or server starts once, here; every log's build (and each city map) connects to it.
    live = LiveHost(options.build.live) if options.build.live is not None else None
    if live is not None:
        options = replace(options, build=replace(options.build, live=live.connect))
    engine = make_engine(options)
    try:
        cities = {city: _build_one_city(city, logs, Path(out) / city, options, engine, progress, left_out, unreadable)
                  for city, logs in sorted(groups.items())}
    finally:
        engine.close()
        if live is not None:
            live.close()
    if all(s.get("status") == "failed" for s in cities.values()):
        first = next(iter(cities.values()))
        raise FormatError(f"{out}: no log could be mapped ({sum(s['logs']['failed'] for s in cities.values())} "
                          f"failed; first: {first['failed'][0]['log_id']}: {first['failed'][0]['error']})")
    all_mapped = not unreadable and all(s["logs"]["failed"] == 0 for s in cities.values())
    return {"out": str(out), "cities": cities, "left_out": left_out, "unreadable": unreadable,
            "all_mapped": all_mapped}


def _inputs(logs: dict[str, int], left_out: list[dict], unreadable: list[dict]) -> dict[str, Any]:
    """The count of every input log, by what became of it (a city's summary's "inputs")."""
    mapped = logs["built"] + logs["reused"]
    return {"logs": logs["total"] + len(left_out) + len(unreadable), "mapped": mapped, "failed": logs["failed"],
            "left_out": len(left_out), "unreadable": len(unreadable),
            "all_mapped": logs["failed"] == 0 and not unreadable}


def _failed_city(city: str, out: Path, logs: list[LogEntry], per_log: dict[str, dict], left_out: list[dict],
                 unreadable: list[dict]) -> dict[str, Any]:
    """The summary of a city none of whose logs could be mapped: written as the city's
    summary.json unless an earlier run published a map there (kept as it was)."""
    counts = {"total": len(logs), "built": 0, "reused": 0, "failed": len(logs)}
    summary = {"city": city, "status": "failed", "error": f"no log of city {city} could be mapped",
               "logs": counts, "inputs": _inputs(counts, left_out, unreadable),
               "per_log": [per_log[e.log_id] for e in logs],
               "failed": [{"log_id": p["log_id"], "path": p["path"], "error": p["error"], "attempts": p["attempts"]}
                          for p in per_log.values()],
               "left_out": left_out, "unreadable": unreadable}
    try:
        published = "map" in json.loads((out / SUMMARY).read_text())
    except (OSError, ValueError):
        published = False
    if not published:
        write_json(out / SUMMARY, {"output_format": OUTPUT_FORMAT, "output_kind": "city", **summary})
    log.warning("%s: no log of city %s could be mapped (%d failed)", out, city, len(logs))
    return summary


def _build_one_city(city: str, logs: list[LogEntry], out: Path, options: CityOptions, engine,
                    progress: bool, left_out: list[dict], unreadable: list[dict]) -> dict[str, Any]:
    started = time.perf_counter()
    output = CityFolder(out, [e.path for e in logs], "city", keep=(LOGS_DIR,))
    output.open()
    try:
        logs_dir = output.prepare()
        per_log = {e.log_id: {"log_id": e.log_id, "path": str(e.path)} for e in logs}
        build_options = replace(options.build, formats=LOG_FORMATS, threads=engine.cpus)
        todo = []
        for e in logs:
            OutputFolder(logs_dir / e.log_id).tidy()    # what a run killed after publishing it left
            if state_is_complete(logs_dir / e.log_id, build_options):
                per_log[e.log_id]["status"] = "reused"
            else:
                todo.append(e)
        t0 = time.perf_counter()
        _build_logs(todo, logs_dir, build_options, options.retries, engine, per_log, progress, city)
        build_s = time.perf_counter() - t0
        built_frames = sum(p.get("frames", 0) for p in per_log.values() if p.get("status") == "built")
        done = [e for e in logs if per_log[e.log_id]["status"] in ("built", "reused")]
        if not done:
            return _failed_city(city, out, logs, per_log, left_out, unreadable)
        t0 = time.perf_counter()
        states = [StateIndex.read(logs_dir / e.log_id) for e in done]
        check_mergeable(states)
        store = TileStore.create(output.staging / STATE_DIR, states[0].layout)
        keys = _merge(states, store, engine, progress, city)
        georef = georeference_for(city, options.build.origin) if options.build.origin else _common_georef(states)
        reading = _lane_reading(states[0].folder)
        store.finish([s.logs[0] for s in states], keys,
                     {"georeference": georef_dict(georef), "fusion": to_dict(options.build.fusion),
                      LINE_SETTINGS_KEY: to_dict(reading)})
        merge_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        exported = _export(store, output.staging, options, georef, [e for e in logs if e in done], progress, reading)
        export_s = time.perf_counter() - t0
        for state in states:
            _add_log_figures(per_log[state.logs[0]], state.folder.parent)
        counts = {"total": len(logs), "built": sum(p["status"] == "built" for p in per_log.values()),
                  "reused": sum(p["status"] == "reused" for p in per_log.values()),
                  "failed": sum(p["status"] == "failed" for p in per_log.values())}
        summary = {
            "city": city, "status": "mapped", "engine": engine.name, "workers": engine.workers,
            "threads_per_worker": engine.cpus, "startup_s": engine.startup_s,
            "logs": counts, "inputs": _inputs(counts, left_out, unreadable),
            "per_log": [per_log[e.log_id] for e in logs],
            "failed": [{"log_id": p["log_id"], "path": p["path"], "error": p["error"], "attempts": p["attempts"]}
                       for p in per_log.values() if p["status"] == "failed"],
            "left_out": left_out, "unreadable": unreadable,
            **exported["summary"],
            "frames": {"used": sum(p.get("frames") or 0 for p in per_log.values()), "built": built_frames},
            "frames_per_s": built_frames / build_s if build_s > 0 and built_frames else None,
            "timings_s": {"build": build_s, "merge": merge_s, "export": export_s,
                          "total": time.perf_counter() - started},
            "outputs": {**exported["written"], "map_state": STATE_DIR, "logs": LOGS_DIR, "summary": SUMMARY},
            "georeference": georef_dict(georef),
            "config": {"out": str(out), "engine": options.engine, "address": options.address,
                       "workers": options.workers, **_jsonable(to_dict(options.build))},
        }
        output.publish(summary)
        return summary
    finally:
        output.close()


def _build_logs(todo: list[LogEntry], logs_dir: Path, build_options: BuildOptions, retries: int, engine,
                per_log: dict[str, dict], progress: bool, city: str) -> None:
    """Build `todo`'s states; each failure is retried `retries` times, then recorded."""
    reused = len(per_log) - len(todo)
    bar = tqdm(total=len(per_log), initial=reused, desc=f"city {city}", unit="log", disable=not progress)
    started, frames, failed = time.perf_counter(), 0, 0
    attempts = dict.fromkeys((e.log_id for e in todo), 0)
    try:
        round_ = todo
        for _ in range(retries + 1):
            if not round_:
                break
            jobs = [(str(e.path), str(logs_dir / e.log_id), build_options) for e in round_]
            again = []
            for i, result in engine.run(build_log_task, jobs):
                e = round_[i]
                attempts[e.log_id] += 1
                entry = per_log[e.log_id]
                entry.update(attempts=attempts[e.log_id], seconds=result["seconds"])
                if result["ok"]:
                    entry.update(status="built", frames=result["frames"])
                    entry.pop("error", None)
                    frames += result["frames"]
                    bar.update()
                else:
                    entry.update(status="failed", error=result["error"])
                    again.append(e)
                    log.warning("%s: %s (attempt %d)", e.path, result["error"], attempts[e.log_id])
                elapsed = time.perf_counter() - started
                bar.set_postfix_str(f"{frames / max(elapsed, 1e-9):.1f} frames/s"
                                    + (f", {len(again) + failed} failing" if again or failed else ""))
            round_ = again
        failed = len(round_)
        bar.update(failed)
    finally:
        bar.close()


def _merge(states: list[StateIndex], store: TileStore, engine, progress: bool, city: str) -> list[tuple[int, int]]:
    """Merge the states into the store, one task per block of tiles."""
    keys = set().union(*(s.keys for s in states))
    blocks = plan_blocks(keys, store.layout)
    jobs = []
    for block in blocks:
        wanted = set(block)
        jobs.append(([s for s in states if s.keys & wanted], block, str(store.folder)))
    written: list[tuple[int, int]] = []
    for _, result in tqdm(engine.run(merge_task, jobs), total=len(jobs), desc=f"merging {city}", unit="block",
                          disable=not progress, leave=False):
        written.extend(tuple(k) for k in result)
    return sorted(written)


def _common_georef(states: list[StateIndex]):
    first = states[0].extra.get("georeference")
    for s in states[1:]:
        if s.extra.get("georeference") != first:
            raise FormatError(f"{s.folder}: georeference differs from {states[0].folder}'s; pass --origin "
                              "to choose one")
    return georef_from_dict(first)


def _add_log_figures(entry: dict[str, Any], folder: Path) -> None:
    """The log's own map figures (from its summary), for comparison with the city's."""
    summary = json.loads((folder / SUMMARY).read_text())
    entry["frames"] = summary.get("frames", {}).get("used", entry.get("frames"))
    entry["observed_area_m2"] = summary.get("map", {}).get("observed_area_m2")
    if "accuracy" in summary:
        entry["drivable_iou"] = summary["accuracy"]["drivable_iou"]


def _lane_reading(state_folder: Path) -> LaneReading:
    """The lane-line settings a log's build read its weights' paint with (all logs of a
    city are built with the same weights)."""
    meta = state_folder / "map.json"
    return lane_reading(json.loads(meta.read_text()).get(LINE_SETTINGS_KEY), str(meta))


def _export(store: TileStore, folder: Path, options: CityOptions, georef, logs: list[LogEntry],
            progress: bool, reading: LaneReading | None = None) -> dict[str, Any]:
    """The city's exports from the store, by windows (lane lines read with `reading`); its
    map figures and accuracy."""
    formats = with_implied(options.build.formats)
    raster = windowed.StoreRaster(store, options.build.fusion, progress=progress)
    written: dict[str, Any] = {}
    if "geotiff" in formats:
        windowed.write_geotiff_windowed(raster, folder / "map.tif", georef, progress)
        written["geotiff"] = {"file": "map.tif", "crs": f"EPSG:{georef.epsg}" if georef else None}
    if "png" in formats or "rrd" in formats:
        rgba, ids, factor = windowed.overview(raster)
        if "png" in formats:
            windowed.write_picture_png(rgba, raster.classes, raster.resolution_m * factor, folder / "map.png")
            written["png"] = "map.png"
    if "tiles" in formats:
        index = windowed.write_tiles_windowed(raster, folder / "tiles", georef, progress)
        written["tiles"] = {"folder": "tiles", "scheme": index["scheme"], "tiles": index["tiles"],
                            "zoom": [index["zoom_min"], index["zoom_max"]]}
    if "geojson" in formats:
        if georef is None:
            log.warning("geojson skipped: the city has no georeference (pass --origin LAT,LON)")
            written["geojson"] = {"skipped": "no georeference; pass --origin LAT,LON"}
        else:
            written["geojson"] = {"file": "map.geojson",
                                  "features": windowed.write_geojson_windowed(raster, folder / "map.geojson", georef)}
    # Vectorised once, for the vector files and the web page (which draws them in city
    # metres where the city has no georeference).
    vectors = (windowed.vectorize_windowed(raster, settings=reading)
               if "web" in formats or ({"vectors", "osm"} & set(formats) and georef is not None) else None)
    seen = _logs_seen(logs)
    # One graph over the whole city's elements, as `hdmap merge` makes it: lanes run on
    # across the logs' seams; each log's drive gives directions where it drove.
    t_graph = time.perf_counter()
    graph = (windowed.lane_graph_windowed(raster, vectors, [t.translations_m for t in seen.trajectories.values()])
             if georef is not None and {"vectors", "osm"} & set(formats) else None)
    graph_s = time.perf_counter() - t_graph
    written.update(_write_vectors(folder, formats, georef, vectors, graph))
    if "tiles" in formats:
        r = raster.resolution_m
        bounds = (raster.left_m, raster.top_m - raster.shape[0] * r, raster.left_m + raster.shape[1] * r, raster.top_m)
        if "pmtiles" in formats:
            written["pmtiles"] = write_pmtiles(folder / "tiles", folder / ARCHIVE, index, bounds, georef,
                                               store.layout.city)
        if "web" in formats:
            written["web"] = write_web_page(folder, index, bounds, georef, vectors, seen.paths, store.layout.city,
                                            ARCHIVE if "pmtiles" in formats else None,
                                            lane_features(graph, georef) if graph is not None else None)
    if "rrd" in formats:
        r = raster.resolution_m
        extent = (raster.left_m, raster.top_m, raster.left_m + raster.shape[1] * r, raster.top_m - raster.shape[0] * r)
        record_city(folder / "map.rrd", raster.classes, georef, store.layout.city, ids, rgba, extent, seen.paths,
                    options.build.live)
        written["rrd"] = "map.rrd"
    cell = raster.cell_m2
    summary: dict[str, Any] = {"map": {
        "observed_area_m2": raster.observed_cells * cell,
        "class_area_m2": {c: n * cell for c, n in raster.class_cells.items()},
        "tiles": len(store.keys), "tile_m": store.layout.tile_m, "resolution_m": raster.resolution_m,
        "state_bytes": len(store.keys) * store.layout.tile_bytes, "state_disk_bytes": store.nbytes,
        "raster_px": list(raster.shape)}}
    if seen.areas and "drivable" in raster.classes:
        summary["accuracy"] = {**windowed.drivable_accuracy_windowed(raster, seen.areas),
                               "against": "the union of the logs' drivable areas"}
    if graph is not None:
        osm = folder / "map.osm" if "file" in written.get("osm", {}) else None
        summary["lane_graph"] = {**_lane_graph_summary(raster, graph, seen, osm, georef), "seconds": graph_s}
    return {"written": written, "summary": summary}


def _lane_graph_summary(raster: windowed.StoreRaster, graph: LaneGraph, seen: _LogsSeen, osm: Path | None,
                        georef: GeoReference) -> dict[str, Any]:
    """A sequence's `lane_graph` summary (`lane_graph_summary`) for the city: its score
    against the lanes of all its logs' maps on the city's observed area, and, in place of
    the one drive's `route`, `routes`: each log's route in the written `osm`, by log id."""
    from hdmap.vectorize.evaluate import ROUTE_REACH_M, lane_graph_summary

    lanes = VectorMap([], seen.lane_segments) if seen.lane_segments else None
    out = lane_graph_summary(raster, graph, lanes)
    if osm is not None:
        from hdmap.export import lanelet2_check

        llmap, _ = lanelet2_check.load(osm, georef)
        rules = lanelet2_check.vehicle_rules()
        routing = lanelet2_check.routing_graph(llmap, rules)
        out["routes"] = {log_id: lanelet2_check.drive_route(llmap, routing, rules, trajectory, ROUTE_REACH_M)
                         for log_id, trajectory in seen.trajectories.items()}
        out["route_reach_m"] = ROUTE_REACH_M
    return out


def _write_vectors(folder: Path, formats: tuple[str, ...], georef: GeoReference | None,
                   vectors: MapVectors | None, graph: LaneGraph | None = None) -> dict[str, Any]:
    """vectors.geojson and map.osm of the HD-map elements (`vectors`, vectorised by windows
    where either is wanted) and their lane `graph`; both are in WGS84, so a city without a
    georeference skips them."""
    wanted = {fmt: name for fmt, name in (("vectors", "vectors.geojson"), ("osm", "map.osm")) if fmt in formats}
    if not wanted:
        return {}
    if georef is None:
        for fmt in wanted:
            log.warning("%s skipped: the city has no georeference (pass --origin LAT,LON)", fmt)
        return {fmt: {"skipped": "no georeference; pass --origin LAT,LON"} for fmt in wanted}
    written: dict[str, Any] = {}
    if "vectors" in wanted:
        written["vectors"] = {"file": wanted["vectors"],
                              "features": write_vectors_geojson(vectors, folder / wanted["vectors"], georef, graph)}
    if "osm" in wanted:
        written["osm"] = {"file": wanted["osm"], **write_lanelet2(vectors, folder / wanted["osm"], georef, graph)}
    return written


@dataclass(frozen=True)
class _LogsSeen:
    """What the city's logs hold beside their images, in log-id order.

    Attributes:
        areas: the drivable areas of the logs' maps, each distinct area once (logs of one
            city share them).
        lane_segments: the lane segments of the logs' maps, each id once.
        paths: each log's (N, 3) ego positions thinned to about one a metre (pictures).
        trajectories: each log's poses (lane directions, routes).
    """

    areas: list[np.ndarray]
    lane_segments: list[LaneSegment]
    paths: dict[str, np.ndarray]
    trajectories: dict[str, Trajectory]


def _logs_seen(logs: list[LogEntry]) -> _LogsSeen:
    """`_LogsSeen` of `logs`, read from their poses and maps (not their images)."""
    areas: dict[bytes, np.ndarray] = {}
    lanes: dict[int, LaneSegment] = {}
    paths: dict[str, np.ndarray] = {}
    trajectories: dict[str, Trajectory] = {}
    for e in logs:
        seq = open_sequence(e.path, require_images=False)
        trajectories[e.log_id] = seq.trajectory
        xyz = seq.trajectory.translations_m
        step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1).mean() if len(xyz) > 1 else 1.0
        paths[e.log_id] = xyz[::max(1, int(1.0 / max(step, 1e-6)))]
        vector_map = seq.vector_map
        for area in (vector_map.drivable_areas if vector_map is not None else []):
            areas.setdefault(np.round(area[:, :2], 3).tobytes(), area)
        for segment in (vector_map.lane_segments if vector_map is not None else []):
            lanes.setdefault(segment.id, segment)
    return _LogsSeen(list(areas.values()), list(lanes.values()), paths, trajectories)


__all__ = ["ENGINES", "CityOptions", "LocalEngine", "LogEntry", "RayEngine", "build_city", "find_logs",
           "group_by_city", "state_is_complete"]
