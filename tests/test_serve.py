"""`hdmap serve`: read-only, confined to its folder, byte ranges, content types, Ctrl-C."""

from __future__ import annotations

import http.client
import os
import signal
import subprocess
import sys
import threading

import pytest

from hdmap.errors import MissingFileError, OutputError
from hdmap.serve import byte_range, content_type, make_server, resolve_request


@pytest.fixture
def site(tmp_path):
    """A served folder with a file, a subfolder, a hidden file, links in and out, and a
    secret beside it (outside)."""
    root = tmp_path / "site"
    (root / "tiles" / "18").mkdir(parents=True)
    (root / "data.bin").write_bytes(bytes(range(256)) * 40)        # 10240 bytes
    (root / "map.html").write_text("<!DOCTYPE html><title>t</title>")
    (root / "tiles" / "18" / "0.png").write_bytes(b"\x89PNG....")
    (root / ".hidden").write_text("staging")
    (tmp_path / "secret.txt").write_text("not yours")
    (root / "out-link").symlink_to(tmp_path / "secret.txt")
    (root / "out-dir").symlink_to(tmp_path)
    (root / "in-link").symlink_to(root / "map.html")
    return root


@pytest.fixture
def server(site):
    srv = make_server(site, "127.0.0.1", 0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def request(server, path, method="GET", headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", server.server_address[1], timeout=10)
    try:
        conn.request(method, path, headers=headers or {})  # the path is sent as written
        response = conn.getresponse()
        return response.status, dict(response.getheaders()), response.read()
    finally:
        conn.close()


def test_resolve_request_keeps_to_the_folder(site):
    root = site.resolve()
    assert resolve_request(root, "/map.html") == root / "map.html"
    assert resolve_request(root, "/map.html?source=pmtiles#x") == root / "map.html"
    assert resolve_request(root, "/") == root
    assert resolve_request(root, "/in-link") == root / "map.html"
    for bad in ("/../secret.txt", "/tiles/../../secret.txt", "/%2e%2e/secret.txt", "/tiles/%2E%2E/%2e%2e/x",
                "/.hidden", "/out-link", "/out-dir/secret.txt", "/map.html%00.png", "/..%5csecret.txt"):
        assert resolve_request(root, bad) is None, bad


def test_byte_ranges():
    assert byte_range(None, 100) is None
    assert byte_range("bytes=0-9", 100) == (0, 9)
    assert byte_range("bytes=90-200", 100) == (90, 99)      # clipped to the end
    assert byte_range("bytes=95-", 100) == (95, 99)
    assert byte_range("bytes=-10", 100) == (90, 99)         # the last 10
    assert byte_range("bytes=-500", 100) == (0, 99)
    assert byte_range("bytes=100-", 100) is False
    assert byte_range("bytes=9-3", 100) is False
    assert byte_range("bytes=-0", 100) is False
    assert byte_range("bytes=0-1,5-6", 100) is None          # several ranges: the whole file
    assert byte_range("items=0-1", 100) is None


def test_content_types(tmp_path):
    assert content_type(tmp_path / "map.html").startswith("text/html")
    assert content_type(tmp_path / "map-data.js").startswith("text/javascript")
    assert content_type(tmp_path / "a.png") == "image/png"
    assert content_type(tmp_path / "map.pmtiles") == "application/vnd.pmtiles"
    assert content_type(tmp_path / "vectors.geojson") == "application/geo+json"
    assert content_type(tmp_path / "LICENSE").startswith("text/plain")


def test_files_ranges_and_heads(server, site):
    status, headers, body = request(server, "/map.html")
    assert status == 200 and headers["Content-Type"].startswith("text/html") and body.startswith(b"<!DOCTYPE")
    assert headers["Accept-Ranges"] == "bytes"
    data = (site / "data.bin").read_bytes()
    status, headers, body = request(server, "/data.bin", headers={"Range": "bytes=1000-1999"})
    assert status == 206 and body == data[1000:2000]
    assert headers["Content-Range"] == f"bytes 1000-1999/{len(data)}" and headers["Content-Length"] == "1000"
    status, headers, body = request(server, "/data.bin", headers={"Range": "bytes=-7"})
    assert status == 206 and body == data[-7:]
    status, headers, body = request(server, "/data.bin", headers={"Range": "bytes=20000-"})
    assert status == 416 and headers["Content-Range"] == f"bytes */{len(data)}" and body == b""
    status, headers, body = request(server, "/data.bin", method="HEAD")
    assert status == 200 and headers["Content-Length"] == str(len(data)) and body == b""
    status, _, body = request(server, "/data.bin")
    assert status == 200 and body == data
    assert request(server, "/tiles/18/0.png")[1]["Content-Type"] == "image/png"
    assert request(server, "/nothing.png")[0] == 404


def test_refuses_traversal_links_out_and_writes(server, site):
    for path in ("/../secret.txt", "/tiles/../../secret.txt", "/%2e%2e/secret.txt", "/out-link",
                 "/out-dir/secret.txt", "/.hidden"):
        status, _, body = request(server, path)
        assert status == 403 and b"not yours" not in body, path
    assert request(server, "/in-link")[0] == 200
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        status, headers, _ = request(server, "/map.html", method=method)
        assert status == 405 and headers["Allow"] == "GET, HEAD"
    assert (site / "map.html").read_text() == "<!DOCTYPE html><title>t</title>"


def test_folders_are_listed_without_hidden_names(server):
    status, headers, _ = request(server, "/tiles")
    assert status == 301 and headers["Location"] == "/tiles/"
    status, _, body = request(server, "/")
    assert status == 200 and b"map.html" in body and b"tiles/" in body and b".hidden" not in body


def test_bad_folder_and_busy_port(tmp_path, server):
    with pytest.raises(MissingFileError, match="no such folder"):
        make_server(tmp_path / "missing", "127.0.0.1", 0)
    with pytest.raises(OutputError, match="another --port"):
        make_server(tmp_path, "127.0.0.1", server.server_address[1])


def test_cli_serves_until_ctrl_c(site):
    # SIGINT as a terminal's Ctrl-C sends it; the child gets the default handler even where
    # this process was started with SIGINT ignored (a background job).
    proc = subprocess.Popen([sys.executable, "-c", "from hdmap.cli.main import main; main()", "serve", str(site),
                             "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving ") and "map.html" in line, line + proc.stderr.read()
        url = line.split(" at ", 1)[1].split()[0]
        host_port = url.removeprefix("http://").split("/")[0]
        conn = http.client.HTTPConnection(host_port, timeout=10)
        conn.request("GET", "/map.html")
        assert conn.getresponse().status == 200
        conn.close()
        os.kill(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in out and "Traceback" not in err


def test_a_client_that_hangs_up_mid_file_is_no_error(server, site, capsys):
    import socket
    import time

    (site / "big.bin").write_bytes(bytes(20 * 2**20))
    with socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=10) as s:
        s.sendall(b"GET /big.bin HTTP/1.1\r\nHost: x\r\n\r\n")
        assert s.recv(64).startswith(b"HTTP/1.1 200")
    time.sleep(0.5)
    assert request(server, "/map.html")[0] == 200
    assert "Traceback" not in capsys.readouterr().err
