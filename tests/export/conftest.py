"""Maps built once per test session for the web page, PMTiles and `hdmap serve` tests:
the small simulated log (tests/conftest.py's `sim_log`) fused from ground-truth BEVs of
the `hdmap` class set (lane lines, crossings), so a build takes seconds; one placed on
the Earth with an origin (XYZ web tiles), one left in plane city metres (local tiles)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hdmap.build import BuildOptions, build_sequence

ORIGIN = (40.44, -79.99)


@pytest.fixture(scope="session")
def web_maps(sim_log, tmp_path_factory) -> dict[str, Path]:
    """{"geo": folder, "local": folder}, each with map.html, tiles/ and map.pmtiles (and
    vectors.geojson for "geo")."""
    root = tmp_path_factory.mktemp("web-maps")
    folders = {}
    for name, origin, formats in (("geo", ORIGIN, ("web", "pmtiles", "vectors")), ("local", None, ("web", "pmtiles"))):
        options = BuildOptions(bev_source="groundtruth", classes="hdmap", every=2, formats=formats, origin=origin)
        build_sequence(sim_log, root / name, options, progress=False)
        folders[name] = root / name
    return folders


def read_page_data(folder: Path) -> dict:
    """The `window.HDMAP_DATA` object of `folder/map-data.js`."""
    text = (folder / "map-data.js").read_text()
    prefix = "window.HDMAP_DATA = "
    assert text.startswith(prefix) and text.rstrip().endswith(";")
    return json.loads(text[len(prefix):].rstrip().rstrip(";"))
