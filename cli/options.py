"""Option decorators shared by several commands, and output helpers."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import click

from hdmap.config import from_dict, packaged_config, read_toml
from hdmap.errors import ConfigError, MissingFileError
from hdmap.export import DEFAULT_FORMATS, FORMATS
from hdmap.shipped import resolve_weights
from hdmap.threads import available_cores, check_threads

json_option = click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")

camera_option = click.option(
    "--camera", default=None, metavar="NAME",
    help="Camera to read (default ring_front_center; stereo_front_left for Argoverse 1).")


def cameras_option(fn):  # noqa: ANN001, ANN201 - a click decorator
    """`--cameras front|ring|NAME[,NAME...]` and its one-camera form `--camera NAME`,
    given to the command as one `cameras` argument (None: front)."""
    @functools.wraps(fn)
    def command(*args, camera=None, cameras=None, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if camera is not None and cameras is not None:
            raise click.UsageError("--camera and --cameras: give one of them")
        return fn(*args, cameras=cameras if cameras is not None else camera, **kwargs)

    command = click.option(
        "--cameras", default=None, metavar="front|ring|NAME[,NAME...]",
        help="Cameras to map: front (ring_front_center), ring (every ring camera the log has: seven in "
             "Argoverse 1 and 2), or a list of camera names [front].")(command)
    return click.option("--camera", default=None, metavar="NAME", help="One camera: the same as --cameras NAME.")(
        command)



def _threads_callback(ctx: click.Context, param: click.Parameter, value: int | None) -> int | None:
    # A ConfigError, not click.BadParameter: the group turns it into one line, no usage text.
    return check_threads(value, "--threads")


threads_option = click.option(
    "--threads", type=int, default=None, metavar="N", callback=_threads_callback,
    help=f"Threads of the network and image processing [the cores this process may use: {available_cores()}].")

def _weights_callback(ctx: click.Context, param: click.Parameter, value: Path | None) -> Path | None:
    if value is None:
        return None
    try:
        return resolve_weights(value)
    except MissingFileError as err:
        raise click.BadParameter(str(err)) from err


weights_option = click.option("--weights", type=click.Path(path_type=Path), default=None, callback=_weights_callback,
                              help="Checkpoint, or the name of shipped weights (hdmap/weights) [cpu_hdmap: the HD-map "
                                   "elements; cpu_default is the faster map of drivable area and vehicles].")

every_option = click.option("--every", type=int, default=1, show_default=True, help="Fuse every n-th frame.")

bev_source_option = click.option(
    "--bev-source", type=click.Choice(["model", "groundtruth"]), default="model", show_default=True,
    help="Fuse network predictions, or ground-truth BEVs from the logs' maps and cuboids.")

classes_option = click.option(
    "--classes", default=None, metavar="SET",
    help="Class set of the ground-truth BEVs with --bev-source groundtruth: default (drivable, vehicle) "
         "or hdmap (adds white and yellow lane lines and crossings) [default].")

fusion_option = click.option("--fusion", "fusion_path", default=None, help="Fusion TOML [configs/fusion.toml].")

device_option = click.option(
    "--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
    help="Where the network runs: auto takes a CUDA GPU where torch sees one (batches of 8 frames there).")

backend_option = click.option(
    "--backend", type=click.Choice(["auto", "torch", "onnx"]), default="auto", show_default=True,
    help="Network runtime: ONNX Runtime (exported from the checkpoint once, cached in ~/.cache/hdmap), "
         "eager torch, or auto (ONNX Runtime where it can run the model, else torch).")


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


def parse_origin(text: str | None) -> tuple[float, float] | None:
    """`--origin LAT,LON` in degrees, or None."""
    if text is None:
        return None
    try:
        lat, lon = (float(v) for v in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--origin {text!r}: expected LAT,LON in degrees, e.g. 40.44,-79.99") from err
    return lat, lon


def example(*commands: str) -> str:
    """A command's help epilog: its example commands, kept as written (click's \\b)."""
    return "\b\nExample:\n" + "\n".join(f"  {c}" for c in commands)


def load_fusion_config(path: str | None):
    """The fusion config of `--fusion PATH` (None: configs/fusion.toml), checked on load."""
    from hdmap.mapping.fusion import FusionConfig

    source = Path(path) if path else packaged_config("fusion")
    return from_dict(FusionConfig, read_toml(source), str(source))


formats_option = click.option("--formats", default=",".join(DEFAULT_FORMATS), show_default=True,
                              help=f"Comma-separated outputs, of {','.join(FORMATS)} (web and pmtiles "
                                   "also write tiles).")
origin_option = click.option("--origin", default=None, metavar="LAT,LON",
                             help="WGS84 position of the city origin (for logs without a known city, "
                                  "e.g. simulated ones).")


def live_options(fn):  # noqa: ANN001, ANN201 - a click decorator
    """Rerun's operating modes, as its SDK names them: `--spawn`, `--connect [URL]`,
    `--serve-grpc [--grpc-port P]` (one of them), given to the command as one `live`
    argument (`hdmap.export.rerun.LiveOptions`, None: no live stream)."""
    @functools.wraps(fn)
    def command(*args, spawn=False, connect=None, serve_grpc=False, grpc_port=None, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        modes = [m for m, on in (("spawn", spawn), ("connect", connect is not None), ("serve_grpc", serve_grpc)) if on]
        if len(modes) > 1:
            raise click.UsageError("--spawn, --connect and --serve-grpc: give one of them")
        if grpc_port is not None and modes not in (["spawn"], ["serve_grpc"]):
            raise click.UsageError("--grpc-port is the port of --spawn or --serve-grpc")
        live = None
        if modes:
            from hdmap.export.rerun import DEFAULT_GRPC_PORT, LiveOptions

            live = LiveOptions(modes[0], url=connect or None, grpc_port=grpc_port or DEFAULT_GRPC_PORT)
            if live.mode == "serve_grpc":
                click.echo(f"streaming to viewers that connect to {live.target} "
                           f"(`rerun --connect {live.target}`) while the build runs", err=True)
        return fn(*args, live=live, **kwargs)

    for option in reversed((
            click.option("--spawn", is_flag=True,
                         help="Start a Rerun viewer (or use the one on --grpc-port) and stream the build to it."),
            click.option("--connect", is_flag=False, flag_value="", default=None, metavar="[URL]",
                         help="Stream the build to a running Rerun viewer or receiver at URL "
                              "[Rerun's default: rerun+http://127.0.0.1:9876/proxy]."),
            click.option("--serve-grpc", is_flag=True,
                         help="Serve the build's stream over gRPC on 127.0.0.1 for Rerun viewers to connect "
                              "to while it runs."),
            click.option("--grpc-port", type=int, default=None, metavar="P",
                         help="Port of --spawn's viewer or of --serve-grpc's server [9876]."))):
        command = option(command)
    return command
