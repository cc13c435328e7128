"""Argoverse 2 sensor logs: read them into a `Sequence`, and write them (the simulator).

Layout of `<log_id>/`:
    city_SE3_egovehicle.feather            ego poses (timestamp_ns, qw..qz, tx_m..tz_m)
    calibration/intrinsics.feather         per camera fx_px.. k1..k3, height_px, width_px
    calibration/egovehicle_SE3_sensor.feather
    sensors/cameras/<camera>/<timestamp_ns>.jpg
    annotations.feather                    cuboids in the ego frame at sweep time
    map/log_map_archive_<log_id>____<CITY>_city_<n>.json
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from hdmap.data.annotations import Annotations
from hdmap.data.feather import read_table, write_table
from hdmap.data.records import Cuboids, LaneSegment, VectorMap, check_boxes, check_unit_quaternions
from hdmap.data.sequence import Sequence
from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3, matrix_to_quat_wxyz, quat_wxyz_to_matrix
from hdmap.geometry.trajectory import Trajectory

FORMAT = "argoverse2"
DEFAULT_CAMERA = "ring_front_center"
POSES_FILE = "city_SE3_egovehicle.feather"
INTRINSICS_FILE = Path("calibration/intrinsics.feather")
EXTRINSICS_FILE = Path("calibration/egovehicle_SE3_sensor.feather")
ANNOTATIONS_FILE = "annotations.feather"
CAMERAS_DIR = Path("sensors/cameras")
# JPEG's limit; larger calibrated sizes are damaged values.
MAX_IMAGE_SIDE_PX = 65535
# Argoverse cities are letters ("PIT"); simulated worlds add a seed ("SIM-42").
_MAP_NAME = re.compile(r"log_map_archive_(?P<log>.+)____(?P<city>[A-Z][A-Z0-9-]*)_city_(?P<n>\d+)\.json$")

_POSE_COLUMNS = {"timestamp_ns": "int", "qw": "float", "qx": "float", "qy": "float",
                 "qz": "float", "tx_m": "float", "ty_m": "float", "tz_m": "float"}
_INTRINSIC_COLUMNS = {"sensor_name": "str", "fx_px": "float", "fy_px": "float", "cx_px": "float",
                      "cy_px": "float", "k1": "float", "k2": "float", "k3": "float",
                      "height_px": "int", "width_px": "int"}
_EXTRINSIC_COLUMNS = {"sensor_name": "str",
                      **{k: v for k, v in _POSE_COLUMNS.items() if k != "timestamp_ns"}}
_ANNOTATION_COLUMNS = {"timestamp_ns": "int", "track_uuid": "str", "category": "str",
                       "length_m": "float", "width_m": "float", "height_m": "float",
                       **{k: "float" for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")}}


def is_argoverse2_log(root: Path) -> bool:
    return (root / POSES_FILE).is_file() or (root / INTRINSICS_FILE).is_file()


def read_trajectory(root: Path) -> Trajectory:
    """The ego poses `city_SE3_ego` of city_SE3_egovehicle.feather.

    Raises:
        MissingFileError, CorruptFileError: the file is absent or unreadable.
        FormatError: columns missing, values not finite, quaternions not unit, timestamps
            not strictly increasing.
    """
    path = root / POSES_FILE
    t = read_table(path, _POSE_COLUMNS)
    quats = check_unit_quaternions(np.column_stack([t["qw"], t["qx"], t["qy"], t["qz"]]), str(path))
    trans = np.column_stack([t["tx_m"], t["ty_m"], t["tz_m"]])
    return Trajectory(t["timestamp_ns"], quats, trans, source=str(path))


def read_cameras(root: Path) -> dict[str, PinholeCamera]:
    """All cameras of the log's calibration, by sensor name.

    Raises:
        MissingFileError, CorruptFileError: a calibration file is absent or unreadable.
        FormatError: a camera lacks extrinsics, is listed twice, or has invalid values.
    """
    intr_path = root / INTRINSICS_FILE
    intr = read_table(intr_path, _INTRINSIC_COLUMNS)
    extr_path = root / EXTRINSICS_FILE
    extr = read_table(extr_path, _EXTRINSIC_COLUMNS)
    quats = check_unit_quaternions(np.column_stack([extr["qw"], extr["qx"], extr["qy"], extr["qz"]]),
                                   str(extr_path))
    translations = np.column_stack([extr["tx_m"], extr["ty_m"], extr["tz_m"]])
    poses = {}
    for i, name in enumerate(extr["sensor_name"]):
        if name in poses:
            raise FormatError(f"{extr_path}: sensor {name!r} is listed twice")
        if not np.isfinite(translations[i]).all():
            raise FormatError(f"{extr_path}: sensor {name!r} has translation {translations[i].tolist()}; "
                              "expected finite tx_m, ty_m, tz_m")
        poses[name] = SE3.from_quat_wxyz(quats[i], translations[i])
    cameras = {}
    for i, name in enumerate(intr["sensor_name"]):
        if name not in poses:
            raise FormatError(f"{extr_path}: no extrinsics for camera {name!r}")
        if name in cameras:
            raise FormatError(f"{intr_path}: camera {name!r} is listed twice")
        width, height = int(intr["width_px"][i]), int(intr["height_px"][i])
        distortion = (intr["k1"][i], intr["k2"][i], intr["k3"][i])
        if not np.isfinite(distortion).all():
            raise FormatError(f"{intr_path}: camera {name!r} has distortion {distortion}; expected finite k1..k3")
        if not (0 < width <= MAX_IMAGE_SIDE_PX and 0 < height <= MAX_IMAGE_SIDE_PX):
            raise FormatError(f"{intr_path}: camera {name!r} is {width}x{height} px; "
                              f"expected 1..{MAX_IMAGE_SIDE_PX} px a side")
        try:
            cameras[name] = PinholeCamera(
                name=name, fx_px=intr["fx_px"][i], fy_px=intr["fy_px"][i], cx_px=intr["cx_px"][i],
                cy_px=intr["cy_px"][i], width_px=width, height_px=height, ego_SE3_cam=poses[name],
                distortion=distortion)
        except FormatError as err:
            raise FormatError(f"{intr_path}: {err}") from err
    return cameras


def read_cuboid_rows(path: Path) -> tuple[np.ndarray, Cuboids]:
    """(timestamps (N,), cuboids in the ego frame of their sweep) of annotations.feather.

    Raises:
        MissingFileError, CorruptFileError: the file is absent or unreadable.
        FormatError: columns missing, values not finite, sizes negative, quaternions not unit.
    """
    t = read_table(path, _ANNOTATION_COLUMNS)
    quats = check_unit_quaternions(np.column_stack([t["qw"], t["qx"], t["qy"], t["qz"]]), str(path))
    sizes = np.column_stack([t["length_m"], t["width_m"], t["height_m"]])
    centers = np.column_stack([t["tx_m"], t["ty_m"], t["tz_m"]])
    check_boxes(sizes, centers, str(path))
    cuboids = Cuboids(
        categories=t["category"], track_ids=t["track_uuid"],
        sizes_m=sizes, centers_m=centers, rotations=quat_wxyz_to_matrix(quats).reshape(-1, 3, 3))
    return t["timestamp_ns"], cuboids


def find_map_file(root: Path) -> Path | None:
    files = sorted((root / "map").glob("log_map_archive_*.json"))
    return files[0] if files else None


def map_city(path: Path) -> str | None:
    """The city a map archive's name gives (`..._PIT_city_<n>.json` -> "PIT"), or None."""
    match = _MAP_NAME.search(Path(path).name)
    return match.group("city") if match else None


def read_vector_map(path: Path) -> VectorMap:
    """The vector map of a map archive JSON (drivable areas, lane segments, crossings).

    Raises:
        CorruptFileError: not readable JSON.
        FormatError: not a map archive, or an element lacks a key or has a bad value.
    """
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise CorruptFileError(f"{path}: not a readable JSON map archive ({err})") from err
    if not isinstance(data, dict) or "drivable_areas" not in data:
        raise FormatError(f"{path}: expected a map archive with 'drivable_areas'")
    try:
        areas = [_xyz(a["area_boundary"]) for a in data["drivable_areas"].values()]
        lanes = [
            LaneSegment(_typed(s["id"], int), _xyz(s["left_lane_boundary"]), _xyz(s["right_lane_boundary"]),
                        _typed(s.get("left_lane_mark_type", "NONE"), str),
                        _typed(s.get("right_lane_mark_type", "NONE"), str),
                        _typed(s.get("is_intersection", False), bool), _typed(s.get("lane_type", "VEHICLE"), str),
                        tuple(_typed(j, int) for j in s.get("successors") or ()),
                        _neighbor(s.get("left_neighbor_id")), _neighbor(s.get("right_neighbor_id")))
            for s in (data.get("lane_segments") or {}).values()]
        crossings = [(_xyz(c["edge1"]), _xyz(c["edge2"]))
                     for c in (data.get("pedestrian_crossings") or {}).values()]
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as err:
        raise FormatError(f"{path}: malformed map element ({err!r})") from err
    return VectorMap(areas, lanes, crossings, source=str(path))


def _typed(value: object, kind: type) -> object:
    # bool is an int subclass in Python; an id of `true` is as damaged as one of "7".
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise TypeError(f"expected {kind.__name__}, got {value!r}")
    if kind is int and not -(2**63) <= value < 2**63:  # ids end up in int64 arrays
        raise ValueError(f"id {value} does not fit 64 bits")
    return value


def _neighbor(value: object) -> int | None:
    return None if value is None else _typed(value, int)


def _xyz(points: list[dict]) -> np.ndarray:
    rows = [[p["x"], p["y"], p.get("z", 0.0)] for p in points]
    # np.array would turn numeric strings and booleans into numbers silently.
    if any(isinstance(v, bool) or not isinstance(v, int | float) for row in rows for v in row):
        raise TypeError("polyline coordinates must be numbers")
    arr = np.array(rows, dtype=np.float64).reshape(-1, 3)
    if len(arr) < 2 or not np.isfinite(arr).all():
        raise ValueError(f"polyline needs >= 2 finite points, got {len(arr)}")
    return arr


def list_images(root: Path, camera: str) -> tuple[list[Path], np.ndarray]:
    """The camera's image paths and their timestamps (the file names), sorted.

    Raises:
        MissingFileError: the camera has no image folder.
        FormatError: an image is not named by its timestamp.
    """
    folder = root / CAMERAS_DIR / camera
    if not folder.is_dir():
        raise MissingFileError(f"{folder}: no images for camera {camera!r}")
    stamped = []
    for p in folder.iterdir():
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        if not p.stem.isdigit():
            raise FormatError(f"{p}: image name must be its timestamp in ns, e.g. 315966...jpg")
        stamped.append((int(p.stem), p))
    stamped.sort()
    return [p for _, p in stamped], np.array([t for t, _ in stamped], dtype=np.int64)


def load(root: Path, camera: str = DEFAULT_CAMERA, *, require_images: bool = True) -> Sequence:
    """Open an Argoverse 2 sensor log for one camera.

    Args:
        root: the log folder.
        camera: sensor name of the camera.
        require_images: when False, a log without the camera's image folder opens with no
            frames (for `hdmap inspect`: poses, map and annotations are still useful).

    Raises:
        MissingFileError, CorruptFileError, FormatError: see the `read_*` functions; also an
            unknown camera, or (with `require_images`) no image folder for it.
    """
    root = Path(root)
    trajectory = read_trajectory(root)
    cameras = read_cameras(root)
    if camera not in cameras:
        raise FormatError(f"{root / INTRINSICS_FILE}: no camera {camera!r}; "
                          f"the log has {sorted(cameras)}")
    if require_images or (root / CAMERAS_DIR / camera).is_dir():
        paths, stamps = list_images(root, camera)
    else:
        paths, stamps = [], np.zeros(0, dtype=np.int64)
    annotations = None
    if (root / ANNOTATIONS_FILE).is_file():
        ts, rows = read_cuboid_rows(root / ANNOTATIONS_FILE)
        annotations = Annotations.from_rows(ts, rows, trajectory.at, source=str(root / ANNOTATIONS_FILE))
    map_file = find_map_file(root)
    match = _MAP_NAME.search(map_file.name) if map_file else None
    city = match.group("city") if match else "UNKNOWN"
    return Sequence(
        root=root, format=FORMAT, log_id=match.group("log") if match else root.name, city=city, camera=cameras[camera],
        image_paths=paths, timestamps_ns=stamps, trajectory=trajectory, annotations=annotations,
        load_vector_map=(lambda: read_vector_map(map_file)) if map_file else None,
        calibrated_cameras=tuple(sorted(cameras)), image_folder=root / CAMERAS_DIR / camera, cameras=cameras,
        camera_images=lambda name: camera_images(root, name))


def camera_images(root: Path, camera: str) -> tuple[Path, list[Path], np.ndarray]:
    """(image folder, image paths, timestamps) of `camera`; none when it has no folder."""
    folder = root / CAMERAS_DIR / camera
    if not folder.is_dir():
        return folder, [], np.zeros(0, dtype=np.int64)
    return (folder, *list_images(root, camera))


# --- writing (used by the simulator) -------------------------------------------------


def write_trajectory(root: Path, trajectory: Trajectory) -> None:
    q, p = trajectory.quats_wxyz, trajectory.translations_m
    write_table(root / POSES_FILE, {
        "timestamp_ns": trajectory.timestamps_ns, "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2],
        "qz": q[:, 3], "tx_m": p[:, 0], "ty_m": p[:, 1], "tz_m": p[:, 2]})


def write_calibration(root: Path, cameras: list[PinholeCamera]) -> None:
    (root / INTRINSICS_FILE).parent.mkdir(parents=True, exist_ok=True)
    write_table(root / INTRINSICS_FILE, {
        "sensor_name": [c.name for c in cameras],
        **{k: np.array([getattr(c, k) for c in cameras]) for k in ("fx_px", "fy_px", "cx_px", "cy_px")},
        **{f"k{i + 1}": np.array([c.distortion[i] for c in cameras]) for i in range(3)},
        "height_px": np.array([c.height_px for c in cameras], dtype=np.uint16),
        "width_px": np.array([c.width_px for c in cameras], dtype=np.uint16)})
    q = np.array([c.ego_SE3_cam.quat_wxyz for c in cameras])
    t = np.array([c.ego_SE3_cam.translation for c in cameras])
    write_table(root / EXTRINSICS_FILE, {
        "sensor_name": [c.name for c in cameras], "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2],
        "qz": q[:, 3], "tx_m": t[:, 0], "ty_m": t[:, 1], "tz_m": t[:, 2]})


def write_annotations(root: Path, timestamps_ns: np.ndarray, cuboids_ego: Cuboids) -> None:
    q = matrix_to_quat_wxyz(cuboids_ego.rotations).reshape(-1, 4)
    c, s = cuboids_ego.centers_m, cuboids_ego.sizes_m
    write_table(root / ANNOTATIONS_FILE, {
        "timestamp_ns": np.asarray(timestamps_ns, dtype=np.int64),
        "track_uuid": list(cuboids_ego.track_ids), "category": list(cuboids_ego.categories),
        "length_m": s[:, 0], "width_m": s[:, 1], "height_m": s[:, 2],
        "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
        "tx_m": c[:, 0], "ty_m": c[:, 1], "tz_m": c[:, 2],
        "num_interior_pts": np.full(len(c), 100, dtype=np.int64)})


def write_vector_map(root: Path, log_id: str, city: str, vector_map: VectorMap) -> Path:
    def pts(a: np.ndarray) -> list[dict]:
        return [{"x": round(float(x), 4), "y": round(float(y), 4), "z": round(float(z), 4)}
                for x, y, z in a]

    predecessors: dict[int, list[int]] = {}
    for s in vector_map.lane_segments:
        for j in s.successors:
            predecessors.setdefault(j, []).append(s.id)
    data = {
        "drivable_areas": {str(i): {"area_boundary": pts(a), "id": i}
                           for i, a in enumerate(vector_map.drivable_areas)},
        "lane_segments": {str(s.id): {
            "id": s.id, "is_intersection": s.is_intersection, "lane_type": s.lane_type,
            "left_lane_boundary": pts(s.left_boundary_m), "left_lane_mark_type": s.left_mark_type,
            "right_lane_boundary": pts(s.right_boundary_m),
            "right_lane_mark_type": s.right_mark_type, "successors": list(s.successors),
            "predecessors": predecessors.get(s.id, []),
            "right_neighbor_id": s.right_neighbor_id, "left_neighbor_id": s.left_neighbor_id}
            for s in vector_map.lane_segments},
        "pedestrian_crossings": {str(i): {"edge1": pts(e1), "edge2": pts(e2), "id": i}
                                 for i, (e1, e2) in enumerate(vector_map.pedestrian_crossings)},
    }
    folder = root / "map"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"log_map_archive_{log_id}____{city}_city_0.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)
    return path
