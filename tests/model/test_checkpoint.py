"""Checkpoints: round trip, half precision, and every way loading must refuse."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from hdmap.errors import ConfigError, CorruptFileError, MissingFileError
from hdmap.model import FTVP
from hdmap.model.checkpoint import default_weights, load_checkpoint, load_model, save_checkpoint


@pytest.fixture
def model(tiny_model_config):
    torch.manual_seed(3)
    m = FTVP(tiny_model_config).eval()
    return m


def _out(model, x):
    with torch.no_grad():
        return model(x).logits


def test_round_trip_gives_the_same_network(tmp_path, model, tiny_model_config):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, epoch=3, metrics={"val_mean_iou": 0.5})
    loaded, payload = load_model(path, expected=tiny_model_config)
    x = torch.rand(1, 3, 128, 128)
    assert torch.equal(_out(model, x), _out(loaded, x))
    assert payload["epoch"] == 3 and payload["metrics"] == {"val_mean_iou": 0.5}
    assert not list(tmp_path.glob(".*partial*"))


def test_half_precision_weights_load_into_float32(tmp_path, model):
    path = tmp_path / "half.pt"
    save_checkpoint(path, model, epoch=0, metrics={}, half=True)
    loaded, _ = load_model(path)
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    x = torch.rand(1, 3, 128, 128)
    assert torch.allclose(_out(model, x), _out(loaded, x), atol=5e-2)


def test_checkpoint_of_another_config_is_refused(tmp_path, model, tiny_model_config):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, epoch=0, metrics={})
    other = dataclasses.replace(tiny_model_config, name="other", encoder_width=16)
    with pytest.raises(ConfigError, match="trained with config 'tiny'"):
        load_model(path, expected=other)


def test_strict_loading_names_the_file(tmp_path, model):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, epoch=0, metrics={})
    payload = load_checkpoint(path)
    payload["model"].pop(next(iter(payload["model"])))
    broken = tmp_path / "broken.pt"
    torch.save(payload, broken)
    with pytest.raises(ConfigError, match="broken.pt: weights do not fit"):
        load_model(broken)


def test_unreadable_and_foreign_files(tmp_path):
    with pytest.raises(MissingFileError):
        load_checkpoint(tmp_path / "nope.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CorruptFileError, match="garbage.pt"):
        load_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CorruptFileError, match="not an hdmap FTVP checkpoint"):
        load_checkpoint(foreign)


def test_checkpoints_are_loaded_without_pickled_code(tmp_path, model):
    class Evil:
        def __reduce__(self):
            return (print, ("ran code",))
    path = tmp_path / "evil.pt"
    torch.save({"format": "hdmap-ftvp-1", "model": Evil(), "config": {}, "epoch": 0}, path)
    with pytest.raises(CorruptFileError):
        load_checkpoint(path)


def test_shipped_weights_are_small_and_load():
    path = default_weights()
    if not path.is_file():
        pytest.fail(f"shipped weights missing at {path}")
    assert path.stat().st_size <= 20_000_000
    model, payload = load_model(path)
    assert model.config.name == "cpu_default"
    assert payload["metrics"]
