"""`hdmap simulate OUT`: write a simulated Argoverse 2 log (or images for a real log)."""

from __future__ import annotations

import click

from hdmap.cli.options import echo_record, example, json_option, threads_option
from hdmap.config import from_dict, packaged_config, read_toml
from hdmap.threads import configure_threads


@click.command("simulate", epilog=example("hdmap simulate data/sim-7 --seed 7 --layout varied --frames 200"))
@click.argument("out", type=click.Path(path_type=str))
@click.option("--config", "config_path", type=click.Path(path_type=str), default=None,
              help="TOML with simulation settings [default: configs/simulation.toml].")
@click.option("--seed", type=int, default=None, help="Seed of the world, drive and sensor noise [0].")
@click.option("--drive", type=int, default=None,
              help="Drive K through the seed's world: route, traffic and start time from K, so the "
                   "drives of one seed overlap and merge into one city map [0].")
@click.option("--frames", type=int, default=None, help="Camera frames to render [200].")
@click.option("--fps", type=float, default=None,
              help="Camera frame rate [10 for a new log, 20 with --from-log].")
@click.option("--scale", "camera_scale", type=float, default=None,
              help="Image size relative to the real 1550x2048 ring_front_center camera [0.25].")
@click.option("--traffic", type=int, default=None, help="Moving vehicles [25].")
@click.option("--layout", type=click.Choice(["grid", "varied", "detailed"]), default=None,
              help="World style: a jittered grid; varied junctions, medians and lane counts "
                   "with camera and palette jitter; or detailed: varied plus turn pockets, lane "
                   "drops, bus bays, parking lots and driveways [grid].")
@click.option("--cameras", default=None,
              help="Cameras to render: front (ring_front_center), ring (the seven ring cameras, each "
                   "with its Argoverse 2 calibration and trigger time) or names, e.g. "
                   "ring_side_left,ring_rear_right [front].")
@click.option("--from-log", "from_log", type=click.Path(path_type=str), default=None,
              help="Render images for this real Argoverse 2 log (poses, map and cuboids kept).")
@threads_option
@json_option
def simulate_command(out: str, config_path: str | None, seed: int | None, drive: int | None,
                     frames: int | None,
                     fps: float | None, camera_scale: float | None, traffic: int | None,
                     layout: str | None, cameras: str | None, from_log: str | None, threads: int | None,
                     as_json: bool) -> None:
    """Write an Argoverse 2 sensor log to OUT (a new folder), with a preview.png of a few
    frames beside their ground-truth BEVs (with several cameras: the ring at one moment)."""
    from hdmap.data.simulate.log import SimulationConfig, render_real_log, simulate_log

    configure_threads(threads)
    path = config_path or packaged_config("simulation")
    config = from_dict(SimulationConfig, read_toml(path), str(path), seed=seed, drive=drive, frames=frames,
                       camera_scale=camera_scale, traffic=traffic, layout=layout,
                       cameras=None if from_log else cameras,  # a real log may name any camera it calibrates
                       fps=fps if fps is not None or from_log else None)
    if from_log:
        summary = render_real_log(from_log, out, camera_scale=config.camera_scale, fps=fps or 20.0,
                                  seed=config.seed, jpeg_quality=config.jpeg_quality, max_frames=frames,
                                  cameras=cameras or config.cameras)
    else:
        summary = simulate_log(out, config)
    echo_record(summary, as_json, f"wrote {summary.path}")
