"""Live Rerun: a build streams to a headless Rerun receiver on 127.0.0.1 (`rerun --port P
--save FILE`), which saves what it got; the tests read that file back. A receiver that
never was, or that goes away, costs one warning and no outputs, in bounded time."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from click.testing import CliRunner

from hdmap.build import BuildOptions, build_sequence
from hdmap.cli.main import cli
from hdmap.data.records import CameraFrame
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import ConfigError
from hdmap.export.raster import MapRaster
from hdmap.export.rerun import (
    LIVE_CONNECT_TIMEOUT_S,
    LIVE_FLUSH_TIMEOUT_S,
    LiveHost,
    LiveOptions,
    RerunRecorder,
    live_sink,
)
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig

CAMERA = AV2_RING_FRONT_CENTER
GRID = BevGrid()
LOGGER = "hdmap.export.rerun"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


class Receiver:
    """A headless Rerun receiver saving what it is sent (or, with `connect`, what the
    server there streams) into `path`."""

    def __init__(self, path: Path, port: int | None = None, connect: str | None = None):
        self.path, self.port = path, port or free_port()
        where = ["--connect", connect] if connect else ["--bind", "127.0.0.1", "--port", str(self.port)]
        self.proc = subprocess.Popen([sys.executable, "-m", "rerun", *where, "--save", str(path)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 30
        while not connect and time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                time.sleep(0.1)
        if not connect:
            self.stop()
            raise AssertionError("the Rerun receiver did not start")

    def stop(self) -> None:
        """Ctrl-C, as a person ends it (to its group: `python -m rerun` runs the receiver as a child)."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def entities(self) -> dict[str, int]:
        """Rows per entity of what the receiver saved (after `stop`)."""
        return rows(self.path)


@pytest.fixture
def receiver(tmp_path):
    r = Receiver(tmp_path / "received.rrd")
    yield r
    r.stop()


def rows(path: Path) -> dict[str, int]:
    """Rows per entity in the file, over all its recordings."""
    counts: dict[str, int] = {}
    with warnings.catch_warnings():     # a receiver ended by Ctrl-C writes no footer: read it whole
        warnings.filterwarnings("ignore", "RRD file has no footer")
        reader = rr.chunk.RrdReader(path)
        for store in reader.recordings():
            for chunk in reader.stream(store=store).to_chunks():
                counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def record_frames(recorder: RerunRecorder, fuser: Fuser, first: int, n: int) -> None:
    """Frames along a straight road: the map grows tile by tile."""
    p = np.zeros((2, *GRID.shape), np.float32)
    p[0] = 1.0
    visible = GRID.visibility_mask(CAMERA)
    image = np.zeros((CAMERA.height_px, CAMERA.width_px, 3), np.uint8)
    for i in range(first, first + n):
        frame = CameraFrame(i * 10**8, image, CAMERA, SE3.from_yaw(0.0, [2.0 * i, 0.0, 0.0]), i)
        fuser.add(p, visible, frame.city_SE3_cam, frame.timestamp_ns)
        recorder.frame(frame, p, visible)


def test_a_build_streams_camera_bev_map_tiles_and_trajectory_to_a_receiver(sim_log, tmp_path, receiver, caplog):
    live = LiveOptions("connect", url=url(receiver.port), refresh_frames=5, refresh_s=0.0)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        summary = build_sequence(sim_log, tmp_path / "map", BuildOptions(bev_source="groundtruth", formats=("rrd",),
                                                                         live=live), progress=False)
    receiver.stop()
    assert not [r for r in caplog.records if r.name == LOGGER]
    got = receiver.entities()
    frames = summary["frames"]["used"]
    camera = f"/world/ego_vehicle/{summary['camera']}"
    assert got["/world/ego_vehicle"] >= frames and got[f"/bev/{summary['camera']}"] == frames
    assert got[camera] >= frames                  # one image a frame, the pinhole and extrinsics once
    tiles = {e: n for e, n in got.items() if e.startswith("/world/live/map/")}
    # A refresh sends the tiles that changed, each its own entity: several tiles, each sent
    # far fewer times than there are frames.
    assert len(tiles) >= 2 and max(tiles.values()) <= frames // 5
    refreshes = got["/world/live/trajectory"]                     # the path so far, at each refresh
    assert max(tiles.values()) <= refreshes <= frames // 5 and got["/world/live"] == 1      # cleared at the end
    for entity in ("/world/map", "/map/stitched", "/world/trajectory"):  # the stitched map when the build ends
        assert entity in got, entity
    # The file holds the same recording.
    saved = rows(tmp_path / "map" / "map.rrd")
    assert saved[camera] == got[camera] and set(tiles) <= set(saved)
    assert rr.chunk.RrdReader(tmp_path / "map" / "map.rrd").blueprints()


def test_a_city_build_streams_each_log_and_the_city_map(sim_log, tmp_path, receiver):
    from hdmap.city import CityOptions, build_city

    live = LiveOptions("connect", url=url(receiver.port), refresh_frames=10, refresh_s=0.0)
    build = BuildOptions(bev_source="groundtruth", formats=("rrd",), every=2, live=live)
    report = build_city([sim_log], tmp_path / "city", CityOptions(build=build), progress=False)
    receiver.stop()
    (city,) = report["cities"]
    assert (tmp_path / "city" / city / "map.rrd").is_file()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "RRD file has no footer")
        reader = rr.chunk.RrdReader(receiver.path)
        recordings = reader.recordings()
        assert len(recordings) == 2                 # the log's build, then the city map
        streamed = [{c.entity_path for c in reader.stream(store=r).to_chunks()} for r in recordings]
    log_rec = next(e for e in streamed if "/bev/ring_front_center" in e)
    city_rec = next(e for e in streamed if any(p.startswith("/world/trajectories/") for p in e))
    assert any(p.startswith("/world/live/map/") for p in log_rec) and "/world/map" in city_rec


def test_a_receiver_that_never_was_costs_one_warning_and_no_output(sim_log, tmp_path, caplog):
    live = LiveOptions("connect", url=url(free_port()))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        summary = build_sequence(sim_log, tmp_path / "map", BuildOptions(bev_source="groundtruth",
                                                                         formats=("rrd", "png"), every=4, live=live),
                                 progress=False)
    warnings = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len(warnings) == 1 and "no Rerun viewer or receiver answers" in warnings[0]
    assert set(summary["outputs"]) >= {"rrd", "png"}
    assert rows(tmp_path / "map" / "map.rrd")["/bev/ring_front_center"] == summary["frames"]["used"]


def test_a_receiver_that_never_was_is_given_up_on_in_bounded_time(tmp_path, caplog):
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    t = time.monotonic()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        recorder = RerunRecorder(None, fuser.map.classes, None, "nobody",
                                 live=LiveOptions("connect", url=url(free_port())), fuser=fuser)
        record_frames(recorder, fuser, 0, 3)
        recorder.close(MapRaster.from_map(fuser.map, FusionConfig()))
    assert time.monotonic() - t < LIVE_CONNECT_TIMEOUT_S + 2
    assert not recorder.active and len([r for r in caplog.records if r.name == LOGGER]) == 1


def test_a_receiver_that_goes_away_costs_one_warning_and_the_file_is_whole(tmp_path, receiver, caplog):
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    live = LiveOptions("connect", url=url(receiver.port), refresh_frames=2, refresh_s=0.0)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        recorder = RerunRecorder(tmp_path / "map.rrd", fuser.map.classes, None, "gone", live=live, fuser=fuser)
        record_frames(recorder, fuser, 0, 10)
        recorder.rec.flush(timeout_sec=10)
        receiver.kill()
        record_frames(recorder, fuser, 10, 10)
        t = time.monotonic()
        recorder.close(MapRaster.from_map(fuser.map, FusionConfig()))
    assert time.monotonic() - t < LIVE_FLUSH_TIMEOUT_S + 8      # the flush's bound, and Rerun's 5 s at disconnect
    warnings = [r.getMessage() for r in caplog.records if r.name == LOGGER]
    assert len(warnings) == 1 and "broke off" in warnings[0]
    saved = rows(tmp_path / "map.rrd")
    assert saved["/bev/ring_front_center"] == 20 and "/world/map" in saved


def test_serve_grpc_streams_to_a_viewer_that_connects(tmp_path):
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    live = LiveOptions("serve_grpc", grpc_port=free_port(), refresh_frames=2, refresh_s=0.0)
    recorder = RerunRecorder(None, fuser.map.classes, None, "served", live=live, fuser=fuser)
    viewer = Receiver(tmp_path / "viewer.rrd", connect=live.target)
    try:
        record_frames(recorder, fuser, 0, 6)
        recorder.rec.flush(timeout_sec=10)
        deadline = time.monotonic() + 20      # the server buffers: a viewer that comes late gets it all
        while time.monotonic() < deadline:
            try:
                if rows(viewer.path).get("/bev/ring_front_center", 0) == 6:
                    break
            except (OSError, ValueError, RuntimeError):  # not there yet, or mid-write (a partial frame)
                pass
            time.sleep(0.2)
        recorder.close(MapRaster.from_map(fuser.map, FusionConfig()))
    finally:
        viewer.stop()
    got = rows(viewer.path)
    assert got["/bev/ring_front_center"] == 6 and any(e.startswith("/world/live/map/") for e in got)


def test_a_live_host_serves_once_for_builds_that_connect(tmp_path):
    """build city's way: one server, here; each build's recorder connects to it."""
    live = LiveOptions("serve_grpc", grpc_port=free_port())
    host = LiveHost(live)
    viewer = Receiver(tmp_path / "viewer.rrd", connect=live.target)
    try:
        assert host.connect == LiveOptions("connect", url=live.target)
        fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
        recorder = RerunRecorder(None, fuser.map.classes, None, "one log", live=host.connect, fuser=fuser)
        assert recorder.streaming
        record_frames(recorder, fuser, 0, 3)
        recorder.close(MapRaster.from_map(fuser.map, FusionConfig()))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                if rows(viewer.path).get("/bev/ring_front_center", 0) == 3:
                    break
            except (OSError, ValueError, RuntimeError):  # not there yet, or mid-write
                pass
            time.sleep(0.2)
    finally:
        host.close()
        viewer.stop()
    assert rows(viewer.path)["/bev/ring_front_center"] == 3


def test_serve_grpc_on_a_port_in_use_is_refused(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        live = LiveOptions("serve_grpc", grpc_port=busy.getsockname()[1])
        with pytest.raises(ConfigError, match="in use"):
            RerunRecorder(None, ("drivable",), None, "busy", live=live)


def test_spawn_without_a_display_warns_and_starts_nothing(monkeypatch, caplog):
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda *a, **k: pytest.fail("spawned a viewer"))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert live_sink(rr.RecordingStream("hdmap"), LiveOptions("spawn", grpc_port=free_port())) is None
    assert "no display" in caplog.records[-1].getMessage()


def test_the_fuser_says_which_tiles_changed():
    fuser = Fuser.new_map(("drivable",), FusionConfig())
    p = np.ones((1, *GRID.shape), np.float32)
    visible = GRID.visibility_mask(CAMERA)
    fuser.add(p, visible, SE3.from_yaw(0.0, [0.0, 0.0, 0.0]).compose(CAMERA.ego_SE3_cam), 0)
    changed = fuser.take_changed()
    assert changed and set(changed) == set(fuser.map.tiles) and fuser.take_changed() == []
    fuser.add(p, visible, SE3.from_yaw(0.0, [300.0, 0.0, 0.0]).compose(CAMERA.ego_SE3_cam), 1)
    assert set(fuser.take_changed()) == set(fuser.map.tiles) - set(changed)     # only the new place's


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"mode": "stream"}, "live mode"),
    ({"mode": "connect", "url": "http://127.0.0.1:9876"}, "expected a Rerun URL"),
    ({"mode": "serve_grpc", "grpc_port": 70000}, "grpc-port"),
    ({"mode": "spawn", "url": "rerun+http://127.0.0.1:9876/proxy"}, "for --connect"),
])
def test_bad_live_options_are_refused(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        LiveOptions(**kwargs)


@pytest.mark.parametrize(("args", "match"), [
    (["--spawn", "--connect"], "give one of them"),
    (["--grpc-port", "9000"], "--grpc-port is the port of"),
    (["--connect", "localhost:9876"], "expected a Rerun URL"),
])
def test_the_build_command_refuses_mixed_or_bad_modes(sim_log, tmp_path, args, match):
    result = CliRunner().invoke(cli, ["build", "sequence", str(sim_log), "--out", str(tmp_path / "m"),
                                      "--bev-source", "groundtruth", *args])
    assert result.exit_code != 0 and match in result.output
    assert not (tmp_path / "m").exists()
