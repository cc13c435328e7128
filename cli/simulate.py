"""`hdmap simulate OUT`: write a simulated Argoverse 2 log (or images for a real log)."""

from __future__ import annotations

import click

from hdmap.cli.options import echo_record, json_option
from hdmap.data.simulate.log import SimulationConfig, render_real_log, simulate_log


@click.command("simulate")
@click.argument("out", type=click.Path(path_type=str))
@click.option("--seed", default=0, show_default=True, help="Seed of the world, drive and sensor noise.")
@click.option("--frames", default=200, show_default=True, help="Camera frames to render.")
@click.option("--fps", type=float, default=None,
              help="Camera frame rate [default: 10 for a new log, 20 with --from-log].")
@click.option("--scale", "camera_scale", default=0.25, show_default=True,
              help="Image size relative to the real 1550x2048 ring_front_center camera.")
@click.option("--traffic", default=25, show_default=True, help="Moving vehicles.")
@click.option("--from-log", "from_log", type=click.Path(path_type=str), default=None,
              help="Render images for this real Argoverse 2 log (poses, map and cuboids kept).")
@json_option
def simulate_command(out: str, seed: int, frames: int, fps: float | None, camera_scale: float,
                     traffic: int, from_log: str | None, as_json: bool) -> None:
    """Write an Argoverse 2 sensor log to OUT (a new folder), with a preview.png of a few
    frames beside their ground-truth BEVs."""
    if from_log:
        frames_given = click.get_current_context().get_parameter_source("frames")
        max_frames = frames if frames_given == click.core.ParameterSource.COMMANDLINE else None
        summary = render_real_log(from_log, out, camera_scale=camera_scale, fps=fps or 20.0, seed=seed,
                                  max_frames=max_frames)
    else:
        config = SimulationConfig(seed=seed, frames=frames, fps=fps or 10.0, camera_scale=camera_scale,
                                  traffic=traffic)
        summary = simulate_log(out, config)
    echo_record(summary, as_json, f"wrote {summary.path}")
