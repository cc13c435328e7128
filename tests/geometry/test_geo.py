"""GeoReference: Argoverse city frames -> UTM and WGS84."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdmap.errors import ConfigError
from hdmap.geometry.geo import ARGOVERSE_CITY_ORIGINS, GeoReference, utm_zone_for_longitude

CITIES = sorted(ARGOVERSE_CITY_ORIGINS)
EXPECTED_EPSG = {"ATX": 32614, "DTW": 32617, "MIA": 32617, "PAO": 32610, "PIT": 32617, "WDC": 32618}


def test_pit_origin_projects_to_known_utm():
    geo = GeoReference.for_city("PIT")
    np.testing.assert_allclose(geo.utm_origin_m, [583710.0, 4477260.0], atol=0.5)
    assert geo.epsg == 32617


def test_city_table_matches_design():
    assert CITIES == ["ATX", "DTW", "MIA", "PAO", "PIT", "WDC"]
    assert ARGOVERSE_CITY_ORIGINS["PIT"] == (17, 40.44177902989321, -80.01294377242584)


@pytest.mark.parametrize("city", CITIES)
def test_city_origin_maps_back_to_its_lat_lon(city):
    zone, lat, lon = ARGOVERSE_CITY_ORIGINS[city]
    geo = GeoReference.for_city(city)
    assert geo.epsg == EXPECTED_EPSG[city] == 32600 + zone
    lon_lat = geo.city_to_wgs84(np.zeros((1, 2)))
    np.testing.assert_allclose(lon_lat, [[lon, lat]], atol=1e-9)  # GeoJSON order: lon, lat
    np.testing.assert_allclose(geo.wgs84_to_city([[lon, lat]]), [[0.0, 0.0]], atol=1e-6)
    # The zone follows from the longitude too.
    assert utm_zone_for_longitude(lon) == zone


def test_lookup_is_case_insensitive_and_unknown_city_gives_none():
    assert GeoReference.for_city("pit") == GeoReference.for_city("PIT")
    assert GeoReference.for_city("UNKNOWN") is None
    assert GeoReference.for_city("") is None


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(CITIES), st.floats(-20_000, 20_000), st.floats(-20_000, 20_000))
def test_city_wgs84_round_trip(city, x, y):
    geo = GeoReference.for_city(city)
    xy = np.array([[x, y]])
    np.testing.assert_allclose(geo.wgs84_to_city(geo.city_to_wgs84(xy)), xy, atol=1e-5)
    np.testing.assert_allclose(geo.utm_to_city(geo.city_to_utm(xy)), xy, atol=1e-9)


def test_city_axes_are_east_and_north():
    geo = GeoReference.for_city("PIT")
    origin, east, north = geo.city_to_wgs84(np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]]))
    assert east[0] > origin[0] and east[1] == pytest.approx(origin[1], abs=1e-3)
    assert north[1] > origin[1] and north[0] == pytest.approx(origin[0], abs=1e-3)
    # 1 km north is about 1/111 degree of latitude.
    assert north[1] - origin[1] == pytest.approx(1000 / 111_000, rel=0.01)
    np.testing.assert_allclose(geo.city_to_utm([[10.0, -5.0]]), [geo.utm_origin_m + [10, -5]])


def test_from_origin_picks_the_zone():
    geo = GeoReference.from_origin(48.137, 11.575)  # Munich, zone 32
    assert geo.utm_zone == 32 and geo.epsg == 32632
    np.testing.assert_allclose(geo.city_to_wgs84([[0.0, 0.0]]), [[11.575, 48.137]], atol=1e-9)
    assert utm_zone_for_longitude(-180.0) == 1 and utm_zone_for_longitude(179.9) == 60


@pytest.mark.parametrize("lat,lon,zone", [(-33.9, 18.4, 34), (85.0, 0.0, 31), (40.0, 200.0, 17),
                                          (40.0, -80.0, 0), (40.0, -80.0, 61)])
def test_invalid_reference_is_config_error(lat, lon, zone):
    with pytest.raises(ConfigError):
        GeoReference(lat, lon, zone)
