"""Training: loss weighting, augmentation, a few steps that lower the loss, resume."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil

import numpy as np
import pytest
import torch

from hdmap.errors import ConfigError, MissingFileError, OutputError
from hdmap.model import FTVP
from hdmap.model.checkpoint import load_checkpoint
from hdmap.model.losses import ftvp_loss, positive_weights, segmentation_loss
from hdmap.train import TrainConfig, build_frameset, colour_jitter, load_train_config, train


@pytest.fixture(scope="module")
def frames(sim_log, tiny_model_config):
    return build_frameset([sim_log], tiny_model_config, every=4)


def test_frameset_holds_labelled_input_images(frames):
    assert frames.images.shape == (10, 128, 128, 3) and frames.images.dtype == np.uint8
    assert frames.masks.shape == (10, 2, 256, 256)
    assert frames.visible.shape[1:] == (256, 256)
    f = frames.class_frequencies()
    assert 0.2 < f[0] < 0.9 and 0.0 < f[1] < 0.2      # road common, vehicles rare


def test_positive_weights_are_the_square_root_of_the_inverse_frequency_ratio():
    w = positive_weights(torch.tensor([0.5, 0.04]))
    assert torch.allclose(w, torch.tensor([1.0, (0.96 / 0.04) ** 0.5]))


def test_loss_ignores_invisible_cells():
    logits = torch.zeros(1, 1, 4, 4)
    masks = torch.zeros(1, 1, 4, 4)
    valid = torch.zeros(1, 4, 4, dtype=torch.bool)
    valid[0, 0, 0] = True
    masks[0, 0, 1:, 1:] = 1.0                      # wrong labels only where invisible
    loss = segmentation_loss(logits, masks, valid, torch.ones(1))
    assert loss.item() == pytest.approx(np.log(2.0), rel=1e-6)


def test_colour_jitter_is_seeded_and_stays_in_range():
    images = torch.rand(4, 3, 8, 8)
    cfg = TrainConfig()
    a = colour_jitter(images, torch.Generator().manual_seed(1), cfg)
    b = colour_jitter(images, torch.Generator().manual_seed(1), cfg)
    assert torch.equal(a, b) and not torch.equal(a, images)
    assert a.min() >= 0 and a.max() <= 1


def test_a_few_steps_lower_the_loss(frames, tiny_model_config):
    torch.manual_seed(0)
    model = FTVP(tiny_model_config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    pos_weight = positive_weights(torch.tensor(frames.class_frequencies(), dtype=torch.float32))
    images, masks, valid = frames.batch(np.arange(4))
    losses = []
    for _ in range(12):
        loss, _ = ftvp_loss(model(images), masks, valid, pos_weight, 0.001)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3])


def test_train_writes_checkpoints_curves_and_resumes(tmp_path, sim_log, tiny_model_config):
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-3, every=8, threads=1)
    out = tmp_path / "run"
    train([sim_log], [sim_log], out, tiny_model_config, TrainConfig(**{**cfg.__dict__, "epochs": 1}))
    first = load_checkpoint(out / "last.pt")
    assert first["epoch"] == 0 and "optimizer" in first
    assert (out / "best.pt").is_file() and (out / "curves.png").is_file()
    train([sim_log], [sim_log], out, tiny_model_config, cfg, resume=True)
    second = load_checkpoint(out / "last.pt")
    assert second["epoch"] == 1
    history = json.loads((out / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]
    assert set(history[-1]["val"]["classes"]) == {"drivable", "vehicle"}


def test_a_fresh_run_replaces_no_file_of_an_earlier_run_or_a_user(tmp_path, sim_log, tiny_model_config):
    cfg = TrainConfig(epochs=1, batch_size=4, lr=1e-3, every=8, threads=1)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("kept")
    (mine / "history.json").write_text("my own history")      # a user's file of a name a run writes
    with pytest.raises(OutputError, match=r"mine: holds history.json already; continue that run with --resume"):
        train([sim_log], [sim_log], mine, tiny_model_config, cfg, max_steps=0)
    assert sorted(p.name for p in mine.iterdir()) == ["history.json", "notes.txt"]
    assert (mine / "history.json").read_text() == "my own history"
    # A folder with other files only gets the run's files beside them.
    (mine / "history.json").unlink()
    train([sim_log], [sim_log], mine, tiny_model_config, cfg, max_steps=0)
    assert (mine / "notes.txt").read_text() == "kept" and (mine / "last.pt").is_file()
    with pytest.raises(MissingFileError, match=r"empty/last.pt: not found; --resume continues the run in --out"):
        train([sim_log], [sim_log], tmp_path / "empty", tiny_model_config, cfg, resume=True)
    assert not (tmp_path / "empty").exists()


def test_train_can_start_from_a_checkpoint(tmp_path, sim_log, tiny_model_config):
    cfg = TrainConfig(epochs=1, batch_size=4, lr=1e-3, every=8, threads=1)
    train([sim_log], [sim_log], tmp_path / "a", tiny_model_config, cfg)
    start = load_checkpoint(tmp_path / "a" / "last.pt")["model"]
    # Zero steps of fine-tuning leave the starting weights as they were.
    train([sim_log], [sim_log], tmp_path / "b", tiny_model_config, cfg, max_steps=0, init=tmp_path / "a" / "last.pt")
    tuned = load_checkpoint(tmp_path / "b" / "last.pt")["model"]
    assert all(torch.equal(start[k], tuned[k]) for k in start if start[k].is_floating_point()
               and "running" not in k)


def test_fine_tuning_may_move_the_input_camera_but_not_change_the_network(tmp_path, sim_log, tiny_model_config,
                                                                         caplog):
    cfg = TrainConfig(epochs=1, batch_size=4, lr=1e-3, every=8, threads=1)
    train([sim_log], [sim_log], tmp_path / "a", tiny_model_config, cfg, max_steps=0)
    start = tmp_path / "a" / "last.pt"
    rectified = dataclasses.replace(tiny_model_config, input=dataclasses.replace(tiny_model_config.input, rectify=True))
    with caplog.at_level(logging.WARNING, logger="hdmap.train"):
        train([sim_log], [sim_log], tmp_path / "b", rectified, cfg, max_steps=0, init=start)
    assert "rectify=True" in caplog.text and str(start) in caplog.text  # the move is said, not silent
    tuned = load_checkpoint(tmp_path / "b" / "last.pt")
    assert tuned["config"]["input"]["rectify"] is True
    before = load_checkpoint(start)["model"]
    assert all(torch.equal(before[k], tuned["model"][k]) for k in before if before[k].is_floating_point()
               and "running" not in k)
    wider = dataclasses.replace(tiny_model_config, encoder_width=2 * tiny_model_config.encoder_width)
    with pytest.raises(ConfigError, match="encoder_width"):
        train([sim_log], [sim_log], tmp_path / "c", wider, cfg, max_steps=0, init=start)


def test_train_config_of_the_cpu_default():
    cfg = load_train_config("cpu_default")
    assert (cfg.lr, cfg.poly_power) == (1e-4, 0.9)


def test_frameset_skips_a_corrupt_frame_and_keeps_its_arrays_aligned(sim_log, tiny_model_config, tmp_path, frames):
    log = tmp_path / "sim-5"
    shutil.copytree(sim_log, log)
    first = sorted(log.glob("sensors/cameras/*/*.jpg"))[0]
    first.write_bytes(b"not a jpeg")
    damaged = build_frameset([log], tiny_model_config, every=4)
    assert len(damaged) == len(damaged.masks) == len(damaged.visible_index) == len(frames) - 1
    # The frames after the damaged one are the same frames, in the same slots shifted by one.
    np.testing.assert_array_equal(damaged.images, frames.images[1:])
    np.testing.assert_array_equal(damaged.masks, frames.masks[1:])


def _weights(path):
    return load_checkpoint(path)["model"]


def test_a_run_killed_inside_an_epoch_resumes_at_its_step_with_identical_weights(tmp_path, sim_log,
                                                                                   tiny_model_config, monkeypatch):
    import hdmap.train

    cfg = TrainConfig(epochs=2, batch_size=2, lr=1e-3, every=8, threads=1, checkpoint_minutes=0.0)
    train([sim_log], [sim_log], tmp_path / "whole", tiny_model_config, cfg)

    calls = {"n": 0}
    real_loss = hdmap.train.ftvp_loss

    def dying_loss(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:                       # step 2 of epoch 2 (5 frames: 2 steps an epoch)
            raise KeyboardInterrupt
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(hdmap.train, "ftvp_loss", dying_loss)
    with pytest.raises(KeyboardInterrupt):
        train([sim_log], [sim_log], tmp_path / "killed", tiny_model_config, cfg)
    saved = load_checkpoint(tmp_path / "killed" / "last.pt")
    assert saved["partial_epoch"]["step"] > 0    # a checkpoint from inside the epoch
    monkeypatch.setattr(hdmap.train, "ftvp_loss", real_loss)
    train([sim_log], [sim_log], tmp_path / "killed", tiny_model_config, cfg, resume=True)
    whole, resumed = _weights(tmp_path / "whole" / "last.pt"), _weights(tmp_path / "killed" / "last.pt")
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)
    history = json.loads((tmp_path / "killed" / "history.json").read_text())
    assert [h["epoch"] for h in history] == [1, 2]


def test_stretches_of_minutes_resumed_one_after_another_give_the_weights_of_one_run(tmp_path, sim_log,
                                                                                      tiny_model_config):
    cfg = TrainConfig(epochs=2, batch_size=2, lr=1e-3, every=8, threads=1)   # 5 frames: 2 steps an epoch
    train([sim_log], [sim_log], tmp_path / "whole", tiny_model_config, cfg)
    out = tmp_path / "stretches"
    # 0 minutes: each stretch stops after its first step, mid-epoch or at an epoch's end.
    stops = [train([sim_log], [sim_log], out, tiny_model_config, cfg, resume=k > 0, minutes=0.0)
             for k in range(4)]
    assert [s.get("stopped") for s in stops] == [{"epoch": 1, "step": 1, "steps": 2},
                                                 {"epoch": 2, "step": 0, "steps": 2},
                                                 {"epoch": 2, "step": 1, "steps": 2}, None]
    assert stops[-1]["epoch"] == 2                       # the last stretch ends the run
    whole, stretched = _weights(tmp_path / "whole" / "last.pt"), _weights(out / "last.pt")
    assert all(torch.equal(whole[k], stretched[k]) for k in whole)
    assert [h["epoch"] for h in json.loads((out / "history.json").read_text())] == [1, 2]
    # The epochs' mean losses too: the running sums a stretch saves are the ones it resumes with.
    def losses(run):
        return [h["loss"] for h in json.loads((run / "history.json").read_text())]
    assert losses(out) == losses(tmp_path / "whole")
    with pytest.raises(ConfigError, match="minutes of training: -1"):
        train([sim_log], [sim_log], tmp_path / "bad", tiny_model_config, cfg, minutes=-1)


def test_a_second_run_in_the_same_folder_is_refused_and_stale_partials_removed(tmp_path, sim_log,
                                                                                 tiny_model_config, caplog):
    from hdmap.errors import OutputError
    from hdmap.outputs import FileLock

    out = tmp_path / "run"
    out.mkdir()
    (out / ".last.pt.partial").write_bytes(b"")   # what a kill during a save leaves
    cfg = TrainConfig(epochs=1, batch_size=4, lr=1e-3, every=8, threads=1)
    with FileLock(out / ".train.lock", what=str(out)):
        with pytest.raises(OutputError, match="another hdmap run"):
            train([sim_log], [sim_log], out, tiny_model_config, cfg)
    assert (out / ".last.pt.partial").exists()    # not touched while another run holds the folder
    train([sim_log], [sim_log], out, tiny_model_config, cfg)
    assert not (out / ".last.pt.partial").exists() and "left by a run killed while saving" in caplog.text


def test_device_and_precision_choices():
    from hdmap.errors import ConfigError
    from hdmap.train import autocast_dtype, select_device

    assert select_device("cpu") == torch.device("cpu")
    assert autocast_dtype("auto", torch.device("cpu")) is None          # CPU trains in float32
    assert autocast_dtype("float32", torch.device("cuda", 0)) is None
    assert autocast_dtype("float16", torch.device("cuda", 0)) is torch.float16
    if not torch.cuda.is_available():
        assert select_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError, match="no CUDA device"):
            select_device("cuda")
    with pytest.raises(ConfigError, match="device"):
        TrainConfig(device="tpu")
    with pytest.raises(ConfigError, match="workers"):
        TrainConfig(workers=-1)


def test_cli_prepare_builds_the_cache_and_train_takes_the_new_options(tmp_path, sim_log, monkeypatch):
    from click.testing import CliRunner

    from hdmap.cli.main import cli

    cache = tmp_path / "cache"
    result = CliRunner().invoke(cli, ["train", str(sim_log), "--val", str(sim_log), "--prepare", "--every", "8",
                                      "--cache", str(cache), "--workers", "0"], obj={})
    assert result.exit_code == 0, result.output
    assert "cached 5 training frames of 1 logs" in result.output
    assert len(list(cache.glob("*/*/manifest.json"))) == 1
    seen = {}
    monkeypatch.setattr("hdmap.train.train", lambda *a, **k: seen.update(k, cfg=a[4]) or {})
    result = CliRunner().invoke(cli, ["train", str(sim_log), "--val", str(sim_log), "--out", str(tmp_path / "r"),
                                      "--device", "cpu", "--workers", "1", "--cache", str(cache)], obj={})
    assert result.exit_code == 0, result.output
    assert seen["cache"] == cache and (seen["cfg"].device, seen["cfg"].workers) == ("cpu", 1)
