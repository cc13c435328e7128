"""Per-class BCE weights (`TrainConfig.class_weights`): a training setting that weighs
classes' terms, leaves the unweighted loss exact, and lets a fine-tuning stage start from
weights of the same network."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hdmap.errors import ConfigError
from hdmap.model.config import load_model_config
from hdmap.model.losses import bce_class_weights, positive_weights, segmentation_loss
from hdmap.train import load_train_config

CLASSES = ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")


def test_no_weights_leave_the_loss_exactly_as_before():
    assert bce_class_weights(CLASSES, {}) is None
    torch.manual_seed(0)
    logits, masks = torch.randn(2, 5, 8, 8), (torch.rand(2, 5, 8, 8) > 0.7).float()
    valid = torch.ones(2, 8, 8, dtype=torch.bool)
    pos = positive_weights(torch.full((5,), 0.1))
    ones = bce_class_weights(CLASSES, {"vehicle": 1.0})
    plain = segmentation_loss(logits, masks, valid, pos).item()
    assert segmentation_loss(logits, masks, valid, pos, ones).item() == plain


def test_a_weight_multiplies_that_class_term_only():
    """Two classes with known per-class BCE: the loss is the class-weighted mean."""
    logits = torch.zeros(1, 2, 4, 4)                 # p = 0.5 everywhere: BCE log 2 per cell
    masks = torch.zeros(1, 2, 4, 4)                  # all negative: pos_weight plays no part
    valid = torch.ones(1, 4, 4, dtype=torch.bool)
    pos = torch.ones(2)
    plain = segmentation_loss(logits, masks, valid, pos).item()
    weighted = segmentation_loss(logits, masks, valid, pos, bce_class_weights(("drivable", "vehicle"),
                                                                              {"vehicle": 3.0})).item()
    assert plain == pytest.approx(torch.log(torch.tensor(2.0)).item(), rel=1e-6)
    assert weighted == pytest.approx(plain * (1 + 3) / 2, rel=1e-6)


def test_unknown_classes_and_non_positive_weights_are_refused():
    with pytest.raises(ConfigError, match=r"class_weights for \['truck'\].*expected some of \['drivable'"):
        bce_class_weights(CLASSES, {"truck": 2.0})
    with pytest.raises(ConfigError, match="expected positive numbers"):
        bce_class_weights(CLASSES, {"vehicle": 0})


def test_the_stage_2_config_is_the_stage_1_network_with_vehicles_weighted():
    """`--init` needs the same model config; only the [train] table differs."""
    assert load_model_config("training/cpu_hdmap_stage2") == load_model_config("cpu_hdmap")
    assert load_train_config("training/cpu_hdmap_stage2").class_weights == {"vehicle": 2.5}
    assert load_train_config("cpu_hdmap").class_weights == {}


def test_the_stage_4_config_is_the_same_network_on_rectified_input():
    """Stage 4 starts (`--init`) from stage 3: the network is the same, its input camera level."""
    stage2, stage4 = load_model_config("training/cpu_hdmap_stage2"), load_model_config("training/cpu_hdmap_stage4")
    assert stage4.input == dataclasses.replace(stage2.input, rectify=True)
    assert dataclasses.replace(stage4, input=stage2.input) == stage2
    assert load_train_config("training/cpu_hdmap_stage4").class_weights == {"vehicle": 2.5}


def test_the_stage_12_config_is_stage_4s_network_with_the_lane_lines_weighted_too():
    assert load_model_config("training/cpu_hdmap_stage12") == load_model_config("training/cpu_hdmap_stage4")
    assert load_train_config("training/cpu_hdmap_stage12").class_weights == {"vehicle": 2.5, "lane_white": 2.0,
                                                                   "lane_yellow": 2.0}
    assert dataclasses.replace(load_train_config("training/cpu_hdmap_stage12"), class_weights={"vehicle": 2.5}) \
        == load_train_config("training/cpu_hdmap_stage4")


def test_a_config_file_with_weights_for_foreign_classes_is_refused_naming_it(tmp_path):
    config = tmp_path / "mine.toml"
    config.write_text('[model]\nname = "mine"\nclasses = "default"\n\n[train.class_weights]\nlane_white = 2.0\n')
    with pytest.raises(ConfigError, match=r"mine\.toml \[train\]: class_weights for \['lane_white'\]"):
        load_train_config(config)
    config.write_text('[model]\nname = "mine"\nclasses = "default"\n\n[train.class_weights]\nvehicle = 2.0\n')
    assert load_train_config(config).class_weights == {"vehicle": 2.0}
