"""Mirroring training frames left to right: image and BEV flip together, and for a level
centred input camera the mirrored frame is the view of the mirrored world."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import ConfigError
from hdmap.geometry.grid import BevGrid
from hdmap.model.checkpoint import load_checkpoint
from hdmap.model.config import InputConfig, load_model_config
from hdmap.train import TrainConfig, check_mirror, load_train_config, mirror_batch, train


def _batch(b: int = 4):
    g = torch.Generator().manual_seed(0)
    return (torch.rand(b, 3, 6, 10, generator=g), torch.rand(b, 2, 8, 8, generator=g),
            torch.rand(b, 8, 8, generator=g) > 0.5)


def test_all_mirrored_flips_the_image_columns_and_the_bev_columns_together():
    images, masks, valid = _batch()
    mi, mm, mv = mirror_batch(images, masks, valid, torch.Generator().manual_seed(1), 1.0)
    assert torch.equal(mi, images.flip(-1)) and torch.equal(mm, masks.flip(-1)) and torch.equal(mv, valid.flip(-1))
    assert torch.equal(mi[0, :, 2, 0], images[0, :, 2, 9])         # column 0 <- column 9
    assert torch.equal(images, _batch()[0])                        # the input is left as it was


def test_no_mirroring_draws_nothing_and_returns_the_batch():
    images, masks, valid = _batch()
    g = torch.Generator().manual_seed(1)
    state = g.get_state()
    out = mirror_batch(images, masks, valid, g, 0.0)
    assert all(a is b for a, b in zip(out, (images, masks, valid), strict=True))
    assert torch.equal(g.get_state(), state)


def test_a_share_is_mirrored_seeded_and_the_same_whatever_the_ranks():
    images, masks, valid = _batch(400)
    a = mirror_batch(images, masks, valid, torch.Generator().manual_seed(3), 0.5)
    b = mirror_batch(images, masks, valid, torch.Generator().manual_seed(3), 0.5)
    flipped = [bool(torch.equal(a[0][i], images[i].flip(-1))) for i in range(400)]
    assert 160 < sum(flipped) < 240 and torch.equal(a[0], b[0])
    # Each frame's mask and valid cells go with its image.
    assert all(torch.equal(a[1][i], masks[i].flip(-1) if f else masks[i]) for i, f in enumerate(flipped))
    # Two ranks of 200 each take their rows of the same global draws.
    halves = [mirror_batch(images[k * 200:(k + 1) * 200], masks[k * 200:(k + 1) * 200], valid[k * 200:(k + 1) * 200],
                           torch.Generator().manual_seed(3), 0.5, 400, k * 200)[0] for k in range(2)]
    assert torch.equal(torch.cat(halves), a[0])


def test_for_a_level_centred_input_camera_the_mirror_image_is_the_mirrored_worlds_view():
    """A ground point (x, y) and its mirror (x, -y): the BEV cells are mirror columns exactly,
    the pixels mirror columns within the half pixel cx 128 lies off the centre column."""
    grid = BevGrid()
    camera = load_model_config("training/cpu_hdmap_stage13").input.camera(AV2_RING_FRONT_CENTER.ego_SE3_cam)
    bev = np.array([[10.0, 3.0], [25.0, -6.5], [38.0, 1.2], [6.0, 0.4]])
    mirrored = bev * [1.0, -1.0]
    cells, cells_m = grid.bev_to_cell(bev), grid.bev_to_cell(mirrored)
    assert np.allclose(cells_m[:, 0], cells[:, 0]) and np.allclose(cells_m[:, 1], grid.cols - 1 - cells[:, 1])
    ego_SE3_bev = BevGrid.ego_SE3_bev(camera)
    to_ego = [ego_SE3_bev.transform_points(np.column_stack([p, np.zeros(len(p))])) for p in (bev, mirrored)]
    (uv, _), (uv_m, _) = (camera.project_ego(p) for p in to_ego)
    assert np.allclose(uv_m[:, 1], uv[:, 1], atol=1e-9)
    assert np.abs(uv_m[:, 0] - (camera.width_px - 1 - uv[:, 0])).max() <= 1.0 + 1e-9
    # The camera's view on the ground is its own mirror image but for a column at the edge.
    visible = grid.visibility_mask(camera)
    assert (visible != visible[:, ::-1]).mean() < 0.01


def test_mirroring_is_refused_for_a_camera_whose_mirror_image_is_no_view():
    model = load_model_config("training/cpu_hdmap_stage13")
    check_mirror(TrainConfig(mirror=0.5), model)
    for inp in (dataclasses.replace(model.input, rectify=False), dataclasses.replace(model.input, cx_px=130.0)):
        with pytest.raises(ConfigError, match="mirror"):
            check_mirror(TrainConfig(mirror=0.5), dataclasses.replace(model, input=inp))
    check_mirror(TrainConfig(), dataclasses.replace(model, input=InputConfig(cx_px=100.0)))  # off: no check
    for share in (-0.1, 1.5):
        with pytest.raises(ConfigError, match="mirror"):
            TrainConfig(mirror=share)


def test_the_stage_13_config_is_stage_12s_with_half_the_frames_mirrored():
    assert load_model_config("training/cpu_hdmap_stage13") == load_model_config("training/cpu_hdmap_stage12")
    assert load_train_config("training/cpu_hdmap_stage13").mirror == 0.5
    assert dataclasses.replace(load_train_config("training/cpu_hdmap_stage13"), mirror=0.0) \
        == load_train_config("training/cpu_hdmap_stage12")


def test_training_with_mirroring_is_deterministic_and_not_training_without(tmp_path, sim_log, tiny_model_config):
    model = dataclasses.replace(tiny_model_config, input=dataclasses.replace(tiny_model_config.input, rectify=True))
    cfg = TrainConfig(epochs=1, batch_size=2, lr=1e-3, every=8, threads=1)

    def weights(name: str, mirror: float) -> dict[str, torch.Tensor]:
        train([sim_log], [sim_log], tmp_path / name, model, dataclasses.replace(cfg, mirror=mirror), max_steps=2,
              cache=tmp_path / "cache")
        return load_checkpoint(tmp_path / name / "last.pt")["model"]

    a, b, plain = weights("a", 0.5), weights("b", 0.5), weights("plain", 0.0)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], plain[k]) for k in a if a[k].is_floating_point())
    with pytest.raises(ConfigError, match="mirror"):
        train([sim_log], [sim_log], tmp_path / "refused", tiny_model_config, dataclasses.replace(cfg, mirror=0.5))
