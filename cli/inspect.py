"""`hdmap inspect LOG`: the summary of a log."""

from __future__ import annotations

import click

from hdmap.cli.options import camera_option, echo_record, json_option
from hdmap.data import open_sequence


@click.command("inspect")
@click.argument("log", type=click.Path(path_type=str))
@camera_option
@json_option
def inspect_command(log: str, camera: str | None, as_json: bool) -> None:
    """Print the summary of LOG: format, city, camera, frames, duration, path length."""
    echo_record(open_sequence(log, camera).info(), as_json, f"log {log}")
