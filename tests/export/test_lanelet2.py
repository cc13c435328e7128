"""Lanelet2 map.osm: written with lanelet2, loaded back with `lanelet2.io.load`."""

from __future__ import annotations

import numpy as np
import pytest

lanelet2 = pytest.importorskip("lanelet2")

from hdmap.export.lanelet2 import projector, write_lanelet2  # noqa: E402
from hdmap.geometry.geo import GeoReference  # noqa: E402
from hdmap.vectorize.elements import Crossing, LaneLine, MapVectors, RoadEdge  # noqa: E402

GEOREF = GeoReference.for_city("PIT")


def vectors() -> MapVectors:
    x = np.linspace(100.0, 130.0, 4)
    return MapVectors(
        [LaneLine(np.column_stack([x, np.full(4, 50.0)]), "white", "dashed", 0.9),
         LaneLine(np.column_stack([x, np.full(4, 53.5)]), "yellow", "double_solid", 0.8),
         LaneLine(np.column_stack([x, np.full(4, 57.0)]), "yellow", "dashed_solid", 0.8)],
        [Crossing(np.array([[131.0, 45.0], [134.0, 45.0], [134.0, 60.0], [131.0, 60.0]]))],
        [RoadEdge(np.column_stack([x, np.full(4, 45.0)]))])


def test_map_osm_loads_back_with_its_tags_and_positions(tmp_path):
    path = tmp_path / "map.osm"
    counts = write_lanelet2(vectors(), path, GEOREF)
    assert counts == {"line_strings": 4, "lanelets": 0, "crosswalks": 1}
    loaded = lanelet2.io.load(str(path), projector(GEOREF))
    tags = sorted((ls.attributes["type"], ls.attributes["subtype"] if "subtype" in ls.attributes else "",
                   ls.attributes["color"] if "color" in ls.attributes else "")
                  for ls in loaded.lineStringLayer if ls.attributes["type"] != "virtual")
    assert tags == [("line_thin", "dashed", "white"), ("line_thin", "dashed_solid", "yellow"),
                    ("line_thin", "solid_solid", "yellow"), ("road_border", "", "")]
    # Positions come back in the city frame (the projector's local frame) to the millimetre.
    dashed = next(ls for ls in loaded.lineStringLayer if ls.attributes["type"] == "line_thin"
                  and ls.attributes["subtype"] == "dashed")
    xy = np.array([[p.x, p.y] for p in dashed])
    assert np.abs(xy - vectors().lane_lines[0].points_m).max() < 1e-3
    (crosswalk,) = list(loaded.laneletLayer)
    assert crosswalk.attributes["subtype"] == "crosswalk"
    left = np.array([[p.x, p.y] for p in crosswalk.leftBound])
    right = np.array([[p.x, p.y] for p in crosswalk.rightBound])
    assert {round(float(np.linalg.norm(left[1] - left[0]))), round(float(np.linalg.norm(right[1] - right[0])))} == {15}
    assert np.dot(left[1] - left[0], right[1] - right[0]) > 0


def test_the_file_holds_wgs84_coordinates_of_the_city_origin(tmp_path):
    import xml.etree.ElementTree as ET

    path = tmp_path / "map.osm"
    write_lanelet2(MapVectors([], [], [RoadEdge(np.array([[0.0, 0.0], [10.0, 0.0]]))]), path, GEOREF)
    nodes = ET.parse(path).getroot().findall("node")
    lat_lon = sorted((float(n.get("lat")), float(n.get("lon"))) for n in nodes)
    expected = sorted(map(tuple, GEOREF.city_to_wgs84(np.array([[0.0, 0.0], [10.0, 0.0]]))[:, ::-1]))
    assert np.allclose(lat_lon, expected, atol=1e-7)
