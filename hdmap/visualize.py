"""Class colours and BEV pictures shared by previews, evaluation and exports."""

from __future__ import annotations

import numpy as np

# RGB per class name; classes not listed get grey.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "drivable": (128, 128, 140),
    "vehicle": (30, 120, 255),
    "pedestrian": (255, 60, 60),
    "large_vehicle": (255, 150, 0),
    "bicycle": (180, 60, 255),
    "bus": (255, 220, 0),
    "trailer": (0, 200, 170),
    "motorcycle": (255, 80, 200),
}
BACKGROUND = (22, 26, 30)


def bev_to_rgb(layers: np.ndarray, classes: tuple[str, ...], visible: np.ndarray | None = None,
               threshold: float = 0.5) -> np.ndarray:
    """(C, H, W) masks or probabilities -> (H, W, 3) uint8 picture; later classes are drawn
    over earlier ones (vehicles over the road); cells outside `visible` are dimmed."""
    _, h, w = layers.shape
    out = np.empty((h, w, 3), dtype=np.uint8)
    out[:] = BACKGROUND
    for layer, name in zip(layers, classes, strict=True):
        out[layer > threshold] = CLASS_COLORS.get(name, (160, 160, 160))
    if visible is not None:
        out[~visible] = (out[~visible] * 0.35).astype(np.uint8)
    return out
