"""`--cameras ring`: every ring camera with its Argoverse 2 calibration, its own trigger
times and its own ground truth; known ground points land where its pinhole model says."""

from __future__ import annotations

import filecmp
from pathlib import Path

import cv2
import numpy as np
import pyarrow.feather as feather
import pytest
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.data import argoverse2
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import VectorMap
from hdmap.data.simulate.cameras import AV2_RING, RING, heading_deg, select_cameras, trigger_offset_ns
from hdmap.data.simulate.log import START_NS, SimulationConfig, jittered_camera, render_real_log, simulate_log
from hdmap.data.simulate.render import Palette, Renderer, Scene
from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3, matrix_to_quat_wxyz, yaw_to_matrix
from hdmap.geometry.trajectory import Trajectory
from tests.conftest import AV2_LOG

SMALL = dict(frames=3, camera_scale=0.05, traffic=3)
# When each camera fires after its sweep starts, as a share of the period (its heading in
# whole degrees clockwise from ahead, over 360).
SHARE = {"ring_front_center": 0.0, "ring_front_right": 45 / 360, "ring_side_right": 99 / 360,
         "ring_rear_right": 153 / 360, "ring_rear_left": 207 / 360, "ring_side_left": 261 / 360,
         "ring_front_left": 315 / 360}


def _stamps(root: Path, name: str) -> np.ndarray:
    return argoverse2.list_images(root, name)[1]


@pytest.fixture(scope="module")
def ring_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("ring") / "log"
    simulate_log(out, SimulationConfig(seed=7, cameras="ring", **SMALL))
    return out


def test_a_ring_log_has_seven_cameras_with_their_calibration_and_no_distortion(ring_log):
    assert sorted(p.name for p in (ring_log / argoverse2.CAMERAS_DIR).iterdir()) == sorted(RING)
    cameras = argoverse2.read_cameras(ring_log)
    assert list(cameras) == list(RING)
    for name, camera in cameras.items():
        want = AV2_RING[name].scaled(0.05)
        assert (camera.fx_px, camera.cx_px, camera.cy_px) == pytest.approx((want.fx_px, want.cx_px, want.cy_px))
        assert camera.size == want.size == ((78, 102) if name == "ring_front_center" else (102, 78))
        assert np.allclose(camera.ego_SE3_cam.as_matrix(), want.ego_SE3_cam.as_matrix(), atol=1e-9)
        image = cv2.imread(str(argoverse2.list_images(ring_log, name)[0][0]))
        assert image.shape[:2] == (camera.height_px, camera.width_px)
    table = feather.read_table(ring_log / argoverse2.INTRINSICS_FILE).to_pydict()
    assert table["k1"] == table["k2"] == table["k3"] == [0.0] * 7
    # The calibration is Argoverse 2's: ring_front_center portrait, the others landscape,
    # about 45, 99 and 153 degrees to either side.
    assert [heading_deg(AV2_RING[n]) for n in RING] == [0, -45, -99, -153, 153, 99, 45]


def test_each_camera_fires_at_its_own_offset_after_every_sweep_within_the_poses(ring_log):
    sweeps = START_NS + np.arange(3) * 100_000_000
    trajectory = argoverse2.read_trajectory(ring_log)
    for name in RING:
        stamps = _stamps(ring_log, name)
        assert np.array_equal(stamps, sweeps + round(SHARE[name] * 100_000_000)), name
        assert (np.diff(stamps) > 0).all()
        assert trajectory.start_ns <= stamps[0] and stamps[-1] <= trajectory.end_ns
        assert trajectory.at(int(stamps[-1])) is not None  # interpolated, not refused
    every = np.sort(np.concatenate([_stamps(ring_log, n) for n in RING]))
    assert len(np.unique(every)) == 21  # no two cameras fire together
    assert trigger_offset_ns(AV2_RING["ring_front_left"], 1e9 / 5) == 175_000_000  # at 5 fps


def test_same_seed_same_ring_bytes_and_its_front_camera_is_the_front_log(tmp_path, ring_log):
    again = tmp_path / "again"
    simulate_log(again, SimulationConfig(seed=7, cameras="ring", **SMALL), preview=False)
    for name in RING:
        a, b = (argoverse2.list_images(root, name)[0] for root in (ring_log, again))
        assert [p.name for p in a] == [p.name for p in b]
        assert all(filecmp.cmp(x, y, shallow=False) for x, y in zip(a, b, strict=True)), name
    for table in ("city_SE3_egovehicle.feather", "annotations.feather", "calibration/egovehicle_SE3_sensor.feather"):
        assert filecmp.cmp(ring_log / table, again / table, shallow=False)
    front = tmp_path / "front"
    simulate_log(front, SimulationConfig(seed=7, **SMALL), preview=False)
    a, b = (argoverse2.list_images(root, "ring_front_center")[0] for root in (ring_log, front))
    assert all(filecmp.cmp(x, y, shallow=False) for x, y in zip(a, b, strict=True))
    assert [p.name for p in (front / argoverse2.CAMERAS_DIR).iterdir()] == ["ring_front_center"]


def test_a_list_of_cameras_renders_those_alone(tmp_path, ring_log):
    out = tmp_path / "two"
    summary = simulate_log(out, SimulationConfig(seed=7, cameras="ring_side_left,ring_rear_right", **SMALL),
                           preview=False)
    assert summary.cameras == ("ring_side_left", "ring_rear_right")
    assert sorted(p.name for p in (out / argoverse2.CAMERAS_DIR).iterdir()) == ["ring_rear_right", "ring_side_left"]
    assert list(argoverse2.read_cameras(out)) == ["ring_side_left", "ring_rear_right"]
    # A camera's images do not depend on which others are rendered with it.
    for name in summary.cameras:
        a, b = (argoverse2.list_images(root, name)[0] for root in (out, ring_log))
        assert all(filecmp.cmp(x, y, shallow=False) for x, y in zip(a, b, strict=True))


def test_an_unknown_camera_is_an_error_naming_it_and_the_valid_ones(tmp_path):
    with pytest.raises(ConfigError, match="unknown camera ring_side_lft; expected front, ring or .*ring_side_left"):
        SimulationConfig(cameras="ring_side_left,ring_side_lft")
    with pytest.raises(ConfigError, match="listed twice"):
        select_cameras("ring_side_left,ring_side_left")
    with pytest.raises(ConfigError, match="empty camera name"):
        select_cameras("ring_side_left,")
    with pytest.raises(ConfigError, match="as one string"):
        SimulationConfig(cameras=("ring_side_left",))
    result = CliRunner().invoke(cli, ["simulate", str(tmp_path / "x"), "--cameras", "ring_rear_middle",
                                      "--frames", "2", "--scale", "0.05"])
    assert result.exit_code != 0
    assert "ring_rear_middle" in result.output and "ring_front_left" in result.output
    assert not (tmp_path / "x").exists()


def test_varied_layouts_jitter_each_cameras_mount_deterministically(tmp_path):
    out = tmp_path / "varied"
    simulate_log(out, SimulationConfig(seed=5, layout="varied", cameras="ring", **SMALL), preview=False)
    cameras = argoverse2.read_cameras(out)
    moved = []
    for k, name in enumerate(RING):
        stream = [5, 0, 1] + ([k] if k else [])
        want = jittered_camera(AV2_RING[name], np.random.default_rng(stream)).scaled(0.05)
        assert np.allclose(cameras[name].ego_SE3_cam.as_matrix(), want.ego_SE3_cam.as_matrix(), atol=1e-6)
        assert cameras[name].fx_px == pytest.approx(want.fx_px)
        nominal = AV2_RING[name].ego_SE3_cam
        offset = cameras[name].ego_SE3_cam.translation - nominal.translation
        # Within the ranges about each camera's own mount, and heading where it is named for.
        assert abs(offset[0]) <= 0.14 and abs(offset[1]) < 1e-9 and abs(offset[2]) <= 0.16
        assert abs(heading_deg(cameras[name]) - heading_deg(AV2_RING[name])) <= 1
        moved.append(offset)
    assert len({tuple(np.round(m, 6)) for m in moved}) == 7  # each camera its own jitter


def test_the_preview_shows_the_ring_at_one_moment(ring_log):
    preview = cv2.imread(str(ring_log / "preview.png"))
    grid = BevGrid()
    tallest = AV2_RING["ring_front_center"].scaled(0.05)
    image_h = tallest.height_px * grid.cols // tallest.width_px
    assert preview.shape[:2] == (image_h + grid.rows + 8, 7 * (grid.cols + 8))


def _ground_scene(crossings: list[tuple[np.ndarray, np.ndarray]]) -> VectorMap:
    road = np.array([[-150.0, -150.0, 0.0], [150.0, -150.0, 0.0], [150.0, 150.0, 0.0], [-150.0, 150.0, 0.0]])
    return VectorMap([road], [], crossings)


def _stripe_crossing(centre: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A crossing of one stripe, 0.5 m across `direction` and 2 m along it, centred on
    `centre` (2-D): its edges run across `direction`, 1.2 m long and 2 m apart, and its one
    stripe from 0.25 to 0.75 m along them (`render.zebra_stripes`)."""
    u = direction / np.linalg.norm(direction)
    n = np.array([-u[1], u[0]])
    a0 = centre - u - 0.5 * n
    b0 = centre + u - 0.5 * n
    return (np.array([[*a0, 0.0], [*(a0 + 1.2 * n), 0.0]]), np.array([[*b0, 0.0], [*(b0 + 1.2 * n), 0.0]]))


def _write_real_log(root: Path, speed_mps: float) -> Trajectory:
    """A log with poses, the shared log's seven ring cameras (full size) and a map of one
    asphalt square with a painted stripe 10 m out along each camera's heading, placed where
    that camera is when it fires in the first frame (the ego drives along x)."""
    t = np.arange(0, 201) * 10_000_000  # 2 s at 100 Hz
    xyz = np.column_stack([speed_mps * t / 1e9, np.zeros(len(t)), np.zeros(len(t))])
    quats = matrix_to_quat_wxyz(np.repeat(yaw_to_matrix(0.0)[None], len(t), axis=0))
    trajectory = Trajectory(START_NS + t, quats, xyz)
    argoverse2.write_trajectory(root, trajectory)
    argoverse2.write_calibration(root, [AV2_RING[n] for n in RING])
    crossings = []
    for name in RING:
        camera = AV2_RING[name]
        pose = trajectory.at(START_NS + trigger_offset_ns(camera, 1e8))
        heading = np.radians(heading_deg(camera))
        ego_xy = camera.ego_SE3_cam.translation[:2] + 10.0 * np.array([np.cos(heading), np.sin(heading)])
        city_xy = pose.transform_points(np.array([[*ego_xy, 0.0]]))[0, :2]
        crossings.append(_stripe_crossing(city_xy, np.array([np.cos(heading), np.sin(heading)])))
    argoverse2.write_vector_map(root, "known", "PIT", _ground_scene(crossings))
    return trajectory


def _area_centre(quad_px: np.ndarray) -> np.ndarray:
    """The centroid of a (4, 2) image quadrilateral's area (what the painted pixels average to)."""
    x, y = quad_px[:, 0], quad_px[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    return np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (3 * cross.sum())


def test_a_painted_stripe_appears_where_each_cameras_pinhole_model_puts_it_at_its_own_time(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    _write_real_log(real, speed_mps=12.0)
    out = tmp_path / "rendered"
    render_real_log(real, out, camera_scale=0.25, fps=10.0, max_frames=1, preview=False, cameras="ring")
    cameras = argoverse2.read_cameras(out)
    trajectory = argoverse2.read_trajectory(out)
    vector_map = argoverse2.read_vector_map(argoverse2.find_map_file(out))
    for k, name in enumerate(RING):
        (path,), (stamp,) = argoverse2.list_images(out, name)
        assert stamp == START_NS + round(SHARE[name] * 1e8)
        camera = cameras[name]
        assert camera.distortion == (0.0, 0.0, 0.0)
        e1, e2 = vector_map.pedestrian_crossings[k]
        along = (e1[1] - e1[0]) / np.linalg.norm(e1[1] - e1[0])
        stripe_city = np.array([e1[0] + 0.25 * along, e1[0] + 0.75 * along, e2[0] + 0.75 * along, e2[0] + 0.25 * along])
        # The stripe seen from the pose at the camera's own time, and from the pose at its
        # sweep's start (where a camera firing with the sweep would have seen it).
        uv, uv_sweep = (_area_centre(camera.project_ego(trajectory.at(t).inverse().transform_points(stripe_city))[0])
                        for t in (int(stamp), START_NS))
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(float)
        v, u = np.mgrid[: image.shape[0], : image.shape[1]]
        near = np.hypot(u - uv[0], v - uv[1]) < 25
        window = image[near]
        paint = near & (image > (np.median(window) + window.max()) / 2)  # the paint on the asphalt
        assert paint.sum() > 20, name
        found = np.array([u[paint].mean(), v[paint].mean()])
        # The ground raster's 6 cm cells are 2.5 px at 10 m here: half a cell of rounding.
        assert np.linalg.norm(found - uv) < 1.5, (name, found, uv)
        if SHARE[name] > 0.2:
            assert np.linalg.norm(found - uv_sweep) > 5.0, name


def _flat_palette() -> Palette:
    return Palette(asphalt=(70, 70, 70), sidewalk=(150, 150, 150), kerb=(200, 200, 200), terrain=(40, 120, 40),
                   white_paint=(240, 240, 240), yellow_paint=(220, 180, 50), sky_zenith=(70, 120, 200),
                   sky_horizon=(180, 190, 200), sun_direction=(0.0, 0.0, 1.0), ambient=0.5,
                   haze_m=1e9, noise_sigma=0.0)


@pytest.mark.parametrize("name", RING)
def test_each_cameras_ground_truth_with_its_own_view_agrees_with_its_image(name):
    # A road 10 m wide along x through the ego, terrain beside it: each camera sees both.
    road = np.array([[-200.0, 5.0], [200.0, 5.0], [200.0, -5.0], [-200.0, -5.0]])
    scene = Scene(sidewalk_polys=[], kerb_polys=[], road_polys=[[road]], paint_polys=[], strokes=[], buildings=[])
    camera = AV2_RING[name].scaled(0.25)
    renderer = Renderer(camera, scene, _flat_palette(), seed=0)
    renderer._texture[:] = 1.0
    image = renderer.render(SE3.identity(), None).astype(int)
    grid = BevGrid()
    gt = GroundTruthRasterizer(grid, camera, class_set("default"))(
        SE3.identity(), VectorMap([np.column_stack([road, np.zeros(4)])]), None)
    assert np.array_equal(gt.visible, grid.visibility_mask(camera))
    counts = []
    for colour, expected in (((70, 70, 70), True), ((40, 120, 40), False)):
        v, u = np.nonzero(np.abs(image - colour).max(axis=2) < 8)
        ego = camera.unproject_to_ground(np.column_stack([u, v]).astype(float))
        rc = np.round(grid.bev_to_cell(grid.ego_SE3_bev(camera).inverse().transform_points(ego)[:, :2])).astype(int)
        inside = (rc[:, 0] >= 0) & (rc[:, 0] < grid.rows) & (rc[:, 1] >= 0) & (rc[:, 1] < grid.cols)
        rc = rc[inside]
        # What the image shows is in the view mask (but for cells across the image edge).
        assert gt.visible[rc[:, 0], rc[:, 1]].mean() > 0.95
        assert (gt.masks[0][rc[:, 0], rc[:, 1]] == expected).mean() > 0.98
        counts.append(len(rc))
    assert min(counts) > 300, counts


def test_from_log_renders_the_named_cameras_of_the_log_and_keeps_the_others_rows(tmp_path):
    out = tmp_path / "two"
    result = CliRunner().invoke(cli, ["simulate", str(out), "--from-log", str(AV2_LOG), "--cameras",
                                      "ring_side_left,stereo_front_left", "--frames", "2", "--scale", "0.05",
                                      "--fps", "10"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (out / argoverse2.CAMERAS_DIR).iterdir()) == ["ring_side_left", "stereo_front_left"]
    cameras, real = argoverse2.read_cameras(out), argoverse2.read_cameras(AV2_LOG)
    assert list(cameras)[:2] == ["ring_side_left", "stereo_front_left"] and set(cameras) == set(real)
    for name in ("ring_side_left", "stereo_front_left"):
        assert cameras[name].distortion == (0.0, 0.0, 0.0) and cameras[name].size == real[name].scaled(0.05).size
        stamps = _stamps(out, name)
        assert len(stamps) == 2
        assert stamps[0] - argoverse2.read_trajectory(AV2_LOG).start_ns == trigger_offset_ns(real[name], 1e8)
    # The cameras not rendered keep their rows as the log had them.
    assert cameras["ring_front_center"].distortion == real["ring_front_center"].distortion != (0.0, 0.0, 0.0)
    result = CliRunner().invoke(cli, ["simulate", str(tmp_path / "bad"), "--from-log", str(AV2_LOG),
                                      "--cameras", "ring_rear_middle"])
    assert result.exit_code != 0 and "ring_rear_middle" in result.output and "stereo_front_right" in result.output
