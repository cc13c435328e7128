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
    # The HD-map layers, muted, so that the vector elements drawn over them in full colour
    # (`hdmap.export.png.VECTOR_COLORS`) stand out; each its own, so the legend tells them apart.
    "lane_white": (200, 200, 205),
    "lane_yellow": (200, 160, 40),
    "lane_dashed": (120, 170, 210),
    "ped_crossing": (150, 105, 160),
    "image_paint": (225, 225, 210),   # paint seen in the camera images (hdmap.mapping.paint)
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


def plot_curves(series: dict[str, list[float]], title: str, size: tuple[int, int] = (720, 420)) -> np.ndarray:
    """Line plot of named series over epochs -> (H, W, 3) uint8 RGB (no plotting library
    needed; OpenCV draws it)."""
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 40, 40
    values = [v for s in series.values() for v in s if np.isfinite(v)]
    n = max((len(s) for s in series.values()), default=0)
    cv2.putText(img, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    if not values or n == 0:
        return img
    lo, hi = min(values), max(values)
    hi = hi if hi > lo else lo + 1.0
    def xy(i, v):
        x = left + (w - left - right) * (i / max(n - 1, 1))
        y = h - bottom - (h - top - bottom) * (v - lo) / (hi - lo)
        return int(round(x)), int(round(y))
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (180, 180, 180), 1)
    for k in range(5):
        v = lo + (hi - lo) * k / 4
        cv2.putText(img, f"{v:.3g}", (5, xy(0, v)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1)
    cv2.putText(img, f"epoch 1..{n}", (w // 2 - 30, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (80, 80, 80), 1)
    palette = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
    for k, (name, s) in enumerate(series.items()):
        color = palette[k % len(palette)]
        pts = [xy(i, v) for i, v in enumerate(s) if np.isfinite(v)]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, color, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, color, -1)
        cv2.putText(img, name, (w - right - 170, top + 18 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1)
    return img
