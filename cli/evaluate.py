"""`hdmap eval`: metrics of a checkpoint on logs."""

from __future__ import annotations

import json
from pathlib import Path

import click

from hdmap.cli.options import backend_option, device_option, json_option, threads_option


@click.command("eval")
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Checkpoint (default: the shipped CPU-default weights).")
@click.option("--every", type=int, default=1, show_default=True, help="Use every n-th frame.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("hdmap-eval"), show_default=True,
              help="Folder for the image / prediction / ground-truth pictures (named hdmap-eval_*.png; "
                   "no other file there is touched).")
@click.option("--pictures", type=int, default=4, show_default=True, help="Pictures per log.")
@threads_option
@backend_option
@device_option
@json_option
def eval_command(logs, weights, every, out, pictures, threads, backend, device, as_json) -> None:
    """Evaluate on LOGS (log folders or folders of logs): dataset-level IoU and average
    precision per class on visible cells, and the paper's per-image protocol."""
    from hdmap.data import expand_logs
    from hdmap.evaluate import evaluate
    from hdmap.predict import Predictor

    predictor = Predictor(weights, batch_size=4, threads=threads, backend=backend, device=device)
    summary = evaluate(expand_logs(list(logs)), predictor, every=every, pictures=pictures, out=out)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
        return
    click.echo(f"{summary['frames']} frames, weights {summary['weights']} ({summary['config']})")
    click.echo(f"  {'class':<12} {'IoU':>6} {'AP':>6}   paper protocol: {'mIoU':>6} {'mPrec':>6}")
    rows = list(summary["classes"].items()) + [("mean", summary["mean"])]
    for name, v in rows:
        pp = v["paper_protocol"]
        click.echo(f"  {name:<12} {v['iou']:6.3f} {v['ap']:6.3f}                   "
                   f"{pp['mean_iou']:6.3f} {pp['mean_precision']:6.3f}")
    if summary["pictures"]:
        click.echo(f"{len(summary['pictures'])} pictures written to {summary['pictures_dir']}/")
