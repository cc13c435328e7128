"""The FTVP network: shapes, gradients, the CVT and cycle loss against their definitions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hdmap.config import packaged_config, read_toml
from hdmap.errors import ConfigError
from hdmap.model import FTVP, ModelConfig, load_model_config
from hdmap.model.cross_view import CrossViewTransformer
from hdmap.model.encoder import ResNet18Encoder
from hdmap.model.projection import CycledViewProjection, cycle_loss


def test_encoder_scales_and_channels():
    enc = ResNet18Encoder(16)
    feats = enc(torch.zeros(1, 3, 64, 96))
    assert enc.channels == (16, 32, 64, 128)
    assert [tuple(f.shape[1:]) for f in feats] == [(16, 16, 24), (32, 8, 12), (64, 4, 6), (128, 2, 3)]


def test_resnet18_at_full_width_has_the_standard_parameter_count():
    # torchvision's resnet18 has 11,689,512 parameters, of which the fc layer is 513,000.
    assert sum(p.numel() for p in ResNet18Encoder(64).parameters()) == 11_689_512 - 513_000


@pytest.mark.parametrize("name,batch", [("cpu_default", 2), ("ftvp_paper", 1)])
def test_output_shapes_at_every_scale(name, batch):
    cfg = load_model_config(name)
    model = FTVP(cfg).eval()
    with torch.no_grad():
        out = model(torch.rand(batch, 3, cfg.input.height_px, cfg.input.width_px))
    assert out.logits.shape == (batch, 2, 256, 256)
    assert [tuple(s.shape) for s in out.side_logits] == [(batch, 2, 8, 8), (batch, 2, 16, 16), (batch, 2, 32, 32)]
    assert torch.isfinite(out.logits).all() and all(torch.isfinite(s).all() for s in out.side_logits)
    assert out.cycle_loss is not None and torch.isfinite(out.cycle_loss)


def test_every_parameter_receives_a_gradient(tiny_model_config):
    torch.manual_seed(0)
    model = FTVP(tiny_model_config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    images = torch.rand(2, 3, 128, 128)
    # Two steps: residual branches start as identity (zero-initialised last BN), so
    # their convolutions only see gradient once that BN has moved off zero.
    for _ in range(2):
        optimizer.zero_grad()
        out = model(images)
        loss = out.logits.square().mean() + sum(s.square().mean() for s in out.side_logits) + out.cycle_loss
        loss.backward()
        optimizer.step()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert missing == []


def test_cross_view_transformer_equals_its_definition():
    torch.manual_seed(1)
    c, h, w = 3, 2, 2
    cvt = CrossViewTransformer(c)
    front, top, cycled = (torch.randn(1, c, h, w) for _ in range(3))
    with torch.no_grad():
        out = cvt(front, top, cycled).numpy()[0]
        q = cvt.query_conv(top).numpy()[0].reshape(c, -1)
        k = cvt.key_conv(front).numpy()[0].reshape(c, -1)
        v = cvt.value_conv(cycled).numpy()[0].reshape(c, -1)
        wconv, bconv = cvt.fuse_conv.weight.numpy(), cvt.fuse_conv.bias.numpy()
    n = h * w
    r = np.array([[q[:, i] @ k[:, j] / np.linalg.norm(q[:, i]) / np.linalg.norm(k[:, j]) for j in range(n)]
                  for i in range(n)])
    attention, index = r.max(axis=1), r.argmax(axis=1)
    t = v[:, index].reshape(c, h, w)
    stacked = np.concatenate([front.numpy()[0], t])  # Concat(X, T)
    padded = np.pad(stacked, ((0, 0), (1, 1), (1, 1)))
    conv = np.zeros((c, h, w))
    for o in range(c):
        for y in range(h):
            for x in range(w):
                conv[o, y, x] = np.sum(wconv[o] * padded[:, y:y + 3, x:x + 3]) + bconv[o]
    expected = top.numpy()[0] + conv * attention.reshape(1, h, w)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)


def test_cycle_loss_is_the_l1_distance_of_x_and_x_cycled():
    torch.manual_seed(2)
    cvp = CycledViewProjection((4, 4), cycle=True)
    x = torch.randn(2, 5, 4, 4)
    top, back = cvp(x)
    assert top.shape == back.shape == x.shape
    assert torch.isclose(cycle_loss(x, back), (x - back).abs().sum() / x.numel())


ABLATION_ROWS = {
    "baseline": dict(mlp=False, correlation=False, cycle=False, feature_selection=False, multi_scale=False,
                     deep_supervision=False),
    "+mlp": dict(mlp=True, correlation=False, cycle=False, feature_selection=False, multi_scale=False,
                 deep_supervision=False),
    "+correlation": dict(mlp=True, correlation=True, cycle=False, feature_selection=False, multi_scale=False,
                         deep_supervision=False),
    "+cycle": dict(mlp=True, correlation=True, cycle=True, feature_selection=False, multi_scale=False,
                   deep_supervision=False),
    "+feature selection": dict(mlp=True, correlation=True, cycle=True, feature_selection=True, multi_scale=False,
                               deep_supervision=False),
    "+multi-scale": dict(mlp=True, correlation=True, cycle=True, feature_selection=True, multi_scale=True,
                         deep_supervision=False),
    "+deep supervision": {},
}


@pytest.mark.parametrize("row", list(ABLATION_ROWS))
def test_ablation_rows_are_switches_of_one_network(row, tiny_model_config):
    cfg = dataclasses.replace(tiny_model_config, **ABLATION_ROWS[row])
    out = FTVP(cfg).eval()(torch.rand(1, 3, 128, 128))
    assert out.logits.shape == (1, 2, 128, 128)
    assert (out.cycle_loss is not None) == cfg.cycle
    assert len(out.side_logits) == (0 if not cfg.deep_supervision else (3 if cfg.multi_scale else 1))


def test_packaged_cpu_config_equals_the_dataclass_defaults():
    data = read_toml(packaged_config("cpu_default"))["model"]
    assert load_model_config("cpu_default") == ModelConfig()
    assert set(data) == {f.name for f in dataclasses.fields(ModelConfig)}


def test_bad_model_configs(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nwidth = 3\n")
    with pytest.raises(ConfigError, match="unknown keys"):
        load_model_config(bad)
    with pytest.raises(ConfigError, match="needs mlp"):
        ModelConfig(mlp=False)
    with pytest.raises(ConfigError, match="decoder_channels"):
        ModelConfig(decoder_channels=(8, 8))
