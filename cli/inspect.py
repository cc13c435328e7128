"""`hdmap inspect LOG`: the summary of a log."""

from __future__ import annotations

import dataclasses

import click

from hdmap.cli.options import camera_option, echo_record, example, json_option


@click.command("inspect", epilog=example("hdmap inspect examples/sim-0042"))
@click.argument("log", type=click.Path(path_type=str))
@camera_option
@json_option
def inspect_command(log: str, camera: str | None, as_json: bool) -> None:
    """Print the summary of LOG: format, city, camera, frames, poses, map, annotations,
    and every calibrated camera with its frame count and rate.

    A log without images (such as a real Argoverse 2 log before `hdmap simulate
    --from-log` renders them) is summarised too, with a note that it has no frames.
    """
    from hdmap.data import open_sequence

    info = open_sequence(log, camera, require_images=False).info()
    data = dataclasses.asdict(info)
    hint = None
    if not info.has_images:
        hint = f"{log} has no images for camera {info.camera}; it cannot be built into a map as is."
        if info.format == "argoverse2":
            hint += f" Render them with: hdmap simulate OUT --from-log {log}"
        data["hint"] = hint
    if not as_json:
        data["calibrated_cameras"] = ", ".join(info.calibrated_cameras)
        data["cameras"] = "; ".join(f"{c.name} {c.frames} frames" + (f" at {c.rate_hz:.1f} Hz" if c.rate_hz else "")
                                    for c in info.cameras)
        data.pop("hint", None)
    echo_record(data, as_json, f"log {log}")
    if hint and not as_json:
        click.echo(f"no images: {hint}")
