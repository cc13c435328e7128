"""open_sequence: format detection and the errors for folders that are not logs."""

from __future__ import annotations

import pytest

from hdmap.data import Sequence, open_sequence
from hdmap.errors import HdmapError, MissingFileError


def test_detects_argoverse2(av2_copy):
    seq = open_sequence(av2_copy.root)
    assert isinstance(seq, Sequence)
    assert seq.format == "argoverse2" and seq.camera.name == "ring_front_center"
    assert len(seq) == 3


def test_detects_argoverse1(av1_log):
    seq = open_sequence(str(av1_log))  # a str path works too
    assert seq.format == "argoverse1" and seq.camera.name == "ring_front_center"
    assert len(seq) == 4


def test_camera_argument(av1_log):
    seq = open_sequence(av1_log, camera="ring_side_left")
    assert seq.camera.name == "ring_side_left"
    assert all(p.parent.name == "ring_side_left" for p in seq.image_paths)


def test_missing_folder(tmp_path):
    path = tmp_path / "no-such-log"
    with pytest.raises(MissingFileError) as err:
        open_sequence(path)
    assert str(path) in str(err.value)
    # Callers that know nothing of hdmap can catch the builtin.
    assert isinstance(err.value, FileNotFoundError) and isinstance(err.value, HdmapError)


def test_file_instead_of_folder(tmp_path):
    path = tmp_path / "log.txt"
    path.write_text("hello")
    with pytest.raises(MissingFileError) as err:
        open_sequence(path)
    assert str(path) in str(err.value)


def test_folder_that_is_neither_format(tmp_path, make_jpeg):
    folder = tmp_path / "holiday_photos"
    make_jpeg(folder / "ring_front_center" / "0001.jpg", 20, 10)
    (folder / "notes.json").write_text("{}")
    with pytest.raises(MissingFileError, match="not a log folder") as err:
        open_sequence(folder)
    msg = str(err.value)
    assert str(folder) in msg
    assert "city_SE3_egovehicle.feather" in msg and "vehicle_calibration_info.json" in msg


def test_empty_folder(tmp_path):
    with pytest.raises(MissingFileError, match="not a log folder"):
        open_sequence(tmp_path)


def test_shared_av2_log_has_no_images(av2_log):
    with pytest.raises(MissingFileError) as err:
        open_sequence(av2_log)
    assert str(av2_log / "sensors" / "cameras" / "ring_front_center") in str(err.value)


def test_missing_pose_file_via_open_sequence(av2_copy):
    path = av2_copy.root / "city_SE3_egovehicle.feather"
    path.unlink()  # still recognised as AV2 by its calibration
    with pytest.raises(MissingFileError) as err:
        open_sequence(av2_copy.root)
    assert str(path) in str(err.value)


def test_skipped_describes_the_latest_pass_only(av2_copy):
    images = sorted(av2_copy.image_dir.glob("*.jpg"))
    images[1].write_bytes(b"not a jpeg")
    seq = open_sequence(av2_copy.root)
    for _ in range(2):
        assert len(list(seq.frames())) == len(images) - 1
        assert [s.index for s in seq.skipped] == [1]


def test_shared_av2_log_opens_without_images_when_allowed(av2_log):
    seq = open_sequence(av2_log, require_images=False)
    assert len(seq) == 0 and list(seq.frames()) == [] and seq.skipped == []
    info = seq.info()
    assert info.format == "argoverse2" and info.city == "PIT" and not info.has_images
    assert info.num_frames == 0 and info.duration_s == 0.0 and info.path_length_m == 0.0
    assert info.num_poses == 2706 and info.poses_duration_s == pytest.approx(15.95, abs=0.01)
    assert info.poses_path_length_m == pytest.approx(seq.trajectory.path_length_m()) and info.poses_path_length_m > 50
    assert (info.map_drivable_areas, info.map_lane_segments, info.map_pedestrian_crossings) == (13, 183, 11)
    assert (info.annotation_sweeps, info.annotation_cuboids) == (156, 11364)
    assert "ring_front_center" in info.calibrated_cameras and len(info.calibrated_cameras) == 9


def test_unknown_camera_is_an_error_even_without_images(av2_log):
    with pytest.raises(HdmapError, match="fisheye"):
        open_sequence(av2_log, "fisheye", require_images=False)
