"""`hdmap build city LOGS... --out DIR`: one map per city from many logs, local or on Ray."""

from __future__ import annotations

import json
from pathlib import Path

import click

from hdmap.cli.options import (
    bev_source_option,
    cameras_option,
    classes_option,
    every_option,
    example,
    formats_option,
    fusion_option,
    json_option,
    live_options,
    load_fusion_config,
    origin_option,
    parse_origin,
    weights_option,
)
from hdmap.export import parse_formats

# Exit status of `build city` when the city maps were written but some input log failed or
# could not be read (0: every log mapped or left out by --city; 1: an error, nothing mapped).
EXIT_SOME_LOGS_FAILED = 3


@click.command("city", epilog=example("hdmap build city ../shared/data/av2/val --out city-maps --engine ray"))
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder: one DIR/<city>/ each.")
@click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="Run the logs' builds in this process, or as Ray tasks.")
@click.option("--address", default=None, metavar="ADDR",
              help="Ray cluster to join (e.g. 10.0.0.5:6379, or 'auto') [a local Ray instance].")
@click.option("--workers", type=int, default=None, metavar="N",
              help="Tasks at a time with --engine ray [the CPUs Ray has / --threads].")
@click.option("--city", default=None, help="Map only this city; logs of other cities are left out and listed.")
@weights_option
@cameras_option
@every_option
@bev_source_option
@classes_option
@formats_option
@origin_option
@fusion_option
@click.option("--threads", type=int, default=None, metavar="N",
              help="Network threads (and Ray CPUs) per task [1: the map is then the same bit for bit "
                   "whatever the engine and the workers].")
@live_options
@json_option
def city_command(logs, out, engine, address, workers, city, weights, cameras, every, bev_source, classes, formats,
                 origin, fusion_path, threads, live, as_json) -> None:
    """Build the city maps of LOGS (log folders or folders of logs, e.g. an Argoverse 2
    split): each city's map in DIR/<city>/, each log's state in DIR/<city>/logs/<log_id>/.
    A rerun reuses the logs already built. Every input log is listed in each city's
    summary.json (built, reused, failed, left out or unreadable, with why). Exit status: 0
    when every log was mapped (or left out by --city), 3 when the maps were written but
    some log failed or could not be read, 1 on an error."""
    from hdmap.build import BuildOptions
    from hdmap.city import CityOptions, build_city

    build = BuildOptions(weights=weights, cameras=cameras, every=every, bev_source=bev_source, classes=classes,
                         formats=parse_formats(formats), origin=parse_origin(origin),
                         fusion=load_fusion_config(fusion_path), threads=threads, live=live)
    options = CityOptions(build=build, engine=engine, address=address, workers=workers, city=city)
    report = build_city(list(logs), out, options, progress=not as_json)
    if as_json:
        click.echo(json.dumps(report, indent=2, default=str))
    else:
        _print_report(report, out)
    if not report["all_mapped"]:
        raise click.exceptions.Exit(EXIT_SOME_LOGS_FAILED)


def _print_report(report: dict, out: Path) -> None:
    for name, s in report["cities"].items():
        n = s["logs"]
        click.echo(f"{name}: not mapped, all {n['total']} logs failed" if s["status"] == "failed" else
                   f"{name}: {n['built']} logs built, {n['reused']} reused, {n['failed']} failed "
                   f"({s['engine']}, {s['workers']} workers x {s['threads_per_worker']} threads)")
        for failed in s["failed"]:
            click.echo(f"  failed {failed['log_id']}: {failed['error']}")
        if s["status"] == "failed":
            continue
        fps = s.get("frames_per_s")
        click.echo(f"  mapped {s['map']['observed_area_m2']:.0f} m2 in {s['map']['tiles']} tiles"
                   + (f", {fps:.1f} frames/s" if fps else "")
                   + f", {s['timings_s']['total']:.1f} s")
        if "accuracy" in s and s["accuracy"]["drivable_iou"] is not None:
            click.echo(f"  drivable IoU against the logs' maps: {s['accuracy']['drivable_iou']:.3f}")
        click.echo(f"  outputs in {Path(out) / name}/")
    for item in report["left_out"]:
        click.echo(f"left out (city {item['city']}): {item['path']}")
    for item in report["unreadable"]:
        click.echo(f"unreadable: {item['path']}: {item['error']}")
    if not report["all_mapped"]:
        click.echo(f"not every log was mapped (exit status {EXIT_SOME_LOGS_FAILED}); each input log is "
                   f"listed in {out}/<city>/summary.json")
