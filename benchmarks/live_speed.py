"""Live Rerun cost: a build's frames/s streaming with `--connect` to a headless receiver,
against the same build without, and the bytes streamed per frame.

    python benchmarks/live_speed.py [--log examples/sim-0042] [--bev-source model|groundtruth]
                                    [--every N] [--repeats 3] [--busy K]

Each round builds the log twice in this process, without streaming and then with
`LiveOptions("connect")` to a receiver started for that run (`rerun --bind 127.0.0.1
--port P --save FILE`, as the tests use it), both writing `map.rrd`. Figures: the median
over the rounds of each build's loop frames/s (`frames_per_s` of its summary; the same
stages, so the difference is what the stream costs: logging, the live map tiles, the
receiver's own share of the cores) and wall seconds, their ratio (target >= 0.85), and the
receiver's saved file over the frames (bytes streamed per frame). On a shared machine the
frames/s swing by more than the stream costs, so the CPU time is measured too: this
process's (all its threads) and the receiver's, per frame; `cpu_ratio` = CPU a frame
without / CPU a frame with the stream (the receiver's included), the speed ratio on a
machine whose cores are all busy. `--busy K`: beside K busy processes
(benchmarks/busy.py). JSON on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

TARGET = 0.85


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_receiver(path: Path) -> tuple[subprocess.Popen, int]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rerun", "--bind", "127.0.0.1", "--port", str(port),
                             "--save", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc, port
        except OSError:
            time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    raise SystemExit("the Rerun receiver did not start")


def stop_receiver(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=Path(__file__).resolve().parent.parent / "examples" / "sim-0042")
    parser.add_argument("--bev-source", default="model", choices=["model", "groundtruth"])
    parser.add_argument("--every", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--busy", type=int, default=0, help="busy processes beside the runs")
    args = parser.parse_args()

    from busy import busy_processes

    from hdmap.build import BuildOptions, build_sequence
    from hdmap.export.rerun import LiveOptions

    base = BuildOptions(bev_source=args.bev_source, every=args.every, formats=("rrd",))
    runs: dict[str, list[dict]] = {"without": [], "connect": []}
    with tempfile.TemporaryDirectory(prefix="live-speed-") as tmp, busy_processes(args.busy):
        root = Path(tmp)
        for r in range(args.repeats):
            for kind in ("without", "connect"):
                out = root / f"{kind}-{r}"
                received = root / f"received-{r}.rrd"
                receiver = None
                options = base
                if kind == "connect":
                    receiver, port = start_receiver(received)
                    options = replace(base, live=LiveOptions("connect", url=f"rerun+http://127.0.0.1:{port}/proxy"))
                children_cpu = _children_cpu_s()
                try:
                    t, cpu = time.perf_counter(), time.process_time()
                    summary = build_sequence(args.log, out, options, progress=False)
                    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
                finally:
                    if receiver is not None:
                        stop_receiver(receiver)
                frames = summary["frames"]["used"]
                run = {"frames_per_s": summary["frames_per_s"], "wall_s": wall, "frames": frames,
                       "cpu_s_per_frame": cpu / frames, "rrd_bytes": (out / "map.rrd").stat().st_size}
                if kind == "connect":
                    run["streamed_bytes_per_frame"] = received.stat().st_size / frames
                    # The receiver's CPU (a waited-for descendant): what it takes from the build's cores.
                    run["receiver_cpu_s_per_frame"] = (_children_cpu_s() - children_cpu) / frames
                runs[kind].append(run)
                print(f"round {r + 1}/{args.repeats} {kind}: {run['frames_per_s']:.2f} frames/s, {wall:.1f} s",
                      file=sys.stderr)

    def median(kind: str, key: str) -> float:
        return statistics.median(run[key] for run in runs[kind])

    ratio = median("connect", "frames_per_s") / median("without", "frames_per_s")
    cpu_with = median("connect", "cpu_s_per_frame") + median("connect", "receiver_cpu_s_per_frame")
    print(json.dumps({
        "log": str(args.log), "bev_source": args.bev_source, "every": args.every, "repeats": args.repeats,
        "busy": args.busy, "cores": len(os.sched_getaffinity(0)),
        "frames_per_s": {"without": median("without", "frames_per_s"), "connect": median("connect", "frames_per_s")},
        "wall_s": {"without": median("without", "wall_s"), "connect": median("connect", "wall_s")},
        "speed_ratio": ratio, "target": TARGET, "meets_target": ratio >= TARGET,
        "cpu_s_per_frame": {"without": median("without", "cpu_s_per_frame"),
                            "connect": median("connect", "cpu_s_per_frame"),
                            "receiver": median("connect", "receiver_cpu_s_per_frame")},
        "cpu_ratio": median("without", "cpu_s_per_frame") / cpu_with,
        "streamed_bytes_per_frame": median("connect", "streamed_bytes_per_frame"),
        "rrd_bytes": {"without": median("without", "rrd_bytes"), "connect": median("connect", "rrd_bytes")},
        "runs": runs,
    }, indent=2))


if __name__ == "__main__":
    main()
