"""The web page (`--formats web`) and the PMTiles archive (`--formats pmtiles`) as files:
what the page is handed, where it places the map, and the archive read back. The page in
a browser: test_web_browser.py."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from pmtiles.reader import MmapSource, Reader
from pmtiles.tile import TileType

from hdmap.errors import ConfigError, FormatError
from hdmap.export import DEFAULT_FORMATS, FORMATS, parse_formats, with_implied
from hdmap.export.web import TRAJECTORY_STEP_M, VECTOR_LAYERS, page_data, trajectory_features, write_web_page
from hdmap.geometry.geo import GeoReference
from tests.export.conftest import ORIGIN, read_page_data


def test_web_and_pmtiles_imply_the_tiles_and_are_not_default():
    assert parse_formats("web") == ("web", "tiles")
    assert parse_formats("pmtiles,png") == ("pmtiles", "png", "tiles")
    assert parse_formats("tiles,web") == ("tiles", "web")
    assert with_implied(("rrd",)) == ("rrd",)
    assert "web" in FORMATS and "pmtiles" in FORMATS
    assert "web" not in DEFAULT_FORMATS and "pmtiles" not in DEFAULT_FORMATS
    with pytest.raises(ConfigError, match="html"):
        parse_formats("html")


@pytest.mark.parametrize("name", ["geo", "local"])
def test_the_page_and_everything_it_loads_are_in_the_folder(web_maps, name):
    folder = web_maps[name]
    page = (folder / "map.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', page)
    local = [r for r in refs if not r.startswith("data:")]
    assert len(local) == 6                          # 2 stylesheets, 4 scripts
    for ref in local:
        assert (folder / ref).is_file(), ref
    # Nothing from the network: no absolute URL in the page or its own script (a CDN).
    for text in (page, (folder / "web" / "hdmap-map.js").read_text()):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text
    for licence in ("leaflet-1.9.4/LICENSE", "pmtiles-4.5.0/LICENSE", "pmtiles-4.5.0/LICENSE-fflate"):
        assert (folder / "web" / licence).stat().st_size > 500
    assert (folder / "web" / "leaflet-1.9.4" / "images" / "layers.png").is_file()  # leaflet.css's images
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["outputs"]["web"]["file"] == "map.html"
    assert summary["outputs"]["pmtiles"]["file"] == "map.pmtiles"


@pytest.mark.parametrize("name", ["geo", "local"])
def test_the_page_lists_exactly_the_tiles_that_exist(web_maps, name):
    folder = web_maps[name]
    data = read_page_data(folder)
    listed = {f"{z}/{x}/{y}" for z, cols in data["tiles"]["present"].items() for x, ys in cols.items() for y in ys}
    on_disk = {p.relative_to(folder / "tiles").with_suffix("").as_posix() for p in (folder / "tiles").rglob("*.png")}
    assert listed == on_disk and listed
    index = json.loads((folder / "tiles" / "index.json").read_text())
    assert data["tiles"]["zoom_min"] == index["zoom_min"] and data["tiles"]["zoom_max"] == index["zoom_max"]
    assert data["tiles"]["url"] == "tiles/{z}/{x}/{y}.png"


def test_a_georeferenced_page_is_in_web_mercator_with_the_vector_files_features(web_maps):
    folder = web_maps["geo"]
    data = read_page_data(folder)
    assert data["crs"] == "EPSG:3857"
    vectors = json.loads((folder / "vectors.geojson").read_text())["features"]
    page = data["features"]["features"]
    # The page draws what vectors.geojson holds: the map's elements and its lane centerlines.
    assert [f for f in page if f["properties"]["class"] != "trajectory"] == vectors
    classes = {f["properties"]["class"] for f in page}
    assert {"lane_white", "road_edge", "ped_crossing", "lane_centerline", "trajectory"} <= classes
    assert [layer["name"] for layer in data["layers"]] == [c for c in VECTOR_LAYERS if c in classes]
    # Every feature lies in the page's bounds (lon/lat near the origin).
    (south, west), (north, east) = data["bounds"]
    assert abs(south - ORIGIN[0]) < 0.01 and abs(west - ORIGIN[1]) < 0.01
    for f in page:
        coords = np.array(f["geometry"]["coordinates"], dtype=object)
        xy = np.concatenate([np.asarray(r, float) for r in coords]) if f["geometry"]["type"] == "Polygon" \
            else np.asarray(f["geometry"]["coordinates"], float)
        assert (xy[:, 0] >= west - 1e-4).all() and (xy[:, 0] <= east + 1e-4).all()
        assert (xy[:, 1] >= south - 1e-4).all() and (xy[:, 1] <= north + 1e-4).all()


def test_an_unreferenced_page_is_in_plane_city_metres(web_maps, sim_log):
    folder = web_maps["local"]
    data = read_page_data(folder)
    assert data["crs"] == "local"
    index = json.loads((folder / "tiles" / "index.json").read_text())
    ox, oy = index["origin_city_m"]
    (bottom, left), (top, right) = data["bounds"]
    assert (left, top) == pytest.approx((ox, oy))    # the tile grid starts at the map's corner
    assert right > left and top > bottom
    trajectory = [f for f in data["features"]["features"] if f["properties"]["class"] == "trajectory"]
    assert len(trajectory) == 1
    xy = np.asarray(trajectory[0]["geometry"]["coordinates"])
    from hdmap.data import open_sequence

    poses = open_sequence(sim_log, require_images=False).trajectory.translations_m[:, :2]
    assert np.abs(xy[0] - poses[0]).max() < 1e-3 and np.abs(xy[-1] - poses[-1]).max() < 1e-3
    lines = [f for f in data["features"]["features"] if f["properties"]["class"] == "lane_white"]
    assert lines
    for f in lines:
        line = np.asarray(f["geometry"]["coordinates"])
        assert (line[:, 0] >= left).all() and (line[:, 0] <= right).all()
        assert (line[:, 1] >= bottom).all() and (line[:, 1] <= top).all()


def test_the_trajectory_is_thinned_and_keeps_its_ends():
    xy = np.column_stack([np.arange(0, 10.001, 0.1), np.zeros(101), np.zeros(101)])
    (feature,) = trajectory_features({"log": xy}, None)
    line = np.asarray(feature["geometry"]["coordinates"])
    steps = np.linalg.norm(np.diff(line, axis=0), axis=1)
    assert line[0].tolist() == [0.0, 0.0] and line[-1].tolist() == [10.0, 0.0]
    assert len(line) == 21 and steps.min() >= TRAJECTORY_STEP_M - 1e-9
    assert feature["properties"] == {"class": "trajectory", "log_id": "log", "length_m": 10.0, "poses": 101}
    assert trajectory_features({"one pose": xy[:1]}, None) == []
    lonlat = trajectory_features({"log": xy}, GeoReference.from_origin(*ORIGIN))[0]["geometry"]["coordinates"]
    assert lonlat[0] == pytest.approx([ORIGIN[1], ORIGIN[0]], abs=1e-6)


def test_a_page_without_tiles_or_of_the_wrong_scheme_is_refused(web_maps, tmp_path):
    index = json.loads((web_maps["local"] / "tiles" / "index.json").read_text())
    with pytest.raises(FormatError, match="no tile"):
        write_web_page(tmp_path, index, (0.0, 0.0, 10.0, 10.0), None, None)
    with pytest.raises(FormatError, match="scheme 'local'"):
        page_data(index, {"18": {"0": [0]}}, (0.0, 0.0, 10.0, 10.0), GeoReference.from_origin(*ORIGIN), [], "t", None)


def test_script_end_tags_in_the_data_cannot_end_a_script(web_maps, tmp_path):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(web_maps["local"] / "tiles", folder / "tiles")
    index = json.loads((folder / "tiles" / "index.json").read_text())
    write_web_page(folder, index, (0.0, 0.0, 10.0, 10.0), None, None, title="</script><b>x</b>")
    assert "</script><b>" not in (folder / "map-data.js").read_text()
    assert read_page_data(folder)["title"] == "</script><b>x</b>"
    assert "<title>&lt;/script&gt;&lt;b&gt;x&lt;/b&gt;</title>" in (folder / "map.html").read_text()


@pytest.mark.parametrize("name", ["geo", "local"])
def test_the_pmtiles_archive_holds_every_tile_unchanged(web_maps, name):
    folder = web_maps[name]
    index = json.loads((folder / "tiles" / "index.json").read_text())
    with open(folder / "map.pmtiles", "rb") as f:
        reader = Reader(MmapSource(f))
        header, metadata = reader.header(), reader.metadata()
        assert header["tile_type"] == TileType.PNG
        assert (header["min_zoom"], header["max_zoom"]) == (index["zoom_min"], index["zoom_max"])
        assert metadata["hdmap"]["scheme"] == index["scheme"]
        tiles = sorted((folder / "tiles").rglob("*.png"))
        assert header["addressed_tiles_count"] == len(tiles)
        for path in tiles:
            z, x, y = (int(p) for p in path.relative_to(folder / "tiles").with_suffix("").parts)
            assert reader.get(z, x, y) == path.read_bytes()
        assert reader.get(index["zoom_max"], 10**5, 10**5) is None
    if name == "geo":
        (south, west), (north, east) = read_page_data(folder)["bounds"]
        assert header["min_lon_e7"] / 1e7 == pytest.approx(west, abs=1e-6)
        assert header["max_lat_e7"] / 1e7 == pytest.approx(north, abs=1e-6)


def test_extra_features_get_their_layers_known_classes_in_their_colours(web_maps, tmp_path):
    import shutil

    folder = tmp_path / "m"
    shutil.copytree(web_maps["local"] / "tiles", folder / "tiles")
    index = json.loads((folder / "tiles" / "index.json").read_text())
    line = {"type": "LineString", "coordinates": [[110.0, -120.0], [110.0, -100.0]]}
    extra = [{"type": "Feature", "geometry": line, "properties": {"class": "lane_centerline", "lanelet_id": 7}},
             {"type": "Feature", "geometry": line, "properties": {"class": "stop_line"}}]
    written = write_web_page(folder, index, (103.0, -157.0, 131.0, -93.0), None, None, extra_features=extra)
    data = read_page_data(folder)
    assert written["features"] == 2 and data["features"]["features"] == extra
    assert data["layers"] == [{"name": "lane_centerline", "color": "#78e6ff"},
                              {"name": "stop_line", "color": "#a0a0a0"}]
