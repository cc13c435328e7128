"""GeoTIFF export: a Cloud Optimized GeoTIFF in the city's UTM zone.

Bands: one per class (fused probability, band description = class name), then the
observation count. float32, NaN (the nodata value) where no frame observed the cell.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rasterio
from rasterio.transform import Affine

from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference

COUNT_BAND = "observations"
GDAL_CACHE_MB = 128  # GDAL's block cache while writing (its default, 5 % of RAM, holds the whole map once more)


def utm_transform(raster: MapRaster, georef: GeoReference) -> Affine:
    e0, n0 = georef.utm_origin_m
    r = raster.resolution_m
    return Affine(r, 0.0, raster.left_m + e0, 0.0, -r, raster.top_m + n0)


def write_geotiff(raster: MapRaster, path: Path, georef: GeoReference | None) -> None:
    """Write `path` as a COG with overviews (GDAL's COG driver, deflate, 256 px blocks,
    overviews down to about 128 px, at least one even for a small map).
    Without a georeference the raster keeps city coordinates and has no CRS."""
    path = Path(path)
    h, w = raster.shape
    data = np.concatenate([raster.probabilities, np.where(raster.observed, raster.count, np.nan)[None]],
                          dtype=np.float32)
    transform = utm_transform(raster, georef) if georef else raster.city_transform()
    tmp = path.with_name(f".{path.stem}.partial.tif")
    profile = {"driver": "COG", "width": w, "height": h, "count": data.shape[0], "dtype": "float32",
               "nodata": float("nan"), "transform": transform, "compress": "deflate", "predictor": 3,
               "blocksize": 256, "overview_resampling": "average", "bigtiff": "if_safer",
               "overview_count": int(min(8, max(1, np.ceil(np.log2(max(h, w) / 128)))))}
    if georef:
        profile["crs"] = f"EPSG:{georef.epsg}"
    with rasterio.Env(GDAL_CACHEMAX=GDAL_CACHE_MB), rasterio.open(tmp, "w", **profile) as dst:
        dst.write(data)
        for i, name in enumerate((*raster.classes, COUNT_BAND), start=1):
            dst.set_band_description(i, name)
        dst.update_tags(software="hdmap", resolution_m=str(raster.resolution_m), threshold=str(raster.threshold))
    os.replace(tmp, path)
