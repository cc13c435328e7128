"""`hdmap.data.rig`: every camera of a log, each with its own timestamps and poses."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from hdmap.data import argoverse1, argoverse2, open_rig
from hdmap.data.rig import RING_CAMERAS, CameraSelectionError, parse_selection
from hdmap.errors import FormatError
from tests.conftest import write_jpeg

# Offsets of the cameras' triggers within a 100 ms round, as the lidar sweeps past them.
OFFSETS_MS = {"ring_front_center": 0, "ring_front_left": 12, "ring_side_left": 27, "ring_rear_left": 43,
              "ring_rear_right": 57, "ring_side_right": 73, "ring_front_right": 88}


@pytest.fixture
def ring_copy(av2_copy, av2_pose_timestamps):
    """The AV2 copy (three front images at 20 Hz) plus four rounds of the other six ring
    cameras at 10 Hz, each camera at its own offset in the round."""
    t0 = av2_copy.image_timestamps_ns[0]
    for name, offset in OFFSETS_MS.items():
        if name == "ring_front_center":
            continue
        for k in range(4):
            t = t0 + k * 100_000_000 + offset * 1_000_000
            write_jpeg(av2_copy.root / "sensors" / "cameras" / name / f"{t}.jpg", 128, 97)
    return av2_copy


def test_every_ring_camera_with_its_own_times_and_poses(ring_copy):
    rig = open_rig(ring_copy.root, "ring")
    assert rig.cameras == RING_CAMERAS and rig.skipped_cameras == []
    frames = list(rig.frames())
    assert len(frames) == len(rig) == 3 + 6 * 4
    times = [f.timestamp_ns for f in frames]
    assert times == sorted(times)
    trajectory = argoverse2.read_trajectory(ring_copy.root)
    cameras = argoverse2.read_cameras(ring_copy.root)
    for frame in frames:
        # Each image is placed with the ego pose at its own time and its own extrinsics.
        expected = trajectory.at(frame.timestamp_ns)
        np.testing.assert_allclose(frame.city_SE3_ego.as_matrix(), expected.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(frame.camera.ego_SE3_cam.as_matrix(),
                                   cameras[frame.camera.name].ego_SE3_cam.as_matrix())
        assert frame.image.shape[1::-1] == frame.camera.size


def test_a_known_city_point_projects_with_the_cameras_own_time(ring_copy):
    """The ego drives on between two cameras' triggers: a fixed city point lands where the
    side camera's own pose puts it, not where the front camera's (43 ms earlier) would."""
    rig = open_rig(ring_copy.root, "ring_front_center,ring_rear_left")
    frames = {(f.camera.name, f.index): f for f in rig.frames()}
    front, rear = frames["ring_front_center", 0], frames["ring_rear_left", 0]
    assert rear.timestamp_ns - front.timestamp_ns == 43_000_000
    # A ground point 6 m behind and 3 m left of the ego at the rear camera's time.
    point_city = rear.city_SE3_ego.transform_points(np.array([[-6.0, 3.0, 0.0]]))
    uv, depth = rear.camera.project_cam(rear.city_SE3_cam.inverse().transform_points(point_city))
    assert depth[0] > 0 and rear.camera.in_image(uv)[0]
    stale = front.city_SE3_ego.compose(rear.camera.ego_SE3_cam)
    uv_stale, _ = rear.camera.project_cam(stale.inverse().transform_points(point_city))
    moved_m = np.linalg.norm(front.city_SE3_ego.translation - rear.city_SE3_ego.translation)
    assert moved_m > 0.1 and np.linalg.norm(uv - uv_stale) > 1.0


def test_moments_group_one_round_of_the_cameras(ring_copy):
    rig = open_rig(ring_copy.root, "ring")
    moments = list(rig.moments())
    # Front images at 0, 50, 100 ms; the others at 0..88 ms past 0, 100, 200 and 300 ms:
    # each within half a front period (25 ms) of a front frame or past the end.
    by_moment = {m.index: sorted(f.camera.name for f in m.frames) for m in moments}
    assert by_moment[0] == sorted(["ring_front_center", "ring_front_left"])
    assert "ring_side_left" in by_moment[1] and "ring_front_center" in by_moment[1]
    assert [m.index for m in moments] == sorted(m.index for m in moments)
    assert sum(len(m.frames) for m in moments) == len(rig)
    # Every camera's every-th image: 2 of the 3 front ones, 2 of each other camera's 4.
    assert sum(len(m.frames) for m in rig.moments(every=2)) == rig.count(2) == 2 + 6 * 2


def test_one_camera_rig_reads_as_its_sequence(ring_copy):
    seq = argoverse2.load(ring_copy.root)
    rig = open_rig(ring_copy.root)
    assert rig.cameras == ("ring_front_center",)
    got = [(f.index, f.moment, f.timestamp_ns) for f in rig.frames()]
    assert got == [(f.index, f.index, f.timestamp_ns) for f in seq.frames()]


def test_a_missing_or_empty_camera_folder_is_skipped_with_a_warning(ring_copy, caplog):
    folder = ring_copy.root / "sensors" / "cameras"
    for p in (folder / "ring_side_right").iterdir():
        p.unlink()
    for p in (folder / "ring_rear_right").iterdir():
        p.unlink()
    (folder / "ring_rear_right").rmdir()
    with caplog.at_level(logging.WARNING):
        rig = open_rig(ring_copy.root, "ring")
    assert [c.name for c in rig.skipped_cameras] == ["ring_side_right", "ring_rear_right"]
    assert "no images" in rig.skipped_cameras[0].reason and "no image folder" in rig.skipped_cameras[1].reason
    assert len(rig.cameras) == 5
    assert any("2 of 7 selected cameras skipped" in r.getMessage() for r in caplog.records)


def test_a_camera_without_calibration_is_an_error_naming_it(ring_copy):
    with pytest.raises(CameraSelectionError, match="ring_top_center.*the log calibrates"):
        open_rig(ring_copy.root, "ring_front_center,ring_top_center")


def test_no_selected_camera_with_images_is_an_error(av2_log):
    with pytest.raises(FormatError, match="no images for camera"):
        open_rig(av2_log, "ring")


@pytest.mark.parametrize("text, message", [
    ("ring_front_center,,ring_side_left", "empty names"),
    ("ring_side_left,ring_side_left", "named twice"),
    ("front,ring_side_left", "stand alone"),
])
def test_malformed_selections(text, message):
    with pytest.raises(FormatError, match=message):
        parse_selection(text)


def test_selection_words():
    assert parse_selection(None) == parse_selection("") == ("front",)
    assert parse_selection("ring") == ("ring",)
    assert parse_selection(" ring_side_left , ring_front_center") == ("ring_side_left", "ring_front_center")


def test_argoverse1_ring_reader(av1_log):
    rig = open_rig(av1_log, "ring")
    assert rig.format == argoverse1.FORMAT and rig.cameras == RING_CAMERAS
    frames = list(rig.frames())
    assert {f.camera.name for f in frames} == set(RING_CAMERAS)
    assert len(frames) == len(rig) == 7 * len(argoverse1.load(av1_log).timestamps_ns)
    for f in frames:
        assert f.image.shape[1::-1] == f.camera.size
