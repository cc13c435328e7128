"""The picture of the live Rerun viewer in docs/ (docs/viewing.md): what a viewer shows
part-way through a build with `--connect`.

    xvfb-run -a -s "-screen 0 1600x900x24" python scripts/live_screenshot.py [OUT.jpg] [--log LOG] [--at 60]

A headless receiver (`rerun --port P --save FILE`) takes the build's stream and is stopped
once `--at` frames have passed: the file then holds what a live viewer had at that moment.
The Rerun viewer opens it (following the latest time, as it follows a live stream) in the X
server of xvfb-run, rendering on the CPU (Mesa's llvmpipe; Debian: `xvfb mesa-vulkan-drivers`),
and `--screenshot-to` saves it. Progress on stderr.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, nargs="?", default=ROOT / "docs" / "images" / "live-viewer.jpg")
    parser.add_argument("--log", type=Path, default=ROOT / "examples" / "sim-0042")
    parser.add_argument("--at", type=int, default=60, help="frames into the build")
    args = parser.parse_args()
    if not os.environ.get("DISPLAY"):
        raise SystemExit("no X display: run under xvfb-run (see the docstring)")
    import rerun.blueprint as rrb

    from hdmap.export.rerun import blueprint

    viewer = [shutil.which("rerun") or sys.executable, *([] if shutil.which("rerun") else ["-m", "rerun"])]
    with tempfile.TemporaryDirectory(prefix="live-shot-") as tmp:
        tmp = Path(tmp)
        port = free_port()
        receiver = subprocess.Popen([*viewer, "--bind", "127.0.0.1", "--port", str(port), "--save",
                                     str(tmp / "live.rrd")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    start_new_session=True)
        time.sleep(3)
        build = subprocess.Popen(["hdmap", "build", "sequence", str(args.log),
                                  "--formats", "png", "--out", str(tmp / "map"),
                                  "--connect", f"rerun+http://127.0.0.1:{port}/proxy"],
                                 stderr=subprocess.PIPE, text=True)
        seen = ""
        while build.poll() is None and f" {args.at}/" not in seen[-300:]:
            seen += build.stderr.read(1)            # the progress bar
        os.killpg(receiver.pid, signal.SIGINT)
        receiver.wait(30)
        print(f"stream saved at frame {args.at}", file=sys.stderr)
        build.stderr.read()
        build.wait()
        layout = blueprint(False, ("ring_front_center",))
        rrb.Blueprint(layout.root_container, rrb.TimePanel(state="collapsed", play_state="following"),
                      collapse_panels=True).save("hdmap", tmp / "following.rbl")
        subprocess.run([*viewer, "--screenshot-to", str(tmp / "shot.png"), "--window-size", "1600x900",
                        str(tmp / "live.rrd"), str(tmp / "following.rbl")], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
        shot = cv2.imread(str(tmp / "shot.png"))
    shot = cv2.resize(shot, (1600, 900), interpolation=cv2.INTER_AREA)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), shot, [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
