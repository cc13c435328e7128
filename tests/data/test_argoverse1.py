"""The Argoverse 1 tracking-log reader on the shared AV1 test log.

The log has three poses (timestamps 0, 1, 2 ns), four tiny 200 x 125 placeholder images
per camera (timestamps 0..3 ns) and three annotated sweeps of two boxes each.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from hdmap.data import argoverse1
from hdmap.errors import CorruptFileError, FormatError, MissingFileError
from hdmap.geometry.geo import GeoReference

# ring_front_center of vehicle_calibration_info.json
FX = 1392.1069298937407
CX, CY = 980.1759848618066, 604.3534182680304


def test_load_sequence(av1_log):
    seq = argoverse1.load(av1_log)
    assert seq.format == "argoverse1"
    assert seq.log_id == "1"
    assert seq.city == "PIT"
    assert seq.georeference == GeoReference.for_city("PIT")
    assert len(seq) == 4
    np.testing.assert_array_equal(seq.timestamps_ns, [0, 1, 2, 3])
    assert [p.name for p in seq.image_paths] == [f"ring_front_center_{i}.jpg" for i in range(4)]
    assert seq.vector_map is None  # AV1 maps live outside the logs


def test_camera_calibration(av1_log):
    seq = argoverse1.load(av1_log)
    cam = seq.camera
    assert cam.name == "ring_front_center"
    assert cam.size == (1920, 1200)
    assert cam.fx_px == pytest.approx(FX) and cam.fy_px == pytest.approx(FX)
    assert (cam.cx_px, cam.cy_px) == pytest.approx((CX, CY))
    assert cam.distortion == pytest.approx((-0.1720396447593493, 0.11689572230654095,
                                            -0.02511932396889168))
    np.testing.assert_allclose(cam.ego_SE3_cam.translation,
                               [1.6519358245144808, -0.0005354981581146487, 1.3613890006792675])
    assert cam.ego_SE3_cam.rotation[0, 2] > 0.99  # optical axis forward
    cameras = argoverse1.read_cameras(av1_log)
    assert len(cameras) == 9
    assert cameras["stereo_front_left"].size == (2464, 2056)
    assert cameras["ring_side_left"].size == (1920, 1200)


def test_poses(av1_log):
    traj = argoverse1.read_trajectory(av1_log)
    np.testing.assert_array_equal(traj.timestamps_ns, [0, 1, 2])
    # rotation [w, x, y, z] = [0, 1, 0, 0]: 180 deg about x.
    p0 = traj.at(0)
    np.testing.assert_allclose(p0.rotation, np.diag([1, -1, -1]), atol=1e-12)
    np.testing.assert_allclose(p0.translation, [1, 0, 0])
    p1 = traj.at(1)
    np.testing.assert_allclose(p1.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(p1.translation, [2, 0, 0])


def test_frames(av1_log):
    seq = argoverse1.load(av1_log)
    frames = list(seq.frames())
    assert [f.index for f in frames] == [0, 1, 2, 3] and seq.skipped == []
    f = frames[0]
    assert f.image.shape == (125, 200, 3)
    cam = f.camera
    assert cam.size == (200, 125) and cam.distortion == seq.camera.distortion  # used as published
    s = 200 / 1920
    assert cam.fx_px == pytest.approx(FX * s)
    assert cam.cx_px == pytest.approx((CX + 0.5) * s - 0.5)
    assert cam.cy_px == pytest.approx((CY + 0.5) * 125 / 1200 - 0.5)
    np.testing.assert_allclose(f.city_SE3_ego.translation, [1, 0, 0])
    # Frame 3 (3 ns) is 1 ns past the last pose: held at the pose of 2 ns, which is
    # rotation [0, 0, 1, 0] (180 deg about y) at (2, 1, 0).
    np.testing.assert_allclose(frames[3].city_SE3_ego.rotation, np.diag([-1, 1, -1]), atol=1e-12)
    np.testing.assert_allclose(frames[3].city_SE3_ego.translation, [2, 1, 0])


def test_annotations(av1_log):
    seq = argoverse1.load(av1_log)
    ann = seq.annotations
    assert len(ann) == 3
    assert len(ann.cuboids_city) == 6
    cub = seq.cuboids_at(1)
    assert sorted(cub.track_ids) == ["00000000-0000-0000-0000-000000000000",
                                     "00000000-0000-0000-0000-000000000001"]
    assert list(cub.categories) == ["REGULAR_VEHICLE"] * 2  # AV1 "VEHICLE"
    order = np.argsort(cub.track_ids)
    np.testing.assert_allclose(cub.centers_m[order], [[0, 0, 0], [2, 2, 0]], atol=1e-12)
    np.testing.assert_allclose(cub.sizes_m, 2.0)
    # In the city frame: the ego pose at 1 ns is the identity moved to (2, 0, 0).
    city = ann.city_cuboids_at(1)
    np.testing.assert_allclose(np.sort(city.centers_m[:, 0]), [2, 4])
    # At 0 ns the pose is 180 deg about x at (1, 0, 0): ego (2, 2, 0) is city (3, -2, 0).
    city0 = ann.city_cuboids_at(0)
    k = list(city0.track_ids).index("00000000-0000-0000-0000-000000000001")
    np.testing.assert_allclose(city0.centers_m[k], [3, -2, 0], atol=1e-12)


def test_info(av1_log):
    info = argoverse1.load(av1_log).info()
    assert info.path == str(av1_log)
    assert info.format == "argoverse1"
    assert info.log_id == "1" and info.city == "PIT"
    assert info.camera == "ring_front_center"
    assert info.calibrated_size == (1920, 1200)
    assert info.image_size == (200, 125)  # the test log's placeholder images
    assert info.num_frames == 4
    assert info.duration_s == pytest.approx(3e-9)
    # (1, 0, 0) -> (2, 0, 0) -> (2, 1, 0)
    assert info.path_length_m == pytest.approx(2.0)
    assert not info.has_map and info.has_annotations and info.georeferenced


def test_stereo_camera_placeholder_has_wrong_aspect_ratio(av1_log):
    # stereo_front_left is 2464 x 2056; the placeholders are 200 x 125.
    seq = argoverse1.load(av1_log, camera="stereo_front_left")
    assert seq.camera.size == (2464, 2056)
    with pytest.raises(CorruptFileError, match="2464x2056") as err:
        seq.frame(0)
    assert str(seq.image_paths[0]) in str(err.value)
    assert list(seq.frames()) == []
    assert [s.index for s in seq.skipped] == [0, 1, 2, 3]


# --- bad inputs -------------------------------------------------------------------------


def test_unknown_camera(av1_log):
    with pytest.raises(FormatError, match="no_such_camera") as err:
        argoverse1.load(av1_log, camera="no_such_camera")
    assert str(av1_log / "vehicle_calibration_info.json") in str(err.value)


def test_malformed_pose_json(av1_copy):
    path = av1_copy / "poses" / "city_SE3_egovehicle_1.json"
    path.write_text('{"rotation": [1, 0, 0, 0], "translation": [2, 0')
    with pytest.raises(CorruptFileError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_pose_json_missing_a_key(av1_copy):
    path = av1_copy / "poses" / "city_SE3_egovehicle_2.json"
    path.write_text(json.dumps({"rotation": [1, 0, 0, 0]}))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_pose_json_with_short_rotation(av1_copy):
    path = av1_copy / "poses" / "city_SE3_egovehicle_0.json"
    path.write_text(json.dumps({"rotation": [1, 0, 0], "translation": [0, 0, 0]}))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_zero_pose_quaternion(av1_copy):
    path = av1_copy / "poses" / "city_SE3_egovehicle_0.json"
    path.write_text(json.dumps({"rotation": [0, 0, 0, 0], "translation": [0, 0, 0]}))
    with pytest.raises(FormatError, match="quaternion") as err:
        argoverse1.load(av1_copy)
    assert str(av1_copy / "poses") in str(err.value)


def test_missing_poses(av1_copy):
    for f in (av1_copy / "poses").iterdir():
        f.unlink()
    with pytest.raises(MissingFileError) as err:
        argoverse1.load(av1_copy)
    assert str(av1_copy / "poses") in str(err.value)


def test_bad_pose_file_name(av1_copy):
    bad = av1_copy / "poses" / "city_SE3_egovehicle_latest.json"
    bad.write_text(json.dumps({"rotation": [1, 0, 0, 0], "translation": [0, 0, 0]}))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(bad) in str(err.value)


def test_missing_city_info(av1_copy):
    path = av1_copy / "city_info.json"
    path.unlink()
    with pytest.raises(MissingFileError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_city_info_without_city(av1_copy):
    path = av1_copy / "city_info.json"
    path.write_text(json.dumps({"name": "PIT"}))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_malformed_calibration(av1_copy):
    path = av1_copy / "vehicle_calibration_info.json"
    data = json.loads(path.read_text())
    del data["camera_data_"][0]["value"]["focal_length_x_px_"]
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match="focal_length_x_px_") as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_truncated_calibration(av1_copy):
    path = av1_copy / "vehicle_calibration_info.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(CorruptFileError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_malformed_annotation_label(av1_copy):
    path = av1_copy / "per_sweep_annotations_amodal" / "tracked_object_labels_1.json"
    labels = json.loads(path.read_text())
    del labels[0]["center"]
    path.write_text(json.dumps(labels))
    with pytest.raises(FormatError, match="center") as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_corrupt_jpeg(av1_copy, caplog):
    bad = av1_copy / "ring_front_center" / "ring_front_center_2.jpg"
    bad.write_bytes(b"garbage")
    seq = argoverse1.load(av1_copy)
    assert [f.index for f in seq.frames()] == [0, 1, 3]
    assert seq.skipped[0].index == 2 and seq.skipped[0].path == str(bad)
    with pytest.raises(CorruptFileError) as err:
        seq.frame(2)
    assert str(bad) in str(err.value)


def test_unknown_label_class_maps_to_other(av1_copy):
    path = av1_copy / "per_sweep_annotations_amodal" / "tracked_object_labels_0.json"
    labels = json.loads(path.read_text())
    labels[1]["label_class"] = "UFO"
    labels[0]["label_class"] = "PEDESTRIAN"
    path.write_text(json.dumps(labels))
    cub = argoverse1.load(av1_copy).cuboids_at(0)
    assert sorted(cub.categories) == ["OTHER", "PEDESTRIAN"]


# --- the fault matrix: values a damaged file can hold ----------------------------------


def _edit_json(path, edit) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))  # NaN is written as NaN, which json reads back


@pytest.mark.parametrize("pose", [
    {"rotation": [1, 0, 0, 0], "translation": [float("nan"), 0, 0]},
    {"rotation": [float("nan"), 0, 0, 0], "translation": [0, 0, 0]},
    {"rotation": [2, 0, 0, 0], "translation": [0, 0, 0]},
], ids=["nan translation", "nan rotation", "non-unit rotation"])
def test_bad_pose_values(av1_copy, pose):
    path = av1_copy / "poses" / "city_SE3_egovehicle_1.json"
    path.write_text(json.dumps(pose))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(av1_copy / "poses") in str(err.value)


def test_pose_values_as_text(av1_copy):
    # np.asarray(..., float) would parse these silently.
    path = av1_copy / "poses" / "city_SE3_egovehicle_1.json"
    path.write_text(json.dumps({"rotation": ["1", "0", "0", "0"], "translation": [2, 0, 0]}))
    with pytest.raises(FormatError, match="expected a number") as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_city_name_of_the_wrong_type(av1_copy):
    path = av1_copy / "city_info.json"
    path.write_text(json.dumps({"city_name": ["PIT"]}))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("edit", [
    lambda v: v.update(focal_length_x_px_="1392.1"),
    lambda v: v.update(distortion_coefficients_=[float("nan"), 0, 0]),
    lambda v: v["vehicle_SE3_camera_"].update(translation=[0, float("inf"), 0]),
    lambda v: v["vehicle_SE3_camera_"]["rotation"].update(coefficients=[0, 0, 0, 0]),
], ids=["text focal length", "nan distortion", "inf translation", "zero rotation"])
def test_bad_calibration_values(av1_copy, edit):
    path = av1_copy / "vehicle_calibration_info.json"
    _edit_json(path, lambda d: edit(d["camera_data_"][0]["value"]))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy, camera=json.loads(path.read_text())["camera_data_"][0]["key"][10:])
    assert str(path) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("edit", [
    lambda o: o.update(length=float("nan")), lambda o: o.update(width=-2),
    lambda o: o.update(height="2"), lambda o: o["rotation"].update(w=5.0),
    lambda o: o.update(track_label_uuid=7),
], ids=["nan size", "negative size", "text size", "non-unit rotation", "numeric track id"])
def test_bad_label_values(av1_copy, edit):
    path = av1_copy / "per_sweep_annotations_amodal" / "tracked_object_labels_1.json"
    _edit_json(path, lambda labels: edit(labels[0]))
    with pytest.raises(FormatError) as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_label_file_that_is_not_a_list(av1_copy):
    path = av1_copy / "per_sweep_annotations_amodal" / "tracked_object_labels_0.json"
    path.write_text(json.dumps({"label_class": "VEHICLE"}))
    with pytest.raises(FormatError, match="list of object labels") as err:
        argoverse1.load(av1_copy)
    assert str(path) in str(err.value)


def test_truncated_jpeg_is_skipped(av1_copy):
    bad = av1_copy / "ring_front_center" / "ring_front_center_1.jpg"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    seq = argoverse1.load(av1_copy)
    assert [f.index for f in seq.frames()] == [0, 2, 3]
    assert [(s.index, s.kind) for s in seq.skipped] == [(1, "truncated_image")]


def test_log_without_images_opens_when_allowed(av1_copy):
    for f in (av1_copy / "ring_front_center").iterdir():
        f.unlink()
    (av1_copy / "ring_front_center").rmdir()
    with pytest.raises(MissingFileError):
        argoverse1.load(av1_copy)
    seq = argoverse1.load(av1_copy, require_images=False)
    assert len(seq) == 0 and list(seq.frames()) == []
    info = seq.info()
    assert not info.has_images and info.num_frames == 0 and info.image_size is None
    assert info.num_poses == 3 and info.poses_path_length_m == pytest.approx(2.0)
    assert info.poses_tilted == 2            # the test log's poses 0 and 2 are turned 180 degrees
    assert info.annotation_sweeps == 3 and info.annotation_cuboids == 6
    assert info.map_drivable_areas is None
