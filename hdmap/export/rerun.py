"""Rerun export: `map.rrd` with the cameras and their pinholes, the per-frame BEVs, the ego
trajectory and the stitched map in the city frame, plus geo entities when the log is
georeferenced, and a blueprint that opens on a useful layout; and the same recording
streamed live while a build runs (`LiveOptions`: Rerun's operating modes spawn,
connect and serve_grpc), beside the file or without it.

Entities:
    world                          city frame, z up
    world/ego_vehicle              ego pose per frame (Transform3D), its box (static)
    world/ego_vehicle/<camera>     per camera: extrinsics and pinhole (static), image per frame
    world/map                      the stitched map as a textured mesh on the ground under the
                                   trajectory (heights from the ego poses, see `ground_heights`)
    world/live/map/<ix>_<iy>       live only: each map tile that changed, at most once per
                                   refresh (`LiveOptions`), and in 2D as map/live/<ix>_<iy>;
                                   world/live/trajectory the path so far. Cleared when the
                                   stitched map and the trajectory come
    world/map/vectors/*            lane lines, crossings and road edges as line strips (maps
                                   with lane-line layers only)
    world/trajectory               ego path (line strip)
    bev/<camera>                   per-frame BEV of each camera as a segmentation image
    map/stitched                   the stitched map as a segmentation image (2D view), placed
                                   in map cells (x east, y south from the city origin), as
                                   the live tiles are
    geo/trajectory, geo/ego        WGS84 line and current position, for the map view
"""

from __future__ import annotations

import atexit
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial import cKDTree

from hdmap.data.records import CameraFrame
from hdmap.errors import ConfigError, FormatError, OutputError
from hdmap.export.files import draws_vectors
from hdmap.export.png import VECTOR_COLORS, colorize
from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser
from hdmap.mapping.tiles import TiledMap
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.visualize import CLASS_COLORS

UNOBSERVED_ID = 255
MAP_BELOW_GROUND_M = 0.02  # the map sits just under the ego's wheels: the trajectory stays visible
FLUSH_TIMEOUT_S = 120.0
ABORT_TIMEOUT_S = 10.0
# The ego's box in its own frame (origin on the rear axle): a mid-size sedan.
EGO_CENTER_M = (1.4, 0.0, 0.75)
EGO_HALF_SIZE_M = (2.4, 0.95, 0.75)

log = logging.getLogger(__name__)

LIVE_MODES = ("spawn", "connect", "serve_grpc")
DEFAULT_GRPC_PORT = 9876            # Rerun's: its viewer's, its gRPC server's and its default URL's
LIVE_HOST = "127.0.0.1"             # serve_grpc listens here only (forward the port to share it)
LIVE_CONNECT_TIMEOUT_S = 2.0        # a receiver that does not accept a connection in this is taken as absent
LIVE_FLUSH_TIMEOUT_S = 10.0         # at close, a live receiver gets this long to take the rest of the stream
LIVE_TILE_STEP = 2                  # live tiles at half resolution: a quarter of the bytes; the end brings full
LIVE_ENTITIES = ("world/live", "map/live")     # what only a live stream shows, cleared when the build ends
# Rerun logs each failed send of a gRPC sink (every half second once a receiver is gone);
# hdmap says it once. RUST_LOG, read when the process's first recording starts, wins.
QUIET_RERUN_LOG = "warn,re_grpc_client=off,re_sdk::recording_stream=off,re_sdk::grpc_server=off"


@dataclass(frozen=True)
class LiveOptions:
    """Where a build streams its recording while it runs, in Rerun's operating modes.

    Attributes:
        mode: "spawn" (start a Rerun viewer listening on `grpc_port`, or use the one there,
            and stream to it), "connect" (stream to a running viewer or receiver at `url`) or
            "serve_grpc" (host a gRPC server on 127.0.0.1:`grpc_port` for viewers to connect
            to; it buffers, so a viewer that comes late gets the stream from the start, and
            it ends with the build).
        url: the receiver of "connect" (None: Rerun's default, `rerun+http://127.0.0.1:9876/proxy`).
        grpc_port: the port of "spawn" and "serve_grpc".
        refresh_frames, refresh_s: the map's changed tiles are sent at most every
            `refresh_frames` frames and at most once per `refresh_s` seconds.
    """

    mode: str
    url: str | None = None
    grpc_port: int = DEFAULT_GRPC_PORT
    refresh_frames: int = 10
    refresh_s: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in LIVE_MODES:
            raise ConfigError(f"live mode {self.mode!r}: expected one of {LIVE_MODES}")
        if self.url is not None and self.mode != "connect":
            raise ConfigError(f"a URL ({self.url}) is for --connect, not --{self.mode.replace('_', '-')}")
        if isinstance(self.grpc_port, bool) or not isinstance(self.grpc_port, int) or not 1 <= self.grpc_port <= 65535:
            raise ConfigError(f"--grpc-port {self.grpc_port!r}: expected a port number in 1..65535")
        if not isinstance(self.refresh_frames, int) or self.refresh_frames < 1 or not self.refresh_s >= 0:
            raise ConfigError(f"live refresh every {self.refresh_frames} frames / {self.refresh_s} s: expected "
                              "a whole number of frames >= 1 and seconds >= 0")
        if self.url is not None:
            _url_address(self.url)

    @property
    def target(self) -> str:
        """The URL the stream goes to, or (serve_grpc) the one viewers connect to."""
        if self.mode == "connect" and self.url is not None:
            return self.url
        return f"rerun+http://{LIVE_HOST}:{self.grpc_port}/proxy"


def _url_address(url: str) -> tuple[str, int]:
    """(host, port) of a Rerun gRPC URL, checked as Rerun checks it."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path != "/proxy" or not parts.hostname:
        raise ConfigError(f"--connect {url}: expected a Rerun URL such as rerun+http://127.0.0.1:9876/proxy "
                          "(scheme rerun, rerun+http or rerun+https, path /proxy)")
    return parts.hostname, port or (443 if parts.scheme == "rerun+https" else DEFAULT_GRPC_PORT)


def _answers(host: str, port: int, timeout_s: float = LIVE_CONNECT_TIMEOUT_S) -> bool:
    """Whether something accepts TCP connections at host:port within `timeout_s`."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def has_display() -> bool:
    """Whether a window can open here (the Rerun viewer needs one)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                or os.name == "nt" or os.uname().sysname == "Darwin")


def live_sink(rec: rr.RecordingStream, live: LiveOptions) -> rr.GrpcSink | rr.GrpcServerSink | None:
    """The sink that streams `rec` as `live` says, or None, after one warning, where no
    viewer or receiver is there to take it: the build goes on and writes its files.

    Raises:
        ConfigError: serve_grpc on a port already in use.
    """
    if live.mode == "serve_grpc":
        if _answers(LIVE_HOST, live.grpc_port, 0.5):
            raise ConfigError(f"--serve-grpc: port {live.grpc_port} of {LIVE_HOST} is in use (a viewer or another "
                              "build?); choose another with --grpc-port")
        return rr.GrpcServerSink(LIVE_HOST, live.grpc_port)
    url = live.target
    host, port = _url_address(url)
    if live.mode == "spawn" and not _answers(host, port, 0.5):
        if not has_display():
            log.warning("--spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so no Rerun viewer "
                        "can open; the build goes on without streaming. Use --serve-grpc and connect a viewer "
                        "from a machine with a screen")
            return None
        rec.spawn(port=live.grpc_port, connect=False)   # returns once the viewer listens (or gave up)
    if not _answers(host, port):
        log.warning("no Rerun viewer or receiver answers at %s: the build goes on without streaming "
                    "(start one with `rerun` or `rerun --port %d --save FILE`)", url, port)
        return None
    return rr.GrpcSink(url)


def class_ids(layers: np.ndarray, classes: tuple[str, ...], observed: np.ndarray | None,
              threshold: float = 0.5) -> np.ndarray:
    """(C, H, W) probabilities -> (H, W) uint8 ids: 0 none, i + 1 class i (later classes
    over earlier), 255 unobserved."""
    ids = np.zeros(layers.shape[1:], np.uint8)
    for i, layer in enumerate(layers):
        ids[np.nan_to_num(layer, nan=0.0) > threshold] = i + 1
    if observed is not None:
        ids[~observed] = UNOBSERVED_ID
    return ids


def annotation_context(classes: tuple[str, ...]) -> rr.AnnotationContext:
    infos = [rr.AnnotationInfo(id=0, label="none", color=(58, 64, 70))]
    infos += [rr.AnnotationInfo(id=i + 1, label=c, color=CLASS_COLORS.get(c, (160, 160, 160)))
              for i, c in enumerate(classes)]
    infos.append(rr.AnnotationInfo(id=UNOBSERVED_ID, label="not observed", color=(0, 0, 0, 0)))
    return rr.AnnotationContext(infos)


def blueprint(georeferenced: bool, cameras: tuple[str, ...] = ()) -> rrb.Blueprint:
    """The layout: the city frame, each camera's image and BEV, the stitched map (and the
    Earth where the map is georeferenced)."""
    right = [rrb.Spatial2DView(origin="map", name="stitched map")]
    if georeferenced:
        right.append(rrb.MapView(origin="geo", name="on the Earth"))
    images = [rrb.Spatial2DView(origin=f"world/ego_vehicle/{c}", name=c) for c in cameras]
    bevs = [rrb.Spatial2DView(origin=f"bev/{c}", name=f"BEV {c}") for c in cameras]
    columns = [rrb.Spatial3DView(origin="world", name="city frame")]
    if len(cameras) == 1:
        columns.append(rrb.Vertical(*images, *bevs))
    elif cameras:                       # the images above, the BEVs below, each a grid
        columns.append(rrb.Vertical(rrb.Grid(*images), rrb.Grid(*bevs)))
    columns.append(rrb.Vertical(*right))
    return rrb.Blueprint(rrb.Horizontal(*columns, column_shares=[3, 2, 2][:len(columns)]), collapse_panels=True)


def ground_heights(xy: np.ndarray, positions: np.ndarray, neighbours: int = 4) -> np.ndarray:
    """Ground height at map points, from the ego trajectory.

    The ego origin (rear axle) is on the ground, so the poses sample the road surface:
    each point takes the inverse-distance mean height of its nearest poses. City heights
    are arbitrary (Argoverse cities sit at tens of metres) and logs climb hills, so one
    constant would leave the car floating above, or sunk into, its map.

    Args:
        xy: (N, 2) city x, y of the points.
        positions: (P, 3) ego positions in the city frame; none gives height 0.
        neighbours: poses averaged per point.

    Returns:
        (N,) float64 city z of the ground at each point.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) == 0:
        return np.zeros(len(xy))
    k = min(neighbours, len(positions))
    distance, index = cKDTree(positions[:, :2]).query(xy, k=k)
    distance, index = distance.reshape(len(xy), k), index.reshape(len(xy), k)
    weight = 1.0 / (distance + 1.0) ** 2       # +1 m: poses metres apart weigh alike
    return (weight * positions[index, 2]).sum(axis=1) / weight.sum(axis=1)


def ground_mesh(left_m: float, top_m: float, right_m: float, bottom_m: float, positions: np.ndarray,
                spacing_m: float = 5.0, max_side: int = 128) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A grid mesh over the map's extent, draped on the ground under the trajectory.

    Args:
        left_m, top_m, right_m, bottom_m: the map's edges in the city frame.
        positions: (P, 3) ego positions (see `ground_heights`).
        spacing_m: vertex spacing (wider where `max_side` vertices per side do not cover it).
        max_side: most vertices per side.

    Returns:
        (V, 3) vertex positions, (T, 3) triangle indices and (V, 2) texture coordinates
        (u right, v down: texture row 0 is the map's north edge).
    """
    nx = int(np.clip(np.ceil((right_m - left_m) / spacing_m), 1, max_side - 1)) + 1
    ny = int(np.clip(np.ceil((top_m - bottom_m) / spacing_m), 1, max_side - 1)) + 1
    u, v = np.meshgrid(np.linspace(0.0, 1.0, nx), np.linspace(0.0, 1.0, ny))
    xy = np.stack([left_m + u * (right_m - left_m), top_m - v * (top_m - bottom_m)], axis=-1).reshape(-1, 2)
    z = ground_heights(xy, positions) - MAP_BELOW_GROUND_M
    i = np.arange(ny * nx).reshape(ny, nx)[:-1, :-1].ravel()
    triangles = np.concatenate([np.stack([i, i + 1, i + nx + 1], axis=1), np.stack([i, i + nx + 1, i + nx], axis=1)])
    return np.column_stack([xy, z]), triangles, np.column_stack([u.ravel(), v.ravel()])


def _transform(pose: SE3) -> rr.Transform3D:
    q = pose.quat_wxyz
    return rr.Transform3D(translation=pose.translation, quaternion=[q[1], q[2], q[3], q[0]])


class RerunRecorder:
    """Records a build: into `path` (staged as a hidden file, renamed by `close`), streamed
    live (`live`), or both, from one recording with a sink for each.

    Args:
        path: the .rrd to write, or None for a live stream alone.
        classes: layer names (the annotation context).
        georef: the map's georeference, or None.
        name: the recording's name (its id derives from it: outputs stay reproducible).
        jpeg_quality: of camera images that come without their JPEG file.
        live: where to stream while the build runs (None: the file alone).
        fuser: the build's fuser; with a live stream its changed tiles are sent as the map
            grows (`LiveOptions.refresh_frames`, `refresh_s`). `frame` must be called from
            the thread that adds frames to it.
    """

    def __init__(self, path: Path | None, classes: tuple[str, ...], georef: GeoReference | None, name: str,
                 jpeg_quality: int = 85, live: LiveOptions | None = None, fuser: Fuser | None = None):
        self.path = Path(path) if path is not None else None
        self.tmp = self.path.with_name(f".{self.path.stem}.partial.rrd") if self.path is not None else None
        self.classes = classes
        self.georef = georef
        self.jpeg_quality = jpeg_quality
        self.live = live
        if live is not None:
            os.environ.setdefault("RUST_LOG", QUIET_RERUN_LOG)
        # A recording id derived from the log name keeps outputs reproducible.
        rid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"hdmap/{name}"))
        self.rec = rr.RecordingStream("hdmap", recording_id=rid)
        sink = live_sink(self.rec, live) if live is not None else None
        self.streaming = sink is not None
        sinks = [*([rr.FileSink(self.tmp)] if self.tmp is not None else []), *([sink] if sink is not None else [])]
        self.active = bool(sinks)      # no sink at all: a recording would only fill memory
        self.cameras: list[str] = []
        self._laid_out: tuple[str, ...] = ()      # the cameras of the blueprint sent last
        self.positions: list[np.ndarray] = []
        self.fuser = fuser if self.streaming else None
        self._frames_since_refresh = 0
        self._refreshed_at = time.monotonic()
        self._live = False          # whether anything was logged under LIVE_ENTITIES
        if not self.active:
            return
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(georef is not None))
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/ego_vehicle", rr.Boxes3D(centers=[EGO_CENTER_M], half_sizes=[EGO_HALF_SIZE_M],
                                                     colors=[(255, 80, 0)]), static=True)
        self.rec.log("bev", annotation_context(classes), static=True)
        self.rec.log("map", annotation_context(classes), static=True)
        if fuser is not None:
            fuser.take_changed()            # from here on: what changed since the last refresh

    def frame(self, frame: CameraFrame, probabilities: np.ndarray, visible: np.ndarray) -> None:
        """Log one camera frame at its time: the ego pose, the camera's image (its pinhole
        and extrinsics once per camera), its BEV; live, the map's changed tiles when due."""
        if not self.active:
            return
        rec = self.rec
        rec.set_time("frame", sequence=int(frame.index))
        rec.set_time("time", timestamp=frame.timestamp_ns * 1e-9)
        rec.log("world/ego_vehicle", _transform(frame.city_SE3_ego))
        cam = frame.camera
        entity = f"world/ego_vehicle/{cam.name}"
        if cam.name not in self.cameras:
            self.cameras.append(cam.name)
            rec.log(entity, _transform(cam.ego_SE3_cam), static=True)
            rec.log(entity, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width_px, cam.height_px],
                                       camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=2.0), static=True)
        else:       # a camera seen again: the round of the cameras is complete, lay them out
            self._send_blueprint()
        jpeg = frame.jpeg  # the stored file where it is the image: no second encoding, no second loss
        if jpeg is None:
            ok, encoded = cv2.imencode(".jpg", frame.image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            jpeg = encoded.tobytes() if ok else None
        if jpeg is not None:
            rec.log(entity, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        rec.log(f"bev/{cam.name}", rr.SegmentationImage(class_ids(probabilities, self.classes, visible)))
        xyz = frame.city_SE3_ego.translation
        self.positions.append(xyz.copy())
        if self.georef is not None:
            lon, lat = self.georef.city_to_wgs84(xyz[None, :2])[0]
            rec.log("geo/ego", rr.GeoPoints(lat_lon=[[lat, lon]], radii=rr.Radius.ui_points(8.0),
                                            colors=[(255, 80, 0)]))
        if self.fuser is not None:
            self._frames_since_refresh += 1
            live = self.live
            if (self._frames_since_refresh >= live.refresh_frames
                    and time.monotonic() - self._refreshed_at >= live.refresh_s):
                self._log_tiles(self.fuser.take_changed())

    def _send_blueprint(self) -> None:
        """The layout with a view for each camera seen, where those changed since it was sent."""
        if tuple(self.cameras) != self._laid_out:
            self._laid_out = tuple(self.cameras)
            self.rec.send_blueprint(blueprint(self.georef is not None, self._laid_out))

    def _log_tiles(self, keys: list[tuple[int, int]]) -> None:
        """Each tile of `keys` as the export would show it now (`MapRaster.from_map`), at
        half resolution, on the ground under the trajectory: one entity a tile, so a
        refresh sends what changed, not the whole map; and the trajectory so far."""
        self._frames_since_refresh = 0
        self._refreshed_at = time.monotonic()
        fuser = self.fuser
        whole = fuser.map
        positions = np.array(self.positions).reshape(-1, 3)
        self.rec.log("world/live/trajectory", rr.LineStrips3D([positions], colors=[(255, 80, 0)], radii=0.15))
        self._live = True
        for key in keys:
            one = TiledMap(whole.classes, whole.dynamic, whole.priors, whole.resolution_m, whole.tile_px,
                           whole.city, tiles={key: whole.tiles[key]})
            try:
                raster = MapRaster.from_map(one, fuser.config, crop=False)
            except FormatError:     # no cell of the tile has enough evidence yet
                continue
            step = LIVE_TILE_STEP
            rgba = colorize(raster)[::step, ::step]
            ids = class_ids(raster.probabilities[:, ::step, ::step], raster.classes, raster.observed[::step, ::step],
                            raster.threshold)
            left, bottom = key[0] * whole.tile_m, key[1] * whole.tile_m
            vertices, triangles, texcoords = ground_mesh(left, bottom + whole.tile_m, left + whole.tile_m, bottom,
                                                         positions, spacing_m=whole.tile_m / 4)
            name = f"{key[0]}_{key[1]}"
            self.rec.log(f"world/live/map/{name}",
                         rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_texcoords=texcoords,
                                   albedo_texture=rgba, vertex_normals=np.tile([0.0, 0.0, 1.0], (len(vertices), 1))))
            # In the 2-D view, in map cells (x east, y south) as the stitched map: the tile's
            # north-west corner, its pixels `step` cells wide.
            n = whole.tile_px
            self.rec.log(f"map/live/{name}", rr.Transform3D(translation=[key[0] * n, -(key[1] + 1) * n, 0.0],
                                                            scale=float(step)), rr.SegmentationImage(ids))

    def close(self, raster: MapRaster | None, max_side_px: int = 4096, vectors: MapVectors | None = None) -> None:
        """Log the stitched map and the trajectory (static), finish the file and the
        stream. `vectors`: `vectorize_raster(raster)` where the caller has it (extracted
        here if needed). A live receiver that went away costs one warning, not the build."""
        if not self.active:
            return
        rec = self.rec
        self._send_blueprint()
        if self._live:              # the stitched map and the whole trajectory replace them
            for entity in LIVE_ENTITIES:
                rec.log(entity, rr.Clear(recursive=True))
        if self.positions:
            path = np.array(self.positions)
            rec.log("world/trajectory", rr.LineStrips3D([path], colors=[(255, 80, 0)], radii=0.15), static=True)
            if self.georef is not None:
                lonlat = self.georef.city_to_wgs84(path[:, :2])
                rec.log("geo/trajectory", rr.GeoLineStrings(lat_lon=[lonlat[:, ::-1]], colors=[(255, 80, 0)],
                                                            radii=rr.Radius.ui_points(3.0)), static=True)
        if raster is not None:
            step = max(1, int(np.ceil(max(raster.shape) / max_side_px)))
            probs, observed = raster.probabilities[:, ::step, ::step], raster.observed[::step, ::step]
            r = raster.resolution_m
            rec.log("map/stitched", rr.Transform3D(translation=[raster.left_m / r, -raster.top_m / r, 0.0],
                                                   scale=float(step)),
                    rr.SegmentationImage(class_ids(probs, raster.classes, observed, raster.threshold)), static=True)
            rgba = colorize(raster)[::step, ::step]
            h, w = raster.shape
            left, top, r = raster.left_m, raster.top_m, raster.resolution_m
            vertices, triangles, texcoords = ground_mesh(left, top, left + w * r, top - h * r,
                                                         np.array(self.positions).reshape(-1, 3))
            rec.log("world/map", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                           vertex_texcoords=texcoords, albedo_texture=rgba,
                                           vertex_normals=np.tile([0.0, 0.0, 1.0], (len(vertices), 1))),
                    static=True)
            if draws_vectors(raster):
                log_vectors(rec, vectors if vectors is not None else vectorize_raster(raster),
                            np.array(self.positions).reshape(-1, 3))
        try:
            _flush(rec, self.live if self.streaming else None)
        except RuntimeError as err:
            self.abort()
            raise OutputError(f"{self.path}: the Rerun recording could not be written ({err}); "
                              f"is the disk full?") from err
        if not _bounded(rec.disconnect, FLUSH_TIMEOUT_S):
            _forget_stuck_recording()
            self.abort()
            raise OutputError(f"{self.path}: the Rerun recording did not finish writing in {FLUSH_TIMEOUT_S:.0f} s; "
                              f"is the disk full or failing?")
        if self.tmp is not None:
            os.replace(self.tmp, self.path)

    def abort(self) -> None:
        """Drop the recording. Bounded too: with its file unwritable, Rerun's disconnect
        can wait forever for the data it still holds."""
        try:
            if self.active and not _bounded(self.rec.disconnect, ABORT_TIMEOUT_S):
                _forget_stuck_recording()
        finally:
            if self.tmp is not None:
                self.tmp.unlink(missing_ok=True)


def _flush(rec: rr.RecordingStream, live: LiveOptions | None) -> None:
    """Flush `rec`'s sinks, bounded: on a full or failing disk the file writer stops, and an
    unbounded flush could wait for it forever (deaf to Ctrl-C); a live receiver gets less.
    A live stream that broke off (Rerun names its gRPC sink) or a receiver too slow to take
    the rest is one warning: the file sink is still written, by the disconnect after.

    Raises:
        RuntimeError: the recording's file could not be written.
    """
    try:
        rec.flush(timeout_sec=LIVE_FLUSH_TIMEOUT_S if live is not None else FLUSH_TIMEOUT_S)
    except RuntimeError as err:
        if live is None or not ("grpc" in str(err).lower() or "timed out" in str(err).lower()):
            raise
        log.warning("the Rerun stream to %s broke off (%s): the viewer missed the rest of the build; its "
                    "files are written as usual", live.target, err)


class LiveHost:
    """`live`'s viewer (spawn) or gRPC server (serve_grpc) started once, in this process,
    for the recordings of many builds, in this process or others (a city build's logs):
    they connect to it (`connect`). It lives until `close` (a spawned viewer, until closed).
    """

    def __init__(self, live: LiveOptions):
        self.rec: rr.RecordingStream | None = None
        self.connect: LiveOptions | None = live if live.mode == "connect" else None
        if live.mode == "connect":
            return
        os.environ.setdefault("RUST_LOG", QUIET_RERUN_LOG)
        rec = rr.RecordingStream("hdmap", recording_id=str(uuid.uuid5(uuid.NAMESPACE_URL, "hdmap/live")))
        sink = live_sink(rec, live)
        if sink is None:        # no viewer could start: said once, and the builds run without
            return
        if live.mode == "serve_grpc":
            rec.set_sinks(sink)     # the server is the recording's: it lives as long as it does
            self.rec = rec
        self.connect = LiveOptions("connect", url=live.target, refresh_frames=live.refresh_frames,
                                   refresh_s=live.refresh_s)

    def close(self) -> None:
        if self.rec is not None and not _bounded(self.rec.disconnect, ABORT_TIMEOUT_S):
            _forget_stuck_recording()
        self.rec = None


def _forget_stuck_recording() -> None:
    """A recording whose disconnect hangs (its file unwritable) would hang Rerun's exit hook
    too, and with it the process: drop the hook. Every recording hdmap keeps is flushed and
    disconnected by `close` itself, so the hook has nothing left to do for them."""
    atexit.unregister(rr.rerun_shutdown)


def log_vectors(rec: rr.RecordingStream, vectors: MapVectors, positions: np.ndarray) -> None:
    """The HD-map elements as LineStrips3D under `world/map/vectors/{lane_white, lane_yellow,
    ped_crossing, road_edge}`, 5 cm above the ground mesh, with their style as a label."""
    def lift(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([xy, ground_heights(xy, positions) + 0.05])

    groups: dict[str, tuple[list[np.ndarray], list[str], tuple[int, int, int]]] = {
        "lane_white": ([], [], VECTOR_COLORS["white"]), "lane_yellow": ([], [], VECTOR_COLORS["yellow"]),
        "ped_crossing": ([], [], VECTOR_COLORS["ped_crossing"]), "road_edge": ([], [], VECTOR_COLORS["road_edge"])}
    for ln in vectors.lane_lines:
        groups[ln.cls][0].append(lift(ln.points_m))
        groups[ln.cls][1].append(ln.style)
    for c in vectors.crossings:
        for ring in (c.polygon_m, *c.holes_m):
            groups["ped_crossing"][0].append(lift(np.vstack([ring, ring[:1]])))
            groups["ped_crossing"][1].append("crossing")
    for e in vectors.road_edges:
        groups["road_edge"][0].append(lift(e.points_m))
        groups["road_edge"][1].append("road edge")
    for name, (strips, labels, color) in groups.items():
        if strips:
            rec.log(f"world/map/vectors/{name}", rr.LineStrips3D(strips, colors=[color], radii=0.08, labels=labels),
                    static=True)


def _bounded(call, timeout_s: float) -> bool:
    """Run `call()` in a daemon thread; whether it returned within `timeout_s` (if not,
    it is left behind: the process can still exit)."""
    done = threading.Event()

    def run() -> None:
        try:
            call()
        finally:
            done.set()

    threading.Thread(target=run, name="hdmap-rerun-close", daemon=True).start()
    return done.wait(timeout_s)


def record_city(path: Path, classes: tuple[str, ...], georef: GeoReference | None, name: str, ids: np.ndarray,
                rgba: np.ndarray, extent_m: tuple[float, float, float, float],
                trajectories: dict[str, np.ndarray], live: LiveOptions | None = None) -> None:
    """Write a city's recording: its map (an overview picture, see
    `hdmap.export.windowed.overview`) in the city frame and as a 2-D image, and every log's
    trajectory, under `world/trajectories/<log_id>` (and `geo/trajectories/<log_id>`); with
    `live` (connect), streamed there too.

    Args:
        path: the .rrd to write (staged, then renamed).
        classes: layer names (the annotation context).
        georef: the city's georeference, or None.
        name: the recording's name (its id derives from it: outputs stay reproducible).
        ids: (H, W) uint8 class ids of the overview.
        rgba: (H, W, 4) uint8 colours of the overview.
        extent_m: (left, top, right, bottom) of the overview in the city frame.
        trajectories: (P, 3) ego positions per log id.
        live: where to stream the recording too, or None.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial.rrd")
    rec = rr.RecordingStream("hdmap", recording_id=str(uuid.uuid5(uuid.NAMESPACE_URL, f"hdmap/city/{name}")))
    sink = live_sink(rec, live) if live is not None else None
    rec.set_sinks(rr.FileSink(tmp), *([sink] if sink is not None else []), default_blueprint=rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="city frame"),
                       rrb.Vertical(rrb.Spatial2DView(origin="map", name="city map"),
                                    *([rrb.MapView(origin="geo", name="on the Earth")] if georef else []))),
        collapse_panels=True))
    try:
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("map", annotation_context(classes), static=True)
        rec.log("map", rr.SegmentationImage(ids), static=True)
        positions = [p for p in trajectories.values() if len(p)]
        for log_id, xyz in sorted(trajectories.items()):
            if len(xyz) < 2:
                continue
            rec.log(f"world/trajectories/{log_id}", rr.LineStrips3D([xyz], colors=[(255, 80, 0)], radii=0.15),
                    static=True)
            if georef is not None:
                lonlat = georef.city_to_wgs84(xyz[:, :2])
                rec.log(f"geo/trajectories/{log_id}",
                        rr.GeoLineStrings(lat_lon=[lonlat[:, ::-1]], colors=[(255, 80, 0)],
                                          radii=rr.Radius.ui_points(3.0)), static=True)
        # Heights from a bounded sample of the poses: the mesh needs the ground, not every pose.
        ground = np.concatenate(positions) if positions else np.zeros((0, 3))
        ground = ground[::max(1, len(ground) // 20000)]
        vertices, triangles, texcoords = ground_mesh(*extent_m, ground)
        rec.log("world/map", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                       vertex_texcoords=texcoords, albedo_texture=rgba,
                                       vertex_normals=np.tile([0.0, 0.0, 1.0], (len(vertices), 1))), static=True)
        _flush(rec, live if sink is not None else None)
    except RuntimeError as err:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: the Rerun recording could not be written ({err}); is the disk full?") from err
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    os.replace(tmp, path)
