"""Option decorators shared by several commands, and output helpers."""

from __future__ import annotations

import dataclasses
import json

import click

json_option = click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")

camera_option = click.option(
    "--camera", default=None, metavar="NAME",
    help="Camera to read (default ring_front_center; stereo_front_left for Argoverse 1).")


def echo_record(record, as_json: bool, title: str) -> None:
    """Print a dataclass as JSON or as aligned `key: value` lines."""
    data = dataclasses.asdict(record) if dataclasses.is_dataclass(record) else dict(record)
    if as_json:
        click.echo(json.dumps(data, indent=2, default=str))
        return
    click.echo(title)
    width = max(len(k) for k in data)
    for key, value in data.items():
        if isinstance(value, float):
            value = f"{value:.2f}"
        click.echo(f"  {key:<{width}}  {value}")
