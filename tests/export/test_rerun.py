"""Rerun export: the stitched map lies on the ground under the ego, at any city height."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from scipy.interpolate import griddata

from hdmap.data.records import CameraFrame
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.export.raster import MapRaster
from hdmap.export.rerun import MAP_BELOW_GROUND_M, RerunRecorder, ground_heights, ground_mesh
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig

CAMERA = AV2_RING_FRONT_CENTER
GRID = BevGrid()


def hill(n: int, base_m: float, slope: float) -> list[SE3]:
    """Ego poses 1 m apart along a curve that climbs `slope` (rise per metre) from `base_m`."""
    poses = []
    for i in range(n):
        yaw = 0.01 * i
        pitch = -np.arctan(slope)                  # nose up: the ego follows the road surface
        rotation = SE3.from_yaw(yaw, [0.0, 0.0, 0.0]).rotation @ np.array(
            [[np.cos(pitch), 0.0, np.sin(pitch)], [0.0, 1.0, 0.0], [-np.sin(pitch), 0.0, np.cos(pitch)]])
        poses.append(SE3(rotation, [100 * np.sin(yaw), 100 * (1 - np.cos(yaw)), base_m + slope * i]))
    return poses


def record(path, poses: list[SE3]) -> None:
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    recorder = RerunRecorder(path, fuser.map.classes, None, "test")
    p = np.zeros((2, *GRID.shape), np.float32)
    p[0] = 1.0
    visible = GRID.visibility_mask(CAMERA)
    image = np.zeros((CAMERA.height_px, CAMERA.width_px, 3), np.uint8)
    for i, pose in enumerate(poses):
        frame = CameraFrame(i * 10**8, image, CAMERA, pose, i)
        fuser.add(p, visible, frame.city_SE3_cam, frame.timestamp_ns)
        recorder.frame(frame, p, visible)
    recorder.close(MapRaster.from_map(fuser.map, FusionConfig()))


def read_entity(path, entity: str, column: str) -> np.ndarray:
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        if chunk.entity_path == entity:
            return np.array(chunk.to_record_batch().column(column).to_pylist()[0])
    raise AssertionError(f"{entity} not in {path}")


@pytest.mark.parametrize(("base_m", "slope"), [(13.0, 0.0), (68.0, 0.06)])
def test_the_map_in_the_recording_meets_the_trajectory(tmp_path, base_m, slope):
    """Read back from the .rrd: under every ego position the map mesh is within 0.5 m
    of the ego's height (it used to sit at z = -0.02, 13 m or 68 m below the car)."""
    path = tmp_path / "map.rrd"
    record(path, hill(40, base_m, slope))
    vertices = read_entity(path, "/world/map", "Mesh3D:vertex_positions")
    trajectory = read_entity(path, "/world/trajectory", "LineStrips3D:strips")[0]
    assert trajectory[:, 2].max() - trajectory[:, 2].min() == pytest.approx(slope * 39, abs=1e-3)
    under = griddata(vertices[:, :2], vertices[:, 2], trajectory[:, :2], method="linear")
    covered = np.isfinite(under)              # the camera sees from a few metres ahead of the axle
    assert covered[5:].all()
    np.testing.assert_allclose(under[covered], trajectory[covered, 2] - MAP_BELOW_GROUND_M, atol=0.5)
    assert np.abs(under[covered] - trajectory[covered, 2]).max() < 0.1     # much closer than that here


def test_ground_heights_follow_the_nearest_poses():
    positions = np.array([[x, 0.0, 20.0 + 0.1 * x] for x in range(50)])
    on_path = ground_heights(positions[:, :2], positions)
    np.testing.assert_allclose(on_path, positions[:, 2], atol=0.05)
    beside = ground_heights([[25.0, 30.0]], positions)             # 30 m off the road, abreast of x = 25
    assert beside[0] == pytest.approx(22.5, abs=0.2)
    np.testing.assert_array_equal(ground_heights([[1.0, 2.0]], np.zeros((0, 3))), [0.0])


def test_ground_mesh_covers_the_map_with_bounded_size():
    positions = np.array([[0.0, 0.0, 5.0], [100.0, 0.0, 5.0]])
    vertices, triangles, texcoords = ground_mesh(-10.0, 20.0, 110.0, -20.0, positions)
    assert vertices[:, 0].min() == -10.0 and vertices[:, 0].max() == 110.0
    assert vertices[:, 1].min() == -20.0 and vertices[:, 1].max() == 20.0
    np.testing.assert_allclose(vertices[:, 2], 5.0 - MAP_BELOW_GROUND_M)
    assert triangles.max() == len(vertices) - 1 and texcoords.min() == 0.0 and texcoords.max() == 1.0
    # The north-west corner takes the texture's first pixel (row 0 is north).
    corner = np.flatnonzero((vertices[:, 0] == -10.0) & (vertices[:, 1] == 20.0))[0]
    np.testing.assert_array_equal(texcoords[corner], [0.0, 0.0])
    huge, tris, _ = ground_mesh(0.0, 5000.0, 5000.0, 0.0, positions)
    assert len(huge) <= 128 * 128 and len(tris) == 2 * 127 * 127
