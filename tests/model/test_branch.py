"""The thin classes' decoder branch (`hdmap.model.branch`, `hdmap model add-branch`) and
training a part of a network alone (`TrainConfig.train_only`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from hdmap.backends import OnnxBackend, TorchBackend, cached_onnx
from hdmap.cli.main import cli
from hdmap.errors import ConfigError
from hdmap.model.branch import branched
from hdmap.model.calibration import OFFSETS_KEY, apply_offsets
from hdmap.model.checkpoint import load_model, save_checkpoint
from hdmap.model.classes import widened
from hdmap.model.config import ModelConfig, load_model_config
from hdmap.model.ftvp import FTVP
from hdmap.model.inference import fuse_for_inference
from hdmap.train import TrainConfig, frozen_except, hold_frozen_statistics, load_train_config, train

THIN = ("lane_white", "lane_yellow")


@pytest.fixture(scope="module")
def hdmap_network(tiny_model_config):
    torch.manual_seed(0)
    return FTVP(replace(tiny_model_config, classes="hdmap", thin_classes=THIN)).eval()


def branch_config(network, blocks=3):
    return replace(network.config, thin_branch_blocks=blocks)


def logits(network, image):
    with torch.no_grad():
        return network(image).logits


@pytest.fixture(scope="module")
def image():
    return torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(1))


@pytest.mark.parametrize("blocks", [1, 3])
def test_a_branch_of_copies_computes_the_same_logits(hdmap_network, image, blocks):
    new = branched(hdmap_network, branch_config(hdmap_network, blocks))
    assert new.decoder.thin == (2, 3) and len(new.decoder.branch) == blocks
    assert new.decoder.head.out_channels == 3 and new.decoder.branch_head.out_channels == 2
    assert torch.equal(logits(new, image), logits(hdmap_network, image))
    # The inference form, with oneDNN's ops and with the plain ones ONNX traces, agrees.
    for fused_ops in (None, False):
        assert torch.allclose(fuse_for_inference(new, fused_ops)(image), logits(new, image), atol=1e-4)


def test_the_onnx_export_of_a_branched_network_agrees(hdmap_network, image, tmp_path):
    new = branched(hdmap_network, branch_config(hdmap_network))
    path = tmp_path / "branch.pt"
    save_checkpoint(path, new, epoch=0, metrics={})
    model, _ = load_model(path)
    data, _ = cached_onnx(path, model, tmp_path / "onnx")
    np.testing.assert_allclose(OnnxBackend(data, 1)(image), TorchBackend(model)(image), atol=1e-4)


def test_a_branch_decodes_the_thin_classes_alone(hdmap_network, image):
    new = branched(hdmap_network, branch_config(hdmap_network))
    before = logits(new, image)
    with torch.no_grad():
        new.decoder.branch_head.bias.add_(5.0)
    after = logits(new, image)
    moved = (after - before).abs().amax(dim=(0, 2, 3))
    assert torch.allclose(moved[[2, 3]], torch.tensor(5.0)) and torch.equal(moved[[0, 1, 4]], torch.zeros(3))


def test_offsets_reach_the_class_of_either_head(hdmap_network, image):
    new = branched(hdmap_network, branch_config(hdmap_network))
    before = logits(new, image)
    apply_offsets(new, {"vehicle": 1.0, "lane_yellow": -2.0})
    shift = (logits(new, image) - before).mean(dim=(0, 2, 3))
    assert torch.allclose(shift, torch.tensor([0.0, -1.0, 0.0, 2.0, 0.0]), atol=1e-5)


@pytest.mark.parametrize(("change", "message"), [
    ({"thin_branch_blocks": 4}, "expected 0..3"),
    ({"thin_branch_blocks": 2, "thin_classes": ()}, "needs thin_classes"),
])
def test_the_config_refuses_a_branch_it_cannot_build(hdmap_network, change, message):
    with pytest.raises(ConfigError, match=message):
        replace(hdmap_network.config, **change)
    assert ModelConfig(multi_scale=False, thin_branch_blocks=5, thin_classes=("vehicle",)).thin_branch_blocks == 5


def test_adding_a_branch_refuses_other_changes(hdmap_network):
    with pytest.raises(ConfigError, match=r"differs .* in \['encoder_width'\]"):
        branched(hdmap_network, replace(branch_config(hdmap_network), encoder_width=16))
    with pytest.raises(ConfigError, match="has no thin-class branch"):
        branched(hdmap_network, hdmap_network.config)
    with pytest.raises(ConfigError, match="already has"):
        branched(branched(hdmap_network, branch_config(hdmap_network)), branch_config(hdmap_network, 2))
    dash = replace(hdmap_network.config, classes="hdmap_dash", thin_classes=(*THIN, "lane_dashed"))
    with pytest.raises(ConfigError, match="widen it first"):
        widened(branched(hdmap_network, branch_config(hdmap_network)), replace(dash, thin_branch_blocks=3),
                {"lane_dashed": "lane_white"})


def test_a_widened_network_takes_a_branch_of_its_three_line_classes(hdmap_network, image):
    """Widen, then branch (configs/training/cpu_hdmap_dash_branch.toml's recipe): the line type's
    channel starts as lane_white's, in the branch, and every other class keeps its logits."""
    dash = replace(hdmap_network.config, classes="hdmap_dash", thin_classes=(*THIN, "lane_dashed"))
    wide = widened(hdmap_network, dash, {"lane_dashed": "lane_white"})
    new = branched(wide, replace(dash, thin_branch_blocks=3))
    assert new.decoder.thin == (2, 3, 5) and new.decoder.branch_head.out_channels == 3
    out, old = logits(new, image), logits(hdmap_network, image)
    assert torch.equal(out[:, :5], old) and torch.equal(out[:, 5], old[:, 2])


def test_a_branch_may_take_some_of_the_thin_classes(hdmap_network, image):
    """`thin_classes` picks what the branch decodes (configs/training/cpu_hdmap_dash_type.toml: the
    lines' type alone, their paint left to the shared decoder); the logits stay."""
    new = branched(hdmap_network, replace(branch_config(hdmap_network), thin_classes=("lane_yellow",)))
    assert new.decoder.thin == (3,) and new.decoder.branch_head.out_channels == 1
    assert new.decoder.head.out_channels == 4
    assert torch.equal(logits(new, image), logits(hdmap_network, image))
    with pytest.raises(ConfigError, match=r"differs .* in \['classes'\]"):
        branched(hdmap_network, replace(branch_config(hdmap_network), classes="hdmap_dash",
                                        thin_classes=(*THIN, "lane_dashed")))


def test_the_packaged_branch_configs_differ_in_their_classes_alone():
    plain, dash = load_model_config("training/cpu_hdmap_branch"), load_model_config("training/cpu_hdmap_dash_branch")
    assert dash.classes == "hdmap_dash" and dash.thin_classes == (*THIN, "lane_dashed")
    assert replace(dash, classes=plain.classes, thin_classes=plain.thin_classes) == plain
    assert load_train_config("training/cpu_hdmap_dash_branch") == load_train_config("training/cpu_hdmap_branch")
    assert replace(load_model_config("training/cpu_hdmap_dash_type"), thin_classes=dash.thin_classes) == dash


def test_the_vehicles_may_take_the_branch_and_train_alone_in_it(hdmap_network, image):
    """configs/training/cpu_hdmap_vehicle_branch.toml: the branch decodes the vehicle layer (not a
    lane line); the logits stay, and training the branch moves the vehicles alone."""
    net = branched(hdmap_network, replace(branch_config(hdmap_network), thin_classes=("vehicle",)))
    assert net.decoder.thin == (1,) and net.decoder.head_classes == [0, 2, 3, 4]
    before = logits(net, image)
    assert torch.equal(before, logits(hdmap_network, image))
    optimizer = torch.optim.Adam(frozen_except(net, ("decoder.branch",)), lr=1e-2)
    for _ in range(2):
        net.train()
        hold_frozen_statistics(net, ("decoder.branch",))
        loss = net(image).logits.sigmoid().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = logits(net.eval(), image)
    assert torch.equal(after[:, [0, 2, 3, 4]], before[:, [0, 2, 3, 4]])
    assert not torch.allclose(after[:, 1], before[:, 1])
    packaged = load_model_config("training/cpu_hdmap_vehicle_branch")
    lanes = load_model_config("training/cpu_hdmap_branch")
    assert packaged.thin_classes == ("vehicle",) and replace(packaged, thin_classes=lanes.thin_classes) == lanes
    train = load_train_config("training/cpu_hdmap_vehicle_branch")
    lane_train = load_train_config("training/cpu_hdmap_branch")
    assert train.train_only == ("decoder.branch",) and train.class_weights == {"vehicle": 2.5}
    assert replace(train, class_weights=lane_train.class_weights, epochs=lane_train.epochs) == lane_train


def test_training_only_the_branch_leaves_every_other_output_bit_for_bit(hdmap_network, image):
    net = branched(hdmap_network, branch_config(hdmap_network))
    before = logits(net, image)
    frozen = {k: v.clone() for k, v in net.state_dict().items() if not k.startswith("decoder.branch")}
    params = frozen_except(net, ("decoder.branch",))
    assert {id(p) for p in params} == {id(p) for n, p in net.named_parameters() if n.startswith("decoder.branch")}
    optimizer = torch.optim.Adam(params, lr=1e-2)
    for _ in range(3):
        net.train()
        hold_frozen_statistics(net, ("decoder.branch",))
        assert net.decoder.branch[0].before[1].training and not net.decoder.blocks[0].before[1].training
        loss = net(image).logits[:, [2, 3]].sigmoid().mean() + net(image).logits.mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    net.eval()
    after = logits(net, image)
    assert all(torch.equal(frozen[k], v) for k, v in net.state_dict().items() if k in frozen)  # BN statistics too
    assert torch.equal(after[:, [0, 1, 4]], before[:, [0, 1, 4]])
    assert not torch.allclose(after[:, [2, 3]], before[:, [2, 3]])
    with pytest.raises(ConfigError, match="names no parameter"):
        frozen_except(net, ("decoder.nothing",))


def test_add_branch_and_train_the_branch_alone(hdmap_network, tmp_path, sim_log):
    source = tmp_path / "hdmap.pt"
    save_checkpoint(source, hdmap_network, epoch=3, metrics={}, extra={OFFSETS_KEY: {"vehicle": 1.0}})
    config = tmp_path / "branch.toml"
    config.write_text(
        '[model]\nname = "tiny"\nclasses = "hdmap"\nthin_classes = ["lane_white", "lane_yellow"]\n'
        "encoder_width = 8\nbottleneck_size = 4\ndecoder_channels = [16, 16, 8, 8, 8]\nthin_branch_blocks = 3\n"
        "[model.input]\nwidth_px = 128\nheight_px = 128\nfocal_px = 146.5\ncx_px = 64.0\ncy_px = 42.5\n")
    out = tmp_path / "branch.pt"
    args = ["model", "add-branch", str(source), "--config", str(config), "--out", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    model, payload = load_model(out, expected=branch_config(hdmap_network))
    assert payload[OFFSETS_KEY] == {"vehicle": 1.0} and payload["epoch"] == 3   # the same logits: still fitted
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 1 and "exists" in again.output
    # A few steps of the branch alone, from it, keep every weight outside the branch.
    cfg = TrainConfig(epochs=1, batch_size=4, lr=1e-3, every=8, threads=1, workers=0, train_only=("decoder.branch",))
    train([sim_log], [sim_log], tmp_path / "run", model.config, cfg, max_steps=2, init=out)
    tuned, _ = load_model(tmp_path / "run" / "last.pt")
    start = model.state_dict()
    changed = {k for k, v in tuned.state_dict().items() if not torch.equal(v, start[k])}
    assert changed and all(k.startswith("decoder.branch") for k in changed)
