"""The Argoverse 2 sensor-log reader (and writer) on the shared AV2 log.

The shared log has no images; `av2_copy` (conftest) copies it into tmp_path and adds
three small ring_front_center JPEGs.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from scipy.spatial.transform import Rotation

from hdmap.data import argoverse2
from hdmap.data.records import Cuboids, LaneSegment, VectorMap
from hdmap.data.sequence import SKIP_KINDS, TruncatedImageError
from hdmap.errors import CorruptFileError, FormatError, MissingFileError, PoseError
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.geometry.trajectory import Trajectory

FULL_W, FULL_H = 1550, 2048
NUM_POSES = 2706
NUM_SWEEPS = 156
NUM_CUBOID_ROWS = 11364


def raw(path: Path) -> dict[str, np.ndarray]:
    """A feather table read with pyarrow alone, independent of the reader under test."""
    return {k: np.asarray(v) for k, v in feather.read_table(path).to_pydict().items()}


def rewrite(path: Path, edit) -> None:
    table = feather.read_table(path)
    cols = {k: np.asarray(v) for k, v in table.to_pydict().items()}
    cols = edit(cols)
    feather.write_feather(pa.table(cols), path)


def quat_matrix(qw, qx, qy, qz) -> np.ndarray:
    return Rotation.from_quat([qx, qy, qz, qw]).as_matrix()


def angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(r_a.T @ r_b).magnitude()))


# --- the shared log, read directly ----------------------------------------------------


def test_reads_all_poses(av2_log):
    traj = argoverse2.read_trajectory(av2_log)
    rows = raw(av2_log / "city_SE3_egovehicle.feather")
    assert len(traj) == NUM_POSES
    np.testing.assert_array_equal(traj.timestamps_ns, rows["timestamp_ns"])
    assert traj.start_ns == 315966253572412942 and traj.end_ns == 315966269522412935
    np.testing.assert_allclose(traj.translations_m[0], [5172.668216028519, 2419.102799750701,
                                                        66.92979846582436])
    i = 1234
    pose = traj.at(int(rows["timestamp_ns"][i]))
    np.testing.assert_allclose(pose.translation, [rows["tx_m"][i], rows["ty_m"][i], rows["tz_m"][i]])
    np.testing.assert_allclose(
        pose.rotation, quat_matrix(rows["qw"][i], rows["qx"][i], rows["qy"][i], rows["qz"][i]),
        atol=1e-12)
    assert str(av2_log / "city_SE3_egovehicle.feather") in traj.source


def test_reads_cameras(av2_cameras):
    assert sorted(av2_cameras) == sorted([
        "ring_front_center", "ring_front_left", "ring_front_right", "ring_rear_left",
        "ring_rear_right", "ring_side_left", "ring_side_right", "stereo_front_left",
        "stereo_front_right"])  # the two lidars have extrinsics only
    cam = av2_cameras["ring_front_center"]
    assert cam.size == (FULL_W, FULL_H)  # portrait
    assert cam.fx_px == pytest.approx(1776.0414843455) and cam.cy_px == pytest.approx(1013.5243245107571)
    assert cam.distortion == pytest.approx((-0.24073199487285743, -0.21224344364217385,
                                            0.32590167193407427))
    np.testing.assert_allclose(cam.ego_SE3_cam.translation,
                               [1.6350176513238963, 0.0026764466473251165, 1.3979667966613305])
    np.testing.assert_allclose(
        cam.ego_SE3_cam.rotation,
        quat_matrix(0.5016454083000883, -0.49861992463738697, 0.5010700093854159, -0.4986570973931321),
        atol=1e-12)
    assert av2_cameras["ring_front_left"].size == (2048, 1550)  # landscape


def test_reads_vector_map(av2_vector_map, av2_log):
    vm = av2_vector_map
    assert len(vm.drivable_areas) == 13
    assert len(vm.lane_segments) == 183
    assert len(vm.pedestrian_crossings) == 11
    assert all(a.ndim == 2 and a.shape[1] == 3 and len(a) >= 3 for a in vm.drivable_areas)
    lane = vm.lane_segments[0]
    assert isinstance(lane, LaneSegment) and lane.left_boundary_m.shape[1] == 3
    assert all(e1.shape[1] == 3 and e2.shape[1] == 3 for e1, e2 in vm.pedestrian_crossings)
    assert vm.source.endswith("log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json")
    # The map is in the city frame around the ego trajectory (x ~ 5100, y ~ 2400).
    pts = np.concatenate(vm.drivable_areas)
    assert 4800 < pts[:, 0].mean() < 5500 and 2000 < pts[:, 1].mean() < 2800


def test_reads_cuboid_rows(av2_log):
    stamps, rows = argoverse2.read_cuboid_rows(av2_log / "annotations.feather")
    assert len(rows) == len(stamps) == NUM_CUBOID_ROWS
    assert len(np.unique(stamps)) == NUM_SWEEPS
    assert (rows.categories == "REGULAR_VEHICLE").sum() == 6766
    assert (rows.categories == "PEDESTRIAN").sum() == 2073
    dets = np.linalg.det(rows.rotations)
    np.testing.assert_allclose(dets, 1.0, atol=1e-9)


# --- a copy with images ----------------------------------------------------------------


def test_load_sequence(av2_copy):
    seq = argoverse2.load(av2_copy.root)
    assert seq.format == "argoverse2"
    assert seq.log_id == "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    assert seq.city == "PIT"
    assert seq.georeference == GeoReference.for_city("PIT")
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.timestamps_ns, av2_copy.image_timestamps_ns)
    assert seq.image_paths == [av2_copy.image_path(i) for i in range(3)]
    assert seq.camera.name == "ring_front_center" and seq.camera.size == (FULL_W, FULL_H)
    assert len(seq.trajectory) == NUM_POSES
    assert len(seq.annotations) == NUM_SWEEPS
    assert len(seq.annotations.cuboids_city) == NUM_CUBOID_ROWS
    vm = seq.vector_map
    assert (len(vm.drivable_areas), len(vm.lane_segments), len(vm.pedestrian_crossings)) == (13, 183, 11)
    assert seq.vector_map is vm  # loaded once


def test_frame_image_and_rescaled_camera(av2_copy):
    seq = argoverse2.load(av2_copy.root)
    frame = seq.frame(0)
    w, h = av2_copy.image_size
    assert frame.image.shape == (h, w, 3) and frame.image.dtype == np.uint8
    assert frame.index == 0 and frame.timestamp_ns == av2_copy.image_timestamps_ns[0]
    # RGB order: the JPEG was written as RGB (200, 30, 40), and is used as stored.
    np.testing.assert_allclose(frame.image[[0, h // 2, h - 1], [0, w // 2, w - 1]], [[200, 30, 40]] * 3, atol=6)
    cam = frame.camera
    full = seq.camera
    assert cam.size == (w, h)
    assert cam.distortion == full.distortion  # published coefficients kept as metadata only
    sx, sy = w / FULL_W, h / FULL_H
    assert cam.fx_px == pytest.approx(full.fx_px * sx)
    assert cam.fy_px == pytest.approx(full.fy_px * sy)
    assert cam.cx_px == pytest.approx((full.cx_px + 0.5) * sx - 0.5)
    assert cam.cy_px == pytest.approx((full.cy_px + 0.5) * sy - 0.5)
    np.testing.assert_allclose(cam.ego_SE3_cam.as_matrix(), full.ego_SE3_cam.as_matrix())


def test_frame_poses(av2_copy, av2_log):
    seq = argoverse2.load(av2_copy.root)
    rows = raw(av2_log / "city_SE3_egovehicle.feather")
    ts = rows["timestamp_ns"]
    trans = np.column_stack([rows["tx_m"], rows["ty_m"], rows["tz_m"]])
    # Frame 0 sits exactly on pose row 100.
    f0 = seq.frame(0)
    np.testing.assert_allclose(f0.city_SE3_ego.translation, trans[100])
    np.testing.assert_allclose(
        f0.city_SE3_ego.rotation,
        quat_matrix(rows["qw"][100], rows["qx"][100], rows["qy"][100], rows["qz"][100]), atol=1e-12)
    # Frame 1 falls between two pose rows: translation interpolated linearly.
    t = av2_copy.image_timestamps_ns[1]
    i = int(np.searchsorted(ts, t)) - 1
    assert ts[i] < t < ts[i + 1]
    alpha = (t - ts[i]) / (ts[i + 1] - ts[i])
    f1 = seq.frame(1)
    np.testing.assert_allclose(f1.city_SE3_ego.translation,
                               (1 - alpha) * trans[i] + alpha * trans[i + 1], atol=1e-9)
    r0 = quat_matrix(rows["qw"][i], rows["qx"][i], rows["qy"][i], rows["qz"][i])
    r1 = quat_matrix(rows["qw"][i + 1], rows["qx"][i + 1], rows["qy"][i + 1], rows["qz"][i + 1])
    total = angle_deg(r0, r1)
    assert angle_deg(r0, f1.city_SE3_ego.rotation) == pytest.approx(alpha * total, abs=1e-6)
    # The camera pose composes ego pose and extrinsics.
    np.testing.assert_allclose(f1.city_SE3_cam.as_matrix(),
                               f1.city_SE3_ego.as_matrix() @ f1.camera.ego_SE3_cam.as_matrix())


def test_frames_iteration(av2_copy):
    seq = argoverse2.load(av2_copy.root)
    assert [f.index for f in seq.frames()] == [0, 1, 2]
    assert [f.index for f in seq.frames(every=2)] == [0, 2]
    assert [f.index for f in seq.frames(start=1)] == [1, 2]
    assert [f.index for f in seq.frames(stop=1)] == [0]
    assert [f.index for f in seq.frames(stop=99)] == [0, 1, 2]
    assert seq.skipped == []
    with pytest.raises(FormatError, match="every"):
        list(seq.frames(every=0))


def test_cuboids_at_sweep_time_match_the_file(av2_copy, av2_log):
    seq = argoverse2.load(av2_copy.root)
    rows = raw(av2_log / "annotations.feather")
    sweep = int(np.unique(rows["timestamp_ns"])[10])
    here = rows["timestamp_ns"] == sweep
    cub = seq.cuboids_at(sweep)
    assert isinstance(cub, Cuboids)
    assert len(cub) == here.sum()
    # ego -> city at the sweep time, then back with the same pose: the stored ego boxes.
    order = {tid: i for i, tid in enumerate(cub.track_ids)}
    for j in np.flatnonzero(here)[:20]:
        k = order[rows["track_uuid"][j]]
        np.testing.assert_allclose(cub.centers_m[k], [rows["tx_m"][j], rows["ty_m"][j], rows["tz_m"][j]],
                                   atol=1e-6)
        np.testing.assert_allclose(cub.sizes_m[k],
                                   [rows["length_m"][j], rows["width_m"][j], rows["height_m"][j]])
        assert cub.categories[k] == rows["category"][j]


def test_info(av2_copy, av2_log):
    seq = argoverse2.load(av2_copy.root)
    info = seq.info()
    rows = raw(av2_log / "city_SE3_egovehicle.feather")
    t0, t2 = av2_copy.image_timestamps_ns[0], av2_copy.image_timestamps_ns[2]
    keep = (rows["timestamp_ns"] >= t0) & (rows["timestamp_ns"] <= t2)
    p = np.column_stack([rows["tx_m"], rows["ty_m"], rows["tz_m"]])[keep]
    expected_length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert info.path == str(av2_copy.root)
    assert info.format == "argoverse2"
    assert info.log_id == "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    assert info.city == "PIT"
    assert info.camera == "ring_front_center"
    assert info.calibrated_size == (FULL_W, FULL_H)
    assert info.image_size == av2_copy.image_size
    assert info.num_frames == 3
    assert info.duration_s == pytest.approx(0.1)
    assert info.path_length_m == pytest.approx(expected_length)
    assert info.path_length_m > 0
    assert info.has_map and info.has_annotations and info.georeferenced


def test_log_without_map_or_annotations(av2_copy):
    for f in (av2_copy.root / "map").iterdir():
        f.unlink()
    (av2_copy.root / "annotations.feather").unlink()
    seq = argoverse2.load(av2_copy.root)
    assert seq.city == "UNKNOWN"
    assert seq.vector_map is None and seq.annotations is None
    assert seq.cuboids_at(av2_copy.image_timestamps_ns[0]) is None
    info = seq.info()
    assert not info.has_map and not info.has_annotations and not info.georeferenced


def test_other_camera(av2_copy, make_jpeg):
    folder = av2_copy.root / "sensors" / "cameras" / "ring_front_left"
    t = av2_copy.image_timestamps_ns[0]
    make_jpeg(folder / f"{t}.jpg", 256, 194)  # landscape 2048 x 1550 at 1/8
    seq = argoverse2.load(av2_copy.root, camera="ring_front_left")
    assert seq.camera.name == "ring_front_left" and len(seq) == 1
    assert seq.frame(0).camera.size == (256, 194)


# --- bad inputs -------------------------------------------------------------------------


def test_missing_pose_file(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    path.unlink()
    with pytest.raises(MissingFileError) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("name", ["city_SE3_egovehicle.feather", "calibration/intrinsics.feather",
                                  "calibration/egovehicle_SE3_sensor.feather", "annotations.feather"])
def test_truncated_feather(av2_copy, name):
    path = av2_copy.root / name
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_feather_missing_a_column(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    rewrite(path, lambda c: {k: v for k, v in c.items() if k != "qw"})
    with pytest.raises(FormatError, match="qw") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_intrinsics_missing_a_column(av2_copy):
    path = av2_copy.root / "calibration" / "intrinsics.feather"
    rewrite(path, lambda c: {k: v for k, v in c.items() if k != "width_px"})
    with pytest.raises(FormatError, match="width_px") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_feather_column_with_nulls(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    tx = table.column("tx_m").to_pylist()
    tx[3] = None
    feather.write_feather(table.set_column(table.schema.get_field_index("tx_m"), "tx_m",
                                           pa.array(tx, pa.float64())), path)
    with pytest.raises(FormatError, match="tx_m") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_nan_pose(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"

    def edit(c):
        c["ty_m"] = c["ty_m"].copy()
        c["ty_m"][5] = np.nan
        return c

    rewrite(path, edit)
    with pytest.raises(FormatError, match=r"rows \[5\]") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_unsorted_pose_timestamps(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"

    def edit(c):
        order = np.arange(len(c["timestamp_ns"]))
        order[[10, 11]] = [11, 10]
        return {k: v[order] for k, v in c.items()}

    rewrite(path, edit)
    with pytest.raises(FormatError, match="strictly increasing") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_poses_stored_as_xyzw_are_reported_as_tilted(av2_copy, caplog):
    # The real log's poses lie within 2.9 degrees of level; read in the wrong order, the
    # same quaternions turn the vehicle onto its side or roof.
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    with caplog.at_level(logging.WARNING, logger="hdmap.data.sequence"):
        assert argoverse2.load(av2_copy.root).info().poses_tilted == 0
    assert "tilted" not in caplog.text

    def edit(c):
        w, x, y, z = (c[k].copy() for k in ("qw", "qx", "qy", "qz"))
        c["qw"], c["qx"], c["qy"], c["qz"] = x, y, z, w
        return c

    rewrite(path, edit)
    with caplog.at_level(logging.WARNING, logger="hdmap.data.sequence"):
        seq = argoverse2.load(av2_copy.root)
    tilted = seq.info().poses_tilted
    assert tilted > len(seq.trajectory) // 2
    assert f"{path}: {tilted} of {len(seq.trajectory)} ego poses are tilted more than 30 degrees" in caplog.text
    assert "(w, x, y, z)" in caplog.text


def test_zero_cuboid_quaternion(av2_copy):
    path = av2_copy.root / "annotations.feather"

    def edit(c):
        for k in ("qw", "qx", "qy", "qz"):
            c[k] = c[k].copy()
            c[k][0] = 0.0
        return c

    rewrite(path, edit)
    with pytest.raises(FormatError) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_corrupt_jpeg_is_skipped_by_frames(av2_copy, caplog):
    bad = av2_copy.image_path(1)
    bad.write_bytes(b"\xff\xd8 this is not really a JPEG")
    seq = argoverse2.load(av2_copy.root)
    with caplog.at_level(logging.WARNING, logger="hdmap.data.sequence"):
        frames = list(seq.frames())
    assert [f.index for f in frames] == [0, 2]
    assert len(seq.skipped) == 1
    skipped = seq.skipped[0]
    assert skipped.index == 1 and skipped.path == str(bad) and str(bad) in skipped.reason
    assert any("skipping frame 1" in r.getMessage() for r in caplog.records)
    with pytest.raises(CorruptFileError) as err:
        seq.frame(1)
    assert str(bad) in str(err.value)


def test_empty_image_file(av2_copy):
    bad = av2_copy.image_path(0)
    bad.write_bytes(b"")
    seq = argoverse2.load(av2_copy.root)
    with pytest.raises(CorruptFileError) as err:
        seq.frame(0)
    assert str(bad) in str(err.value)


def test_image_of_wrong_aspect_ratio(av2_copy, make_jpeg):
    bad = make_jpeg(av2_copy.image_path(2), 256, 256)
    seq = argoverse2.load(av2_copy.root)
    with pytest.raises(CorruptFileError, match="1550x2048") as err:
        seq.frame(2)
    assert str(bad) in str(err.value)
    assert [f.index for f in seq.frames()] == [0, 1]
    assert seq.skipped[0].index == 2


def test_image_outside_the_pose_range(av2_copy, make_jpeg, av2_pose_timestamps):
    late = int(av2_pose_timestamps[-1]) + 10**9
    make_jpeg(av2_copy.image_dir / f"{late}.jpg", *av2_copy.image_size)
    seq = argoverse2.load(av2_copy.root)
    assert len(seq) == 4
    with pytest.raises(PoseError, match=str(late)):
        seq.frame(3)
    assert [f.index for f in seq.frames()] == [0, 1, 2]
    assert seq.skipped[0].index == 3


def test_pose_tolerance_applies_to_frames_and_cuboids(av2_copy, make_jpeg, av2_pose_timestamps):
    late = int(av2_pose_timestamps[-1]) + 100_000_000  # 100 ms past the last pose
    make_jpeg(av2_copy.image_dir / f"{late}.jpg", *av2_copy.image_size)
    seq = argoverse2.load(av2_copy.root)
    with pytest.raises(PoseError):  # default tolerance: 50 ms
        seq.frame(3)
    with pytest.raises(PoseError):
        seq.cuboids_at(late)
    seq.pose_tolerance_ns = 200_000_000
    frame = seq.frame(3)
    np.testing.assert_allclose(frame.city_SE3_ego.translation,
                               seq.trajectory.at(int(av2_pose_timestamps[-1])).translation)
    # The last sweep is ~460 ms before: no boxes, but a pose for the query.
    assert len(seq.cuboids_at(late)) == 0


def test_unknown_camera(av2_copy):
    with pytest.raises(FormatError, match="no_such_camera") as err:
        argoverse2.load(av2_copy.root, camera="no_such_camera")
    assert str(av2_copy.root / "calibration" / "intrinsics.feather") in str(err.value)


def test_camera_without_images(av2_copy):
    with pytest.raises(MissingFileError) as err:
        argoverse2.load(av2_copy.root, camera="ring_rear_left")
    assert str(av2_copy.root / "sensors" / "cameras" / "ring_rear_left") in str(err.value)


def test_image_name_not_a_timestamp(av2_copy, make_jpeg):
    bad = make_jpeg(av2_copy.image_dir / "frame_0001.jpg", *av2_copy.image_size)
    with pytest.raises(FormatError) as err:
        argoverse2.load(av2_copy.root)
    assert str(bad) in str(err.value)


def test_malformed_map_json(av2_copy):
    path = argoverse2.find_map_file(av2_copy.root)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    seq = argoverse2.load(av2_copy.root)  # the map is read lazily
    with pytest.raises(CorruptFileError) as err:
        _ = seq.vector_map
    assert str(path) in str(err.value)


def test_map_json_without_drivable_areas(av2_copy):
    path = argoverse2.find_map_file(av2_copy.root)
    path.write_text(json.dumps({"lane_segments": {}}))
    with pytest.raises(FormatError, match="drivable_areas") as err:
        argoverse2.read_vector_map(path)
    assert str(path) in str(err.value)


def test_map_element_missing_a_key(av2_copy):
    path = argoverse2.find_map_file(av2_copy.root)
    data = json.loads(path.read_text())
    first = next(iter(data["lane_segments"].values()))
    del first["left_lane_boundary"]
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match="left_lane_boundary") as err:
        argoverse2.read_vector_map(path)
    assert str(path) in str(err.value)


# --- writing (the simulator's output) round-trips through the reader ---------------------


def test_write_read_round_trip(tmp_path, av2_cameras, av2_vector_map):
    root = tmp_path / "sim-log"
    root.mkdir()
    q = Rotation.from_euler("z", [[0.0], [10.0], [20.0]], degrees=True).as_quat()[:, [3, 0, 1, 2]]
    traj = Trajectory([100, 200, 300], q, [[0, 0, 0], [1, 0, 0], [2, 0.5, 0]])
    argoverse2.write_trajectory(root, traj)
    back = argoverse2.read_trajectory(root)
    np.testing.assert_array_equal(back.timestamps_ns, traj.timestamps_ns)
    np.testing.assert_allclose(back.quats_wxyz, traj.quats_wxyz)
    np.testing.assert_allclose(back.translations_m, traj.translations_m)

    cams = [av2_cameras["ring_front_center"], av2_cameras["ring_side_left"]]
    argoverse2.write_calibration(root, cams)
    read = argoverse2.read_cameras(root)
    for cam in cams:
        got = read[cam.name]
        assert got.size == cam.size and got.distortion == pytest.approx(cam.distortion)
        np.testing.assert_allclose(got.K, cam.K)
        np.testing.assert_allclose(got.ego_SE3_cam.as_matrix(), cam.ego_SE3_cam.as_matrix(), atol=1e-12)

    boxes = Cuboids(np.array(["BUS", "PEDESTRIAN"], dtype=object), np.array(["a", "b"], dtype=object),
                    np.array([[10.0, 3.0, 3.0], [0.5, 0.5, 1.7]]), np.array([[5.0, 1.0, 1.5], [3.0, -2.0, 0.8]]),
                    np.stack([SE3.from_yaw(0.3, [0, 0, 0]).rotation, np.eye(3)]))
    argoverse2.write_annotations(root, np.array([100, 200]), boxes)
    stamps, rows = argoverse2.read_cuboid_rows(root / "annotations.feather")
    np.testing.assert_array_equal(stamps, [100, 200])
    assert list(rows.categories) == ["BUS", "PEDESTRIAN"] and list(rows.track_ids) == ["a", "b"]
    np.testing.assert_allclose(rows.centers_m, boxes.centers_m)
    np.testing.assert_allclose(rows.rotations, boxes.rotations, atol=1e-12)

    small = VectorMap(av2_vector_map.drivable_areas[:2], av2_vector_map.lane_segments[:3],
                      av2_vector_map.pedestrian_crossings[:1])
    path = argoverse2.write_vector_map(root, "sim-log", "PIT", small)
    assert path == argoverse2.find_map_file(root)
    vm = argoverse2.read_vector_map(path)
    assert (len(vm.drivable_areas), len(vm.lane_segments), len(vm.pedestrian_crossings)) == (2, 3, 1)
    np.testing.assert_allclose(vm.drivable_areas[1], small.drivable_areas[1], atol=1e-4)
    assert vm.lane_segments[2].id == small.lane_segments[2].id


# --- the fault matrix: values a damaged file can hold ----------------------------------


def _set(column: str, row: int, value):
    def edit(c):
        c[column] = c[column].astype(type(value)) if isinstance(value, float) else c[column].copy()
        c[column][row] = value
        return c
    return edit


def test_nan_pose_quaternion(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    rewrite(path, _set("qx", 7, np.nan))
    with pytest.raises(FormatError, match=r"rows \[7\].*unit quaternions") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_non_unit_pose_quaternion(av2_copy):
    # A flipped exponent bit: a valid float, but no longer a rotation as stored.
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    rewrite(path, _set("qw", 3, 1e8))
    with pytest.raises(FormatError, match=r"rows \[3\]") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_repeated_pose_timestamp(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"

    def edit(c):
        c["timestamp_ns"] = c["timestamp_ns"].copy()
        c["timestamp_ns"][20] = c["timestamp_ns"][19]
        return c

    rewrite(path, edit)
    with pytest.raises(FormatError, match="row 20") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_pose_file_without_timestamps(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    rewrite(path, lambda c: {k: v for k, v in c.items() if k != "timestamp_ns"})
    with pytest.raises(FormatError, match="timestamp_ns") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_missing_timestamp_values(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    ts = table.column("timestamp_ns").to_pylist()
    ts[0] = None
    feather.write_feather(table.set_column(0, "timestamp_ns", pa.array(ts, pa.int64())), path)
    with pytest.raises(FormatError, match="'timestamp_ns' has 1 missing values") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("values", [lambda t: t.astype(np.float64), lambda t: t.astype(str)],
                         ids=["float", "text"])
def test_timestamps_of_the_wrong_type(av2_copy, values):
    # float64 cannot hold nanosecond timestamps exactly; text would be parsed silently.
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    rewrite(path, lambda c: {**c, "timestamp_ns": values(c["timestamp_ns"])})
    with pytest.raises(FormatError, match="'timestamp_ns'.*is not int") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_repeated_column(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    feather.write_feather(table.append_column("qw", table.column("qx")), path)
    with pytest.raises(FormatError, match=r"\['qw'\] appear more than once") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_empty_feather_file(av2_copy):
    path = av2_copy.root / "calibration" / "intrinsics.feather"
    path.write_bytes(b"")
    with pytest.raises(CorruptFileError) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("column, value, match", [
    ("fx_px", np.nan, "invalid intrinsics"), ("k2", np.inf, "expected finite k1..k3"),
    ("width_px", 0, "0x2048 px"), ("height_px", 70000, "1550x70000 px"),
])
def test_bad_intrinsics(av2_copy, column, value, match):
    path = av2_copy.root / "calibration" / "intrinsics.feather"

    def edit(c):
        c[column] = c[column].astype(np.float64 if isinstance(value, float) else np.int64)
        c[column][list(c["sensor_name"]).index("ring_front_center")] = value
        return c

    rewrite(path, edit)
    with pytest.raises(FormatError, match=match) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("column, value", [("qz", 0.7), ("ty_m", np.nan)])
def test_bad_extrinsics(av2_copy, column, value):
    path = av2_copy.root / "calibration" / "egovehicle_SE3_sensor.feather"
    rewrite(path, _set(column, 0, value))
    with pytest.raises(FormatError) as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_camera_listed_twice(av2_copy):
    path = av2_copy.root / "calibration" / "intrinsics.feather"
    rewrite(path, lambda c: {k: np.concatenate([v, v[:1]]) for k, v in c.items()})
    with pytest.raises(FormatError, match="listed twice") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("column, value", [("length_m", np.nan), ("width_m", -1.0), ("tx_m", np.inf)])
def test_bad_cuboid_values(av2_copy, column, value):
    path = av2_copy.root / "annotations.feather"
    rewrite(path, _set(column, 12, value))
    with pytest.raises(FormatError, match=r"cuboid rows \[12\]") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


def test_cuboid_sweep_outside_the_poses(av2_copy, av2_pose_timestamps):
    path = av2_copy.root / "annotations.feather"
    late = int(av2_pose_timestamps[-1]) + 10**9
    rewrite(path, _set("timestamp_ns", 0, late))
    with pytest.raises(FormatError, match=f"sweep at {late} ns has no ego pose") as err:
        argoverse2.load(av2_copy.root)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("edit", [
    lambda s: s.update(id=True), lambda s: s.update(id=10**400), lambda s: s.update(left_lane_mark_type=3),
    lambda s: s["left_lane_boundary"][0].update(x="5100.0"), lambda s: s.update(is_intersection="no"),
], ids=["bool id", "huge id", "mark type", "text coordinate", "text flag"])
def test_map_element_of_the_wrong_type(av2_copy, edit):
    path = argoverse2.find_map_file(av2_copy.root)
    data = json.loads(path.read_text())
    edit(next(iter(data["lane_segments"].values())))
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError, match="malformed map element") as err:
        argoverse2.read_vector_map(path)
    assert str(path) in str(err.value)


def test_map_with_nan_coordinate(av2_copy):
    path = argoverse2.find_map_file(av2_copy.root)
    data = json.loads(path.read_text())
    next(iter(data["drivable_areas"].values()))["area_boundary"][2]["y"] = float("nan")
    path.write_text(json.dumps(data))  # written as NaN, which Python's json reads back
    with pytest.raises(FormatError, match="finite") as err:
        argoverse2.read_vector_map(path)
    assert str(path) in str(err.value)


def test_repeated_image_timestamp(av2_copy, make_jpeg):
    # 0<t>.jpg and <t>.jpg name the same timestamp.
    t = av2_copy.image_timestamps_ns[1]
    make_jpeg(av2_copy.image_dir / f"0{t}.jpg", *av2_copy.image_size)
    with pytest.raises(FormatError, match="unique and sorted"):
        argoverse2.load(av2_copy.root)


# --- skipped frames and their kinds -----------------------------------------------------


def _textured_jpeg(path: Path, size) -> bytes:
    rng = np.random.default_rng(1)
    bgr = (rng.random((size[1], size[0], 3)) * 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", bgr)
    assert ok
    path.write_bytes(buf.tobytes())
    return buf.tobytes()


def test_half_truncated_jpeg_is_skipped(av2_copy):
    bad = av2_copy.image_path(1)
    data = _textured_jpeg(bad, av2_copy.image_size)
    bad.write_bytes(data[: len(data) // 2])
    seq = argoverse2.load(av2_copy.root)
    assert [f.index for f in seq.frames()] == [0, 2]
    (skipped,) = seq.skipped
    assert skipped.kind == "truncated_image" and skipped.path == str(bad)
    assert "truncated JPEG" in skipped.reason and str(bad) in skipped.reason
    with pytest.raises(TruncatedImageError):
        seq.frame(1)


def test_jpeg_padded_after_its_end_marker_is_read(av2_copy):
    path = av2_copy.image_path(0)
    data = _textured_jpeg(path, av2_copy.image_size)
    path.write_bytes(data + b"\x00" * 100)
    frame = argoverse2.load(av2_copy.root).frame(0)
    assert frame.image.shape == (av2_copy.image_size[1], av2_copy.image_size[0], 3)


def test_truncated_png_is_skipped(av2_copy):
    path = av2_copy.image_dir / f"{av2_copy.image_timestamps_ns[2]}.jpg"
    path.unlink()
    png = path.with_suffix(".png")
    bgr = (np.random.default_rng(2).random((256, 194, 3)) * 255).astype(np.uint8)
    assert cv2.imwrite(str(png), bgr)
    png.write_bytes(png.read_bytes()[:-20])
    seq = argoverse2.load(av2_copy.root)
    assert [f.index for f in seq.frames()] == [0, 1]
    assert seq.skipped[0].kind == "truncated_image" and "truncated PNG" in seq.skipped[0].reason


def test_skip_kinds(av2_copy, make_jpeg, av2_pose_timestamps):
    late = int(av2_pose_timestamps[-1]) + 10**9
    make_jpeg(av2_copy.image_dir / f"{late}.jpg", *av2_copy.image_size)  # frame 3: no pose
    seq = argoverse2.load(av2_copy.root)
    av2_copy.image_path(0).unlink()  # gone after the log was opened
    av2_copy.image_path(1).write_bytes(b"\xff\xd8\xff\xe0 not a JPEG \xff\xd9")
    make_jpeg(av2_copy.image_path(2), 256, 256)
    assert list(seq.frames()) == []
    assert [(s.index, s.kind) for s in seq.skipped] == [
        (0, "missing_image"), (1, "corrupt_image"), (2, "image_size"), (3, "pose")]
    assert all(s.kind in SKIP_KINDS for s in seq.skipped)
    assert str(av2_copy.image_path(0)) in seq.skipped[0].reason


def test_a_known_ground_point_stays_at_its_pinhole_pixel(av2_copy):
    """Argoverse images are published undistorted: the reader must not undistort them again.
    A dot drawn where the pinhole model puts a ground point 8 m ahead and 2 m left is read
    back at that pixel (the shared log's k1..k3 would move it by about 9 % of its distance
    from the principal point), and the frame's camera projects the point there."""
    seq = argoverse2.load(av2_copy.root)
    w, h = av2_copy.image_size
    cam = seq.camera.resized(w, h)
    ground_ego = np.array([[8.0, 2.0, 0.0]])
    (u, v), = np.rint(cam.project_ego(ground_ego)[0]).astype(int)
    assert 10 < u < w - 10 and h // 2 < v < h - 10
    image = np.zeros((h, w, 3), np.uint8)
    cv2.circle(image, (int(u), int(v)), 3, (255, 255, 255), -1)
    cv2.imwrite(str(av2_copy.image_dir / f"{av2_copy.image_timestamps_ns[0]}.png"), image)
    (av2_copy.image_dir / f"{av2_copy.image_timestamps_ns[0]}.jpg").unlink()
    frame = argoverse2.load(av2_copy.root).frame(0)
    bright = np.argwhere(frame.image[:, :, 0] > 128)
    np.testing.assert_allclose(bright.mean(axis=0), [v, u], atol=0.5)
    np.testing.assert_allclose(frame.camera.project_ego(ground_ego)[0][0], [u, v], atol=0.5)
