"""Widening a network to a larger class set (`hdmap.model.classes`, `hdmap model add-classes`)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from click.testing import CliRunner

from hdmap.cli.main import cli
from hdmap.errors import ConfigError
from hdmap.model.calibration import OFFSETS_KEY
from hdmap.model.checkpoint import load_model, save_checkpoint
from hdmap.model.classes import widened
from hdmap.model.ftvp import FTVP


@pytest.fixture(scope="module")
def hdmap_network(tiny_model_config):
    torch.manual_seed(0)
    return FTVP(replace(tiny_model_config, classes="hdmap", thin_classes=("lane_white", "lane_yellow"))).eval()


def dash_config(network):
    return replace(network.config, classes="hdmap_dash", thin_classes=("lane_white", "lane_yellow", "lane_dashed"))


def logits(network, image):
    with torch.no_grad():
        return network(image).logits


def test_widened_network_keeps_every_class_and_starts_the_new_one_as_its_like(hdmap_network):
    wide = widened(hdmap_network, dash_config(hdmap_network), {"lane_dashed": "lane_white"})
    assert wide.classes == (*hdmap_network.classes, "lane_dashed")
    image = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    old, new = logits(hdmap_network, image), logits(wide, image)
    assert new.shape[1] == old.shape[1] + 1
    assert torch.equal(new[:, :5], old)                                  # the old classes, bit for bit
    assert torch.equal(new[:, 5], old[:, hdmap_network.classes.index("lane_white")])


@pytest.mark.parametrize(("change", "like", "message"), [
    ({"encoder_width": 16}, {"lane_dashed": "lane_white"}, "differs from the network's"),
    ({}, {}, "needs a class of 'hdmap' to start from"),
    ({}, {"lane_dashed": "road"}, "needs a class of 'hdmap' to start from"),
    ({}, {"lane_dashed": "lane_white", "vehicle": "lane_white"}, "not classes that 'hdmap_dash' adds"),
    ({"classes": "default", "thin_classes": ()}, {}, "lacks ['lane_white', 'lane_yellow', 'ped_crossing']"),
    ({"classes": "hdmap", "thin_classes": ("lane_white", "lane_yellow")}, {}, "adds no class"),
])
def test_widening_refuses_what_it_cannot_keep(hdmap_network, change, like, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        widened(hdmap_network, replace(dash_config(hdmap_network), **change), like)


def test_add_classes_writes_a_checkpoint_that_trains_on_the_new_config(hdmap_network, tmp_path):
    source = tmp_path / "hdmap.pt"
    save_checkpoint(source, hdmap_network, epoch=3, metrics={}, extra={OFFSETS_KEY: {"vehicle": 1.0}},
                    half=True)
    config = tmp_path / "dash.toml"
    config.write_text(
        '[model]\nname = "tiny"\nclasses = "hdmap_dash"\nthin_classes = ["lane_white", "lane_yellow", "lane_dashed"]\n'
        "encoder_width = 8\nbottleneck_size = 4\ndecoder_channels = [16, 16, 8, 8, 8]\n"
        "[model.input]\nwidth_px = 128\nheight_px = 128\nfocal_px = 146.5\ncx_px = 64.0\ncy_px = 42.5\n")
    out = tmp_path / "dash.pt"
    args = ["model", "add-classes", str(source), "--config", str(config), "--like", "lane_dashed=lane_white",
            "--out", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    model, payload = load_model(out, expected=dash_config(hdmap_network))
    assert model.classes[-1] == "lane_dashed" and payload["epoch"] == 3
    assert OFFSETS_KEY not in payload                              # fitted for the old weights
    assert all(v.dtype == torch.float16 for v in payload["model"].values() if v.is_floating_point())
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 1 and "exists" in again.output
    bad = CliRunner().invoke(cli, [*args[:5], "--like", "lane_dashed", "--out", str(tmp_path / "x.pt")])
    assert bad.exit_code == 1 and "expected NEW=OLD" in bad.output
