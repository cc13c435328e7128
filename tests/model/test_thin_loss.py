"""The Dice term for thin classes: off by default, and a few steps lower the lane-line loss."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hdmap.model import FTVP
from hdmap.model.config import load_model_config
from hdmap.model.losses import dice_weights, ftvp_loss, positive_weights, soft_dice_loss
from hdmap.train import build_frameset


def test_configs_without_thin_classes_keep_the_plain_loss():
    assert load_model_config("cpu_default").thin_classes == ()
    assert dice_weights(("drivable", "vehicle"), (), 1.0) is None
    hd = load_model_config("cpu_hdmap")
    assert hd.classes == "hdmap" and hd.thin_classes == ("lane_white", "lane_yellow")
    w = dice_weights(("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing"), hd.thin_classes, 1.0)
    assert w.tolist() == [0.0, 0.0, 1.0, 1.0, 0.0]


def test_soft_dice_is_0_for_a_perfect_and_near_1_for_a_missed_line():
    masks = torch.zeros(1, 1, 16, 16)
    masks[0, 0, :, 7:9] = 1.0
    valid = torch.ones(1, 16, 16, dtype=torch.bool)
    perfect = (masks * 2 - 1) * 50
    assert soft_dice_loss(perfect, masks, valid, torch.ones(1)).item() == pytest.approx(0.0, abs=1e-3)
    assert soft_dice_loss(torch.full_like(masks, -50.0), masks, valid, torch.ones(1)).item() > 0.95


def test_a_few_steps_lower_the_loss_of_the_new_classes(sim_log, tiny_model_config):
    config = dataclasses.replace(tiny_model_config, classes="hdmap", thin_classes=("lane_white", "lane_yellow"))
    frames = build_frameset([sim_log], config, every=4)
    assert frames.masks.shape[1] == 5 and frames.masks[:, 2].any() and frames.masks[:, 4].any()
    torch.manual_seed(0)
    model = FTVP(config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    pos_weight = positive_weights(torch.tensor(frames.class_frequencies(), dtype=torch.float32))
    dice = dice_weights(frames.classes, config.thin_classes, config.dice_weight)
    images, masks, valid = frames.batch(np.arange(4))
    new = [2, 3, 4]

    def new_class_loss() -> float:
        with torch.no_grad():
            out = model(images)
            return ftvp_loss(type(out)(out.logits[:, new], [s[:, new] for s in out.side_logits], None),
                             masks[:, new], valid, pos_weight[new], 0.0, dice[new])[0].item()

    before = new_class_loss()
    for _ in range(12):
        loss, _ = ftvp_loss(model(images), masks, valid, pos_weight, 0.001, dice)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert new_class_loss() < 0.9 * before
