"""HD-map vectors in GeoJSON, map.png and the tiles, read back; today's outputs unchanged."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from hdmap.export.files import export_raster
from hdmap.export.png import VECTOR_COLORS, colorize, write_map_png
from hdmap.export.raster import MapRaster
from hdmap.export.vector import write_vectors_geojson
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.elements import Crossing, LaneLine, MapVectors, RoadEdge

GEOREF = GeoReference.for_city("PIT")
R = 0.15625


def raster(classes=("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")) -> MapRaster:
    probs = np.zeros((len(classes), 160, 320), np.float32)
    probs[0, 40:120, :] = 1.0
    if "lane_white" in classes:
        probs[2, 79:81, 20:300] = 1.0
        probs[4, 45:60, 100:120] = 1.0
    return MapRaster(probs, np.ones((160, 320), np.int32), classes, R, 0.0, 25.0)


def test_geojson_vectors_read_back_with_their_attributes(tmp_path):
    v = MapVectors([LaneLine(np.array([[0.0, 0.0], [20.0, 0.0]]), "yellow", "double_solid", 0.8)],
                   [Crossing(np.array([[0.0, 2.0], [3.0, 2.0], [3.0, 10.0], [0.0, 10.0]]), 0.7)],
                   [RoadEdge(np.array([[0.0, -3.0], [20.0, -3.0]]), 0.9)])
    path = tmp_path / "vectors.geojson"
    assert write_vectors_geojson(v, path, GEOREF) == 3
    data = json.loads(path.read_text())
    assert data["type"] == "FeatureCollection"
    kinds = [(f["geometry"]["type"], f["properties"]["class"]) for f in data["features"]]
    assert kinds == [("LineString", "lane_yellow"), ("Polygon", "ped_crossing"), ("LineString", "road_edge")]
    lane = data["features"][0]
    assert lane["properties"] | {} == {"class": "lane_yellow", "color": "yellow", "style": "double_solid",
                                       "score": 0.8, "length_m": 20.0}
    back = GEOREF.wgs84_to_city(np.array(lane["geometry"]["coordinates"]))
    assert np.abs(back - [[0.0, 0.0], [20.0, 0.0]]).max() < 0.01
    ring = np.array(data["features"][1]["geometry"]["coordinates"][0])
    area2 = np.sum(ring[:-1, 0] * ring[1:, 1] - ring[1:, 0] * ring[:-1, 1])
    assert area2 > 0                                   # RFC 7946: counter-clockwise exterior


def test_map_png_shows_the_lines_in_their_colours(tmp_path):
    r = raster()
    v = MapVectors([LaneLine(np.array([[5.0, 12.5], [45.0, 12.5]]), "yellow", "solid")])
    write_map_png(r, tmp_path / "map.png", vectors=v)
    image = cv2.imread(str(tmp_path / "map.png"))[:, :, ::-1]
    row = image[80, 40:280]                            # y = 12.5 m is between rows 79 and 80
    assert (row == VECTOR_COLORS["yellow"]).all(axis=1).mean() > 0.9


def test_exports_write_vectors_osm_and_draw_on_the_tiles(tmp_path):
    written = export_raster(raster(), tmp_path, ("png", "tiles", "vectors", "osm"), GEOREF)
    assert written["vectors"]["file"] == "vectors.geojson" and written["osm"]["file"] == "map.osm"
    classes = {f["properties"]["class"] for f in json.loads((tmp_path / "vectors.geojson").read_text())["features"]}
    # A map with lane lines has a lane graph: its centerlines too (hdmap.vectorize.lanegraph).
    assert classes == {"lane_white", "ped_crossing", "road_edge", "lane_centerline"}
    tiles = sorted((tmp_path / "tiles").rglob("*.png"))
    white = sum(int((cv2.imread(str(t), cv2.IMREAD_UNCHANGED)[:, :, :3] == (255, 255, 255)).all(axis=2).sum())
                for t in tiles)
    assert white > 0


def test_maps_without_lane_layers_keep_their_pictures(tmp_path):
    r = raster(("drivable", "vehicle"))
    written = export_raster(r, tmp_path, ("png",), None)
    assert written == {"png": "map.png"}
    write_map_png(r, tmp_path / "plain.png")
    assert np.array_equal(cv2.imread(str(tmp_path / "map.png")), cv2.imread(str(tmp_path / "plain.png")))
    assert not (colorize(r)[:, :, :3] == VECTOR_COLORS["road_edge"]).all(axis=2).any()


@pytest.mark.parametrize("fmt", ["vectors", "osm"])
def test_vector_formats_without_a_georeference_are_skipped(tmp_path, fmt):
    written = export_raster(raster(), tmp_path, (fmt,), None)
    assert "skipped" in written[fmt]
    assert not any(tmp_path.iterdir())


def test_each_layer_of_an_hdmap_map_has_its_own_colour_under_the_vectors():
    from hdmap.data.groundtruth import class_set
    from hdmap.mapping.paint import IMAGE_PAINT
    from hdmap.visualize import CLASS_COLORS

    layers = [c.name for name in ("hdmap", "hdmap_dash") for c in class_set(name)] + [IMAGE_PAINT]
    colours = {name: CLASS_COLORS[name] for name in dict.fromkeys(layers)}    # none falls back to grey
    assert len(set(colours.values())) == len(colours)                         # the legend tells them apart
    assert not set(colours.values()) & set(VECTOR_COLORS.values())            # the vectors stand out on them
    rgba = colorize(raster())
    assert tuple(rgba[80, 100, :3]) == CLASS_COLORS["lane_white"]             # a known cell of the white paint
    assert tuple(rgba[50, 110, :3]) == CLASS_COLORS["ped_crossing"]
