"""`hdmap build sequence`, `hdmap export`, `hdmap merge`, `hdmap view`, `hdmap demo`."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import click

from hdmap.build import BuildOptions, build_sequence, export_states
from hdmap.cli.options import camera_option, json_option
from hdmap.config import from_dict, packaged_config, read_toml
from hdmap.errors import ConfigError, MissingFileError
from hdmap.export import FORMATS, parse_formats
from hdmap.mapping.fusion import FusionConfig

DEMO_ORIGIN = (40.44, -79.99)  # downtown Pittsburgh: the demo map lands somewhere real


def parse_origin(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--origin {text!r}: expected LAT,LON in degrees, e.g. 40.44,-79.99") from err
    return lat, lon


def load_fusion_config(path: str | None) -> FusionConfig:
    source = Path(path) if path else packaged_config("fusion")
    return from_dict(FusionConfig, read_toml(source), str(source))


formats_option = click.option("--formats", default=",".join(FORMATS), show_default=True,
                              help="Comma-separated outputs.")
origin_option = click.option("--origin", default=None, metavar="LAT,LON",
                             help="WGS84 position of the city origin (for logs without a known city, "
                                  "e.g. simulated ones).")


def print_report(summary: dict, out: Path) -> None:
    f = summary.get("frames", {})
    m = summary["map"]
    if f:
        fps = summary.get("frames_per_s")
        click.echo(f"{summary['log_id']}: {f['used']} frames fused, {f['skipped']} skipped"
                   + (f", {fps:.1f} frames/s" if fps else ""))
    click.echo(f"  mapped {m['observed_area_m2']:.0f} m2: "
               + ", ".join(f"{c} {a:.0f} m2" for c, a in m["class_area_m2"].items()))
    if "accuracy" in summary:
        click.echo(f"  drivable IoU against the log's map: {summary['accuracy']['drivable_iou']:.3f}"
                   + (f" (mean per-frame {summary['per_frame']['drivable_iou_mean']:.3f})"
                      if "per_frame" in summary else ""))
    click.echo(f"  outputs in {out}/: " + ", ".join(sorted(k for k in summary["outputs"])))


@click.group("build")
def build_group() -> None:
    """Build maps."""


@build_group.command("sequence")
@click.argument("log", type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), default=None,
              help="Checkpoint [the shipped CPU-default weights].")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Output folder [hdmap-out/<log>].")
@camera_option
@click.option("--every", type=int, default=1, show_default=True, help="Fuse every n-th frame.")
@click.option("--bev-source", type=click.Choice(["model", "groundtruth"]), default="model", show_default=True,
              help="Fuse network predictions, or ground-truth BEVs from the log's map and cuboids.")
@formats_option
@origin_option
@click.option("--fusion", "fusion_path", default=None, help="Fusion TOML [configs/fusion.toml].")
@click.option("--batch-size", type=int, default=1, show_default=True)
@json_option
def sequence_command(log, weights, out, camera, every, bev_source, formats, origin, fusion_path,
                     batch_size, as_json) -> None:
    """Build the map of LOG (Argoverse 2, Argoverse 1 or simulated)."""
    if not Path(log).is_dir():
        raise MissingFileError(f"{log}: no such log folder")
    out = out or Path("hdmap-out") / Path(log).name
    options = BuildOptions(weights=weights, camera=camera, every=every, bev_source=bev_source,
                           formats=parse_formats(formats), origin=parse_origin(origin),
                           fusion=load_fusion_config(fusion_path), batch_size=batch_size)
    summary = build_sequence(Path(log), out, options, progress=not as_json)
    if as_json:
        click.echo(json.dumps(summary, indent=2, default=str))
    else:
        print_report(summary, out)


@click.command("export")
@click.argument("state", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Output folder [beside STATE].")
@formats_option
@origin_option
def export_command(state, out, formats, origin) -> None:
    """Re-export a saved map state (an output folder or its map_state/)."""
    state = Path(state)
    out = out or (state.parent if state.name == "map_state" else state).with_name(
        (state.parent if state.name == "map_state" else state).name + "-export")
    summary = export_states([state], out, parse_formats(formats), parse_origin(origin))
    print_report(summary, out)


@click.command("merge")
@click.argument("states", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True)
@formats_option
@origin_option
def merge_command(states, out, formats, origin) -> None:
    """Merge saved map states (of one city) by adding their tiles, and export the result."""
    summary = export_states(list(states), out, parse_formats(formats), parse_origin(origin))
    print_report(summary, out)


@click.command("view")
@click.argument("folder", type=click.Path(path_type=Path))
def view_command(folder) -> None:
    """Open FOLDER/map.rrd in the Rerun viewer."""
    rrd = Path(folder) / "map.rrd" if Path(folder).is_dir() else Path(folder)
    if not rrd.is_file():
        raise MissingFileError(f"{rrd}: no recording; build with --formats including rrd")
    viewer = shutil.which("rerun")
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                       or os.name == "nt" or os.uname().sysname == "Darwin")
    if viewer and has_display:
        subprocess.run([viewer, str(rrd)], check=False)
        return
    why = "no display here" if viewer else "the `rerun` viewer is not on PATH"
    click.echo(f"{why}. Open the recording on a machine with a screen:\n"
               f"  pip install rerun-sdk==0.41.*  &&  rerun {rrd}\n"
               f"or drop the file onto the web viewer at https://app.rerun.io/version/0.41.0/")


@click.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("hdmap-demo"), show_default=True)
@click.option("--seed", type=int, default=7, show_default=True)
@click.option("--frames", type=int, default=150, show_default=True)
def demo_command(out, seed, frames) -> None:
    """Simulate a log and build its map with the shipped weights."""
    from hdmap.data.simulate.log import SimulationConfig, simulate_log

    out = Path(out)
    log_dir = out / f"sim-{seed}"
    if log_dir.exists():
        shutil.rmtree(log_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = from_dict(SimulationConfig, read_toml(packaged_config("simulation")), "simulation.toml",
                    seed=seed, frames=frames)
    click.echo(f"simulating {frames} frames (seed {seed}) into {log_dir}")
    simulate_log(log_dir, cfg)
    map_dir = out / "map"
    options = BuildOptions(origin=DEMO_ORIGIN, fusion=load_fusion_config(None))
    summary = build_sequence(log_dir, map_dir, options)
    print_report(summary, map_dir)
    click.echo(f"view it: hdmap view {map_dir}   (or open {map_dir / 'map.png'})")
