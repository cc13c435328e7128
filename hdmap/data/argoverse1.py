"""Argoverse 1 tracking logs, read into a `Sequence`.

Layout of `<log_id>/`:
    city_info.json                       {"city_name": "PIT"}
    vehicle_calibration_info.json        camera_data_: [{key: "image_raw_<camera>", value: ...}]
    poses/city_SE3_egovehicle_<ts>.json  {rotation: [w, x, y, z], translation: [x, y, z]}
    <camera>/<camera>_<ts>.jpg
    per_sweep_annotations_amodal/tracked_object_labels_<ts>.json

Argoverse 1 keeps its vector maps per city outside the logs, so these logs have no map.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hdmap.data.annotations import Annotations
from hdmap.data.records import Cuboids
from hdmap.data.sequence import Sequence
from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3, quat_wxyz_to_matrix
from hdmap.geometry.trajectory import Trajectory

FORMAT = "argoverse1"
DEFAULT_CAMERA = "ring_front_center"
CALIBRATION_FILE = "vehicle_calibration_info.json"
CITY_FILE = "city_info.json"
# Image sizes of the Argoverse 1 cameras (not stored in the calibration file).
CAMERA_SIZES = {"stereo_front_left": (2464, 2056), "stereo_front_right": (2464, 2056)}
RING_CAMERA_SIZE = (1920, 1200)

# Argoverse 1 label classes -> Argoverse 2 category names, so one class table serves both.
AV1_TO_AV2_CATEGORY = {
    "VEHICLE": "REGULAR_VEHICLE", "LARGE_VEHICLE": "LARGE_VEHICLE", "BUS": "BUS",
    "TRAILER": "VEHICULAR_TRAILER", "SCHOOL_BUS": "SCHOOL_BUS", "EMERGENCY_VEHICLE": "REGULAR_VEHICLE",
    "MOTORCYCLE": "MOTORCYCLE", "MOPED": "MOTORCYCLE", "BICYCLE": "BICYCLE",
    "BICYCLIST": "BICYCLIST", "MOTORCYCLIST": "MOTORCYCLIST", "PEDESTRIAN": "PEDESTRIAN",
    "STROLLER": "STROLLER", "WHEELCHAIR": "WHEELCHAIR", "ON_ROAD_OBSTACLE": "CONSTRUCTION_CONE",
    "ANIMAL": "ANIMAL", "OTHER_MOVER": "OTHER",
}


def is_argoverse1_log(root: Path) -> bool:
    return (root / CALIBRATION_FILE).is_file() or (root / "poses").is_dir()


def _read_json(path: Path) -> object:
    if not path.is_file():
        raise MissingFileError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CorruptFileError(f"{path}: not readable JSON ({err})") from err


def _stamp(path: Path, prefix: str) -> int:
    rest = path.stem[len(prefix):]
    if not rest.isdigit():
        raise FormatError(f"{path}: expected a name {prefix}<timestamp_ns>{path.suffix}")
    return int(rest)


def read_trajectory(root: Path) -> Trajectory:
    folder = root / "poses"
    prefix = "city_SE3_egovehicle_"
    files = sorted(folder.glob(prefix + "*.json"), key=lambda p: _stamp(p, prefix))
    if not files:
        raise MissingFileError(f"{folder}: no {prefix}<ts>.json pose files")
    stamps, quats, trans = [], [], []
    for f in files:
        data = _read_json(f)
        try:
            q = np.asarray(data["rotation"], dtype=np.float64).reshape(4)
            t = np.asarray(data["translation"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{f}: expected {{rotation: [w, x, y, z], translation: [x, y, z]}}") from err
        stamps.append(_stamp(f, prefix))
        quats.append(q)
        trans.append(t)
    return Trajectory(np.array(stamps), np.array(quats), np.array(trans), source=str(folder))


def read_cameras(root: Path) -> dict[str, PinholeCamera]:
    path = root / CALIBRATION_FILE
    data = _read_json(path)
    cameras = {}
    try:
        for entry in data["camera_data_"]:
            name = entry["key"].removeprefix("image_raw_")
            v = entry["value"]
            pose = v["vehicle_SE3_camera_"]
            ego_SE3_cam = SE3.from_quat_wxyz(pose["rotation"]["coefficients"], pose["translation"])
            k = list(v.get("distortion_coefficients_", [0.0, 0.0, 0.0])) + [0.0, 0.0, 0.0]
            width, height = CAMERA_SIZES.get(name, RING_CAMERA_SIZE)
            cameras[name] = PinholeCamera(
                name, v["focal_length_x_px_"], v["focal_length_y_px_"], v["focal_center_x_px_"],
                v["focal_center_y_px_"], width, height, ego_SE3_cam, tuple(k[:3]))
    except (KeyError, TypeError, ValueError) as err:
        raise FormatError(f"{path}: malformed camera calibration ({err!r})") from err
    return cameras


def list_images(root: Path, camera: str) -> tuple[list[Path], np.ndarray]:
    folder = root / camera
    if not folder.is_dir():
        raise MissingFileError(f"{folder}: no images for camera {camera!r}")
    prefix = camera + "_"
    stamped = sorted((_stamp(p, prefix), p) for p in folder.glob(prefix + "*.jpg"))
    return [p for _, p in stamped], np.array([t for t, _ in stamped], dtype=np.int64)


def read_cuboid_rows(root: Path) -> tuple[np.ndarray, Cuboids] | None:
    folder = root / "per_sweep_annotations_amodal"
    prefix = "tracked_object_labels_"
    files = sorted(folder.glob(prefix + "*.json"))
    if not files:
        return None
    stamps, cats, ids, sizes, centers, quats = [], [], [], [], [], []
    for f in files:
        labels = _read_json(f)
        try:
            for obj in labels:
                stamps.append(_stamp(f, prefix))
                cats.append(AV1_TO_AV2_CATEGORY.get(obj["label_class"], "OTHER"))
                ids.append(str(obj["track_label_uuid"]))
                sizes.append([obj["length"], obj["width"], obj["height"]])
                c, r = obj["center"], obj["rotation"]
                centers.append([c["x"], c["y"], c["z"]])
                quats.append([r["w"], r["x"], r["y"], r["z"]])
        except (KeyError, TypeError) as err:
            raise FormatError(f"{f}: malformed object label ({err!r})") from err
    q = np.array(quats, dtype=np.float64).reshape(-1, 4)
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    if not np.isfinite(q).all() or (norms < 1e-9).any():
        raise FormatError(f"{folder}: object rotations must be finite, non-zero quaternions")
    cuboids = Cuboids(np.array(cats, dtype=object), np.array(ids, dtype=object),
                      np.array(sizes, dtype=np.float64).reshape(-1, 3),
                      np.array(centers, dtype=np.float64).reshape(-1, 3),
                      quat_wxyz_to_matrix(q / norms).reshape(-1, 3, 3))
    return np.array(stamps, dtype=np.int64), cuboids


def load(root: Path, camera: str = DEFAULT_CAMERA) -> Sequence:
    """Open an Argoverse 1 tracking log for one camera."""
    root = Path(root)
    city_info = _read_json(root / CITY_FILE)
    if not isinstance(city_info, dict) or "city_name" not in city_info:
        raise FormatError(f"{root / CITY_FILE}: expected {{\"city_name\": ...}}")
    trajectory = read_trajectory(root)
    cameras = read_cameras(root)
    if camera not in cameras:
        raise FormatError(f"{root / CALIBRATION_FILE}: no camera {camera!r}; "
                          f"the log has {sorted(cameras)}")
    paths, stamps = list_images(root, camera)
    rows = read_cuboid_rows(root)
    annotations = Annotations.from_rows(*rows, trajectory.at) if rows else None
    return Sequence(
        root=root, format=FORMAT, log_id=root.name, city=str(city_info["city_name"]).upper(),
        camera=cameras[camera], image_paths=paths, timestamps_ns=stamps, trajectory=trajectory,
        annotations=annotations)
