"""Log-odds fusion of per-frame BEVs into a `TiledMap`.

Per class c and map cell: L_c += w (logit(p_c) - logit(prior_c)), p clipped to
[eps, 1 - eps] first, w a per-cell confidence: 0 outside the frame's visibility mask,
1 up to `near_m` from the camera, falling linearly to `far_weight` at the far edge.
Evidence is computed on the BEV grid, then resampled (bilinear) into the tiles.

Moving vehicles: summing their evidence would leave a ghost wherever a car stood for a
while (the ego waiting behind it at a light), and keeping only the latest view would
freeze an oncoming car into every cell it covered as those cells left the field of view.
Dynamic classes (vehicles) therefore keep two mergeable layers: the probability of each
cell's latest confident observation (merged by time) and the weighted sum of their
probabilities (merged by addition). At export a cell is a vehicle only where both the
latest view and the weighted mean of all views say so: parked cars stay, cars that drove
on leave neither a ghost nor a trail. The log-odds sums are kept for them too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from hdmap.errors import ConfigError, FormatError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.tiles import TiledMap
from hdmap.mapping.warp import city_SE3_bev, warp_to_tiles

DYNAMIC_CLASSES = ("vehicle", "pedestrian", "large_vehicle", "bicycle", "bus", "trailer", "motorcycle")


def logit(p: np.ndarray | float) -> np.ndarray:
    p = np.asarray(p, dtype=np.float32)
    return np.log(p / (1 - p), dtype=np.float32)


@dataclass(frozen=True)
class FusionConfig:
    """Attributes:
        resolution_m, tile_px: map cell size and tile side (cells).
        eps: probabilities are clipped to [eps, 1 - eps] (|logit| <= 3.9 for 0.02).
        priors: prior probability per class name (default 0.5: a cell nobody saw is
            undecided, and the network's own 0.5 threshold stays the decision boundary).
        near_m, far_weight: confidence 1 up to near_m from the camera, then linear down to
            far_weight at the far edge of the BEV.
        observed_weight: a cell counts as observed by a frame when its resampled weight
            is at least this (cells on the border of the field of view are not).
        min_mean_weight: at export, a cell stays unobserved (nodata) unless the mean
            confidence of the views that observed it (summed weight / count) is at least
            this. The mean measures how well the cell was seen, not how often, so the rule
            does not depend on frame rate, speed or `--every`: 0.5 keeps cells seen on
            average from within about 33 m (the near cells and the road the ego drives)
            and drops those only glimpsed at the far edge or the side of the views (side
            streets at junctions, the end of the log), where the network guesses worst.
        min_weight: an optional floor on the summed confidence as well (0: off). A sum
            grows with the number of frames, so it empties the map of a log sampled
            sparsely (`--every 10` left nothing of the example with 4); kept so that map
            states saved with it still load.
        clamp: |L| is clamped to this at export.
        threshold: probability above which a cell is the class, at export.
    """

    resolution_m: float = 0.15625
    tile_px: int = 256
    eps: float = 0.02
    priors: dict[str, float] = field(default_factory=dict)
    near_m: float = 10.0
    far_weight: float = 0.25
    observed_weight: float = 0.1
    min_mean_weight: float = 0.5
    min_weight: float = 0.0
    clamp: float = 12.0
    threshold: float = 0.5

    def __post_init__(self) -> None:
        # Bad values would otherwise surface far away (an empty map, NaN log-odds).
        checks = {
            "resolution_m": (self.resolution_m > 0, "> 0"),
            "tile_px": (isinstance(self.tile_px, int) and self.tile_px >= 1, "an integer >= 1"),
            "eps": (0 < self.eps < 0.5, "in (0, 0.5)"),
            "near_m": (self.near_m >= 0, ">= 0"),
            "far_weight": (0 <= self.far_weight <= 1, "in [0, 1]"),
            "observed_weight": (0 <= self.observed_weight <= 1, "in [0, 1]"),
            "min_mean_weight": (0 <= self.min_mean_weight <= 1, "in [0, 1] (a view weighs at most 1)"),
            "min_weight": (self.min_weight >= 0, ">= 0"),
            "clamp": (self.clamp > 0, "> 0"),
            "threshold": (0 < self.threshold < 1, "in (0, 1)"),
        }
        for name, (ok, expected) in checks.items():
            if not ok:
                raise ConfigError(f"fusion config: {name} = {getattr(self, name)!r}; expected {expected}")
        for name, p in self.priors.items():
            if not 0 < p < 1:
                raise ConfigError(f"fusion config: priors.{name} = {p!r}; expected in (0, 1)")

    def prior(self, name: str) -> float:
        return float(self.priors.get(name, 0.5))


def confidence_weights(grid: BevGrid, visible: np.ndarray, config: FusionConfig) -> np.ndarray:
    """(H, W) float32 confidence of each BEV cell."""
    distance = np.linalg.norm(grid.cell_centers_bev(), axis=2)
    far = np.hypot(grid.forward_m, grid.width_m / 2)
    fall = np.clip((distance - config.near_m) / max(far - config.near_m, 1e-6), 0.0, 1.0)
    w = 1.0 - (1.0 - config.far_weight) * fall
    return (w * visible).astype(np.float32)


def enough_evidence(weight: np.ndarray, count: np.ndarray, config: FusionConfig) -> np.ndarray:
    """Cells the map commits to at export (see `FusionConfig.min_mean_weight`).

    Args:
        weight: (...) summed confidence of each cell (`Tile.weight`).
        count: (...) frames that observed each cell (`Tile.count`), same shape.
        config: the fusion parameters.

    Returns:
        (...) bool: observed, with a mean confidence per view of at least
        `min_mean_weight` and a summed confidence of at least `min_weight`.
    """
    seen = count > 0
    mean = np.divide(weight, count, out=np.zeros(weight.shape, np.float32), where=seen)
    return seen & (mean >= config.min_mean_weight) & (weight >= config.min_weight)


class Fuser:
    """Adds frames to a map. `add` is the only writer of map tiles during a build."""

    def __init__(self, tiled_map: TiledMap, config: FusionConfig, grid: BevGrid | None = None):
        self.map = tiled_map
        self.config = config
        self.grid = grid or BevGrid()
        self._prior_logit = logit(np.array(tiled_map.priors, dtype=np.float32))
        self._dynamic = tiled_map.dynamic_index
        self._weights: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._p: np.ndarray | None = None          # reused buffers of `layers`
        self._evidence: np.ndarray | None = None
        self._footprints: dict[bytes, np.ndarray] = {}
        self.frames = 0

    @classmethod
    def new_map(cls, classes: tuple[str, ...], config: FusionConfig, city: str = "") -> Fuser:
        dynamic = tuple(c for c in classes if c in DYNAMIC_CLASSES)
        m = TiledMap(classes, dynamic, tuple(config.prior(c) for c in classes), config.resolution_m,
                     config.tile_px, city)
        return cls(m, config)

    def _weight(self, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (H, W) confidence of a visibility mask and its (C, H, W) prior term
        -w logit(prior), both cached per mask (a log's camera rarely changes)."""
        key = np.packbits(visible).tobytes()
        cached = self._weights.get(key)
        if cached is None:
            w = confidence_weights(self.grid, visible, self.config)
            cached = self._weights[key] = (w, (-self._prior_logit[:, None, None] * w).astype(np.float32))
        return cached

    def _footprint(self, visible: np.ndarray) -> np.ndarray:
        """(K, 2) convex hull (row, col) of the visible cells: only its bounding box in
        each tile is resampled."""
        key = np.packbits(visible).tobytes()
        hull = self._footprints.get(key)
        if hull is None:
            rows, cols = np.nonzero(visible)
            if len(rows) == 0:
                hull = np.zeros((0, 2))
            else:
                corners = np.concatenate([np.stack([rows + dr, cols + dc], axis=1)
                                          for dr in (-0.5, 0.5) for dc in (-0.5, 0.5)]).astype(np.float32)
                hull = cv2.convexHull(corners).reshape(-1, 2).astype(np.float64)
            self._footprints[key] = hull
        return hull

    def layers(self, probabilities: np.ndarray, visible: np.ndarray) -> np.ndarray:
        """(H, W, C + 1 + D) float32, laid out as `Tile.sums`: weighted evidence per class,
        the weight, and the weighted probabilities of the dynamic classes (divided by the
        resampled weight after warping, so cells outside the view do not bleed into the
        latest layer)."""
        eps = self.config.eps
        w, prior_term = self._weight(visible)
        # Planar maths in reused buffers (contiguous, no allocation: a fifth of the time of
        # the same expression with temporaries), then one interleave into (H, W, K) for OpenCV.
        if self._p is None or self._p.shape != probabilities.shape:
            self._p, self._evidence = np.empty_like(probabilities, np.float32), np.empty_like(probabilities, np.float32)
        p, evidence = self._p, self._evidence
        np.clip(probabilities, eps, 1 - eps, out=p)
        np.subtract(1.0, p, out=evidence)
        np.divide(p, evidence, out=evidence)
        np.log(evidence, out=evidence)              # logit(p)
        np.multiply(evidence, w, out=evidence)
        np.add(evidence, prior_term, out=evidence)  # w (logit(p) - logit(prior))
        planes = [*evidence, w, *(p[k] * w for k in self._dynamic)]
        return cv2.merge(planes).reshape(*w.shape, len(planes))

    def add(self, probabilities: np.ndarray, visible: np.ndarray, city_SE3_cam: SE3,  # noqa: N803
            timestamp_ns: int) -> None:
        """Fuse one frame: (C, H, W) probabilities on the BevGrid of a camera at
        `city_SE3_cam`, with its (H, W) visibility mask.

        Raises:
            FormatError: the layers do not match the map's classes, or some probability
                is NaN or infinite.
        """
        c, d = len(self.map.classes), len(self._dynamic)
        if probabilities.shape[0] != c:
            raise FormatError(f"{probabilities.shape[0]} layers for map classes {self.map.classes}")
        # Clipping keeps NaN, and the unclamped sums would carry it into every later frame
        # and every merge: refuse it here (about 20 us per 2 x 256 x 256 frame).
        if not np.isfinite(probabilities).all():
            bad = probabilities.size - int(np.count_nonzero(np.isfinite(probabilities)))
            raise FormatError(f"frame at {timestamp_ns} ns: {bad} of {probabilities.size} BEV probabilities "
                              f"are NaN or infinite (a broken checkpoint?); expected values in [0, 1]")
        layers = self.layers(probabilities, visible)
        pose = city_SE3_bev(city_SE3_cam)
        threshold = self.config.observed_weight
        footprint = self._footprint(visible)
        for patch in warp_to_tiles([layers], self.grid, pose, self.map.tile_px, self.map.resolution_m, footprint):
            tile = self.map.tile(patch.key)
            values = patch.values[0]
            block = (patch.rows, patch.cols)
            tile.sums[block] += values
            w = cv2.extractChannel(values, c)  # contiguous planes for the per-cell logic

            seen = w >= threshold
            tile.count[block] += seen
            if d:
                latest_t = tile.latest_t[block]
                newer = seen & (timestamp_ns >= latest_t)
                latest_t[newer] = timestamp_ns
                inverse_w = 1.0 / np.maximum(w, 1e-6)
                latest = tile.latest[block]
                for k in range(d):
                    p = cv2.extractChannel(values, c + 1 + k) * inverse_w
                    np.copyto(latest[:, :, k], np.minimum(p, 1.0), where=newer)
        self.frames += 1

