"""City frame -> UTM and WGS84 for the Argoverse cities (facts from av2-api utm.py).

For an Argoverse city, UTM = city_xy + UTM(city origin): a pure translation in that
city's northern UTM zone (WGS84). Other logs are georeferenced only when the user gives
an origin latitude/longitude; the zone then follows from the origin's longitude.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from pyproj import Transformer

from hdmap.errors import ConfigError

# city -> (UTM zone, origin latitude, origin longitude)
ARGOVERSE_CITY_ORIGINS: dict[str, tuple[int, float, float]] = {
    "ATX": (14, 30.27464237939507, -97.7404457407424),
    "DTW": (17, 42.29993066912924, -83.17555750783717),
    "MIA": (17, 25.77452579915163, -80.19656914449405),
    "PAO": (10, 37.416065, -122.13571963362166),
    "PIT": (17, 40.44177902989321, -80.01294377242584),
    "WDC": (18, 38.889377, -77.0355047439081),
}


def utm_zone_for_longitude(lon_deg: float) -> int:
    return int(np.floor((lon_deg + 180.0) / 6.0)) % 60 + 1


@dataclass(frozen=True)
class GeoReference:
    """Places the city frame on the Earth: city (0, 0) is at (origin_lat, origin_lon).

    Attributes:
        origin_lat_deg, origin_lon_deg: WGS84 position of the city origin.
        utm_zone: northern-hemisphere UTM zone of the projected CRS.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    utm_zone: int

    def __post_init__(self) -> None:
        if not (-80.0 <= self.origin_lat_deg <= 84.0 and -180.0 <= self.origin_lon_deg <= 180.0):
            raise ConfigError(f"origin ({self.origin_lat_deg}, {self.origin_lon_deg}) is outside "
                              "the UTM domain; expected latitude in [-80, 84], longitude in [-180, 180]")
        if self.origin_lat_deg < 0:
            raise ConfigError("only northern-hemisphere origins are supported (EPSG:326zz)")
        if not 1 <= self.utm_zone <= 60:
            raise ConfigError(f"UTM zone must be 1..60, got {self.utm_zone}")

    @classmethod
    def for_city(cls, city: str) -> GeoReference | None:
        """The Argoverse georeference of `city`, or None for an unknown city."""
        entry = ARGOVERSE_CITY_ORIGINS.get(city.upper())
        if entry is None:
            return None
        zone, lat, lon = entry
        return cls(lat, lon, zone)

    @classmethod
    def from_origin(cls, lat_deg: float, lon_deg: float) -> GeoReference:
        return cls(lat_deg, lon_deg, utm_zone_for_longitude(lon_deg))

    @property
    def epsg(self) -> int:
        return 32600 + self.utm_zone

    @cached_property
    def _to_utm(self) -> Transformer:
        return Transformer.from_crs("EPSG:4326", f"EPSG:{self.epsg}", always_xy=True)

    @cached_property
    def _to_wgs84(self) -> Transformer:
        return Transformer.from_crs(f"EPSG:{self.epsg}", "EPSG:4326", always_xy=True)

    @cached_property
    def utm_origin_m(self) -> np.ndarray:
        """(2,) UTM easting/northing of the city origin."""
        e, n = self._to_utm.transform(self.origin_lon_deg, self.origin_lat_deg)
        return np.array([e, n])

    def city_to_utm(self, xy_city: np.ndarray) -> np.ndarray:
        """(N, 2) city metres -> (N, 2) UTM easting/northing."""
        return np.asarray(xy_city, dtype=np.float64).reshape(-1, 2) + self.utm_origin_m

    def utm_to_city(self, en_utm: np.ndarray) -> np.ndarray:
        return np.asarray(en_utm, dtype=np.float64).reshape(-1, 2) - self.utm_origin_m

    def city_to_wgs84(self, xy_city: np.ndarray) -> np.ndarray:
        """(N, 2) city metres -> (N, 2) longitude, latitude in degrees (GeoJSON order)."""
        en = self.city_to_utm(xy_city)
        lon, lat = self._to_wgs84.transform(en[:, 0], en[:, 1])
        return np.column_stack([lon, lat])

    def wgs84_to_city(self, lon_lat: np.ndarray) -> np.ndarray:
        ll = np.asarray(lon_lat, dtype=np.float64).reshape(-1, 2)
        e, n = self._to_utm.transform(ll[:, 0], ll[:, 1])
        return self.utm_to_city(np.column_stack([e, n]))
