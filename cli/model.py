"""`hdmap model info`: parameters and FLOPs of a model config; `pack`: shipped-size
checkpoints; `calibrate`: where a checkpoint's probabilities are cut into masks;
`fit-lines`: how a checkpoint's lane paint is read into styled lines; `add-classes`: a
checkpoint widened to a larger class set; `add-branch`: a checkpoint whose thin classes get
a decoder branch of their own."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import click

from hdmap.cli.options import cameras_option, example, json_option, threads_option

if TYPE_CHECKING:  # the commands import torch lazily
    from hdmap.model.ftvp import FTVP

PAPER = {"params_m": 24.43, "gflops": 48.04, "fps_titan_xp": 25}


@click.group("model", epilog=example("hdmap model info --config cpu_hdmap"))
def model_group() -> None:
    """Model configs and their cost."""


@model_group.command("info", epilog=example("hdmap model info --config cpu_hdmap"))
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


@model_group.command("pack", epilog=example("hdmap model pack runs/mine/best.pt runs/mine-packed.pt"))
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--full", is_flag=True, help="Keep float32 weights (default: float16, half the size).")
@click.option("--fitted-from", "fitted_from", default=None, type=click.Path(path_type=Path), metavar="CKPT",
              help="Take the calibration offsets and line settings of CKPT (same class set): for weights of "
                   "which only part was trained (train_only), whose other outputs are CKPT's.")
def pack_command(checkpoint: Path, out: Path, full: bool, fitted_from: Path | None) -> None:
    """Strip a training checkpoint to what inference needs (weights, config, metrics,
    how it was trained) and store it in half precision: this is how the shipped weights
    are made. Training keeps no fitted offsets or line settings (they belong to the
    weights it started from); --fitted-from takes them from a checkpoint whose outputs
    the trained part left unchanged, to refit only what it changed (`calibrate --only`)."""
    from hdmap.errors import ConfigError, OutputError
    from hdmap.model.calibration import CAMERA_OFFSETS_KEY, OFFSETS_KEY
    from hdmap.model.checkpoint import checkpoint_config, load_checkpoint, load_model, save_checkpoint
    from hdmap.shipped import resolve_weights
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY

    if out.exists():
        raise OutputError(f"{out}: exists; pack writes a new checkpoint (remove it or pick another name)")
    model, payload = load_model(checkpoint)
    fitted = (LINE_SETTINGS_KEY, OFFSETS_KEY, CAMERA_OFFSETS_KEY)
    keep = {k: payload[k] for k in ("train_config", "class_frequencies", "train_logs", "val_logs", *fitted)
            if k in payload}
    if fitted_from is not None:
        source = resolve_weights(fitted_from)
        other = load_checkpoint(source)
        classes = checkpoint_config(other, source).classes
        if classes != model.config.classes:
            raise ConfigError(f"{source}: class set {classes!r}, expected "
                              f"{checkpoint}'s {model.config.classes!r} (--fitted-from takes its per-class settings)")
        keep = {k: v for k, v in keep.items() if k not in fitted} | {k: other[k] for k in fitted if k in other}
    if "history" in payload:
        keep["history"] = [h if "val_iou" in h else   # already packed
                           {"epoch": h["epoch"], "loss": h["loss"].get("total"),
                            "val_iou": {c: v["iou"] for c, v in h["val"]["classes"].items()}}
                           for h in payload["history"]]
    save_checkpoint(out, model, epoch=payload["epoch"], metrics=payload.get("metrics", {}), extra=keep,
                    half=not full)
    click.echo(f"{out}: {out.stat().st_size / 1e6:.1f} MB, epoch {payload['epoch'] + 1}, "
               f"{'float32' if full else 'float16'}")


@model_group.command("add-classes", epilog=example(
    "hdmap model add-classes cpu_hdmap --config configs/training/cpu_hdmap_dash.toml --like lane_dashed=lane_white "
    "--out runs/dash-init.pt"))
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("--config", "config_name", required=True,
              help="Model config of the widened network (packaged name or TOML path): CHECKPOINT's, with a larger "
                   "class set.")
@click.option("--like", "like", multiple=True, metavar="NEW=OLD",
              help="Start new class NEW from the channels of CHECKPOINT's class OLD; one per new class.")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The checkpoint to write (a new file).")
def add_classes_command(checkpoint: Path, config_name: str, like: tuple[str, ...], out: Path) -> None:
    """Widen CHECKPOINT to the class set of --config: every weight kept, the new classes'
    output channels copied from the classes --like names (hdmap.model.classes). Fine-tune
    the result with `hdmap train --init OUT --config CONFIG`. Calibration offsets and fitted
    line settings belong to the old weights and are not carried over."""
    from hdmap.errors import ConfigError
    from hdmap.model.classes import widened
    from hdmap.model.config import load_model_config

    pairs = {}
    for item in like:
        new, sep, old = item.partition("=")
        if not sep or not new or not old:
            raise ConfigError(f"--like {item!r}: expected NEW=OLD, e.g. lane_dashed=lane_white")
        pairs[new] = old
    model, wide = _write_reshaped(checkpoint, out, "add-classes", keep_fitted=False,
                                  reshape=lambda model: widened(model, load_model_config(config_name), pairs))
    click.echo(f"{out}: {model.config.classes!r} -> {wide.config.classes!r} ({', '.join(wide.classes)}), "
               f"{out.stat().st_size / 1e6:.1f} MB")


def _write_reshaped(checkpoint: Path, out: Path, command: str, keep_fitted: bool,
                    reshape: Callable[[FTVP], FTVP]) -> tuple[FTVP, FTVP]:
    """Write `reshape(network of CHECKPOINT)` to `out` (a new file), as packed as CHECKPOINT,
    with its epoch, metrics and training record; its calibration offsets and line settings
    too when `keep_fitted` (the new network computes the same logits). A ConfigError of
    `reshape` names CHECKPOINT. Returns (old network, new network)."""
    from hdmap.errors import ConfigError, OutputError
    from hdmap.model.calibration import CAMERA_OFFSETS_KEY, OFFSETS_KEY
    from hdmap.model.checkpoint import is_packed, load_model, save_checkpoint
    from hdmap.shipped import resolve_weights
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY

    if out.exists():
        raise OutputError(f"{out}: exists; {command} writes a new checkpoint (remove it or pick another name)")
    weights = resolve_weights(checkpoint)
    model, payload = load_model(weights)   # the offsets stay apart from the weights, applied on use
    try:
        new = reshape(model)
    except ConfigError as err:
        raise ConfigError(f"{weights}: {err}") from err
    kept = ("train_config", "train_logs", "val_logs", "history") + (
        (OFFSETS_KEY, CAMERA_OFFSETS_KEY, LINE_SETTINGS_KEY) if keep_fitted else ())
    save_checkpoint(out, new, epoch=payload["epoch"], metrics=payload.get("metrics", {}),
                    extra={k: payload[k] for k in kept if k in payload}, half=is_packed(payload))
    return model, new


@model_group.command("add-branch", epilog=example(
    "hdmap model add-branch cpu_hdmap --config configs/training/cpu_hdmap_branch.toml --out runs/branch-init.pt"))
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.option("--config", "config_name", required=True,
              help="Model config of the new network (packaged name or TOML path): CHECKPOINT's, with "
                   "thin_branch_blocks set (and thin_classes, to branch only some of the thin classes).")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The checkpoint to write (a new file).")
def add_branch_command(checkpoint: Path, config_name: str, out: Path) -> None:
    """Give CHECKPOINT's thin classes (lane lines) a decoder branch of their own, copies of
    its last blocks (hdmap.model.branch): the new network computes the same logits, so its
    calibration offsets and line settings are kept. Fine-tune the branch alone with
    `hdmap train --init OUT --config CONFIG` and `train_only = ["decoder.branch"]`."""
    from hdmap.model.branch import branched
    from hdmap.model.config import load_model_config

    _, new = _write_reshaped(checkpoint, out, "add-branch", keep_fitted=True,
                             reshape=lambda model: branched(model, load_model_config(config_name)))
    click.echo(f"{out}: the {', '.join(new.classes[k] for k in new.decoder.thin)} decoded by a branch of "
               f"{new.config.thin_branch_blocks} blocks, {out.stat().st_size / 1e6:.1f} MB")


@model_group.command("fit-lines", epilog=example(
    "hdmap model fit-lines runs/mine-packed.pt data/val --out runs/mine-lines.pt"))
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The checkpoint to write: CHECKPOINT with the fitted settings (a new file).")
@click.option("--every", default=1, show_default=True, help="Fuse every n-th frame of each log.")
@click.option("--only", "only", default=None, metavar="RULES",
              help="Fit just these rules (comma-separated: solid_coverage, dashed_width_m, double_width_m, firm, "
                   "dashed_layer, median_partner_m), keeping CHECKPOINT's others [all].")
@json_option
def fit_lines_command(checkpoint: Path, logs: tuple[Path, ...], out: Path, every: int, only: str | None,
                      as_json: bool) -> None:
    """Fit the paint coverage and widths that tell dashed, solid and double lane lines
    apart in the maps CHECKPOINT builds, on LOGS (validation or tuning logs with a map:
    never those you report figures on), and write CHECKPOINT with them as --out. Builds, eval and exports with
    the new file read its lines that way (hdmap.vectorize.fit)."""
    from hdmap.config import to_dict
    from hdmap.data import expand_logs
    from hdmap.errors import FormatError, OutputError
    from hdmap.model.checkpoint import load_checkpoint, save_with_entry
    from hdmap.shipped import resolve_weights
    from hdmap.vectorize.fit import FIT_RULES, fit_line_settings, lane_maps
    from hdmap.vectorize.lines import LINE_SETTINGS_KEY, LineSettings, lane_reading

    weights = resolve_weights(checkpoint)
    only_rules = None if only is None else tuple(r.strip() for r in only.split(",") if r.strip())
    if only_rules is not None and (not only_rules or set(only_rules) - set(FIT_RULES)):
        raise click.BadParameter(f"{only!r}; expected some of {', '.join(FIT_RULES)}, comma-separated",
                                 param_hint="--only")
    if out.exists():
        raise OutputError(f"{out}: exists; fit-lines writes a new checkpoint (remove it or pick another name)")
    base = lane_reading(load_checkpoint(weights).get(LINE_SETTINGS_KEY), str(weights))
    maps = lane_maps(weights, expand_logs(list(logs)), every, progress=not as_json)
    try:
        reading, report = fit_line_settings(maps, base, only=only_rules)
    except ValueError as err:
        raise FormatError(f"{', '.join(map(str, logs))}: {err}") from err
    save_with_entry(weights, out, LINE_SETTINGS_KEY, to_dict(reading))
    report.update({"checkpoint": str(weights), "out": str(out), "logs": [str(p) for p in logs]})
    if as_json:
        click.echo(json.dumps(report, indent=2))
        return
    b, a = report["before"], report["after"]
    def rules(s: LineSettings) -> str:
        firm = (f", or firm along less than {s.firm_share:.0%} (within {s.firm_margin:g} log-odds of its firmest)"
                if s.firm_share else "")
        firm += f", or where the dashed layer averages {s.dashed_layer:.0%} or more" if s.dashed_layer else ""
        median = (f", single and solid with another line {s.double_spacing_m:g}-{s.median_partner_m:g} m beside it"
                  if s.median_partner_m else "")
        return (f"dashed below {s.solid_coverage:.0%} coverage or {s.dashed_width_m:.2f} m wide{firm}, "
                f"double above {s.double_width_m:.2f} m{median}")

    widths = "; ".join(f"{color}: {rules(s)}" for color, s in (("white", reading.white), ("yellow", reading.yellow)))
    click.echo(f"{out}: {widths}; style right for {a['style_accuracy']:.1%} of {a['matched_length_m']:.0f} m of "
               f"matched lane line on these logs (was {b['style_accuracy']:.1%})")


@model_group.command("calibrate", epilog=example(
    "hdmap model calibrate runs/mine-lines.pt data/val --out runs/mine-calibrated.pt",
    "hdmap model calibrate cpu_hdmap data/ring-tuning --cameras ring --per-camera --every 2 --out runs/ring.pt"))
@click.argument("checkpoint", type=click.Path(path_type=Path))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path),
              help="The checkpoint to write: CHECKPOINT with the fitted offsets (a new file).")
@click.option("--every", default=1, show_default=True, help="Use every n-th frame of each log.")
@click.option("--only", "only", multiple=True, metavar="CLASS",
              help="Fit only this class's offset (repeatable); the others keep CHECKPOINT's. For a "
                   "network of which only part was retrained (train_only).")
@click.option("--per-camera", "per_camera", is_flag=True,
              help="Fit, for each camera of --cameras on its own views, an extra offset per class on top of "
                   "CHECKPOINT's class offsets (which stay); the other cameras keep theirs.")
@cameras_option
@threads_option
@json_option
def calibrate_command(checkpoint: Path, logs: tuple[Path, ...], out: Path, every: int, only: tuple[str, ...],
                      per_camera: bool, cameras: str | None, threads: int | None, as_json: bool) -> None:
    """Fit per-class logit offsets for the largest IoU of CHECKPOINT's masks on LOGS
    (validation or tuning logs with labels: never those you report figures on), and write
    CHECKPOINT with them as --out. The loss's class weighting makes a network overstate
    rare classes; builds, eval and exports with the new file cut its probabilities where
    the offsets say. Painted classes keep offset 0 (hdmap.model.calibration). With
    --cameras ring, one offset per class fits the views of every camera pooled; with
    --per-camera as well, each camera gets extra offsets of its own, fitted on its views
    alone and applied to its views only (a camera whose extra is 0 maps as before)."""
    from tqdm import tqdm

    from hdmap.data import expand_logs, open_rig
    from hdmap.data.groundtruth import class_set, labelled_frames
    from hdmap.errors import ConfigError, FormatError, OutputError
    from hdmap.model.calibration import (
        CAMERA_OFFSETS_KEY,
        OFFSETS_KEY,
        calibrated_classes,
        fit_camera_offsets,
        fit_offsets,
    )
    from hdmap.model.checkpoint import save_with_entry
    from hdmap.predict import Predictor
    from hdmap.shipped import resolve_weights

    weights = resolve_weights(checkpoint)
    if out.exists():
        raise OutputError(f"{out}: exists; calibrate writes a new checkpoint (remove it or pick another name)")
    predictor = Predictor(weights, threads=threads)
    classes = class_set(predictor.config.classes)
    paths = expand_logs(list(logs))

    def views():
        for path in paths:
            sequence = open_rig(path, cameras)
            labelled = labelled_frames(sequence, classes, predictor.grid, every=every, view=predictor.warp.camera)
            for frame, labels, prediction in tqdm(predictor.predict_with(labelled), total=sequence.count(every),
                                                  desc=f"calibrating on {sequence.log_id}", unit="frame",
                                                  leave=False, disable=as_json):
                yield frame.camera.name, prediction.probabilities, labels.masks, labels.visible & prediction.visible

    try:
        if per_camera:
            fitted, report = fit_camera_offsets(views(), predictor.classes, predictor.camera_offsets,
                                                only=only or None)
            key, value = CAMERA_OFFSETS_KEY, predictor.camera_offsets | fitted
        else:
            offsets, report = fit_offsets((view[1:] for view in views()), predictor.classes, predictor.offsets,
                                          only=only or None)
            key, value = OFFSETS_KEY, offsets
    except ConfigError:
        raise                   # a bad --only: the user's, not the logs'
    except ValueError as err:
        raise FormatError(f"{', '.join(map(str, logs))}: {err}") from err
    save_with_entry(weights, out, key, value)
    report.update({"checkpoint": str(weights), "out": str(out), "logs": [str(p) for p in logs]})
    if as_json:
        click.echo(json.dumps(report, indent=2))
        return

    def table(fit: dict) -> None:
        for name, r in fit["classes"].items():
            before = "-" if r["iou_before"] is None else f"{r['iou_before']:.3f}"
            after = "-" if r["iou_after"] is None else f"{r['iou_after']:.3f}"
            why = ("" if r["fitted"] else "  (painted: its fusion prior sets how it adds up)"
                   if name not in calibrated_classes(predictor.classes) else "  (kept: not among --only)")
            click.echo(f"  {name:<14} offset {r['offset']:+.2f}  IoU {before} -> {after}{why}")

    if not per_camera:
        click.echo(f"{out}: offsets fitted on {report['frames']} frames; pooled IoU per class:")
        table(report)
        return
    click.echo(f"{out}: extra offsets per camera fitted on {report['frames']} views, on top of the class offsets "
               f"{predictor.offsets}; pooled IoU per class of each camera's views:")
    for camera, fit in report["cameras"].items():
        click.echo(f"{camera} ({fit['frames']} views):")
        table(fit)
