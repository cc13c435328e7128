"""`hdmap convert LOG --to lanelet2 --out FILE`: a log's own vector map in another format."""

from __future__ import annotations

from pathlib import Path

import click

from hdmap.cli.options import echo_record, example, json_option, origin_option, parse_origin


@click.command("convert", epilog=example(
    "hdmap convert ../shared/data/av2/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede --to lanelet2 --out map.osm"))
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--to", "to", type=click.Choice(["lanelet2"]), required=True, help="Format to write.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="File to write (OSM XML).")
@origin_option
@json_option
def convert_command(log: Path, to: str, out: Path, origin: str | None, as_json: bool) -> None:
    """Write the vector map of the Argoverse 2 log LOG as a routable Lanelet2 map: every lane
    segment a lanelet (its id the segment's), neighbours sharing their boundary, successors
    their end points, line types from the mark types, crossings as crosswalks. The file is
    read back with lanelet2: its vehicle routing graph, the route along the log's drive, and
    the validation issues are printed."""
    from hdmap.export.lanelet2_convert import convert_log

    echo_record(convert_log(log, out, parse_origin(origin)), as_json, f"{to} {out}")
