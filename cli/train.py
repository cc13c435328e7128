"""`hdmap train`: train the FTVP network on logs."""

from __future__ import annotations

from pathlib import Path

import click

from hdmap.cli.options import threads_option


@click.command("train")
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--val", "val_logs", multiple=True, required=True, type=click.Path(path_type=Path),
              help="Validation log (or folder of logs); repeatable.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder for checkpoints and curves.")
@click.option("--config", "config_name", default="cpu_default", show_default=True,
              help="Model config: a packaged name (cpu_default, ftvp_paper) or a TOML path.")
@click.option("--epochs", type=int, default=None)
@click.option("--batch-size", type=int, default=None)
@click.option("--seed", type=int, default=None)
@click.option("--every", type=int, default=None, help="Use every n-th frame.")
@threads_option
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last.pt.")
@click.option("--init", type=click.Path(path_type=Path), default=None,
              help="Start from the weights of this checkpoint (same config): fine-tuning.")
def train_command(logs, val_logs, out, config_name, epochs, batch_size, seed, every, threads, resume, init) -> None:
    """Train on LOGS (log folders, or folders of logs) with ground truth from their maps
    and annotations; validate on --val each epoch."""
    from hdmap.data import expand_logs
    from hdmap.model.config import load_model_config
    from hdmap.train import load_train_config, train

    model_config = load_model_config(config_name)
    train_config = load_train_config(config_name, epochs=epochs, batch_size=batch_size, seed=seed,
                                     every=every, threads=threads)
    train_paths, val_paths = expand_logs(list(logs)), expand_logs(list(val_logs))
    click.echo(f"training {model_config.name} on {len(train_paths)} logs, validating on {len(val_paths)}")
    last = train(train_paths, val_paths, out, model_config, train_config, resume=resume, init=init)
    if last:
        click.echo(f"done: {out / 'best.pt'} (best), {out / 'last.pt'}, {out / 'curves.png'}")
