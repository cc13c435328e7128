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
from hdmap.data.records import Cuboids, check_boxes, check_unit_quaternions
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
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise CorruptFileError(f"{path}: not readable JSON ({err})") from err


def _numbers(value: object, n: int) -> np.ndarray:
    """A JSON list of `n` numbers as float64 (np.asarray alone accepts numeric strings)."""
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"expected a list of {n} numbers, got {value!r}")
    return np.array([_number(v) for v in value], dtype=np.float64)


def _number(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"expected a number, got {value!r}")
    return float(value)  # OverflowError for an int beyond float range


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
            q = _numbers(data["rotation"], 4)
            t = _numbers(data["translation"], 3)
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise FormatError(f"{f}: expected {{rotation: [w, x, y, z], translation: [x, y, z]}} "
                              f"({err!r})") from err
        stamps.append(_stamp(f, prefix))
        quats.append(check_unit_quaternions(q, str(f))[0])
        trans.append(t)
    return Trajectory(np.array(stamps), np.array(quats), np.array(trans), source=str(folder))


def read_cameras(root: Path) -> dict[str, PinholeCamera]:
    """All cameras of vehicle_calibration_info.json, by name (without "image_raw_").

    Raises:
        MissingFileError, CorruptFileError: the file is absent or not JSON.
        FormatError: an entry lacks a key or has an invalid value.
    """
    path = root / CALIBRATION_FILE
    data = _read_json(path)
    cameras = {}
    try:
        for entry in data["camera_data_"]:
            key = entry["key"]
            if not isinstance(key, str):
                raise TypeError(f"camera key must be a string, got {key!r}")
            name = key.removeprefix("image_raw_")
            v = entry["value"]
            pose = v["vehicle_SE3_camera_"]
            q = check_unit_quaternions(_numbers(pose["rotation"]["coefficients"], 4), f"{path} ({name})")[0]
            translation = _numbers(pose["translation"], 3)
            if not np.isfinite(translation).all():
                raise ValueError(f"camera {name!r} has translation {translation.tolist()}; expected finite values")
            ego_SE3_cam = SE3.from_quat_wxyz(q, translation)
            k = v.get("distortion_coefficients_", [0.0, 0.0, 0.0])
            if not isinstance(k, list):
                raise TypeError(f"distortion_coefficients_ must be a list, got {k!r}")
            k = [_number(c) for c in k[:3]] + [0.0] * max(0, 3 - len(k))
            if not np.isfinite(k).all():
                raise ValueError(f"distortion coefficients must be finite, got {k}")
            width, height = CAMERA_SIZES.get(name, RING_CAMERA_SIZE)
            cameras[name] = PinholeCamera(
                name, _number(v["focal_length_x_px_"]), _number(v["focal_length_y_px_"]),
                _number(v["focal_center_x_px_"]), _number(v["focal_center_y_px_"]), width, height,
                ego_SE3_cam, (k[0], k[1], k[2]))
    except (KeyError, TypeError, ValueError, OverflowError) as err:
        # FormatError is a ValueError: messages of SE3/PinholeCamera get the file named here.
        raise FormatError(f"{path}: malformed camera calibration ({err!r})") from err
    return cameras


def list_images(root: Path, camera: str) -> tuple[list[Path], np.ndarray]:
    """The camera's image paths and their timestamps (from the names), sorted.

    Raises:
        MissingFileError: the camera has no image folder.
        FormatError: an image name does not end in its timestamp.
    """
    folder = root / camera
    if not folder.is_dir():
        raise MissingFileError(f"{folder}: no images for camera {camera!r}")
    prefix = camera + "_"
    stamped = sorted((_stamp(p, prefix), p) for p in folder.glob(prefix + "*.jpg"))
    return [p for _, p in stamped], np.array([t for t, _ in stamped], dtype=np.int64)


def read_cuboid_rows(root: Path) -> tuple[np.ndarray, Cuboids] | None:
    """(timestamps (N,), cuboids in the ego frame of their sweep) of the per-sweep labels;
    None when the log has no label files.

    Raises:
        CorruptFileError: a label file is not JSON.
        FormatError: a label lacks a key or has an invalid value.
    """
    folder = root / "per_sweep_annotations_amodal"
    prefix = "tracked_object_labels_"
    files = sorted(folder.glob(prefix + "*.json"))
    if not files:
        return None
    stamps, cats, ids, sizes, centers, quats = [], [], [], [], [], []
    for f in files:
        labels = _read_json(f)
        if not isinstance(labels, list):
            raise FormatError(f"{f}: expected a list of object labels")
        stamp = _stamp(f, prefix)
        first = len(quats)
        try:
            for obj in labels:
                label = obj["label_class"]
                track = obj["track_label_uuid"]
                if not isinstance(label, str) or not isinstance(track, str):
                    raise TypeError(f"label_class and track_label_uuid must be strings, got {label!r}, {track!r}")
                c, r = obj["center"], obj["rotation"]
                size = [_number(obj[k]) for k in ("length", "width", "height")]
                center = [_number(c[k]) for k in ("x", "y", "z")]
                quat = [_number(r[k]) for k in ("w", "x", "y", "z")]
                stamps.append(stamp)
                cats.append(AV1_TO_AV2_CATEGORY.get(label, "OTHER"))
                ids.append(track)
                sizes.append(size)
                centers.append(center)
                quats.append(quat)
        except (KeyError, TypeError, OverflowError) as err:
            raise FormatError(f"{f}: malformed object label ({err!r})") from err
        check_boxes(np.array(sizes[first:]).reshape(-1, 3), np.array(centers[first:]).reshape(-1, 3), str(f))
        check_unit_quaternions(np.array(quats[first:]), str(f))
    q = check_unit_quaternions(np.array(quats, dtype=np.float64), str(folder))
    cuboids = Cuboids(np.array(cats, dtype=object), np.array(ids, dtype=object),
                      np.array(sizes, dtype=np.float64).reshape(-1, 3),
                      np.array(centers, dtype=np.float64).reshape(-1, 3),
                      quat_wxyz_to_matrix(q).reshape(-1, 3, 3))
    return np.array(stamps, dtype=np.int64), cuboids


def load(root: Path, camera: str = DEFAULT_CAMERA, *, require_images: bool = True) -> Sequence:
    """Open an Argoverse 1 tracking log for one camera.

    Args:
        root: the log folder.
        camera: camera name, e.g. "ring_front_center".
        require_images: when False, a log without the camera's image folder opens with no
            frames (for `hdmap inspect`).

    Raises:
        MissingFileError, CorruptFileError, FormatError: a file is absent, unreadable or
            malformed; also an unknown camera, or (with `require_images`) no images for it.
    """
    root = Path(root)
    city_info = _read_json(root / CITY_FILE)
    if not isinstance(city_info, dict) or not isinstance(city_info.get("city_name"), str):
        raise FormatError(f"{root / CITY_FILE}: expected {{\"city_name\": \"<city code>\"}}")
    trajectory = read_trajectory(root)
    cameras = read_cameras(root)
    if camera not in cameras:
        raise FormatError(f"{root / CALIBRATION_FILE}: no camera {camera!r}; "
                          f"the log has {sorted(cameras)}")
    if require_images or (root / camera).is_dir():
        paths, stamps = list_images(root, camera)
    else:
        paths, stamps = [], np.zeros(0, dtype=np.int64)
    rows = read_cuboid_rows(root)
    annotations = (Annotations.from_rows(*rows, trajectory.at, source=str(root / "per_sweep_annotations_amodal"))
                   if rows else None)
    return Sequence(
        root=root, format=FORMAT, log_id=root.name, city=city_info["city_name"].upper(),
        camera=cameras[camera], image_paths=paths, timestamps_ns=stamps, trajectory=trajectory,
        annotations=annotations, calibrated_cameras=tuple(sorted(cameras)), image_folder=root / camera,
        cameras=cameras, camera_images=lambda name: camera_images(root, name))


def camera_images(root: Path, camera: str) -> tuple[Path, list[Path], np.ndarray]:
    """(image folder, image paths, timestamps) of `camera`; none when it has no folder."""
    folder = root / camera
    if not folder.is_dir():
        return folder, [], np.zeros(0, dtype=np.int64)
    return (folder, *list_images(root, camera))
