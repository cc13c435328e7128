"""`hdmap serve DIR`: an output folder over HTTP, for the web page's PMTiles source and for
showing a map to a colleague on the same machine or network.

Read-only and confined: GET and HEAD only (other methods: 405); a path with a `..` segment,
or one that resolves (symbolic links followed) outside DIR, is refused with 403; hidden
names (`.` first, such as a staging folder) are not served. Single byte ranges are
answered with 206 and Content-Range (PMTiles readers fetch a file piece by piece), an
unsatisfiable one with 416. Bound to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import email.utils
import html
import logging
import mimetypes
import os
import re
import socket
import urllib.parse
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from hdmap.errors import ConfigError, MissingFileError, OutputError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
CHUNK = 64 * 1024

# Types of what a build writes (Python's table lacks some, and guesses .js by platform).
CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
    ".json": "application/json", ".geojson": "application/geo+json", ".png": "image/png",
    ".pmtiles": "application/vnd.pmtiles", ".tif": "image/tiff", ".osm": "application/xml",
    ".rrd": "application/octet-stream", ".md": "text/markdown; charset=utf-8", ".txt": "text/plain; charset=utf-8",
}
_RANGE = re.compile(r"bytes=(\d*)-(\d*)")


def content_type(path: Path) -> str:
    """The Content-Type of a served file, by its suffix."""
    suffix = path.suffix.lower()
    if suffix in CONTENT_TYPES:
        return CONTENT_TYPES[suffix]
    if path.name == "LICENSE" or path.name.startswith("LICENSE-"):
        return CONTENT_TYPES[".txt"]
    return mimetypes.guess_type(path.name)[0] or "application/octet-stream"


def resolve_request(root: Path, url_path: str) -> Path | None:
    """The file or folder under `root` (resolved) that `url_path` names, or None where the
    request reaches outside it: a `..` segment (also percent-encoded), a NUL byte, a hidden
    name, or a symbolic link that leads out of `root`."""
    path = urllib.parse.unquote(url_path.split("?", 1)[0].split("#", 1)[0], errors="strict")
    if "\x00" in path or "\\" in path:
        return None
    parts = [p for p in path.split("/") if p]
    if any(p == ".." or p.startswith(".") for p in parts):
        return None
    try:
        target = root.joinpath(*parts).resolve()
    except (OSError, RuntimeError):  # a link loop
        return None
    return target if target == root or target.is_relative_to(root) else None


def byte_range(header: str | None, size: int) -> tuple[int, int] | None | bool:
    """The inclusive (first, last) byte of a `Range` header for a file of `size` bytes;
    None where the whole file is to be sent (no header, several ranges, another unit);
    False where the range cannot be satisfied."""
    if not header:
        return None
    match = _RANGE.fullmatch(header.strip())
    if match is None:
        return None
    first, last = match.groups()
    if not first and not last:
        return None
    if not first:  # the last N bytes
        n = int(last)
        return (max(size - n, 0), size - 1) if n > 0 and size > 0 else False
    start = int(first)
    end = min(int(last), size - 1) if last else size - 1
    if start >= size or end < start:
        return False
    return start, end


class ReadOnlyHandler(BaseHTTPRequestHandler):
    """Serves the files of `self.server.root` (see the module's docstring)."""

    server_version = "hdmap-serve"
    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._respond(send_body=True)

    def do_HEAD(self) -> None:  # noqa: N802
        self._respond(send_body=False)

    def _refuse_method(self) -> None:
        self.send_response(HTTPStatus.METHOD_NOT_ALLOWED)
        self.send_header("Allow", "GET, HEAD")
        self.send_header("Content-Length", "0")
        self.end_headers()

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse_method  # noqa: N815

    def log_message(self, format: str, *args) -> None:  # noqa: A002 (http.server's signature)
        log.info("%s %s", self.address_string(), format % args)

    def _error(self, status: HTTPStatus, message: str) -> None:
        body = f"{status.value} {status.phrase}: {message}\n".encode()
        self.send_response(status)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _respond(self, send_body: bool) -> None:
        root: Path = self.server.root  # type: ignore[attr-defined]
        try:
            target = resolve_request(root, self.path)
        except UnicodeDecodeError:
            target = None
        if target is None:
            self._error(HTTPStatus.FORBIDDEN, "outside the served folder")
            return
        if target.is_dir():
            if not urllib.parse.urlsplit(self.path).path.endswith("/"):
                self.send_response(HTTPStatus.MOVED_PERMANENTLY)
                self.send_header("Location", urllib.parse.urlsplit(self.path).path + "/")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self._listing(target, send_body)
            return
        if not target.is_file():
            self._error(HTTPStatus.NOT_FOUND, "no such file")
            return
        try:
            f = open(target, "rb")  # noqa: SIM115 (closed below, after the copy)
        except OSError:
            self._error(HTTPStatus.FORBIDDEN, "not readable")
            return
        with f:
            size = os.fstat(f.fileno()).st_size
            wanted = byte_range(self.headers.get("Range"), size)
            if wanted is False:
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            first, last = wanted if wanted else (0, size - 1)
            self.send_response(HTTPStatus.PARTIAL_CONTENT if wanted else HTTPStatus.OK)
            self.send_header("Content-Type", content_type(target))
            self.send_header("Content-Length", str(last - first + 1))
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Last-Modified", email.utils.formatdate(os.fstat(f.fileno()).st_mtime, usegmt=True))
            self.send_header("Cache-Control", "no-cache")
            if wanted:
                self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
            self.end_headers()
            if send_body and last >= first:
                f.seek(first)
                remaining = last - first + 1
                try:
                    while remaining > 0:
                        chunk = f.read(min(CHUNK, remaining))
                        if not chunk:
                            break
                        self.wfile.write(chunk)
                        remaining -= len(chunk)
                except (BrokenPipeError, ConnectionResetError):
                    # The browser dropped the request (a tile panned out of view): not an error.
                    self.close_connection = True

    def _listing(self, folder: Path, send_body: bool) -> None:
        index = folder / "index.html"
        if index.is_file():
            self.send_response(HTTPStatus.FOUND)
            self.send_header("Location", "index.html")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        names = sorted(n for n in os.listdir(folder) if not n.startswith("."))
        rel = "/" + folder.relative_to(self.server.root).as_posix()  # type: ignore[attr-defined]
        rel = "/" if rel == "/." else rel + "/"
        items = "".join(f'<li><a href="{urllib.parse.quote(n)}{"/" if (folder / n).is_dir() else ""}">'
                        f'{html.escape(n)}{"/" if (folder / n).is_dir() else ""}</a></li>' for n in names)
        body = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(rel)}</title></head>"
                f"<body><h1>{html.escape(rel)}</h1><ul>{items}</ul></body></html>").encode()
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", CONTENT_TYPES[".html"])
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if send_body:
            self.wfile.write(body)


class FolderServer(ThreadingHTTPServer):
    """A threading HTTP server of one folder; its request threads do not hold up the exit."""

    daemon_threads = True

    def __init__(self, root: Path, host: str, port: int):
        self.root = Path(root).resolve()
        self.address_family = socket.AF_INET6 if ":" in host else socket.AF_INET
        super().__init__((host, port), ReadOnlyHandler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in str(host) else host
        return f"http://{host}:{port}/"


def make_server(root: Path, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> FolderServer:
    """A server of folder `root` on `host`:`port` (port 0: any free one), not yet serving.

    Raises:
        MissingFileError: `root` is not a folder.
        ConfigError: the port is not in 0..65535.
        OutputError: the address cannot be bound (in use, or not this machine's).
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(f"{root}: no such folder to serve")
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port {port}: expected 0..65535")
    try:
        return FolderServer(root, host, port)
    except OSError as err:
        raise OutputError(f"cannot serve on {host}:{port}: {err.strerror or err}"
                          f"{'; pass another --port' if port else ''}") from err


def serve(root: Path, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
          started: Callable[[FolderServer], None] | None = None) -> None:
    """Serve `root` until interrupted (Ctrl-C raises KeyboardInterrupt out of here, after
    the socket is closed); `started(server)` is called once it listens."""
    with make_server(root, host, port) as server:
        if started is not None:
            started(server)
        server.serve_forever()


__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "FolderServer", "byte_range", "content_type", "make_server",
           "resolve_request", "serve"]
