"""`hdmap build sequence`, `hdmap export`, `hdmap merge`, `hdmap view`, `hdmap demo`.

The library (torch, rasterio, Rerun) is imported inside the commands, so that `--help`
and argument errors answer at once.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import click

from hdmap.cli.city import city_command
from hdmap.cli.options import (
    backend_option,
    bev_source_option,
    cameras_option,
    classes_option,
    device_option,
    every_option,
    example,
    formats_option,
    fusion_option,
    json_option,
    live_options,
    load_fusion_config,
    origin_option,
    parse_origin,
    threads_option,
    weights_option,
)
from hdmap.config import from_dict, packaged_config, read_toml
from hdmap.errors import MissingFileError
from hdmap.export import parse_formats

DEMO_ORIGIN = (40.44, -79.99)  # downtown Pittsburgh: the demo map lands somewhere real


def print_report(summary: dict, out: Path) -> None:
    """Print a build, export or merge summary for people (an absent IoU, of cells where
    neither the map nor the truth has any drivable area, reads "n/a")."""
    def _iou_text(iou: float | None) -> str:
        return "n/a" if iou is None else f"{iou:.3f}"

    f = summary.get("frames", {})
    m = summary["map"]
    if f:
        fps = summary.get("frames_per_s")
        kinds = ", ".join(f"{n} {kind}" for kind, n in f.get("skipped_by_kind", {}).items())
        cameras = summary.get("cameras", [])
        if len(cameras) > 1:
            views = summary.get("views_per_s")
            click.echo(f"{summary['log_id']}: {summary.get('moments', f['used'])} frames of {len(cameras)} cameras "
                       f"({f['used']} views) fused, {f['skipped']} views skipped"
                       + (f" ({kinds})" if kinds else "")
                       + (f", {fps:.1f} frames/s ({views:.1f} views/s)" if fps else ""))
        else:
            click.echo(f"{summary['log_id']}: {f['used']} frames fused, {f['skipped']} skipped"
                       + (f" ({kinds})" if kinds else "")
                       + (f", {fps:.1f} frames/s" if fps else ""))
        if summary.get("skipped_cameras"):
            click.echo("  cameras without images: " + ", ".join(c["name"] for c in summary["skipped_cameras"]))
    click.echo(f"  mapped {m['observed_area_m2']:.0f} m2: "
               + ", ".join(f"{c} {a:.0f} m2" for c, a in m["class_area_m2"].items()))
    if "accuracy" in summary:
        per_frame = summary.get("per_frame")
        click.echo(f"  drivable IoU against the log's map: {_iou_text(summary['accuracy']['drivable_iou'])}"
                   + (f" (mean per-frame {_iou_text(per_frame['drivable_iou_mean'])})" if per_frame else ""))
    lines = (summary.get("vector_ap") or {}).get("lane_lines")
    if lines and lines["f1"] is not None:
        click.echo(f"  lane lines within {lines['threshold_m']:g} m of the log's paint: precision "
                   f"{lines['precision']:.3f}, recall {lines['recall']:.3f}, F1 {lines['f1']:.3f}")
    click.echo(f"  outputs in {out}/: " + ", ".join(sorted(k for k in summary["outputs"])))


@click.group("build", epilog=example("hdmap build sequence examples/sim-0042 --origin 40.44,-79.99"))
def build_group() -> None:
    """Build maps."""


build_group.add_command(city_command)


@build_group.command("sequence", epilog=example("hdmap build sequence examples/sim-0042 --origin 40.44,-79.99"))
@click.argument("log", type=click.Path(path_type=Path))
@weights_option
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Output folder [hdmap-out/<log>].")
@cameras_option
@every_option
@bev_source_option
@classes_option
@formats_option
@origin_option
@fusion_option
@click.option("--batch-size", type=int, default=None, help="Frames per network call [1 on the CPU, 8 on CUDA].")
@click.option("--image-paint/--no-image-paint", default=True, show_default=True,
              help="Beside a network with lane lines, also map the paint seen in the images (the image_paint "
                   "layer), which decides whether a lane line is dashed where the camera saw it near.")
@threads_option
@backend_option
@device_option
@live_options
@json_option
def sequence_command(log, weights, out, cameras, every, bev_source, classes, formats, origin, fusion_path,
                     batch_size, image_paint, threads, backend, device, live, as_json) -> None:
    """Build the map of LOG (Argoverse 2, Argoverse 1 or simulated)."""
    if not Path(log).is_dir():
        raise MissingFileError(f"{log}: no such log folder")
    formats, origin = parse_formats(formats), parse_origin(origin)
    from hdmap.build import BuildOptions, build_sequence

    out = out or Path("hdmap-out") / Path(log).name
    options = BuildOptions(weights=weights, cameras=cameras, every=every, bev_source=bev_source, classes=classes,
                           formats=formats, origin=origin, fusion=load_fusion_config(fusion_path),
                           batch_size=batch_size, image_paint=image_paint,
                           threads=threads, backend=backend, device=device, live=live)
    summary = build_sequence(Path(log), out, options, progress=not as_json)
    if as_json:
        click.echo(json.dumps(summary, indent=2, default=str))
    else:
        print_report(summary, out)


@click.command("export", epilog=example("hdmap export hdmap-out/sim-0042 --formats geotiff --out sim-0042-tif"))
@click.argument("state", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Output folder [beside STATE].")
@formats_option
@origin_option
def export_command(state, out, formats, origin) -> None:
    """Re-export a saved map state (an output folder or its map_state/)."""
    from hdmap.build import export_states

    state = Path(state)
    out = out or (state.parent if state.name == "map_state" else state).with_name(
        (state.parent if state.name == "map_state" else state).name + "-export")
    summary = export_states([state], out, parse_formats(formats), parse_origin(origin))
    print_report(summary, out)


@click.command("merge", epilog=example("hdmap merge hdmap-out/drive-1 hdmap-out/drive-2 --out hdmap-out/both"))
@click.argument("states", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(path_type=Path), required=True)
@formats_option
@origin_option
def merge_command(states, out, formats, origin) -> None:
    """Merge saved map states (of one city) by adding their tiles, and export the result."""
    from hdmap.build import export_states

    summary = export_states(list(states), out, parse_formats(formats), parse_origin(origin))
    print_report(summary, out)


@click.command("view", epilog=example("hdmap view hdmap-out/sim-0042"))
@click.argument("folder", type=click.Path(path_type=Path))
def view_command(folder) -> None:
    """Open FOLDER/map.rrd (or a .rrd file) in the Rerun viewer."""
    path = Path(folder)
    if not path.exists():
        raise MissingFileError(f"{path}: does not exist; pass a map output folder (e.g. hdmap-out/<log>)")
    rrd = path / "map.rrd" if path.is_dir() else path
    if not rrd.is_file():
        how = (f"hdmap export {path} --formats rrd --out {path}-rrd" if (path / "map_state").is_dir()
               else "hdmap build sequence LOG --out DIR (rrd is among the default --formats)")
        raise MissingFileError(f"{path}: no recording (map.rrd) in this folder; make one with: {how}")
    import sys

    import rerun as rr

    # The rerun-sdk package ships the viewer: its `rerun` script, or the module itself
    # where the script's folder is not on PATH.
    script = shutil.which("rerun")
    viewer = [script] if script else [sys.executable, "-m", "rerun"]
    from hdmap.export.rerun import has_display

    if has_display():
        subprocess.run([*viewer, str(rrd)], check=False)
        return
    shown = "rerun" if script else "python -m rerun"
    click.echo(f"no display here (DISPLAY and WAYLAND_DISPLAY are unset), and the Rerun viewer "
               f"(`{shown}`, from the installed rerun-sdk {rr.__version__}) needs one. To see {rrd}:\n"
               f"  - in a browser: run `{shown} {rrd} --web-viewer` here and open the address it prints "
               f"(from another machine, forward its ports 9090 and 9876 with ssh -L);\n"
               f"  - on a machine with a screen: copy the file, `pip install rerun-sdk=={rr.__version__}` "
               f"and run `rerun map.rrd`;\n"
               f"  - or drop the file onto https://app.rerun.io/version/{rr.__version__}/")


@click.command("demo", epilog=example("hdmap demo --out hdmap-demo --seed 7"))
@click.option("--out", type=click.Path(path_type=Path), default=Path("hdmap-demo"), show_default=True)
@click.option("--seed", type=int, default=7, show_default=True)
@click.option("--frames", type=int, default=150, show_default=True)
@cameras_option
@threads_option
def demo_command(out, seed, frames, cameras, threads) -> None:
    """Simulate a log (with the cameras chosen) and build its map with the shipped weights."""
    from hdmap.build import BuildOptions, build_sequence
    from hdmap.data.simulate.log import SimulationConfig, simulate_log
    from hdmap.outputs import OutputFolder

    out = Path(out)
    cfg = from_dict(SimulationConfig, read_toml(packaged_config("simulation")), "simulation.toml",
                    seed=seed, frames=frames, cameras=cameras)
    # The demo's folder (log and map) is one hdmap output: it replaces only an earlier demo.
    with OutputFolder(out, kind="demo") as output:
        log_dir = output.staging / f"sim-{seed}"
        click.echo(f"simulating {frames} frames (seed {seed})")
        simulate_log(log_dir, cfg)
        options = BuildOptions(origin=DEMO_ORIGIN, fusion=load_fusion_config(None), threads=threads, cameras=cameras)
        summary = build_sequence(log_dir, output.staging / "map", options)
        output.publish({"log": log_dir.name, "map": "map", "seed": seed, "frames": frames})
    map_dir = out / "map"
    print_report(summary, map_dir)
    click.echo(f"view it: hdmap view {map_dir}   (or open {map_dir / 'map.png'})")

