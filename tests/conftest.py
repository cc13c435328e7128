"""Shared fixtures: paths to the shared test data and writable copies of the logs.

The shared data lives next to the project, at `<project root>/../shared/data` (see
../shared/data/README.md). Tests never write there: anything they modify is copied into
`tmp_path` first.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import settings

from hdmap.data import argoverse2
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3

# No per-example deadline: a slow or busy CI machine must not turn timing into failures.
settings.register_profile("hdmap", deadline=None)
settings.load_profile("hdmap")

# The ONNX export cache (hdmap.backends) of tests goes to a folder of the test session, not
# to the user's ~/.cache; subprocesses started by tests inherit it. Removed when the session's
# process exits (each xdist worker has its own): left behind, every run kept 50-170 MB.
TEST_CACHE = tempfile.mkdtemp(prefix="hdmap-test-cache-")
os.environ["XDG_CACHE_HOME"] = TEST_CACHE
atexit.register(shutil.rmtree, TEST_CACHE, ignore_errors=True)


def pytest_xdist_auto_num_workers(config) -> int:
    """`-n auto` (pyproject.toml): one worker per core this process may use, its CPU
    affinity (`hdmap.threads.available_cores`); xdist alone counts physical cores where
    psutil is installed, and ignores the affinity."""
    from hdmap.threads import available_cores

    return available_cores()


PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data"
AV2_LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
AV2_LOG = SHARED_DATA / "av2" / "val" / AV2_LOG_ID
AV1_LOG = SHARED_DATA / "av1" / "tracking" / "1"

# A network small enough for a CLI or script test to train in seconds (a TOML [model]
# table; tests add their own [train] table).
TINY_MODEL_TOML = """
[model]
name = "tiny"
encoder_width = 8
bottleneck_size = 8
decoder_channels = [16, 16, 8, 8, 4]
"""

# Reduced image size for the AV2 ring_front_center camera (1550 x 2048, portrait): the
# same aspect ratio within the reader's 1 % tolerance (194 / 256 = 0.758 vs 0.757).
AV2_SMALL_SIZE = (194, 256)


def _require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared test data not found at {path}")
    return path


def copy_tree(src: Path, dst: Path) -> Path:
    """Copy a folder with fresh (writable) permissions; the shared data is read-only."""
    for item in src.rglob("*"):
        target = dst / item.relative_to(src)
        if item.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(item, target)
    dst.mkdir(parents=True, exist_ok=True)
    return dst


def write_jpeg(path: Path, width: int, height: int, rgb=(200, 30, 40)) -> Path:
    """A solid-colour JPEG of `width` x `height` (colour given as RGB)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = np.zeros((height, width, 3), dtype=np.uint8)
    bgr[:] = rgb[::-1]
    assert cv2.imwrite(str(path), bgr)
    return path


@pytest.fixture(params=["onnx", "torch"])
def each_backend(request, monkeypatch) -> str:
    """Runs a test once per CPU inference backend, as what "auto" means (HDMAP_BACKEND,
    inherited by subprocesses): the tests that run the network through a build or an eval
    pass with both. (`HDMAP_BACKEND=torch python -m pytest` runs the whole suite on one.)"""
    monkeypatch.setenv("HDMAP_BACKEND", request.param)
    return request.param


@pytest.fixture(scope="session")
def make_jpeg():
    """`make_jpeg(path, width, height, rgb=...)` writes a solid-colour JPEG."""
    return write_jpeg


@pytest.fixture(scope="session")
def av2_log() -> Path:
    """The shared, read-only AV2 log (no images)."""
    return _require(AV2_LOG)


@pytest.fixture(scope="session")
def av1_log() -> Path:
    """The shared, read-only AV1 tracking log."""
    return _require(AV1_LOG)


@pytest.fixture(scope="session")
def av2_cameras(av2_log) -> dict[str, PinholeCamera]:
    return argoverse2.read_cameras(av2_log)


@pytest.fixture(scope="session")
def av2_camera(av2_cameras) -> PinholeCamera:
    """The real AV2 ring_front_center camera (1550 x 2048, distorted)."""
    return av2_cameras["ring_front_center"]


@pytest.fixture(scope="session")
def av2_trajectory(av2_log):
    return argoverse2.read_trajectory(av2_log)


@pytest.fixture(scope="session")
def av2_vector_map(av2_log):
    return argoverse2.read_vector_map(argoverse2.find_map_file(av2_log))


@dataclass
class Av2Copy:
    """A writable copy of the AV2 log with a few small ring_front_center images."""

    root: Path
    image_dir: Path
    image_timestamps_ns: list[int]
    image_size: tuple[int, int]

    def image_path(self, i: int) -> Path:
        return self.image_dir / f"{self.image_timestamps_ns[i]}.jpg"


@pytest.fixture(scope="session")
def av2_pose_timestamps(av2_log) -> np.ndarray:
    return argoverse2.read_trajectory(av2_log).timestamps_ns


@pytest.fixture
def av2_copy(tmp_path, av2_log, av2_pose_timestamps) -> Av2Copy:
    """The AV2 log copied to tmp_path, plus three 194 x 256 JPEGs at 20 Hz.

    The first image sits exactly on pose row 100; the other two fall between pose rows.
    """
    root = copy_tree(av2_log, tmp_path / AV2_LOG_ID)
    t0 = int(av2_pose_timestamps[100])
    stamps = [t0, t0 + 50_000_000, t0 + 100_000_000]
    image_dir = root / "sensors" / "cameras" / "ring_front_center"
    for t in stamps:
        write_jpeg(image_dir / f"{t}.jpg", *AV2_SMALL_SIZE)
    return Av2Copy(root, image_dir, stamps, AV2_SMALL_SIZE)


@pytest.fixture
def av1_copy(tmp_path, av1_log) -> Path:
    """A writable copy of the AV1 tracking log."""
    return copy_tree(av1_log, tmp_path / "1")


@pytest.fixture
def simple_camera() -> PinholeCamera:
    """An ideal forward-looking camera 1.5 m above the ego origin, 1.0 m ahead, pitched
    down by 5 degrees; 640 x 480."""
    # Camera axes in the ego frame: x right = -y_ego, y down = -z_ego, z forward = +x_ego,
    # then pitch the optical axis down about the camera x axis.
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = np.radians(5.0)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(p), -np.sin(p)], [0.0, np.sin(p), np.cos(p)]])
    # Rotating about the camera x axis by +p turns z (forward) towards +y (down).
    ego_R_cam = base @ pitch.T
    return PinholeCamera("simple", 500.0, 500.0, 319.5, 239.5, 640, 480,
                         SE3(ego_R_cam, [1.0, 0.0, 1.5]))


@pytest.fixture(scope="session")
def sim_log(tmp_path_factory) -> Path:
    """A small simulated log (40 frames at 10 Hz, seed 5), shared read-only by tests."""
    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    out = tmp_path_factory.mktemp("sim") / "sim-5"
    simulate_log(out, SimulationConfig(seed=5, frames=40, traffic=15), preview=False)
    return out


@pytest.fixture(scope="session")
def tiny_model_config():
    """A model small enough to train a few steps in a test (output 128, upsampled to the
    256-cell grid by the loss); every switch on."""
    from hdmap.model.config import InputConfig, ModelConfig

    return ModelConfig(name="tiny", input=InputConfig(width_px=128, height_px=128, focal_px=146.5, cx_px=64.0,
                                                      cy_px=42.5),
                       encoder_width=8, bottleneck_size=4, decoder_channels=(16, 16, 8, 8, 8))


@pytest.fixture(scope="session")
def grid_model_config():
    """A small model whose output matches the BevGrid (256), for predictor/build tests."""
    from hdmap.model.config import InputConfig, ModelConfig

    return ModelConfig(name="small", input=InputConfig(), encoder_width=8, decoder_channels=(16, 16, 8, 8, 4))
