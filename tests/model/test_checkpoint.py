"""Checkpoints: round trip, half precision, and every way loading must refuse."""

from __future__ import annotations

import builtins
import dataclasses
import pickle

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


class _WritesMarker:
    """Unpickling this runs `exec`, which writes a marker file: what a malicious checkpoint does."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (builtins.exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def test_malicious_pickle_is_refused_without_running_its_code(tmp_path, model):
    marker = tmp_path / "marker.txt"
    path = tmp_path / "evil.pt"
    state = {k: v.clone() for k, v in model.state_dict().items()}
    torch.save({"format": "hdmap-ftvp-1", "model": state, "config": {}, "epoch": 0,
                "metrics": _WritesMarker(marker)}, path)
    with pytest.raises(CorruptFileError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert "evil.pt" in message and "refused" in message and "exec" in message
    assert "\n" not in message and "\x1b" not in message  # one clean line, not torch's page
    assert not marker.exists()
    with pytest.raises(CorruptFileError):
        load_model(path)
    assert not marker.exists()
    # The payload really is malicious: plain unpickling of it runs its code.
    pickle.loads(pickle.dumps(_WritesMarker(marker)))
    assert marker.read_text() == "ran"


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weights_are_refused(tmp_path, model, bad):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, epoch=0, metrics={})
    payload = load_checkpoint(path)
    names = [k for k, v in payload["model"].items() if v.is_floating_point()]
    payload["model"][names[3]].view(-1)[0] = bad
    broken = tmp_path / "nonfinite.pt"
    torch.save(payload, broken)
    with pytest.raises(CorruptFileError, match="NaN or infinite") as err:
        load_model(broken)
    assert "nonfinite.pt" in str(err.value) and repr(names[3]) in str(err.value)


def test_half_precision_overflow_is_refused(tmp_path, model):
    # A float32 weight beyond float16's range becomes inf when saved with half=True.
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = 1e6
    path = tmp_path / "half.pt"
    save_checkpoint(path, model, epoch=0, metrics={}, half=True)
    with pytest.raises(CorruptFileError, match="NaN or infinite"):
        load_checkpoint(path)


def test_model_entry_must_hold_tensors(tmp_path):
    path = tmp_path / "odd.pt"
    torch.save({"format": "hdmap-ftvp-1", "model": {"w": [1.0, 2.0]}, "config": {}, "epoch": 0}, path)
    with pytest.raises(CorruptFileError, match="odd.pt: 'model' must map parameter names to tensors"):
        load_checkpoint(path)
    torch.save({"format": "hdmap-ftvp-1", "model": {}, "config": 3, "epoch": 0}, path)
    with pytest.raises(CorruptFileError, match="'config'"):
        load_checkpoint(path)


def test_truncated_checkpoint(tmp_path, model):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, model, epoch=0, metrics={})
    data = path.read_bytes()
    for cut in (0, len(data) // 2):
        path.write_bytes(data[:cut])
        with pytest.raises(CorruptFileError, match="ckpt.pt: not a readable PyTorch checkpoint") as err:
            load_checkpoint(path)
        assert "\n" not in str(err.value)


def test_shipped_weights_are_small_and_load():
    path = default_weights()
    if not path.is_file():
        pytest.fail(f"shipped weights missing at {path}")
    assert path.stat().st_size <= 20_000_000
    model, payload = load_model(path)
    assert model.config.name == "cpu_default"
    assert payload["metrics"]
