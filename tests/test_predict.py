"""Input resampling and the Predictor."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hdmap.backends import OnnxBackend, TorchBackend, cached_onnx
from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3
from hdmap.model import FTVP
from hdmap.model.checkpoint import load_model, save_checkpoint
from hdmap.model.config import LEVEL_EGO_R_CAM, InputConfig, ModelConfig, load_model_config
from hdmap.predict import InputWarp, Predictor, images_to_tensor


def tilted(camera: PinholeCamera, yaw_deg: float, pitch_deg: float, roll_deg: float) -> PinholeCamera:
    """`camera` turned about the ego's z and y axes and its own optical axis."""
    turn = Rotation.from_euler("ZY", [yaw_deg, pitch_deg], degrees=True).as_matrix()
    rotation = turn @ camera.ego_SE3_cam.rotation @ Rotation.from_euler("z", roll_deg, degrees=True).as_matrix()
    return dataclasses.replace(camera, ego_SE3_cam=SE3(rotation, camera.ego_SE3_cam.translation))


@pytest.mark.parametrize("scale, turn, rectify", [(0.25, (0, 0, 0), False), (0.125, (0, 0, 0), False),
                                                  (1.0, (0, 0, 0), False), (0.25, (1.0, 3.0, -1.5), False),
                                                  (0.25, (1.0, 3.0, -1.5), True), (0.125, (-1.0, -2.5, 1.0), True),
                                                  (1.0, (0, 0, 0), True)])
def test_input_warp_puts_a_ground_point_where_the_input_camera_sees_it(scale, turn, rectify):
    source = tilted(AV2_RING_FRONT_CENTER.scaled(scale), *turn)
    warp = InputWarp(InputConfig(rectify=rectify))
    target = warp.camera(source)
    if rectify:  # the input camera looks level in the source's heading, from the same place
        axis = source.ego_SE3_cam.rotation[:, 2]
        heading = SE3.from_yaw(np.arctan2(axis[1], axis[0]), np.zeros(3)).rotation
        np.testing.assert_allclose(target.ego_SE3_cam.rotation, heading @ LEVEL_EGO_R_CAM, atol=1e-12)
    else:
        np.testing.assert_array_equal(target.ego_SE3_cam.rotation, source.ego_SE3_cam.rotation)
    np.testing.assert_array_equal(target.ego_SE3_cam.translation, source.ego_SE3_cam.translation)
    point = np.array([[12.0, 1.5, 0.0]])            # ego frame, on the road ahead
    uv_src, _ = source.project_ego(point)
    uv_dst, _ = target.project_ego(point)
    image = np.zeros((source.height_px, source.width_px, 3), np.uint8)
    u, v = np.round(uv_src[0]).astype(int)
    r = max(2, int(6 * scale))
    image[v - r:v + r + 1, u - r:u + r + 1] = 255
    out = warp(image, source)
    assert out.shape == (256, 256, 3)
    rows, cols = np.nonzero(out[:, :, 0] > 60)
    weights = out[rows, cols, 0].astype(float)
    centre = np.array([np.average(cols, weights=weights), np.average(rows, weights=weights)])
    # The dot's centre is rounded to a whole source pixel: allow that, scaled to the input.
    assert np.linalg.norm(centre - uv_dst[0]) < 0.7 * target.fx_px / source.fx_px + 0.3
    if rectify and any(turn):
        # A camera pitched by degrees: rectification moves the point by many input pixels.
        unrectified, _ = InputWarp(InputConfig()).camera(source).project_ego(point)
        assert np.linalg.norm(unrectified[0] - uv_dst[0]) > 5


def test_rectified_input_of_a_level_camera_is_its_plain_resampling():
    level = dataclasses.replace(AV2_RING_FRONT_CENTER.scaled(0.25),
                                ego_SE3_cam=SE3(LEVEL_EGO_R_CAM, AV2_RING_FRONT_CENTER.ego_SE3_cam.translation))
    image = np.random.default_rng(0).integers(0, 256, (level.height_px, level.width_px, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (9, 9), 3)  # smooth, so that two bilinear samplers agree closely
    plain, rectified = InputWarp(InputConfig())(image, level), InputWarp(InputConfig(rectify=True))(image, level)
    assert np.abs(plain.astype(int) - rectified.astype(int)).max() <= 2


def test_predictor_returns_probabilities_on_the_grid(tmp_path, sim_log, grid_model_config):
    torch.manual_seed(0)
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    predictor = Predictor(path, batch_size=3)
    sequence = open_sequence(sim_log)
    results = list(predictor.predict(sequence.frames(stop=5)))
    assert [f.index for f, _ in results] == [0, 1, 2, 3, 4]
    for frame, prediction in results:
        assert prediction.probabilities.shape == (2, 256, 256)
        assert prediction.probabilities.dtype == np.float32
        assert 0.0 <= prediction.probabilities.min() and prediction.probabilities.max() <= 1.0
        assert prediction.visible.shape == (256, 256) and 0.1 < prediction.visible.mean() < 0.9
        assert prediction.timestamp_ns == frame.timestamp_ns
    # Same frames, batch of one: the same numbers (inference is deterministic).
    single = Predictor(path, batch_size=1)
    again = list(single.predict(sequence.frames(stop=2)))
    np.testing.assert_allclose(again[1][1].probabilities, results[1][1].probabilities, atol=1e-5)


def test_a_rectified_predictor_places_its_bev_at_the_level_input_camera(tmp_path, sim_log, grid_model_config):
    rectified = dataclasses.replace(grid_model_config, input=dataclasses.replace(grid_model_config.input,
                                                                               rectify=True))
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(rectified), epoch=0, metrics={})
    predictor = Predictor(path)
    frame = next(open_sequence(sim_log).frames(stop=1))
    yawed = dataclasses.replace(frame, camera=tilted(frame.camera, 1.5, 0.0, 0.0))
    for f in (frame, yawed):
        (_, prediction), = predictor.predict([f])
        pose = prediction.city_SE3_cam
        np.testing.assert_allclose(pose.translation, f.city_SE3_cam.translation, atol=1e-9)
        # Its optical axis is level, in the mounted camera's heading.
        axis = f.city_SE3_cam.rotation[:, 2]
        np.testing.assert_allclose(pose.rotation[:, 2], np.array([*axis[:2], 0.0]) / np.linalg.norm(axis[:2]),
                                   atol=1e-9)
        np.testing.assert_array_equal(prediction.visible, predictor.warp.visible(predictor.grid, f.camera))


def test_predictor_refuses_another_config(tmp_path, grid_model_config, tiny_model_config):
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    with pytest.raises(ConfigError, match="trained with config"):
        Predictor(path, config=tiny_model_config)


EXAMPLE_LOG = Path(__file__).resolve().parents[1] / "examples" / "sim-0042"


@pytest.fixture(scope="module")
def onnx_cache(tmp_path_factory):
    """A private ONNX cache folder ($XDG_CACHE_HOME) for this module's predictors."""
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("xdg-cache")
        mp.setenv("XDG_CACHE_HOME", str(root))
        yield root / "hdmap"


def test_onnx_backend_matches_eager_on_the_example_log(onnx_cache):
    eager = Predictor(backend="torch")
    onnx = Predictor(backend="onnx")
    assert eager.backend.name == "torch" and onnx.backend.name == "onnx"
    assert Path(onnx.backend.source).parent == onnx_cache      # not beside the packaged weights
    frames = list(open_sequence(EXAMPLE_LOG).frames(stop=40, every=10))
    assert len(frames) == 4
    for (_, a), (_, b) in zip(eager.predict(frames), onnx.predict(frames), strict=True):
        np.testing.assert_allclose(b.probabilities, a.probabilities, atol=1e-4)
        np.testing.assert_array_equal(b.probabilities > 0.5, a.probabilities > 0.5)
        np.testing.assert_array_equal(b.visible, a.visible)
    batched = Predictor(backend="onnx", batch_size=3)          # dynamic batch, cache hit
    assert batched.backend.source == onnx.backend.source
    np.testing.assert_allclose(batched.probabilities([onnx.warp(f.image, f.camera) for f in frames[:3]]),
                               eager.probabilities([eager.warp(f.image, f.camera) for f in frames[:3]]),
                               atol=1e-4)


def test_the_shipped_hdmap_weights_predict_the_hdmap_classes_alike_in_both_backends(onnx_cache):
    eager = Predictor("cpu_hdmap", backend="torch")
    onnx = Predictor("cpu_hdmap", backend="onnx")
    assert eager.config == load_model_config("training/cpu_hdmap_stage4")  # the schedule's last stages: rectified input
    assert eager.classes == ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")
    frames = list(open_sequence(EXAMPLE_LOG).frames(stop=40, every=20))
    for (_, a), (_, b) in zip(eager.predict(frames), onnx.predict(frames), strict=True):
        assert a.probabilities.shape == (5, 256, 256)
        np.testing.assert_allclose(b.probabilities, a.probabilities, atol=1e-4)
        # Masks agree wherever rounding cannot decide: a cell within the tolerance of the
        # threshold may fall either side (one of 1.6 M did with the stage 7 weights).
        undecided = np.abs(a.probabilities - 0.5) <= 1e-4
        np.testing.assert_array_equal((b.probabilities > 0.5)[~undecided], (a.probabilities > 0.5)[~undecided])
        assert undecided.mean() < 1e-3                           # 0.03 % of cells here


def test_onnx_cache_is_rebuilt_when_the_checkpoint_changes_or_the_file_is_corrupt(tmp_path, grid_model_config):
    folder = tmp_path / "cache"
    path = tmp_path / "w.pt"
    torch.manual_seed(1)
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    model, _ = load_model(path)
    data, cached = cached_onnx(path, model, folder)
    assert cached.is_file() and cached.read_bytes() == data
    assert cached_onnx(path, model, folder) == (data, cached)  # hit
    image = torch.rand(1, 3, 256, 256)

    def agrees(model_bytes, model):
        np.testing.assert_allclose(OnnxBackend(model_bytes, 1)(image), TorchBackend(model)(image), atol=1e-4)

    # Corrupt file (same length, flipped bytes) and truncated file: exported again.
    for damage in (lambda b: b[:100] + bytes(255 - x for x in b[100:200]) + b[200:], lambda b: b[: len(b) // 2]):
        cached.write_bytes(damage(data))
        again, same = cached_onnx(path, model, folder)
        assert same == cached and cached.read_bytes() == again
        agrees(again, model)
    # Damaged digest file: exported again too.
    cached.with_suffix(".json").write_text("{not json")
    assert cached_onnx(path, model, folder)[1] == cached
    # New weights in the same checkpoint file: another entry, for the new weights.
    torch.manual_seed(2)
    save_checkpoint(path, FTVP(grid_model_config), epoch=1, metrics={})
    changed, _ = load_model(path)
    new_data, new_cached = cached_onnx(path, changed, folder)
    assert new_cached != cached
    agrees(new_data, changed)


def test_onnx_backend_without_a_writable_cache_exports_in_memory(tmp_path, grid_model_config, monkeypatch):
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(blocker))
    predictor = Predictor(path, backend="onnx")
    assert predictor.backend.name == "onnx" and predictor.backend.source == "memory"


def test_predictor_follows_the_config_that_travels_with_the_weights(tmp_path, sim_log):
    # Another input camera (512 x 512, focal twice the default) and the 8-class set.
    config = ModelConfig(name="other", classes="argoverse",
                         input=InputConfig(width_px=512, height_px=512, focal_px=586.0, cx_px=256.0, cy_px=170.0),
                         encoder_width=8, decoder_channels=(16, 16, 8, 8, 4))
    torch.manual_seed(0)
    path = tmp_path / "other.pt"
    save_checkpoint(path, FTVP(config), epoch=0, metrics={})
    model, _ = load_model(path)
    frame = next(iter(open_sequence(sim_log).frames(stop=1)))
    for backend in ("torch", "onnx"):
        predictor = Predictor(path, backend=backend)
        assert predictor.config == config
        assert predictor.classes == tuple(c.name for c in class_set("argoverse"))
        (_, prediction), = predictor.predict([frame])
        assert prediction.probabilities.shape == (8, 256, 256)
        image = InputWarp(config.input)(frame.image, frame.camera)
        assert image.shape == (512, 512, 3)
        with torch.inference_mode():
            expected = torch.sigmoid(model(images_to_tensor([image])).logits)[0].numpy()
        np.testing.assert_allclose(prediction.probabilities, expected, atol=1e-4)


def test_predictor_refuses_a_checkpoint_whose_output_is_not_the_grid(tmp_path, tiny_model_config):
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, FTVP(tiny_model_config), epoch=0, metrics={})
    with pytest.raises(ConfigError, match=f"^{path}: model output is 128 cells a side") as err:
        Predictor(path)
    assert "\n" not in str(err.value)


def test_auto_backend_falls_back_to_torch_where_the_export_fails(tmp_path, monkeypatch):
    monkeypatch.delenv("HDMAP_BACKEND", raising=False)
    # 384 px input: stride-8 features of 48 cells pooled to 32, which ONNX cannot express.
    camera = InputConfig(width_px=384, height_px=384, focal_px=439.5, cx_px=192.0, cy_px=127.5)
    config = ModelConfig(name="odd", input=camera, encoder_width=8, decoder_channels=(16, 16, 8, 8, 4))
    path = tmp_path / "odd.pt"
    save_checkpoint(path, FTVP(config), epoch=0, metrics={})
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert Predictor(path).backend.name == "torch"
    with pytest.raises(ConfigError, match=r"ONNX export failed \(SymbolicValueError: Unsupported: ONNX export of "
                                          r"operator adaptive_avg_pool2d") as err:
        Predictor(path, backend="onnx")
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def test_unknown_backend_is_refused(tmp_path, grid_model_config):
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    with pytest.raises(ConfigError, match="backend 'tensorrt'"):
        Predictor(path, backend="tensorrt")


def test_device_choice_is_checked_before_the_work(sim_log, tmp_path):
    from click.testing import CliRunner

    from hdmap.backends import make_backend
    from hdmap.build import BuildOptions
    from hdmap.cli.main import cli
    from hdmap.model.checkpoint import default_weights

    with pytest.raises(ConfigError, match="device"):
        BuildOptions(device="tpu")
    model, _ = load_model(default_weights())
    with pytest.raises(ConfigError, match="CPU only"):
        make_backend("onnx", model, default_weights(), 1, torch.device("cuda"))
    if not torch.cuda.is_available():
        result = CliRunner().invoke(cli, ["build", "sequence", str(sim_log), "--device", "cuda",
                                          "--out", str(tmp_path / "m")])
        assert result.exit_code == 1 and "no CUDA device" in result.output
        assert not (tmp_path / "m").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_predictions_equal_the_cpu_ones():
    frames = list(open_sequence(Path(__file__).resolve().parents[1] / "examples" / "sim-0042").frames(every=25))
    cpu = Predictor(backend="torch", device="cpu")
    gpu = Predictor(backend="torch", device="cuda", batch_size=4)
    images = [cpu.warp(f.image, f.camera) for f in frames]
    np.testing.assert_allclose(gpu.probabilities(images), cpu.probabilities(images), atol=1e-4)


def test_hdmap_backend_sets_what_auto_means(tmp_path, monkeypatch, grid_model_config):
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("HDMAP_BACKEND", "torch")
    assert Predictor(path).backend.name == "torch"
    assert Predictor(path, backend="onnx").backend.name == "onnx"  # an explicit choice wins
    monkeypatch.setenv("HDMAP_BACKEND", "onnx")
    assert Predictor(path).backend.name == "onnx"
    monkeypatch.setenv("HDMAP_BACKEND", "tensorrt")
    with pytest.raises(ConfigError, match="HDMAP_BACKEND='tensorrt'; expected one of"):
        Predictor(path)


def test_the_line_settings_of_a_checkpoint_reach_the_map_state_and_its_exports(tmp_path, sim_log):
    """Weights fitted by `hdmap model fit-lines` carry how their paint is read; a build
    keeps that beside its map state, so `hdmap export` reads the lines the same way."""
    from hdmap.build import BuildOptions, build_sequence, export_states, load_state
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, LaneReading, LineSettings

    config = ModelConfig(name="lanes", classes="hdmap", input=InputConfig(), encoder_width=8,
                         decoder_channels=(16, 16, 8, 8, 4))
    torch.manual_seed(0)
    fitted = {"white": {"dashed_width_m": 0.3, "double_width_m": 0.7}, "yellow": {"double_width_m": 0.5}}
    path = tmp_path / "lanes.pt"
    save_checkpoint(path, FTVP(config), epoch=0, metrics={}, extra={LINE_SETTINGS_KEY: fitted})
    assert Predictor(path, backend="torch").lane_reading == LaneReading(LineSettings(**fitted["white"]),
                                                                        LineSettings(**fitted["yellow"]))
    build_sequence(sim_log, tmp_path / "map", BuildOptions(weights=path, every=20, formats=("png",), backend="torch"),
                   progress=False)
    _, meta = load_state(tmp_path / "map")
    assert meta[LINE_SETTINGS_KEY]["white"]["dashed_width_m"] == 0.3
    assert meta[LINE_SETTINGS_KEY]["yellow"]["double_width_m"] == 0.5
    export_states([tmp_path / "map" / "map_state"], tmp_path / "again", ("vectors",), origin=(40.44, -79.99))
    _, again = load_state(tmp_path / "again")
    assert again[LINE_SETTINGS_KEY] == meta[LINE_SETTINGS_KEY]
    # Checkpoints are untrusted: bad settings are refused, naming the file.
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, FTVP(config), epoch=0, metrics={},
                    extra={LINE_SETTINGS_KEY: {"white": {"dashed_width_m": -1.0}}})
    with pytest.raises(ConfigError, match=r"bad\.pt.*line_settings"):
        Predictor(bad, backend="torch")


def test_frames_in_flight_are_one_per_thread_on_onnx_runtime_and_one_on_torch(tmp_path, grid_model_config):
    torch.manual_seed(0)
    path = tmp_path / "w.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={})
    assert Predictor(path, backend="onnx", threads=2, streams=None).streams == 2
    assert Predictor(path, backend="onnx", threads=2).streams == 1          # a caller on one thread
    assert Predictor(path, backend="torch", threads=2, streams=None).streams == 1
    # Two streams predict what one does, in the same order.
    frames = list(open_sequence(Path(__file__).resolve().parents[1] / "examples" / "sim-0042").frames(stop=5))
    one = [p.probabilities for _, p in Predictor(path, backend="onnx", threads=1).predict(frames)]
    two = [p.probabilities for _, p in Predictor(path, backend="onnx", threads=2, streams=2).predict(frames)]
    for a, b in zip(one, two, strict=True):
        np.testing.assert_array_equal(a, b)
