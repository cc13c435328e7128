"""Rerun export: `map.rrd` with the camera and its pinhole, the per-frame BEV, the ego
trajectory and the stitched map in the city frame, plus geo entities when the log is
georeferenced, and a blueprint that opens on a useful layout.

Entities:
    world                      city frame, z up
    world/ego                  ego pose per frame (Transform3D)
    world/ego/camera           extrinsics (static), pinhole, image per frame
    world/map                  the stitched map as a textured mesh on the ground under the
                               trajectory (heights from the ego poses, see `ground_heights`)
    world/map/vectors/*        lane lines, crossings and road edges as line strips (maps
                               with lane-line layers only)
    world/trajectory           ego path (line strip)
    bev                        per-frame BEV as a segmentation image
    map                        the stitched map as a segmentation image (2D view)
    geo/trajectory, geo/ego    WGS84 line and current position, for the map view
"""

from __future__ import annotations

import atexit
import os
import threading
import uuid
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from scipy.spatial import cKDTree

from hdmap.data.records import CameraFrame
from hdmap.errors import OutputError
from hdmap.export.files import draws_vectors
from hdmap.export.png import VECTOR_COLORS, colorize
from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.visualize import CLASS_COLORS

UNOBSERVED_ID = 255
MAP_BELOW_GROUND_M = 0.02  # the map sits just under the ego's wheels: the trajectory stays visible
FLUSH_TIMEOUT_S = 120.0
ABORT_TIMEOUT_S = 10.0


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


def blueprint(georeferenced: bool) -> rrb.Blueprint:
    right = [rrb.Spatial2DView(origin="map", name="stitched map")]
    if georeferenced:
        right.append(rrb.MapView(origin="geo", name="on the Earth"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="city frame"),
            rrb.Vertical(rrb.Spatial2DView(origin="world/ego/camera", name="camera"),
                         rrb.Spatial2DView(origin="bev", name="BEV")),
            rrb.Vertical(*right),
            column_shares=[3, 2, 2]),
        collapse_panels=True)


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
    """Streams a build into `path` (staged as a hidden file, renamed by `close`)."""

    def __init__(self, path: Path, classes: tuple[str, ...], georef: GeoReference | None, name: str,
                 jpeg_quality: int = 85):
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.stem}.partial.rrd")
        self.classes = classes
        self.georef = georef
        self.jpeg_quality = jpeg_quality
        # A recording id derived from the log name keeps outputs reproducible.
        rid = str(uuid.uuid5(uuid.NAMESPACE_URL, f"hdmap/{name}"))
        self.rec = rr.RecordingStream("hdmap", recording_id=rid)
        self.rec.save(self.tmp, default_blueprint=blueprint(georef is not None))
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("bev", annotation_context(classes), static=True)
        self.rec.log("map", annotation_context(classes), static=True)
        self._camera_logged = False
        self.positions: list[np.ndarray] = []

    def frame(self, frame: CameraFrame, probabilities: np.ndarray, visible: np.ndarray) -> None:
        rec = self.rec
        rec.set_time("frame", sequence=int(frame.index))
        rec.set_time("time", timestamp=frame.timestamp_ns * 1e-9)
        rec.log("world/ego", _transform(frame.city_SE3_ego))
        cam = frame.camera
        if not self._camera_logged:
            rec.log("world/ego/camera", _transform(cam.ego_SE3_cam), static=True)
            rec.log("world/ego/camera", rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width_px, cam.height_px],
                                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=2.0),
                    static=True)
            self._camera_logged = True
        jpeg = frame.jpeg  # the stored file where it is the image: no second encoding, no second loss
        if jpeg is None:
            ok, encoded = cv2.imencode(".jpg", frame.image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            jpeg = encoded.tobytes() if ok else None
        if jpeg is not None:
            rec.log("world/ego/camera", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        rec.log("bev", rr.SegmentationImage(class_ids(probabilities, self.classes, visible)))
        xyz = frame.city_SE3_ego.translation
        self.positions.append(xyz.copy())
        if self.georef is not None:
            lon, lat = self.georef.city_to_wgs84(xyz[None, :2])[0]
            rec.log("geo/ego", rr.GeoPoints(lat_lon=[[lat, lon]], radii=rr.Radius.ui_points(8.0),
                                            colors=[(255, 80, 0)]))

    def close(self, raster: MapRaster | None, max_side_px: int = 4096, vectors: MapVectors | None = None) -> None:
        """Log the stitched map and the trajectory (static), finish the file. `vectors`:
        `vectorize_raster(raster)` where the caller has it (extracted here if needed)."""
        rec = self.rec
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
            rec.log("map", rr.SegmentationImage(class_ids(probs, raster.classes, observed, raster.threshold)),
                    static=True)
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
        # Bounded: on a full or failing disk the file writer stops, and an unbounded flush
        # could wait for it forever (deaf to Ctrl-C).
        try:
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as err:
            self.abort()
            raise OutputError(f"{self.path}: the Rerun recording could not be written ({err}); "
                              f"is the disk full?") from err
        if not _bounded(rec.disconnect, FLUSH_TIMEOUT_S):
            _forget_stuck_recording()
            self.abort()
            raise OutputError(f"{self.path}: the Rerun recording did not finish writing in {FLUSH_TIMEOUT_S:.0f} s; "
                              f"is the disk full or failing?")
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        """Drop the recording. Bounded too: with its file unwritable, Rerun's disconnect
        can wait forever for the data it still holds."""
        try:
            if not _bounded(self.rec.disconnect, ABORT_TIMEOUT_S):
                _forget_stuck_recording()
        finally:
            self.tmp.unlink(missing_ok=True)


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
                trajectories: dict[str, np.ndarray]) -> None:
    """Write a city's recording: its map (an overview picture, see
    `hdmap.export.windowed.overview`) in the city frame and as a 2-D image, and every log's
    trajectory, under `world/trajectories/<log_id>` (and `geo/trajectories/<log_id>`).

    Args:
        path: the .rrd to write (staged, then renamed).
        classes: layer names (the annotation context).
        georef: the city's georeference, or None.
        name: the recording's name (its id derives from it: outputs stay reproducible).
        ids: (H, W) uint8 class ids of the overview.
        rgba: (H, W, 4) uint8 colours of the overview.
        extent_m: (left, top, right, bottom) of the overview in the city frame.
        trajectories: (P, 3) ego positions per log id.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial.rrd")
    rec = rr.RecordingStream("hdmap", recording_id=str(uuid.uuid5(uuid.NAMESPACE_URL, f"hdmap/city/{name}")))
    rec.save(tmp, default_blueprint=rrb.Blueprint(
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
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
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
