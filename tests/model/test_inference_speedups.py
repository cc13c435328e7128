"""The inference form of the network (hdmap.model.inference): the plain eval model's
outputs within 1e-4, training and the checkpoint format untouched."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from hdmap.backends import TorchBackend
from hdmap.model import FTVP, InputConfig, load_model_config
from hdmap.model.checkpoint import default_weights, load_model
from hdmap.model.inference import InferenceFTVP, _Stem, fuse_for_inference, fused_ops_available

ATOL = 1e-4          # probabilities

MODES = [False, True] if fused_ops_available() else [False]


def _randomise_batch_norm(model: FTVP, seed: int = 0) -> FTVP:
    """Trained-like BN statistics and affine weights (random init has mean 0, var 1 and
    zero-initialised last BNs, which would make the folding trivial)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.2)
                m.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.1)
    return model


def _probabilities_agree(model: FTVP, images: torch.Tensor, fused_ops: bool) -> float:
    fast = fuse_for_inference(model, fused_ops=fused_ops)
    with torch.inference_mode():
        expected = torch.sigmoid(model(images).logits)
        got = torch.sigmoid(fast(images))
    assert got.shape == expected.shape and got.is_contiguous()
    error = float((got - expected).abs().max())
    assert error <= ATOL
    return error


def _images(batch: int, cfg, seed: int = 1) -> torch.Tensor:
    return torch.rand(batch, 3, cfg.input.height_px, cfg.input.width_px, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("fused_ops", MODES)
@pytest.mark.parametrize("batch", [1, 2])
def test_cpu_default_with_the_shipped_weights(fused_ops, batch):
    model, _ = load_model(default_weights())
    _probabilities_agree(model, _images(batch, model.config), fused_ops)


@pytest.mark.parametrize("fused_ops", MODES)
def test_paper_config_at_a_reduced_input(fused_ops):
    # 512 x 512 keeps the paper's widths and FTVP sizes (32, 16, 8) and, with fused ops,
    # runs the stem in bands (a 256 x 256 x 64 convolution output is 16 MB).
    cfg = load_model_config("ftvp_paper")
    cfg = dataclasses.replace(cfg, input=InputConfig(width_px=512, height_px=512, focal_px=586.5, cx_px=256.0,
                                                     cy_px=170.0))
    torch.manual_seed(0)
    model = _randomise_batch_norm(FTVP(cfg)).eval()
    fast = fuse_for_inference(model, fused_ops=fused_ops)
    stem = fast.encoder.stem
    assert not fused_ops or (stem.banded and stem.BAND_BYTES // (2 * 256 * 64 * 4) < 128)
    _probabilities_agree(model, _images(1, cfg), fused_ops)


@pytest.mark.skipif(not fused_ops_available(), reason="no oneDNN fused ops in this torch")
def test_stem_bands_give_the_unbanded_values(monkeypatch):
    model, _ = load_model(default_weights())
    images = _images(2, model.config)
    whole = fuse_for_inference(model)
    with torch.inference_mode():
        expected = whole.encoder.stem(images)
        # 5 pooled rows a band: 13 bands of the 64 rows, the last one short.
        monkeypatch.setattr(_Stem, "BAND_BYTES", 2 * 128 * 32 * 4 * 5)
        banded = whole.encoder.stem(images)
        assert torch.equal(banded, expected)
        reference = model.encoder.stem((images - model.mean) / model.std)
    assert float((banded - reference).abs().max()) <= 1e-4 * float(reference.abs().max())
    _probabilities_agree(model, images, fused_ops=True)


@pytest.mark.parametrize("switch", ["mlp", "correlation", "cycle", "feature_selection", "multi_scale",
                                    "deep_supervision"])
def test_every_ablation_row(tiny_model_config, switch):
    off = {"mlp": dict(mlp=False, correlation=False, cycle=False, feature_selection=False),
           "correlation": dict(correlation=False, feature_selection=False)}.get(switch, {switch: False})
    cfg = dataclasses.replace(tiny_model_config, **off)
    torch.manual_seed(0)
    model = _randomise_batch_norm(FTVP(cfg)).eval()
    for fused_ops in MODES:
        _probabilities_agree(model, _images(2, cfg), fused_ops)


def test_training_is_untouched(tiny_model_config):
    torch.manual_seed(0)
    model = FTVP(tiny_model_config).train()
    before = copy.deepcopy(model)
    keys = list(model.state_dict())
    fast = fuse_for_inference(model)
    assert isinstance(fast, InferenceFTVP) and not fast.training
    assert model.training and all(m.training for m in model.modules())
    assert list(model.state_dict()) == keys
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), before.state_dict().values(),
                                                 strict=True))
    assert all(p.requires_grad for p in model.parameters())
    assert not any(t.requires_grad for t in fast.state_dict().values())
    # A training step gives what it gave before the fusion.
    images = _images(2, tiny_model_config)
    snapshot = copy.deepcopy(model)
    out, ref = model(images), before(images)
    assert torch.equal(out.logits, ref.logits) and torch.equal(out.cycle_loss, ref.cycle_loss)
    (out.logits.mean() + sum(s.mean() for s in out.side_logits) + out.cycle_loss).backward()
    assert all(p.grad is not None for p in model.parameters())
    # The fused module is a snapshot: the training step (new BN statistics) does not reach it.
    with torch.inference_mode():
        assert torch.equal(fast(images), fuse_for_inference(snapshot)(images))


def test_checkpoints_load_strictly_with_unchanged_keys(tmp_path):
    model, payload = load_model(default_weights())
    assert list(model.state_dict()) == list(payload["model"])
    fuse_for_inference(model)
    assert list(model.state_dict()) == list(payload["model"])
    model.load_state_dict(payload["model"], strict=True)


def test_torch_backend_runs_the_inference_form():
    model, _ = load_model(default_weights())
    backend, plain = TorchBackend(model), TorchBackend(model, optimize=False)
    assert isinstance(backend.inference, InferenceFTVP) and plain.inference is None
    images = _images(1, model.config)
    assert abs(backend(images) - plain(images)).max() <= ATOL


@pytest.mark.skipif(not fused_ops_available(), reason="no oneDNN fused ops in this torch")
def test_fused_convolutions_reach_onednn_for_small_maps():
    # aten sends batch-1 inputs under 20480 elements to the _slow_conv2d fallback; the
    # inference form calls oneDNN itself.
    model, _ = load_model(default_weights())
    fast = fuse_for_inference(model)
    with torch.inference_mode(), torch.profiler.profile() as prof:
        fast(_images(1, model.config))
    names = {e.key for e in prof.key_averages()}
    assert "aten::_slow_conv2d_forward" not in names and "aten::native_batch_norm" not in names
    assert "mkldnn::_convolution_pointwise" in names
