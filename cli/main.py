"""The `hdmap` command: a click group; each command group lives in its own module."""

from __future__ import annotations

import logging
import signal
import sys

import click

from hdmap.cli.build import build_group, demo_command, export_command, merge_command, view_command
from hdmap.cli.convert import convert_command
from hdmap.cli.evaluate import eval_command
from hdmap.cli.inspect import inspect_command
from hdmap.cli.model import model_group
from hdmap.cli.options import example
from hdmap.cli.serve import serve_command
from hdmap.cli.simulate import simulate_command
from hdmap.cli.train import train_command
from hdmap.errors import HdmapError


class HdmapGroup(click.Group):
    """Turns library errors (and file-system errors) into a one-line message and exit
    code 1 (traceback with --debug)."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except HdmapError as err:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            raise click.ClickException(str(err)) from err
        except OSError as err:
            # A file-system failure the library did not name (permissions, a vanished
            # file): still one line, naming the path; --debug shows where it came from.
            if ctx.obj and ctx.obj.get("debug"):
                raise
            where = f"{err.filename}: " if err.filename else ""
            raise click.ClickException(f"{where}{err.strerror or err}") from err


@click.group(cls=HdmapGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog=example("hdmap build sequence examples/sim-0042 --origin 40.44,-79.99"))
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.option("-v", "--verbose", is_flag=True, help="More log output.")
@click.version_option(package_name="hdmap")
@click.pass_context
def cli(ctx: click.Context, debug: bool, verbose: bool) -> None:
    """hdmap: panorama HD maps from one front camera."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")


cli.add_command(simulate_command)
cli.add_command(inspect_command)
cli.add_command(convert_command)
cli.add_command(train_command)
cli.add_command(eval_command)
cli.add_command(model_group)
cli.add_command(serve_command)
for command in (build_group, export_command, merge_command, view_command, demo_command):
    cli.add_command(command)


class Terminated(BaseException):
    """SIGTERM (sent by `timeout`, CI, systemd) as an exception, so that a run cleans up
    its staging folder and lock exactly as it does on Ctrl-C."""


def _on_sigterm(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise Terminated


def _terminated(err: BaseException | None) -> bool:
    """Whether `err` is `Terminated`, or came of it: raised inside an extension's callback
    (Ray's, while it waits for a task), the signal can surface as a SystemError caused by it."""
    seen = set()
    while err is not None and id(err) not in seen:
        if isinstance(err, Terminated):
            return True
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return False


def main() -> None:
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        cli(obj={})
    except BaseException as err:
        if not _terminated(err):
            raise
        click.echo("hdmap: terminated (SIGTERM); nothing half-written was left behind", err=True)
        sys.exit(128 + signal.SIGTERM)
