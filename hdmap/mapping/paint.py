"""Road paint seen in the camera image itself, on the network's BEV grid: the `image_paint` layer.

The CPU networks paint a dashed lane line unbroken: they learned the line, not its gaps
(the fused paint of a dashed white line read as solid covers its whole length even in the
near views). The image still shows the dashes: on flat ground the camera image maps onto
the BEV grid by a homography (inverse perspective mapping), and within about 20 m the
paint stands out of the asphalt around it. So each frame also gives, per BEV cell, the
probability that the ground there is painted, from the image alone:

1. The image is warped onto the BEV grid of the network's input camera (the grid the
   network's layers lie on, so the layer fuses with them in one map).
2. Paint is brighter than the road around it, and yellow paint yellower: the contrast of
   each cell against the median of a window wider than any line (`background_m`), in
   grey and in yellowness ((R + G) / 2 - B), whichever is larger.
3. The contrast is measured in units of the frame's own road texture (the median absolute
   deviation of the contrast over the cells seen), so worn paint on coarse asphalt and
   fresh paint on smooth asphalt read alike, and mapped to a probability by a logistic of
   slope 1 centred on `z0` units.
4. Cells beyond `reach_m` ahead or outside the image get exactly 0.5: no evidence either
   way. Fused by log-odds with prior 0.5 they add nothing, and a fused cell at exactly 0.5
   is one the camera never saw near enough (`hdmap.vectorize.lines` reads it so).

The lines themselves still come from the network's layers; the image paint decides
whether a line is dashed where the camera saw it (`LineSettings.image_dashed_below`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.grid import BevGrid

IMAGE_PAINT = "image_paint"  # the layer's name in a map's classes
NO_EVIDENCE = 0.5            # its value where the camera says nothing


@dataclass(frozen=True)
class PaintConfig:
    """Attributes:
        reach_m: cells farther ahead than this get no evidence. Beyond it the warped image
            is smeared along the view (a 6 m dash gap spans under 10 pixels at 20 m).
        background_m: side of the median window of the local road (wider than any line:
            a double line is 0.39 m, a crossing stripe 0.5 m).
        z0: contrast, in units of the frame's road texture, at probability 0.5.
    """

    reach_m: float = 20.0
    background_m: float = 1.7
    z0: float = 3.0

    def __post_init__(self) -> None:
        for name in ("reach_m", "background_m", "z0"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value > 0):
                raise ConfigError(f"paint config: {name} = {value!r}; expected a finite number > 0")


def cell_to_image(grid: BevGrid, camera: PinholeCamera, bev_camera: PinholeCamera) -> np.ndarray:
    """(3, 3) homography taking cells (col, row, 1) of `bev_camera`'s BEV grid to pixels of
    `camera` (flat ground, z = 0 in the ego frame)."""
    e = BevGrid.ego_SE3_bev(bev_camera)
    r, t = e.rotation, e.translation
    ego_from_bev = np.array([[r[0, 0], r[0, 1], t[0]], [r[1, 0], r[1, 1], t[1]], [0.0, 0.0, 1.0]])
    return camera.ground_homography() @ ego_from_bev @ np.linalg.inv(grid.cell_from_bev_matrix())


MAX_CACHED_VIEWS = 16  # camera views kept: one per camera of a rig (seven for the ring), a few more


@dataclass(frozen=True, eq=False)
class _View:
    """What the frames of one camera (and BEV camera) share.

    Attributes:
        homography: (3, 3) cells of the band within reach -> image pixels.
        box: (rows, cols) slices of the band: the cells the camera sees, grown by the
            median window's radius.
        seen_in_box: (h, w) bool, the cells of `box` the camera sees.
    """

    homography: np.ndarray
    box: tuple[slice, slice]
    seen_in_box: np.ndarray


class PaintObserver:
    """Per frame, the `image_paint` probabilities on `grid` (see the module docstring)."""

    def __init__(self, grid: BevGrid, config: PaintConfig | None = None):
        self.grid = grid
        self.config = config or PaintConfig()
        self._window = int(round(self.config.background_m / grid.cell_lateral_m)) | 1   # odd, for medianBlur
        # Only the rows within reach are warped and filtered: half the grid at 20 m of 40.
        self._row0 = max(0, int(round(grid.rows - self.config.reach_m / grid.cell_forward_m)))
        self._views: dict[bytes, _View] = {}   # per camera pair

    def _view(self, camera: PinholeCamera, bev_camera: PinholeCamera) -> _View:
        key = (camera.K.tobytes() + camera.ego_SE3_cam.as_matrix().tobytes() + bytes(str(camera.size), "ascii")
               + bev_camera.ego_SE3_cam.as_matrix().tobytes())
        if key not in self._views:
            seen = self.grid.visibility_mask(camera, bev_camera)[self._row0:]
            shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, self._row0], [0.0, 0.0, 1.0]])
            if len(self._views) >= MAX_CACHED_VIEWS:
                self._views.clear()
            # The seen cells' box, grown by the median window's radius (clipped to the band):
            # a seen cell's window lies inside it, or meets the band's edge where the whole
            # band's would (replicated), so its median is the whole band's.
            rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
            r = self._window // 2
            box = ((slice(max(0, int(rows[0]) - r), int(rows[-1]) + 1 + r),
                    slice(max(0, int(cols[0]) - r), int(cols[-1]) + 1 + r)) if len(rows) else (slice(0, 0),) * 2)
            self._views[key] = _View(cell_to_image(self.grid, camera, bev_camera) @ shift, box,
                                     np.ascontiguousarray(seen[box]))
        return self._views[key]

    def __call__(self, image: np.ndarray, camera: PinholeCamera, bev_camera: PinholeCamera | None = None) -> np.ndarray:
        """(H, W) float32 probability that each cell of `bev_camera`'s BEV (None: `camera`'s)
        is painted, from `image` ((h, w, 3) uint8 RGB of `camera`); `NO_EVIDENCE` where the
        camera does not see the cell within `reach_m`."""
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[:2] != (camera.height_px, camera.width_px):
            raise ConfigError(f"paint: image of shape {image.shape}; expected ({camera.height_px}, "
                              f"{camera.width_px}, 3) for camera {camera.name}")
        view = self._view(camera, bev_camera if bev_camera is not None else camera)
        out = np.full(self.grid.shape, NO_EVIDENCE, np.float32)
        if not view.seen_in_box.any():
            return out
        bev = cv2.warpPerspective(image, view.homography, (self.grid.cols, self.grid.rows - self._row0),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        # Only the box around the seen cells is filtered (a camera sees a wedge of the band).
        # Sums of uint8 channels are exact in float32: the mean of the three, as a sum / 3.
        f = bev[view.box]
        grey = np.add(f[..., 0], f[..., 1], dtype=np.float32)
        yellow = 0.5 * grey
        grey += f[..., 2]
        grey /= np.float32(3.0)
        yellow -= f[..., 2]
        contrast = np.maximum(grey - self._background(grey), yellow - self._background(yellow + 128.0) + 128.0)
        values = contrast[view.seen_in_box]
        # Robust noise scale of the road texture; +1 keeps a flat synthetic road finite.
        scale = 1.4826 * float(np.median(np.abs(values - np.median(values)))) + 1.0
        z = values / scale - self.config.z0
        out[self._row0:][view.box][view.seen_in_box] = 1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0)))
        return out

    def appended(self, layers: np.ndarray, image: np.ndarray, camera: PinholeCamera,
                 bev_camera: PinholeCamera) -> np.ndarray:
        """(C + 1, H, W): a frame's (C, H, W) network `layers` on `bev_camera`'s BEV with
        its `image_paint` layer after them (the map's classes then end in `IMAGE_PAINT`)."""
        return np.concatenate([layers, self(image, camera, bev_camera)[None]])

    def _background(self, layer: np.ndarray) -> np.ndarray:
        """The median of `layer` (values in [0, 255]) over the background window."""
        return cv2.medianBlur(np.clip(layer, 0, 255).astype(np.uint8), self._window).astype(np.float32)


def reads_image_paint(classes: tuple[str, ...]) -> bool:
    """Whether a network of these classes gets the `image_paint` layer beside its own: it
    has lane lines to read (`hdmap.vectorize.lines`)."""
    from hdmap.data.groundtruth import LANE_CLASSES

    return any(name in classes for name in LANE_CLASSES.values())
