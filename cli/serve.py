"""`hdmap serve DIR`: an output folder over HTTP (hdmap.serve), until Ctrl-C."""

from __future__ import annotations

import logging

import click

from hdmap.cli.options import example


@click.command("serve", epilog=example("hdmap serve hdmap-out/sim-0042",
                                       "hdmap serve hdmap-out/sim-0042 --port 8080 --host 0.0.0.0"))
@click.argument("folder", type=click.Path(path_type=str))
@click.option("--port", type=int, default=8000, show_default=True, help="TCP port (0: any free one).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on; 0.0.0.0 lets other machines in.")
def serve_command(folder: str, port: int, host: str) -> None:
    """Serve FOLDER (an output folder of build, export, merge or city) read-only over HTTP:
    the web page (map.html), its tiles, and map.pmtiles with range requests
    (map.html?source=pmtiles reads the tiles from it). Nothing outside FOLDER is served.
    Ctrl-C stops it."""
    from hdmap.serve import serve

    def started(server) -> None:
        page = "map.html" if (server.root / "map.html").is_file() else ""
        click.echo(f"serving {server.root} at {server.url}{page} (read-only; Ctrl-C stops)")
        if host not in ("127.0.0.1", "localhost", "::1"):
            click.echo(f"note: --host {host} lets other machines read this folder", err=True)

    if logging.getLogger().isEnabledFor(logging.INFO):
        logging.getLogger("hdmap.serve").setLevel(logging.INFO)
    try:
        serve(folder, host, port, started)
    except KeyboardInterrupt:
        click.echo("stopped")
