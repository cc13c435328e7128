"""`hdmap model info`: parameters and FLOPs of a model config."""

from __future__ import annotations

import json
from pathlib import Path

import click

from hdmap.cli.options import json_option

PAPER = {"params_m": 24.43, "gflops": 48.04, "fps_titan_xp": 25}


@click.group("model")
def model_group() -> None:
    """Model configs and their cost."""


@model_group.command("info")
@click.option("--config", "config_name", default="cpu_default", show_default=True,
              help="Packaged config name (cpu_default, ftvp_paper) or a TOML path.")
@json_option
def info_command(config_name: str, as_json: bool) -> None:
    """Parameters and FLOPs at the config's input size (batch 1)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from hdmap.model import FTVP, load_model_config

    cfg = load_model_config(config_name)
    torch.manual_seed(0)
    model = FTVP(cfg).eval()
    parts = {name: sum(p.numel() for p in getattr(model, name).parameters())
             for name in ("encoder", "projections", "decoder")}
    image = torch.zeros(1, 3, cfg.input.height_px, cfg.input.width_px)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(image)
    flops = counter.get_total_flops()
    info = {"config": cfg.name, "input": [cfg.input.width_px, cfg.input.height_px],
            "output": [cfg.output_size, cfg.output_size], "classes": list(model.classes),
            "params": sum(parts.values()), "params_by_part": parts,
            "torch_flops": flops, "gmacs": flops / 2 / 1e9,
            "paper": PAPER}
    if as_json:
        click.echo(json.dumps(info, indent=2))
        return
    click.echo(f"{cfg.name}: input {cfg.input.width_px}x{cfg.input.height_px}, output "
               f"{cfg.output_size}x{cfg.output_size}, classes {', '.join(model.classes)}")
    click.echo(f"  parameters  {info['params'] / 1e6:.2f} M  ("
               + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in parts.items()) + ")")
    click.echo(f"  FLOPs       {flops / 1e9:.2f} G as torch counts (2 per multiply-accumulate) = "
               f"{info['gmacs']:.2f} G multiply-accumulates")
    click.echo(f"  paper       {PAPER['params_m']} M parameters, {PAPER['gflops']} GFLOPs "
               "(1024x1024; counts a multiply-accumulate as one FLOP)")


@model_group.command("pack")
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--full", is_flag=True, help="Keep float32 weights (default: float16, half the size).")
def pack_command(checkpoint: Path, out: Path, full: bool) -> None:
    """Strip a training checkpoint to what inference needs (weights, config, metrics,
    how it was trained) and store it in half precision: this is how the shipped weights
    are made."""
    from hdmap.model.checkpoint import load_model, save_checkpoint

    model, payload = load_model(checkpoint)
    keep = {k: payload[k] for k in ("train_config", "class_frequencies", "train_logs", "val_logs") if k in payload}
    if "history" in payload:
        keep["history"] = [{"epoch": h["epoch"], "loss": h["loss"].get("total"),
                            "val_iou": {c: v["iou"] for c, v in h["val"]["classes"].items()}}
                           for h in payload["history"]]
    save_checkpoint(out, model, epoch=payload["epoch"], metrics=payload.get("metrics", {}), extra=keep,
                    half=not full)
    click.echo(f"{out}: {out.stat().st_size / 1e6:.1f} MB, epoch {payload['epoch'] + 1}, "
               f"{'float32' if full else 'float16'}")
