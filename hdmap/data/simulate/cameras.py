"""The cameras of a simulated log: the Argoverse 2 ring, which of them to render, and
when each fires.

The calibrations are those of Argoverse 2 log 7fab2350 (val split) at full size, written
without lens distortion: the simulator renders ideal pinhole images.

Timing: the Argoverse 2 ring cameras are triggered by the spinning lidars, so at every
sweep each camera fires when the lidar passes its heading. A sweep starts facing forward
and turns clockwise seen from above (towards the right, as the Argoverse 2 VLP-32C lidars
spin: av2-api issue 227), so a camera whose heading is `a` degrees to the right of ahead
fires `a / 360` of the sweep period after the sweep starts: ring_front_center at 0,
ring_front_right at 0.125 of the period, ..., ring_front_left at 0.875.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from hdmap.errors import ConfigError
from hdmap.geometry.camera import PinholeCamera
from hdmap.geometry.se3 import SE3

FRONT = "ring_front_center"
# The seven ring cameras in the order the lidar sweeps past them.
RING = ("ring_front_center", "ring_front_right", "ring_side_right", "ring_rear_right",
        "ring_rear_left", "ring_side_left", "ring_front_left")


def _ring_camera(name: str, f_px: float, cx_px: float, cy_px: float, quat_wxyz: list[float],
                 translation_m: list[float]) -> PinholeCamera:
    """A landscape 2048 x 1550 ring camera (fx = fy, as Argoverse 2 calibrates them)."""
    return PinholeCamera(name=name, fx_px=f_px, fy_px=f_px, cx_px=cx_px, cy_px=cy_px, width_px=2048,
                         height_px=1550, ego_SE3_cam=SE3.from_quat_wxyz(quat_wxyz, translation_m))


# ring_front_center is portrait 1550 x 2048, mounted 1.40 m high, 1.64 m ahead of the rear
# axle; the six others are landscape, about 45, 99 and 153 degrees to either side.
AV2_RING: dict[str, PinholeCamera] = {
    "ring_front_center": PinholeCamera(
        name="ring_front_center", fx_px=1776.0414843455, fy_px=1776.0414843455,
        cx_px=777.9905731522801, cy_px=1013.5243245107571, width_px=1550, height_px=2048,
        ego_SE3_cam=SE3.from_quat_wxyz(
            [0.5016454083000883, -0.49861992463738697, 0.5010700093854159, -0.4986570973931321],
            [1.6350176513238963, 0.0026764466473251165, 1.3979667966613305])),
    "ring_front_right": _ring_camera(
        "ring_front_right", 1685.8840901891408, 1028.006768314823, 766.1582232250313,
        [0.26402932593622547, -0.27728561086787995, 0.6702610722695515, -0.6357289517171294],
        [1.551259573878562, -0.19923044066844628, 1.3979179552059033]),
    "ring_side_right": _ring_camera(
        "ring_side_right", 1686.7638467077434, 1028.958595729471, 764.8482765186745,
        [-0.05608575951139094, 0.05360200623431903, 0.723359075890559, -0.6860997448144425],
        [1.305500263356305, -0.27879623228142614, 1.3959945222788004]),
    "ring_rear_right": _ring_camera(
        "ring_rear_right", 1689.2447690376894, 1027.0117714777393, 770.8190672087724,
        [-0.3683557087809761, 0.3682228463383792, 0.603709017425702, -0.6035407438788373],
        [1.1005214781887618, -0.12716800711051623, 1.4150086218824551]),
    "ring_rear_left": _ring_camera(
        "ring_rear_left", 1683.9427194028247, 1029.0437286531248, 765.7692585224911,
        [0.6018894923037899, -0.603460038324157, -0.36995572147209965, 0.36972663597602884],
        [1.0901927612282827, 0.1261058854317256, 1.4187160692640517]),
    "ring_side_left": _ring_camera(
        "ring_side_left", 1688.195048553132, 1027.7157091799895, 765.5452203336209,
        [0.6877336618462229, -0.7214795406285526, -0.059285282990470756, 0.05454299257226344],
        [1.3055450433034086, 0.27568346854280557, 1.4074489240480248]),
    "ring_front_left": _ring_camera(
        "ring_front_left", 1687.5277831424328, 1031.4437114166703, 768.2538486428283,
        [0.6370443421179737, -0.668888208122973, 0.276861731156097, -0.2647841631041512],
        [1.5457804598205394, 0.20369812501815315, 1.3942547233614708]),
}


def select_cameras(spec: str, available: Iterable[str] = RING) -> tuple[str, ...]:
    """The camera names `spec` asks for: "front" (ring_front_center), "ring" (the seven
    ring cameras, in sweep order) or a comma-separated list of names from `available`.

    Raises:
        ConfigError: not a string, an unknown or unavailable name (the message lists the
            valid ones), a name given twice or an empty one.
    """
    names = tuple(available)
    valid = f"expected front, ring or a comma-separated list of {', '.join(names)}"
    if not isinstance(spec, str):
        raise ConfigError(f"cameras {spec!r}: {valid}, as one string")
    if spec == "front":
        chosen: tuple[str, ...] = (FRONT,)
    elif spec == "ring":
        chosen = RING
    else:
        chosen = tuple(s.strip() for s in spec.split(","))
        if not all(chosen):
            raise ConfigError(f"cameras {spec!r}: an empty camera name; {valid}")
        twice = sorted({c for c in chosen if chosen.count(c) > 1})
        if twice:
            raise ConfigError(f"cameras {spec!r}: {', '.join(twice)} listed twice")
    unknown = [c for c in chosen if c not in names]
    if unknown:
        raise ConfigError(f"cameras {spec!r}: unknown camera {', '.join(unknown)}; {valid}")
    return chosen


def heading_deg(camera: PinholeCamera) -> int:
    """The yaw of the camera's optical axis in the ego frame, in whole degrees in
    (-180, 180] (positive to the left): the heading its mount is named for."""
    axis = camera.ego_SE3_cam.rotation[:, 2]
    deg = int(round(float(np.degrees(np.arctan2(axis[1], axis[0])))))
    return 180 if deg == -180 else deg


def trigger_offset_ns(camera: PinholeCamera, period_ns: int) -> int:
    """When `camera` fires after its sweep starts (see the module docstring): in [0, period)."""
    return int(round(period_ns * ((-heading_deg(camera)) % 360) / 360))
