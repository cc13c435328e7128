"""Data-parallel training: two gloo processes under torchrun take one step that matches
one process on the doubled batch."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import torch

from hdmap.config import to_dict
from hdmap.model import FTVP
from hdmap.model.checkpoint import load_checkpoint
from hdmap.model.losses import ftvp_loss, positive_weights
from hdmap.train import TrainConfig, build_frameset, colour_jitter

_SCRIPT = """
import json, os, sys
from pathlib import Path
from hdmap.config import from_dict
from hdmap.model.config import ModelConfig
from hdmap.train import TrainConfig, train

log, out, cache, config = sys.argv[1:5]
model_config = from_dict(ModelConfig, json.loads(Path(config).read_text()), config)
cfg = TrainConfig(**json.loads(sys.argv[5]))
result = train([Path(log)], [Path(log)], Path(out), model_config, cfg, cache=Path(cache), **json.loads(sys.argv[6]))
# A file a rank, not stdout: two ranks' prints interleave on the shared pipe.
Path(out).parent.joinpath(f"result-{os.environ['RANK']}.json").write_text(json.dumps(result.get("stopped")))
"""


def _two_ranks(tmp_path, sim_log, model_config, cfg: TrainConfig, kwargs: dict) -> subprocess.CompletedProcess:
    """`train(..., **kwargs)` of `sim_log` into tmp_path/run under torchrun, two gloo ranks."""
    script = tmp_path / "run.py"
    script.write_text(_SCRIPT)
    config = tmp_path / "model.json"
    config.write_text(json.dumps(to_dict(model_config)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), str(sim_log), str(tmp_path / "run"), str(tmp_path / "cache"), str(config),
                           json.dumps(to_dict(cfg)), json.dumps(kwargs)], env=env, capture_output=True, text=True,
                          timeout=300)


def test_two_gloo_ranks_take_the_step_of_one_process_on_the_doubled_batch(tmp_path, sim_log, tiny_model_config):
    # Adam's first step moves a weight by lr * g / (|g| + eps): where the two halves'
    # gradients nearly cancel, float rounding alone moves it by up to lr (3.5e-5 seen at
    # lr 1e-3), so a small lr keeps that under the tolerance; a wrong split of the batch
    # still moves BatchNorm weights by ~2 lr, above it.
    cfg = TrainConfig(epochs=1, batch_size=2, lr=1e-5, every=8, threads=1, workers=0, device="cpu")
    done = _two_ranks(tmp_path, sim_log, tiny_model_config, cfg, {"max_steps": 1})
    assert done.returncode == 0, done.stderr[-3000:]
    ddp = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ddp["world_size"] == 2

    # One process, the global batch of 4 (2 a rank): same seed, order and jitter draws, on
    # one thread as each rank (another thread count rounds the convolutions' gradients
    # otherwise, and Adam's first step turns a rounding of a nearly cancelling gradient into
    # up to lr: the test passed only after a test that had left torch on one thread).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _one_process_step(sim_log, tiny_model_config, cfg, ddp)
    finally:
        torch.set_num_threads(threads)


def _one_process_step(sim_log, tiny_model_config, cfg, ddp) -> None:
    torch.manual_seed(cfg.seed)
    model = FTVP(tiny_model_config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    frames = build_frameset([sim_log], tiny_model_config, every=cfg.every)
    pos_weight = positive_weights(torch.tensor(frames.class_frequencies(), dtype=torch.float32))
    generator = torch.Generator().manual_seed(cfg.seed * 1000)
    order = torch.randperm(len(frames), generator=generator).numpy()
    images, masks, valid = frames.batch(order[:4])
    images = colour_jitter(images, generator, cfg)
    # BatchNorm normalises each rank's half with its own statistics (DDP without
    # SyncBatchNorm), and DDP averages the two halves' gradients: the loss of the doubled
    # batch is the mean of the halves' mean losses.
    halves = [slice(0, 2), slice(2, 4)]
    loss = sum(ftvp_loss(model(images[h]), masks[h], valid[h], pos_weight, tiny_model_config.cycle_weight)[0]
               for h in halves) / 2
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    # Parameters only: BatchNorm's running statistics are rank 0's (DDP broadcasts them).
    for name, p in model.named_parameters():
        torch.testing.assert_close(ddp["model"][name], p.detach(), atol=1e-6, rtol=0, msg=name)
    start = FTVP(tiny_model_config).state_dict()
    assert any(not torch.equal(start[k], ddp["model"][k]) for k, _ in model.named_parameters())


def _stopped(tmp_path) -> list[dict]:
    """What each rank's `train` returned as "stopped", rank 0 first."""
    return [json.loads((tmp_path / f"result-{rank}.json").read_text()) for rank in range(2)]


def test_two_gloo_ranks_stop_a_stretch_of_minutes_together(tmp_path, sim_log, tiny_model_config):
    # Rank 0's clock decides for both, mid-epoch and at an epoch's start; neither waits
    # on the other at the end (the run would hang until the collective timeout).
    cfg = TrainConfig(epochs=2, batch_size=1, lr=1e-5, every=8, threads=1, workers=0, device="cpu")

    def stretch(resume: bool) -> subprocess.CompletedProcess:
        return _two_ranks(tmp_path, sim_log, tiny_model_config, cfg, {"minutes": 0.0, "resume": resume})

    first = stretch(False)                      # 5 frames, a global batch of 2: 2 steps an epoch
    assert first.returncode == 0, first.stderr[-3000:]
    assert _stopped(tmp_path) == [{"epoch": 1, "step": 1, "steps": 2}] * 2     # both ranks, the same step
    assert load_checkpoint(tmp_path / "run" / "last.pt")["partial_epoch"]["step"] == 1
    second = stretch(True)
    assert second.returncode == 0, second.stderr[-3000:]
    assert _stopped(tmp_path) == [{"epoch": 2, "step": 0, "steps": 2}] * 2
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 0        # epoch 1 done, saved
