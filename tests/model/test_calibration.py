"""Per-class logit offsets (hdmap.model.calibration): the sweep's counts, the fit's rules,
and the offsets reaching the network's output in both backends; per camera, the extra
offsets of each camera reaching its views only."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from hdmap.errors import ConfigError
from hdmap.model.calibration import (
    CAMERA_OFFSETS_KEY,
    OFFSETS_KEY,
    OffsetSweep,
    apply_offsets,
    calibrated_classes,
    camera_offsets_of,
    fit_camera_offsets,
    fit_offsets,
    offsets_of,
)
from hdmap.model.checkpoint import save_checkpoint
from hdmap.model.ftvp import FTVP
from hdmap.predict import Predictor

GRID = (-1.0, 0.0, 1.0, 2.0)


@given(st.integers(0, 2**31 - 1))
def test_the_sweep_counts_what_thresholding_at_each_offset_gives(seed):
    rng = np.random.default_rng(seed)
    p = rng.random((2, 6, 7)).astype(np.float32)
    masks = (rng.random((2, 6, 7)) < 0.3).astype(np.float32)
    valid = rng.random((6, 7)) < 0.8
    sweep = OffsetSweep(("a", "b"), GRID)
    sweep.add(p, masks, valid)
    for c in range(2):
        for j, offset in enumerate(GRID):
            logits = np.log(p[c] / (1 - p[c])) - offset     # the network with the offset subtracted
            pred, truth = (logits >= 0)[valid], (masks[c] > 0.5)[valid]
            expected = [np.sum(pred & truth), np.sum(pred & ~truth), np.sum(~pred & truth)]
            assert sweep.counts[c, j].tolist() == expected


def test_the_fit_moves_an_overstated_class_and_not_one_already_right():
    # Class "vehicle": the truth is where p >= 0.8 (logit 1.39), so the IoU-best offset of
    # the grid is 1. Class "drivable": the truth is where p >= 0.5, so 0 is best.
    p = np.linspace(0.01, 0.99, 99, dtype=np.float32).reshape(1, 99).repeat(2, 0).reshape(2, 1, 99)
    masks = np.stack([p[0] >= 0.5, p[1] >= 0.8]).astype(np.float32)
    valid = np.ones((1, 99), bool)
    offsets, report = fit_offsets([(p, masks, valid)], ("drivable", "vehicle"), grid=GRID)
    assert offsets == {"drivable": 0.0, "vehicle": 1.0}
    assert report["classes"]["vehicle"]["iou_after"] > report["classes"]["vehicle"]["iou_before"]
    # Offsets add to those the predictions were made with.
    again, _ = fit_offsets([(p, masks, valid)], ("drivable", "vehicle"), current={"vehicle": 0.5}, grid=GRID)
    assert again["vehicle"] == 1.5


def test_painted_classes_keep_their_offset_and_a_flat_gain_is_no_reason_to_move():
    assert calibrated_classes(("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")) == (
        "drivable", "vehicle")
    p = np.linspace(0.01, 0.99, 99, dtype=np.float32).reshape(1, 1, 99)
    over = (p >= 0.8).astype(np.float32)                   # overstated, as the vehicle above
    valid = np.ones((1, 99), bool)
    offsets, report = fit_offsets([(p, over, valid)], ("ped_crossing",), current={"ped_crossing": 0.25}, grid=GRID)
    assert offsets == {"ped_crossing": 0.25} and report["classes"]["ped_crossing"]["fitted"] is False
    # Offset 1 gains 0.37 of IoU here (20 / 26 against 20 / 50): a larger minimum keeps 0.
    gain = report["classes"]["ped_crossing"]["iou_by_offset"]
    assert gain["1.0"] - gain["0.0"] == pytest.approx(20 / 26 - 20 / 50, abs=1e-6)
    kept, _ = fit_offsets([(p, over, valid)], ("vehicle",), grid=GRID, min_gain=0.5)
    assert kept == {"vehicle": 0.0}
    moved, _ = fit_offsets([(p, over, valid)], ("vehicle",), grid=GRID, min_gain=0.1)
    assert moved == {"vehicle": 1.0}


def test_only_fits_the_classes_it_names_and_the_others_keep_their_offsets():
    # Both classes are overstated as "vehicle" above (offset 1 is best for each); with
    # only=("vehicle",) the drivable offset stays what the predictions were made with.
    p = np.linspace(0.01, 0.99, 99, dtype=np.float32).reshape(1, 1, 99).repeat(2, 0)
    masks = (p >= 0.8).astype(np.float32)
    valid = np.ones((1, 99), bool)
    frames = [(p, masks, valid)]
    both, _ = fit_offsets(frames, ("drivable", "vehicle"), current={"drivable": 0.25}, grid=GRID)
    assert both == {"drivable": 1.25, "vehicle": 1.0}
    one, report = fit_offsets(frames, ("drivable", "vehicle"), current={"drivable": 0.25}, grid=GRID,
                              only=("vehicle",))
    assert one == {"drivable": 0.25, "vehicle": 1.0}
    assert report["classes"]["vehicle"]["fitted"] and not report["classes"]["drivable"]["fitted"]
    with pytest.raises(ConfigError, match="not classes of the network"):
        fit_offsets(frames, ("drivable", "vehicle"), grid=GRID, only=("bicycle",))
    with pytest.raises(ConfigError, match="painted classes keep offset 0"):
        fit_offsets(frames, ("vehicle", "ped_crossing"), grid=GRID, only=("ped_crossing",))


def test_ties_go_to_the_smaller_offset_and_nothing_to_fit_on_is_an_error():
    p = np.full((1, 1, 4), 0.99, np.float32)               # every offset of the grid gives the same masks
    masks = np.ones((1, 1, 4), np.float32)
    offsets, _ = fit_offsets([(p, masks, np.ones((1, 4), bool))], ("vehicle",), grid=GRID)
    assert offsets == {"vehicle": 0.0}
    with pytest.raises(ValueError, match="no frames"):
        fit_offsets([], ("vehicle",))
    with pytest.raises(ConfigError, match="increasing"):
        OffsetSweep(("vehicle",), (1.0, 0.0))


def test_offsets_shift_the_logits_of_both_backends_exactly(tmp_path, grid_model_config):
    torch.manual_seed(0)
    model = FTVP(grid_model_config).eval()
    plain, shifted = tmp_path / "plain.pt", tmp_path / "shifted.pt"
    save_checkpoint(plain, model, epoch=0, metrics={})
    save_checkpoint(shifted, model, epoch=0, metrics={}, extra={OFFSETS_KEY: {"vehicle": 1.5}})
    images = [np.random.default_rng(1).integers(0, 256, (256, 256, 3), dtype=np.uint8)]
    raw = Predictor(plain, backend="torch").probabilities(images)
    for backend in ("torch", "onnx"):
        predictor = Predictor(shifted, backend=backend)
        assert predictor.offsets == {"vehicle": 1.5}
        got = predictor.probabilities(images)
        logit = np.log(raw / (1 - raw))
        expected = 1 / (1 + np.exp(-(logit - np.array([0.0, 1.5]).reshape(1, 2, 1, 1))))
        np.testing.assert_allclose(got, expected, atol=2e-5)
    # apply_offsets changes the model in place, the head's bias only.
    before = {k: v.clone() for k, v in model.state_dict().items()}
    apply_offsets(model, {"drivable": -0.5})
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert changed == ["decoder.head.bias"]
    assert torch.allclose(model.decoder.head.bias, before["decoder.head.bias"] + torch.tensor([0.5, 0.0]))


@pytest.mark.parametrize("bad, match", [({"tree": 1.0}, "not classes of this model"),
                                        ({"vehicle": float("nan")}, "finite numbers"),
                                        ({"vehicle": "1"}, "finite numbers"),
                                        ([1.0, 2.0], "expected a table")])
def test_bad_offsets_in_a_checkpoint_are_refused_naming_the_file(tmp_path, grid_model_config, bad, match):
    assert offsets_of({}, ("drivable", "vehicle"), "w.pt") == {}
    with pytest.raises(ConfigError, match=match):
        offsets_of({OFFSETS_KEY: bad}, ("drivable", "vehicle"), "w.pt")
    path = tmp_path / "bad.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={}, extra={OFFSETS_KEY: bad})
    with pytest.raises(ConfigError, match=r"bad\.pt.*logit_offsets"):
        Predictor(path, backend="torch")


def test_each_camera_is_fitted_on_its_own_views_on_top_of_its_current_extra():
    # The side camera overstates vehicles (truth where p >= 0.8: offset 1 best), the front
    # one does not (truth where p >= 0.5); lane paint is never moved.
    p = np.linspace(0.01, 0.99, 99, dtype=np.float32).reshape(1, 1, 99).repeat(2, 0)
    valid = np.ones((1, 99), bool)
    classes = ("vehicle", "lane_white")
    views = [("ring_front_center", p, (p >= 0.5).astype(np.float32), valid),
             ("ring_side_left", p, (p >= 0.8).astype(np.float32), valid)] * 2
    offsets, report = fit_camera_offsets(views, classes, grid=GRID)
    assert offsets == {"ring_front_center": {"vehicle": 0.0, "lane_white": 0.0},
                       "ring_side_left": {"vehicle": 1.0, "lane_white": 0.0}}
    assert report["frames"] == 4 and report["cameras"]["ring_side_left"]["frames"] == 2
    side = report["cameras"]["ring_side_left"]["classes"]
    assert side["vehicle"]["iou_after"] > side["vehicle"]["iou_before"] and not side["lane_white"]["fitted"]
    # The views were predicted with an extra of 0.5 on the side camera: the fit adds to it.
    again, _ = fit_camera_offsets(views, classes, current={"ring_side_left": {"vehicle": 0.5}}, grid=GRID)
    assert again["ring_side_left"]["vehicle"] == 1.5 and again["ring_front_center"]["vehicle"] == 0.0
    # A camera that never sees the class keeps 0, though its masks are empty only at 0 and
    # above (IoU undefined there, 0 where an offset would make false cells).
    low = np.full((2, 1, 99), 0.3, np.float32)
    empty, report = fit_camera_offsets([("ring_side_right", low, np.zeros_like(low), valid)], classes, grid=GRID)
    assert empty == {"ring_side_right": {"vehicle": 0.0, "lane_white": 0.0}}
    assert report["cameras"]["ring_side_right"]["classes"]["vehicle"]["iou_by_offset"] == {
        "-1.0": 0.0, "0.0": None, "1.0": None, "2.0": None}
    with pytest.raises(ValueError, match="no frames"):
        fit_camera_offsets([], classes)
    with pytest.raises(ConfigError, match="painted classes keep offset 0"):
        fit_camera_offsets(views, classes, only=("lane_white",))


def _camera_checkpoints(tmp_path, config, extra):
    torch.manual_seed(0)
    model = FTVP(config).eval()
    plain, shifted = tmp_path / "plain.pt", tmp_path / "per-camera.pt"
    save_checkpoint(plain, model, epoch=0, metrics={}, extra={OFFSETS_KEY: {"vehicle": 0.5}})
    save_checkpoint(shifted, model, epoch=0, metrics={},
                    extra={OFFSETS_KEY: {"vehicle": 0.5}, CAMERA_OFFSETS_KEY: extra})
    return plain, shifted


def test_a_cameras_extra_offsets_move_its_views_only_by_the_known_logit(tmp_path, grid_model_config):
    plain, shifted = _camera_checkpoints(tmp_path, grid_model_config,
                                         {"ring_side_left": {"vehicle": 1.5, "drivable": -0.25},
                                          "ring_front_center": {"vehicle": 0.0},
                                          "a_camera_no_log_has": {"vehicle": 3.0}})
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(3)]
    cameras = ["ring_front_center", "ring_side_left", "ring_rear_left"]
    shift = np.array([[0.0, 0.0], [-0.25, 1.5], [0.0, 0.0]]).reshape(3, 2, 1, 1)   # (drivable, vehicle)
    got = {}
    for backend in ("torch", "onnx"):
        raw = Predictor(plain, backend=backend).probabilities(images, cameras)
        predictor = Predictor(shifted, backend=backend)
        assert predictor.offsets == {"vehicle": 0.5}            # the class offsets stay as they were
        assert predictor.camera_offsets["ring_side_left"] == {"vehicle": 1.5, "drivable": -0.25}
        got[backend] = predictor.probabilities(images, cameras)
        # Views of cameras without an extra (or with 0) are the very numbers of the plain checkpoint.
        assert np.array_equal(got[backend][[0, 2]], raw[[0, 2]])
        assert np.array_equal(predictor.probabilities(images), raw)        # no cameras: no extras
        logit = np.log(raw / (1 - raw))
        np.testing.assert_allclose(got[backend], 1 / (1 + np.exp(-(logit - shift))), atol=2e-5)
        # A batch of mixed cameras is each view alone.
        alone = np.concatenate([predictor.probabilities([im], [c]) for im, c in zip(images, cameras, strict=True)])
        np.testing.assert_allclose(got[backend], alone, atol=1e-6)
    np.testing.assert_allclose(got["onnx"], got["torch"], atol=1e-4)


def test_a_checkpoint_without_camera_offsets_predicts_as_before(tmp_path, grid_model_config):
    plain, _ = _camera_checkpoints(tmp_path, grid_model_config, {})
    predictor = Predictor(plain, backend="torch")
    assert predictor.camera_offsets == {} and camera_offsets_of({}, ("vehicle",), "w.pt") == {}
    images = [np.random.default_rng(2).integers(0, 256, (256, 256, 3), dtype=np.uint8)]
    assert np.array_equal(predictor.probabilities(images, ["ring_side_left"]), predictor.probabilities(images))


@pytest.mark.parametrize("bad, match", [({"ring_side_left": {"tree": 1.0}}, "not classes of this model"),
                                        ({"ring_side_left": {"vehicle": float("inf")}}, "finite numbers"),
                                        ({"ring_side_left": {"vehicle": True}}, "finite numbers"),
                                        ({"ring_side_left": 1.0}, "expected a table"),
                                        ([{"vehicle": 1.0}], "expected a table")])
def test_bad_camera_offsets_in_a_checkpoint_are_refused_naming_the_file(tmp_path, grid_model_config, bad, match):
    with pytest.raises(ConfigError, match=match):
        camera_offsets_of({CAMERA_OFFSETS_KEY: bad}, ("drivable", "vehicle"), "w.pt")
    path = tmp_path / "bad.pt"
    save_checkpoint(path, FTVP(grid_model_config), epoch=0, metrics={}, extra={CAMERA_OFFSETS_KEY: bad})
    with pytest.raises(ConfigError, match=r"bad\.pt.*camera_logit_offsets"):
        Predictor(path, backend="torch")
