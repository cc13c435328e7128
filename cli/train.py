"""`hdmap train`: train the FTVP network on logs."""

from __future__ import annotations

from pathlib import Path

import click

from hdmap.cli.options import cameras_option, example, threads_option


@click.command("train", epilog=example(
    "hdmap train data/train --val data/val --out runs/mine --config cpu_hdmap --epochs 4"))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--val", "val_logs", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Validation log (or folder of logs); repeatable.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Folder for checkpoints and curves (required unless --prepare).")
@click.option("--config", "config_name", default="cpu_default", show_default=True,
              help="Model config: a packaged name (cpu_default, ftvp_paper) or a TOML path.")
@click.option("--epochs", type=int, default=None)
@click.option("--batch-size", type=int, default=None)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Peak learning rate [config's]; a larger --batch-size may want a larger one.")
@click.option("--seed", type=int, default=None)
@click.option("--every", type=int, default=None, help="Use every n-th frame.")
@threads_option
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
@click.option("--init", type=click.Path(path_type=Path), default=None,
              help="Start from the weights of this checkpoint (same config): fine-tuning.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help="Where to train [config's, default auto: CUDA where available]; mixed precision on CUDA.")
@click.option("--workers", type=click.IntRange(min=0), default=None,
              help="DataLoader worker processes (0: read in the main process) [config's, default 2]; "
                   "with --prepare, logs cached at once.")
@click.option("--cache", type=click.Path(path_type=Path), default=None,
              help="Frame cache folder [$XDG_CACHE_HOME/hdmap/frames].")
@click.option("--prepare", is_flag=True,
              help="Only build (and verify) the frame cache of LOGS and --val, then exit.")
@click.option("--minutes", type=click.FloatRange(min=0), default=None,
              help="Train for this long, then stop after the step under way with last.pt at it (--resume "
                   "continues it, with the weights an unbroken run has) [until the last epoch].")
@cameras_option
def train_command(logs, val_logs, out, config_name, epochs, batch_size, lr, seed, every, threads, resume, init,
                  device, workers, cache, prepare, minutes, cameras) -> None:
    """Train on LOGS (log folders, or folders of logs) with ground truth from their maps
    and annotations; validate on --val each epoch. Under `torchrun --no-python
    --nproc_per_node N hdmap train ...` the ranks share each batch (DistributedDataParallel)."""
    from hdmap.data import expand_logs
    from hdmap.model.config import load_model_config
    from hdmap.train import cache_frames, load_train_config, train

    model_config = load_model_config(config_name)
    train_config = load_train_config(config_name, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                                     every=every, threads=threads, device=device, workers=workers,
                                     cameras=cameras)
    train_paths, val_paths = expand_logs(list(logs)), expand_logs(list(val_logs))
    if prepare:
        for paths, what in ((train_paths, "training"), (val_paths, "validation")):
            frames = cache_frames(paths, model_config, train_config.every, cache, f"caching {what} frames",
                                  verify=True, workers=train_config.workers, cameras=train_config.cameras)
            click.echo(f"cached {len(frames)} {what} frames of {len(paths)} logs")
        return
    if out is None:
        raise click.UsageError("--out is required (unless --prepare)")
    click.echo(f"training {model_config.name} on {len(train_paths)} logs, validating on {len(val_paths)}")
    last = train(train_paths, val_paths, out, model_config, train_config, resume=resume, init=init, cache=cache,
                 minutes=minutes)
    if "stopped" in last:
        at = last["stopped"]
        click.echo(f"stopped after {minutes:g} minutes at epoch {at['epoch']}, step {at['step']} of {at['steps']}: "
                   f"{out / 'last.pt'}; continue with --resume")
    elif last:
        click.echo(f"done: {out / 'best.pt'} (best), {out / 'last.pt'}, {out / 'curves.png'}")
