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
on leave neither a ghost nor a trail. The log-odds sums are kept for them too. Views
given the same time (the cameras of one moment, `hdmap.data.rig`) are one observation of
the latest layer: where they overlap it keeps the larger probability.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import cv2
import numpy as np

from hdmap.errors import ConfigError, FormatError
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.tiles import Tile, TiledMap
from hdmap.mapping.warp import TilePatch, cell_from_map_pixel, footprint_polygon, resample, tile_patches

DYNAMIC_CLASSES = ("vehicle", "pedestrian", "large_vehicle", "bicycle", "bus", "trailer", "motorcycle")


def logit(p: np.ndarray | float) -> np.ndarray:
    p = np.asarray(p, dtype=np.float32)
    return np.log(p / (1 - p), dtype=np.float32)


# Painted lines are thin: the network gives their cells moderate probabilities (0.35-0.5)
# frame after frame, which at prior 0.5 add up to "no line", so whole lines went missing
# from the fused map (cpu_hdmap on validation seeds 6000..6003: whole-map vector mAP 0.522
# at 0.5, 0.560 at 0.35, 0.536 at 0.2; checked on the unseen seeds 7000..7005 after).
# Crossings are areas, and the network over-covers them (1.5x their area per frame, stage 7
# on the unseen seeds): a view's evidence for one counts only above 0.7, or the fused
# crossings grew 0.6-1.1 m beyond their paint (stage 7 on the validation and 4 tuning
# worlds, whole-map crossing AP pooled: 0.574 at 0.35, 0.576 at 0.5, 0.649 at 0.6, 0.664 at
# 0.7, 0.606 at 0.8).
# The dashed-line layer is a thin line like the paint, so it shares the lines' prior.
PAINT_PRIORS = {"lane_white": 0.35, "lane_yellow": 0.35, "ped_crossing": 0.7, "lane_dashed": 0.35}

# How much the evidence of each ring camera's views counts (1 for the others). Fitted for the
# shipped weights on the ring tuning worlds 6300 and 6301 (every second moment; each
# camera's map state built alone, a coordinate search over {0, 0.25, 0.5, 0.75, 1} of their
# weighted sum; `docs/cameras.md`): fused drivable IoU 0.9525 -> 0.9584 there. Measured after,
# on logs never tuned on (ring builds, cpu_hdmap): the shared Argoverse 2 layout 0.852 ->
# 0.861, unseen worlds 7000 and 7001 0.932 -> 0.940 and 0.937 -> 0.945. The right-hand
# cameras see the kerb and the sidewalk beside the ego closest and say "road" there.
RING_RELIABILITY = {"ring_side_right": 0.25, "ring_rear_left": 0.5, "ring_rear_right": 0.25}


@dataclass(frozen=True)
class FusionConfig:
    """Attributes:
        resolution_m, tile_px: map cell size and tile side (cells).
        eps: probabilities are clipped to [eps, 1 - eps] (|logit| <= 3.9 for 0.02).
        priors: prior probability per class name (0.5 where not given: a cell nobody saw
            is undecided, and the network's own 0.5 threshold stays the decision boundary);
            the default gives the painted classes `PAINT_PRIORS`.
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
        camera_weights: per camera name, the reliability its views' log-odds evidence is
            weighted with (1 where not given; 0 keeps a camera's views out of the class
            layers while they still count as seen); the default is `RING_RELIABILITY`. The
            confidence of the cells, which decides what is observed, is the camera's own.
    """

    resolution_m: float = 0.15625
    tile_px: int = 256
    eps: float = 0.02
    priors: dict[str, float] = field(default_factory=lambda: dict(PAINT_PRIORS))
    near_m: float = 10.0
    far_weight: float = 0.25
    observed_weight: float = 0.1
    min_mean_weight: float = 0.5
    min_weight: float = 0.0
    clamp: float = 12.0
    threshold: float = 0.5
    camera_weights: dict[str, float] = field(default_factory=lambda: dict(RING_RELIABILITY))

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
        for name, w in self.camera_weights.items():
            if isinstance(w, bool) or not isinstance(w, int | float) or not 0 <= w <= 4:
                raise ConfigError(f"fusion config: camera_weights.{name} = {w!r}; expected a number in [0, 4]")

    def prior(self, name: str) -> float:
        return float(self.priors.get(name, 0.5))

    def camera_weight(self, camera: str | None) -> float:
        return float(self.camera_weights.get(camera, 1.0)) if camera is not None else 1.0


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


# Row bands of the visible cells whose layers are computed, each over its own bounding
# box: the view is a wedge, and writing the interleaved layers costs more than their maths.
# Four bands compute 35 of the 54 thousand cells of the camera's bounding box, 10 to 20 %
# faster than one; more bands cost more in numpy calls than they save.
LAYER_BANDS = 4


@dataclass(frozen=True, eq=False)
class _Window:
    """A block of BEV cells whose layers are computed every frame.

    Attributes:
        rows, cols: the block.
        start: where its cells begin in the view's packed per-class buffers.
        weight: (h, w) float32 confidence over the block (contiguous).
        prior_terms: per class, (h, w) float32 -e logit(prior) over the block; None for
            a class whose prior is 0.5 (the term is zero).
        evidence: (h, w) float32 e, the weight of the block's log-odds evidence: the
            confidence times the camera's reliability (`FusionConfig.camera_weights`).
    """

    rows: slice
    cols: slice
    start: int
    weight: np.ndarray
    prior_terms: tuple[np.ndarray | None, ...]
    evidence: np.ndarray

    def of(self, packed: np.ndarray) -> np.ndarray:
        """(C, h, w) view of the block in (C, cells) `packed`."""
        return packed[:, self.start:self.start + self.weight.size].reshape(-1, *self.weight.shape)


@dataclass(frozen=True, eq=False)
class _View:
    """What the frames of one visibility mask share (a log's camera rarely changes).

    Attributes:
        visible: (H, W) bool, the mask (a copy).
        weight: (H, W) float32 `confidence_weights`.
        windows: blocks covering the visible cells, the only ones with evidence.
        cells: cells of all windows.
        footprint: (K, 2) `footprint_polygon` of the mask.
    """

    visible: np.ndarray
    weight: np.ndarray
    windows: tuple[_Window, ...]
    cells: int
    footprint: np.ndarray
    reliability: float = 1.0


class Fuser:
    """Adds frames to a map. `add` is the only writer of map tiles during a build."""

    def __init__(self, tiled_map: TiledMap, config: FusionConfig, grid: BevGrid | None = None,
                 views: dict | None = None):
        """`views`: a cache of visibility masks' `_View`s to share with other fusers of the
        same classes, config and grid (one-frame maps, one per scored frame, see them all)."""
        self.map = tiled_map
        self.config = config
        self.grid = grid or BevGrid()
        self._prior_logit = logit(np.array(tiled_map.priors, dtype=np.float32))
        self._dynamic = tiled_map.dynamic_index
        self._views: dict[bytes, _View] = views if views is not None else {}
        self._view: _View | None = None      # the view `_groups` and the window buffers are for
        self._clipped = self._logit = np.empty((0, 0), np.float32)    # the windows' maths, packed
        c, d = len(tiled_map.classes), len(self._dynamic)
        # The layers `Tile.sums` adds, interleaved in groups of at most 4 channels (what one
        # cv2.warpAffine resamples). Reused, so they stay in cache for the warp: cv2.merge
        # writes past the cache, and resampling its output took three times as long.
        sizes = [min(4, c + 1 + d - k) for k in range(0, c + 1 + d, 4)]
        self._groups = [np.zeros((*self.grid.shape, k), np.float32) for k in sizes]
        self._capacity = 0                   # cells of the per-frame scratch below, grown on demand
        self._warped: list[np.ndarray] = []
        self._w = self._inverse_w = self._p = np.empty(0, np.float32)
        self._seen = self._newer = np.empty(0, bool)
        # Per tile, its latest_t array (weakly: a merge replaces it) and an upper bound on
        # its times: a frame at least as new skips the per-cell time comparison.
        self._newest_t: dict[tuple[int, int], tuple[weakref.ref[np.ndarray], int]] = {}
        self._changed: set[tuple[int, int]] = set()     # tiles `add` wrote since `take_changed`
        self.frames = 0

    @classmethod
    def new_map(cls, classes: tuple[str, ...], config: FusionConfig, city: str = "",
                views: dict | None = None) -> Fuser:
        dynamic = tuple(c for c in classes if c in DYNAMIC_CLASSES)
        m = TiledMap(classes, dynamic, tuple(config.prior(c) for c in classes), config.resolution_m,
                     config.tile_px, city)
        return cls(m, config, views=views)

    def _view_of(self, visible: np.ndarray, reliability: float = 1.0) -> _View:
        """The cached `_View` of a visibility mask and a camera reliability, with the layer
        groups and the window's buffers prepared for it."""
        view = self._view
        if view is not None and view.reliability == reliability and np.array_equal(view.visible, visible):
            return view
        key = (np.packbits(visible).tobytes(), reliability)
        view = self._views.get(key)
        if view is None:
            view = self._views[key] = self._new_view(np.array(visible, bool), reliability)
        # Cells outside the window stay zero; the weight channel is the same every frame.
        c = len(self.map.classes)
        for group in self._groups:
            group.fill(0.0)
        self._groups[c // 4][:, :, c % 4] = view.weight
        self._clipped, self._logit = np.empty((c, view.cells), np.float32), np.empty((c, view.cells), np.float32)
        self._view = view
        return view

    def _new_view(self, visible: np.ndarray, reliability: float = 1.0) -> _View:
        w = confidence_weights(self.grid, visible, self.config)
        windows = []
        cells = 0
        rows = np.flatnonzero(visible.any(axis=1))
        if len(rows):
            edges = np.linspace(rows[0], rows[-1] + 1, LAYER_BANDS + 1).round().astype(int)
            for r0, r1 in zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True):
                cols = np.flatnonzero(visible[r0:r1].any(axis=0))
                if len(cols) == 0:
                    continue
                block = (slice(r0, r1), slice(int(cols[0]), int(cols[-1]) + 1))
                weight = np.ascontiguousarray(w[block])
                evidence = (weight * np.float32(reliability)).astype(np.float32)
                prior_terms = tuple((-prior * evidence).astype(np.float32) if prior != 0 else None
                                    for prior in self._prior_logit.tolist())
                windows.append(_Window(*block, cells, weight, prior_terms, evidence))
                cells += weight.size
        return _View(visible, w, tuple(windows), cells, footprint_polygon(visible), float(reliability))

    def _fill_layers(self, probabilities: np.ndarray, view: _View) -> None:
        """Write the frame's layers into `_groups`, laid out as `Tile.sums`: weighted
        evidence per class, the weight, and the weighted probabilities of the dynamic
        classes (divided by the resampled weight after warping, so cells outside the view
        do not bleed into the latest layer)."""
        eps = self.config.eps
        c = len(self.map.classes)
        # Planar maths with the windows packed end to end in reused contiguous buffers
        # (one numpy call for all of them); each class's last operation writes straight
        # into its interleaved channel.
        p, evidence = self._clipped, self._logit
        for window in view.windows:
            np.clip(probabilities[:, window.rows, window.cols], eps, 1 - eps, out=window.of(p))
        np.subtract(1.0, p, out=evidence)
        np.divide(p, evidence, out=evidence)
        np.log(evidence, out=evidence)              # logit(p)
        for window in view.windows:
            rows, cols, w, e = window.rows, window.cols, window.weight, window.evidence
            window_p, window_evidence = window.of(p), window.of(evidence)
            for k in range(c):
                channel = self._groups[k // 4][rows, cols, k % 4]
                prior_term = window.prior_terms[k]
                if prior_term is None:
                    np.multiply(window_evidence[k], e, out=channel)
                else:                                   # e (logit(p) - logit(prior))
                    np.multiply(window_evidence[k], e, out=window_evidence[k])
                    np.add(window_evidence[k], prior_term, out=channel)
            for j, k in enumerate(self._dynamic, start=c + 1):
                np.multiply(window_p[k], w, out=self._groups[j // 4][rows, cols, j % 4])

    def add(self, probabilities: np.ndarray, visible: np.ndarray, city_SE3_cam: SE3,  # noqa: N803
            timestamp_ns: int, camera: str | None = None) -> None:
        """Fuse one frame: (C, H, W) probabilities on the BevGrid of a camera at
        `city_SE3_cam`, with its (H, W) visibility mask. `camera` (its name) chooses the
        reliability its log-odds evidence is weighted with (`FusionConfig.camera_weights`).

        Raises:
            FormatError: the layers do not match the map's classes or the grid, or some
                probability is NaN or infinite.
        """
        c = len(self.map.classes)
        if probabilities.shape[0] != c:
            raise FormatError(f"{probabilities.shape[0]} layers for map classes {self.map.classes}")
        if probabilities.shape[1:] != self.grid.shape or visible.shape != self.grid.shape:
            raise FormatError(f"BEV {probabilities.shape[1:]} and visibility mask {visible.shape}: expected "
                              f"the fusion grid's {self.grid.shape}")
        # Clipping keeps NaN, and the unclamped sums would carry it into every later frame
        # and every merge: refuse it here (about 20 us per 2 x 256 x 256 frame).
        if not np.isfinite(probabilities).all():
            bad = probabilities.size - int(np.count_nonzero(np.isfinite(probabilities)))
            raise FormatError(f"frame at {timestamp_ns} ns: {bad} of {probabilities.size} BEV probabilities "
                              f"are NaN or infinite (a broken checkpoint?); expected values in [0, 1]")
        view = self._view_of(visible, self.config.camera_weight(camera))
        self._fill_layers(probabilities, view)
        cell_from_pixel = cell_from_map_pixel(self.grid, city_SE3_cam, self.map.resolution_m)
        self._add_patches(tile_patches(view.footprint, cell_from_pixel, self.map.tile_px), timestamp_ns)
        self.frames += 1

    def take_changed(self) -> list[tuple[int, int]]:
        """The keys of the tiles that `add` wrote since the last call, sorted; forgets them.
        A live view redraws just those (`hdmap.export.rerun.RerunRecorder`)."""
        changed, self._changed = sorted(self._changed), set()
        return changed

    def _scratch(self, cells: int) -> None:
        """Make the per-frame buffers hold at least `cells` cells."""
        if cells <= self._capacity:
            return
        cells = max(cells, 2 * self._capacity)
        self._warped = [np.empty(cells * group.shape[2], np.float32) for group in self._groups]
        self._w, self._inverse_w = np.empty(cells, np.float32), np.empty(cells, np.float32)
        self._p = np.empty((len(self._dynamic), cells), np.float32)
        self._seen, self._newer = np.empty(cells, bool), np.empty(cells, bool)
        self._capacity = cells

    def _resampled_channel(self, j: int, out: np.ndarray) -> np.ndarray:
        """Layer channel j of all the frame's patches (resampled, end to end) into `out`."""
        group = self._warped[j // 4][:len(out) * self._groups[j // 4].shape[2]]
        return cv2.extractChannel(group.reshape(1, len(out), -1), j % 4, dst=out.reshape(1, -1)).reshape(-1)

    def _newest(self, key: tuple[int, int], tile: Tile) -> int:
        """An upper bound on the tile's latest times: the newest frame this fuser added to
        it, or their maximum for a tile it has not touched or whose times array was
        replaced (`Tile.merge` makes a new one). Sound while `add` is the only writer of
        the tiles' times."""
        cached = self._newest_t.get(key)
        if cached is not None and cached[0]() is tile.latest_t:
            return cached[1]
        return int(tile.latest_t.max())

    def _add_patches(self, patches: list[TilePatch], timestamp_ns: int) -> None:
        """Resample the layers into the frame's patches and add them to their tiles: sums,
        count of the cells observed (weight at least `observed_weight`) and the latest view
        of the dynamic classes where this frame is at least as new as the cell's latest.

        The patches lie end to end in the scratch buffers, so the maths that needs no tile
        runs once per frame rather than once per patch (each numpy call has a fixed cost).
        All patches are resampled first, while the layers are still in cache, then each
        tile block is updated in one go.
        """
        if not patches:
            return
        c, d = len(self.map.classes), len(self._dynamic)
        shapes = [(p.rows.stop - p.rows.start, p.cols.stop - p.cols.start) for p in patches]
        ends = np.cumsum([h * w for h, w in shapes]).tolist()
        total = ends[-1]
        self._scratch(total)
        warped = []
        for patch, (h, w), end in zip(patches, shapes, ends, strict=True):
            start = end - h * w
            warped.append([resample(group, patch, buffer[start * group.shape[2]:end * group.shape[2]].reshape(h, w, -1))
                           for group, buffer in zip(self._groups, self._warped, strict=True)])
        weight = self._resampled_channel(c, self._w[:total])
        seen = np.greater_equal(weight, self.config.observed_weight, out=self._seen[:total])
        if d:
            inverse_w = np.maximum(weight, 1e-6, out=self._inverse_w[:total])
            np.divide(1.0, inverse_w, out=inverse_w)
            latest_p = self._p[:, :total]
            for k in range(d):
                p = self._resampled_channel(c + 1 + k, latest_p[k])
                np.multiply(p, inverse_w, out=p)
                np.minimum(p, 1.0, out=p)
        for patch, values, (h, w), end in zip(patches, warped, shapes, ends, strict=True):
            tile = self.map.tile(patch.key)
            self._changed.add(patch.key)
            if len(values) == 1:
                # OpenCV adds these strided blocks a third faster than numpy (same sums).
                block = tile.sums[patch.rows, patch.cols]
                cv2.add(block, values[0], dst=block)
            else:                                # groups are strided along the channels: numpy
                for i, group_values in enumerate(values):
                    block = tile.sums[patch.rows, patch.cols, 4 * i:4 * i + group_values.shape[2]]
                    np.add(block, group_values, out=block)
            start = end - h * w
            patch_seen = seen[start:end].reshape(h, w)
            count = tile.count[patch.rows, patch.cols]
            np.add(count, patch_seen.view(np.uint8), out=count)     # bool operands take a slower cast
            if not d:
                continue
            latest_t = tile.latest_t[patch.rows, patch.cols]
            newest = self._newest(patch.key, tile)
            same = None
            if timestamp_ns > newest:           # frames in time order: every cell seen is newer
                newer = patch_seen
            else:
                newer = np.less(latest_t, timestamp_ns, out=self._newer[start:end].reshape(h, w))
                np.logical_and(newer, patch_seen, out=newer)
                # Cells another camera saw at this same moment: one observation, the larger
                # vehicle probability of the two views (a car either camera sees is there).
                same = np.equal(latest_t, timestamp_ns) & patch_seen
                if not same.any():
                    same = None
            np.copyto(latest_t, timestamp_ns, where=newer)
            self._newest_t[patch.key] = (weakref.ref(tile.latest_t), max(newest, timestamp_ns))
            latest = tile.latest[patch.rows, patch.cols]
            for k in range(d):
                view_p = latest_p[k, start:end].reshape(h, w)
                np.copyto(latest[:, :, k], view_p, where=newer)
                if same is not None:
                    np.copyto(latest[:, :, k], np.maximum(latest[:, :, k], view_p), where=same)
