"""`hdmap eval`: metrics of a checkpoint on logs."""

from __future__ import annotations

import json
from pathlib import Path

import click

from hdmap.cli.options import backend_option, cameras_option, device_option, example, json_option, threads_option


@click.command("eval", epilog=example("hdmap eval examples/sim-0042 --weights cpu_hdmap --baseline cpu_default"))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Checkpoint (default: the shipped CPU-default weights).")
@click.option("--every", type=int, default=1, show_default=True, help="Use every n-th frame.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("hdmap-eval"), show_default=True,
              help="Folder for the image / prediction / ground-truth pictures (named hdmap-eval_*.png; "
                   "no other file there is touched).")
@click.option("--pictures", type=int, default=4, show_default=True, help="Pictures per log.")
@click.option("--baseline", type=click.Path(path_type=Path), default=None,
              help="Also evaluate these weights on the same logs, and report how much --weights beats them "
                   "on each pooled figure, with a paired bootstrap interval over the logs.")
@cameras_option
@threads_option
@backend_option
@device_option
@json_option
def eval_command(logs, weights, every, out, pictures, baseline, cameras, threads, backend, device, as_json) -> None:
    """Evaluate on LOGS (log folders or folders of logs): dataset-level IoU and average
    precision per class on visible cells, and the paper's per-image protocol; for logs
    with a map, the Chamfer AP of the vector elements of the fused map and of single
    frames; for two logs or more, 95 % bootstrap intervals over the logs of the pooled
    figures."""
    from hdmap.data import expand_logs
    from hdmap.evaluate import compare, evaluate_with_parts
    from hdmap.predict import Predictor

    def predictor(w: Path | None) -> Predictor:
        return Predictor(w, batch_size=4, threads=threads, backend=backend, device=device, streams=None)

    paths = expand_logs(list(logs))
    # Both checkpoints are loaded first: a bad --baseline fails before the first evaluation, not after it.
    main_predictor, baseline_predictor = predictor(weights), predictor(baseline) if baseline is not None else None
    summary, parts = evaluate_with_parts(paths, main_predictor, every=every, pictures=pictures, out=out,
                                         cameras=cameras)
    if baseline_predictor is not None:
        other, other_parts = evaluate_with_parts(paths, baseline_predictor, every=every, pictures=0, cameras=cameras)
        summary = compare(summary, parts, other, other_parts)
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
    click.echo("cells wrong by side of the ego:")
    click.echo(f"  {'class':<12} {'false left':>12} {'false right':>12} {'missed left':>12} {'missed right':>12}")
    for name, v in summary["classes"].items():
        side = v["by_side"]
        click.echo(f"  {name:<12} {side['left']['fp']:>12} {side['right']['fp']:>12} "
                   f"{side['left']['fn']:>12} {side['right']['fn']:>12}")
    if len(summary["per_log"]) > 1:
        names = list(summary["classes"])
        click.echo("IoU per log:")
        click.echo(f"  {'log':<24} {'frames':>6}" + "".join(f" {name[:12]:>12}" for name in names))
        for log in summary["per_log"].values():
            click.echo(f"  {log['log_id'][:24]:<24} {log['frames']:>6}"
                       + "".join(f" {log['classes'][name]['iou']:12.3f}" for name in names))
    if len(summary.get("per_camera", {})) > 1:
        names = list(summary["classes"])
        click.echo("IoU per camera:")
        click.echo(f"  {'camera':<24} {'frames':>6}" + "".join(f" {name[:12]:>12}" for name in names))
        for camera, v in summary["per_camera"].items():
            click.echo(f"  {camera[:24]:<24} {v['frames']:>6}" + "".join(f" {v['iou'][name]:12.3f}" for name in names))
    if summary["vector_ap"]:
        _echo_vector_ap(summary["vector_ap"])
    if summary.get("lane_graph"):
        _echo_lane_graph(summary["lane_graph"])
    _echo_intervals(summary["intervals"])
    if "difference" in summary:
        _echo_difference(summary["difference"], summary["baseline"]["weights"])
    if summary["pictures"]:
        click.echo(f"{len(summary['pictures'])} pictures written to {summary['pictures_dir']}/")


def _echo_lane_graph(lane_graph: dict) -> None:
    def f(v: float | None) -> str:
        return "     -" if v is None else f"{v:6.3f}"

    click.echo("lane graph against the log's lanes (centerlines within 1 m and 30 degrees; links on matched lanes):")
    click.echo(f"  {'log':<24} {'prec':>6} {'recall':>6} {'F1':>6} {'links':>6} {'l.prec':>6} {'TOP_ll':>6} "
               f"{'lanes':>6} {'R.seen':>6}")
    for v in lane_graph.values():
        s = v["score"]
        click.echo(f"  {v['log_id'][:24]:<24} {f(s['centerline']['precision'])} {f(s['centerline']['recall'])} "
                   f"{f(s['centerline']['f1'])} {f(s['links']['recall'])} {f(s['links']['precision'])} "
                   f"{f(s['top_ll'])} {v['lanelets']:>6} {f(s['centerline'].get('recall_seen_arms'))}")
    click.echo("  (R.seen: the recall without the junction lanes into arms the map never observed)")


def _echo_vector_ap(vector_ap: dict) -> None:
    """A table of the whole-map and per-frame mean AP per log and class."""
    def ap(value: float | None) -> str:
        return f"{value:6.3f}" if value is not None else f"{'-':>6}"

    pooled = vector_ap["pooled"]
    classes = list(pooled["whole_map"]["classes"])
    click.echo("vector AP (Chamfer, mean over 0.5/1/1.5 m) of the whole map and of single frames:")
    click.echo(f"  {'log':<24}" + "".join(f"   {name:>13}" for name in ["mAP", *classes]))
    click.echo(f"  {'':<24}" + f"   {'whole':>6} {'frame':>6}" * (len(classes) + 1))
    rows = [(v["log_id"], v) for v in vector_ap["logs"].values()] + [("pooled", pooled)]
    for name, v in rows:
        whole, frames = v["whole_map"], v["per_frame"]
        pairs = [(whole["mean_ap"], frames["mean_ap"])]
        pairs += [(whole["classes"][c]["mean_ap"], frames["classes"][c]["mean_ap"]) for c in classes]
        click.echo(f"  {name[:24]:<24}" + "".join(f"   {ap(a)} {ap(b)}" for a, b in pairs))
    means = vector_ap["mean_ap"]
    click.echo(f"  {'mean of the logs':<24}   {ap(means['whole_map'])} {ap(means['per_frame'])}")
    _echo_lane_attributes(pooled["whole_map"].get("lane_attributes"))
    lines = pooled["whole_map"].get("lane_lines")
    if lines and lines["f1"] is not None:
        click.echo(f"lane lines within {lines['threshold_m']:g} m of the paint, whole map (pooled): precision "
                   f"{lines['precision']:.3f}, recall {lines['recall']:.3f}, F1 {lines['f1']:.3f}")


def _echo_lane_attributes(attrs: dict | None) -> None:
    """The pooled whole map's lane-line colour and style accuracy, and what the wrong
    styles were read as (metres of matched truth, largest first)."""
    if not attrs or not attrs["matched_length_m"]:
        return
    click.echo(f"lane lines, whole map (pooled): {attrs['matched_length_m']:.0f} m matched, colour right "
               f"{attrs['color_accuracy']:.1%}, style right {attrs['style_accuracy']:.1%}, "
               f"placed {attrs['placement_m']:.2f} m from the truth")
    wrong = sorted(((m, true, read) for true, reads in attrs["style_confusion_m"].items()
                    for read, m in reads.items() if read != true), reverse=True)
    if wrong:
        click.echo("  styles misread: " + ", ".join(f"{true} as {read} {m:.0f} m" for m, true, read in wrong))


def _echo_intervals(intervals: dict | None) -> None:
    """The bootstrap intervals over logs of the pooled figures (`hdmap.intervals`)."""
    if not intervals:
        return
    def span(value: list[float] | None, percent: bool = False) -> str:
        if value is None:
            return "-"
        return f"{value[0]:.1%}-{value[1]:.1%}" if percent else f"{value[0]:.3f}-{value[1]:.3f}"

    click.echo(f"{intervals['level']:.0%} intervals over the {intervals['logs']} logs (bootstrap, "
               f"{intervals['draws']} draws; with few logs, the least the pooled figures could move):")
    click.echo("  IoU " + ", ".join(f"{name} {span(v)}" for name, v in intervals["iou"].items()))
    if intervals["vector_logs"]:
        click.echo(f"  vector mAP whole map {span(intervals['whole_map_mean_ap'])}, per frame "
                   f"{span(intervals['per_frame_mean_ap'])}; lane styles right "
                   f"{span(intervals['style_accuracy'], percent=True)}")


def _echo_difference(difference: dict, baseline: str) -> None:
    """Each pooled figure of --weights minus --baseline's, with its paired interval; a star
    where the interval leaves out 0 (the logs would not have it the other way round)."""
    click.echo(f"--weights minus --baseline {baseline} on the same logs ({difference['level']:.0%} paired "
               f"bootstrap intervals, {difference['draws']} draws; * where the interval leaves out 0):")
    for name, v in difference["figures"].items():
        interval = v["interval"]
        span = f"{interval[0]:+.3f} to {interval[1]:+.3f}" if interval else "-"
        star = " *" if interval and (interval[0] > 0 or interval[1] < 0) else ""
        click.echo(f"  {name:<22} {v['value']:+.3f}   ({span}){star}")
