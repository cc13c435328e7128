"""The web page in a real browser: Debian's headless Chromium driven by Playwright (no
browser download: `executable_path`). From file://, with every request that is not a
file refused; pixels at known map positions; a layer toggle; the PMTiles source over
`hdmap serve`. Skipped, saying why, where Playwright or Chromium is missing."""

from __future__ import annotations

import json
import os
import shutil
import threading

import cv2
import numpy as np
import pytest

from hdmap.export.png import BACKGROUND
from hdmap.export.web import VECTOR_LAYERS
from hdmap.serve import make_server
from tests.export.conftest import read_page_data

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def _chromium() -> str | None:
    found = os.environ.get("HDMAP_CHROMIUM") or next(filter(None, map(shutil.which, BROWSERS)), None)
    return found if found and os.access(found, os.X_OK) else None


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright is not installed (pip install -e '.[test]')")
    executable = _chromium()
    if executable is None:
        pytest.skip(f"no Chromium found ({', '.join(BROWSERS)} on PATH, or HDMAP_CHROMIUM): "
                    "apt-get install chromium")
    with sync_playwright() as p:
        # --no-sandbox: CI runs as root, where Chromium's sandbox refuses to start.
        b = p.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        yield b
        b.close()


class Page:
    """A browser page that records console errors and every request, refusing those whose
    URL does not start with one of `allowed`."""

    def __init__(self, browser, allowed: tuple[str, ...]):
        self.context = browser.new_context(viewport={"width": 900, "height": 700}, device_scale_factor=1)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.refused: list[str] = []
        self.requests: list[tuple[str, dict]] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))

        def route(r):
            self.requests.append((r.request.url, r.request.headers))
            if r.request.url.startswith(allowed):
                r.continue_()
            else:
                self.refused.append(r.request.url)
                r.abort()

        self.page.route("**/*", route)

    def open(self, url: str) -> str:
        self.page.goto(url)
        self.page.wait_for_function("document.body.dataset.hdmapStatus !== 'loading'", timeout=20_000)
        return self.page.evaluate("document.body.dataset.hdmapStatus + ' ' + (document.body.dataset.hdmapMessage||'')")

    def settle(self) -> None:
        """Wait until the tiles in view are loaded and drawn."""
        self.page.wait_for_function("!window.hdmap.tiles.isLoading()", timeout=20_000)
        self.page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")

    def pixel(self, point: dict) -> np.ndarray:
        shot = cv2.imdecode(np.frombuffer(self.page.screenshot(), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        return shot[int(round(point["y"])), int(round(point["x"]))].astype(int)

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def page(browser):
    p = Page(browser, ("file://",))
    yield p
    p.close()


@pytest.mark.parametrize("name", ["geo", "local"])
def test_the_page_gets_ready_from_file_with_no_network(web_maps, page, name):
    status = page.open((web_maps[name] / "map.html").as_uri())
    assert status.strip() == "ready", status
    assert page.errors == [] and page.refused == []
    urls = [u for u, _ in page.requests]
    assert any("/tiles/" in u for u in urls) and any(u.endswith("map-data.js") for u in urls)
    assert page.page.evaluate("document.body.dataset.hdmapSource") == "tiles"
    # The legend has a toggle for the tiles and for each vector layer, and a scale bar.
    toggles = page.page.eval_on_selector_all("input[data-layer]", "els => els.map(e => e.dataset.layer)")
    assert toggles == ["tiles"] + [layer["name"] for layer in read_page_data(web_maps[name])["layers"]]
    assert page.page.locator(".leaflet-control-scale-line").inner_text().endswith("m")


def _raster_cell(folder, colour) -> tuple[int, int, int, int, int]:
    """(z, x, y, col, row) of a pixel of a finest-zoom tile whose 9 x 9 neighbourhood all
    has `colour` (RGB): a place the map shows in that class's colour."""
    index = json.loads((folder / "tiles" / "index.json").read_text())
    z = index["zoom_max"]
    for path in sorted((folder / "tiles" / str(z)).rglob("*.png")):
        rgb = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, [2, 1, 0]]
        same = (rgb == colour).all(axis=2).astype(np.uint8)
        inner = cv2.erode(same, np.ones((9, 9), np.uint8))
        rows, cols = np.nonzero(inner)
        if len(rows):
            k = len(rows) // 2
            return z, int(path.parent.name), int(path.stem), int(cols[k]), int(rows[k])
    raise AssertionError(f"no tile of {folder} shows {colour}")


@pytest.mark.parametrize("name", ["geo", "local"])
def test_map_positions_show_their_class_colours_and_a_toggle_hides_a_layer(web_maps, page, name):
    folder = web_maps[name]
    data = read_page_data(folder)
    assert page.open((folder / "map.html").as_uri()).strip() == "ready"
    layers = [layer["name"] for layer in data["layers"]]

    # A raster cell of the drivable class, vector layers off: the tile's drivable colour.
    drivable = tuple(json.loads((folder / "tiles" / "index.json").read_text())["colors"]["drivable"])
    z, x, y, col, row = _raster_cell(folder, drivable)
    for layer in layers:
        page.page.uncheck(f"input[data-layer={layer}]")
    point = page.page.evaluate(f"""() => {{
        const m = window.hdmap.map;
        const ll = m.unproject(L.point({x * 256 + col + 0.5}, {y * 256 + row + 0.5}), {z});
        m.setView(ll, {z}, {{animate: false}});
        return m.latLngToContainerPoint(ll);
    }}""")
    page.settle()
    assert np.abs(page.pixel(point) - drivable).max() <= 2

    # A road edge vertex, tiles off and only its layer on: the road-edge colour; unticking
    # its toggle leaves the page background there.
    page.page.uncheck("input[data-layer=tiles]")
    page.page.check("input[data-layer=road_edge]")
    edge = next(f for f in data["features"]["features"] if f["properties"]["class"] == "road_edge")
    coords = np.asarray(edge["geometry"]["coordinates"])
    k = len(coords) // 2
    lng, lat = (coords[k - 1] + coords[k]) / 2          # the middle of a segment, not an end
    point = page.page.evaluate(f"""() => {{
        const m = window.hdmap.map;
        m.setView([{lat}, {lng}], {data["tiles"]["zoom_max"]}, {{animate: false}});
        return m.latLngToContainerPoint([{lat}, {lng}]);
    }}""")
    page.settle()
    assert np.abs(page.pixel(point) - VECTOR_LAYERS["road_edge"]).max() <= 2
    page.page.uncheck("input[data-layer=road_edge]")
    page.settle()
    assert np.abs(page.pixel(point) - BACKGROUND).max() <= 2

    # The properties of a clicked feature.
    page.page.check("input[data-layer=road_edge]")
    page.settle()
    page.page.mouse.click(point["x"], point["y"])
    popup = page.page.locator(".leaflet-popup-content")
    popup.wait_for(timeout=5_000)
    assert "road_edge" in popup.inner_text() and "length_m" in popup.inner_text()
    assert page.errors == [] and page.refused == []


@pytest.mark.parametrize("name", ["geo", "local"])
def test_the_pmtiles_page_over_hdmap_serve(web_maps, browser, name):
    server = make_server(web_maps[name], "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    p = Page(browser, (server.url,))
    try:
        status = p.open(server.url + "map.html?source=pmtiles")
        assert status.strip() == "ready", status
        assert p.page.evaluate("document.body.dataset.hdmapSource") == "pmtiles"
        urls = [(u, h) for u, h in p.requests]
        ranges = [h.get("range") for u, h in urls if u.endswith("/map.pmtiles")]
        assert ranges and all(r and r.startswith("bytes=") for r in ranges)
        assert not any("/tiles/" in u for u, _ in urls)           # every tile came out of the archive
        assert p.errors == [] and p.refused == []
    finally:
        p.close()
        server.shutdown()
        server.server_close()


def test_pmtiles_from_file_falls_back_to_the_tile_folder(web_maps, page):
    assert page.open((web_maps["local"] / "map.html").as_uri() + "?source=pmtiles").strip() == "ready"
    assert page.page.evaluate("document.body.dataset.hdmapSource") == "tiles"
    assert "served over HTTP" in page.page.locator(".hdmap-note").inner_text()
    assert page.errors == [] and page.refused == []


def test_a_missing_tile_sets_the_error_status(web_maps, page, tmp_path):
    folder = tmp_path / "broken"
    shutil.copytree(web_maps["local"], folder)
    for tile in (folder / "tiles").rglob("*.png"):
        tile.unlink()
    status = page.open((folder / "map.html").as_uri())
    assert status.startswith("error tile "), status
