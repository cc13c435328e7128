"""The fused map as one north-up raster: what every export reads."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from rasterio.transform import Affine

if TYPE_CHECKING:
    import shapely

from hdmap.errors import FormatError
from hdmap.mapping.fusion import FusionConfig, enough_evidence, logit
from hdmap.mapping.tiles import TiledMap

CROP_MARGIN = 2   # cells kept around the observed ones when a raster is cropped to them


@dataclass(frozen=True, eq=False)
class MapRaster:
    """Attributes:
        probabilities: (C, H, W) float32 fused probability, NaN where unobserved.
        count: (H, W) int32 frames that observed each cell.
        classes: layer names.
        resolution_m: cell size.
        left_m, top_m: city x of the left edge and city y of the top edge (row 0 is north).
    """

    probabilities: np.ndarray
    count: np.ndarray
    classes: tuple[str, ...]
    resolution_m: float
    left_m: float
    top_m: float
    threshold: float = 0.5

    @property
    def shape(self) -> tuple[int, int]:
        return self.count.shape

    @property
    def observed(self) -> np.ndarray:
        return self.count > 0

    @cached_property
    def observed_region(self) -> shapely.Geometry:
        """The observed cells as a polygon in city metres, shrunk by the edge margin
        (`hdmap.vectorize.areas.observed_region`): where elements are extracted and
        compared. Kept: the vector exports, the road edges and the vector AP all need it."""
        from hdmap.vectorize.areas import observed_region

        return observed_region(self.observed, self.city_transform())

    def mask(self, name: str) -> np.ndarray:
        """(H, W) bool: observed cells above the threshold for class `name`."""
        p = self.probabilities[self.classes.index(name)]
        return self.observed & (np.nan_to_num(p, nan=0.0) > self.threshold)

    def city_transform(self) -> Affine:
        """Affine from (col, row) pixel-corner coordinates to city (x, y)."""
        r = self.resolution_m
        return Affine(r, 0.0, self.left_m, 0.0, -r, self.top_m)

    def cell_centers_city(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        x = self.left_m + (np.asarray(cols) + 0.5) * self.resolution_m
        y = self.top_m - (np.asarray(rows) + 0.5) * self.resolution_m
        return np.stack([x, y], axis=-1)

    @classmethod
    def from_map(cls, tiled_map: TiledMap, config: FusionConfig, crop: bool = True) -> MapRaster:
        """The exported map of `tiled_map`: build, export and merge all make it here.

        Clamps and converts the sums to probabilities (static classes), or combines the
        latest and the mean layers (dynamic classes); cells without enough evidence
        (`hdmap.mapping.fusion.enough_evidence`) are unobserved (NaN); crops to the
        observed cells.

        Raises:
            FormatError: the map has no tile, a tile holds non-finite sums, or no cell
                received enough evidence (an empty map is never exported).
        """
        tx0, ty0, tx1, ty1 = tiled_map.bounds_tiles()
        n = tiled_map.tile_px
        h, w = (ty1 - ty0 + 1) * n, (tx1 - tx0 + 1) * n
        c = len(tiled_map.classes)
        prior = logit(np.array(tiled_map.priors, dtype=np.float32))
        dynamic = tiled_map.dynamic_index
        parts = []      # (tile, the box of its cells with enough evidence, their mask, its row and column)
        for (tx, ty), tile in tiled_map.tiles.items():
            if not np.isfinite(tile.sums).all():
                # Fuser.add refuses such frames; a state saved before it did may hold them.
                raise FormatError(f"map tile {(tx, ty)} holds NaN or infinite sums; rebuild the map")
            seen = enough_evidence(tile.weight, tile.count, config)
            # Only the box of the cells with enough evidence is converted: the rest stays
            # unobserved (NaN, count 0), and a tile at the edge of the drive holds a sliver.
            rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
            if len(rows):
                box = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1))
                parts.append((tile, box, seen[box], (ty1 - ty) * n + box[0].start, (tx - tx0) * n + box[1].start))
        if not parts:
            raise FormatError(no_evidence_message(tiled_map, config))
        # The raster's window: the tiles' whole box, or (crop) the observed cells' box and a
        # margin, allocated as such (a long drive's box of tiles is several times its cells).
        r0, c0, r1, c1 = 0, 0, h, w
        if crop:
            r0 = max(min(p[3] for p in parts) - CROP_MARGIN, 0)
            c0 = max(min(p[4] for p in parts) - CROP_MARGIN, 0)
            r1 = min(max(p[3] + p[2].shape[0] for p in parts) + CROP_MARGIN, h)
            c1 = min(max(p[4] + p[2].shape[1] for p in parts) + CROP_MARGIN, w)
        probs = np.full((c, r1 - r0, c1 - c0), np.nan, np.float32)
        count = np.zeros((r1 - r0, c1 - c0), np.int32)
        for tile, box, seen, row, col in parts:
            sums = tile.sums[box]
            lo = np.clip(sums[:, :, :c], -config.clamp, config.clamp) + prior
            p = (1.0 / (1.0 + np.exp(-lo))).astype(np.float32)
            if dynamic:
                # A vehicle stays on the map where the latest view still shows it and the
                # weighted mean of all views agrees (see hdmap.mapping.fusion).
                mean = sums[:, :, c + 1:] / np.maximum(sums[:, :, c], 1e-6)[:, :, None]
                p[:, :, dynamic] = np.minimum(tile.latest[box], mean)
            p[~seen] = np.nan
            block = (slice(row - r0, row - r0 + p.shape[0]), slice(col - c0, col - c0 + p.shape[1]))
            probs[(slice(None), *block)] = p.transpose(2, 0, 1)
            count[block] = np.where(seen, tile.count[box], 0)
        r = tiled_map.resolution_m
        left = tx0 * tiled_map.tile_m + c0 * r
        top = (ty1 + 1) * tiled_map.tile_m - r0 * r
        return cls(probs, count, tiled_map.classes, r, left, top, config.threshold)


def no_evidence_message(tiled_map: TiledMap, config: FusionConfig) -> str:
    """Why no cell of `tiled_map` made it into the exported map, in numbers."""
    views = max((int(t.count.max()) for t in tiled_map.tiles.values()), default=0)
    cells = tiled_map.observed_cells()
    best = max((float(np.max(np.divide(t.weight, t.count, out=np.zeros(t.weight.shape, np.float32),
                                       where=t.count > 0)))
                for t in tiled_map.tiles.values()), default=0.0)
    total = max((float(t.weight.max()) for t in tiled_map.tiles.values()), default=0.0)
    why = (f"the best mean confidence per view is {best:.2f} (min_mean_weight {config.min_mean_weight})"
           if best < config.min_mean_weight else
           f"the largest summed confidence is {total:.2f} (min_weight {config.min_weight})")
    return (f"no cell of the map received enough evidence: {cells} cells in {len(tiled_map.tiles)} tiles "
            f"seen by at most {views} frames each, and {why}; fuse more frames (a smaller --every) "
            f"or lower the minimum in the fusion config")
