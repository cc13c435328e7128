"""Junction curves: cubic Beziers that turn from one lane into another (their handles, their points).

Shared by the simulator's junction lanes (hdmap.data.simulate.topology) and the lane graph's
junction lanelets (hdmap.vectorize.lanegraph), so the truth and the graph bend alike.
"""

from __future__ import annotations

import numpy as np


def corner_handles(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray,
                   share: float) -> tuple[float, float] | None:
    """Handle lengths of a cubic Bezier from `p0` leaving along unit `d0` to `p1` arriving
    along unit `d1`: `share` of the way to the corner `q` where the two lines meet (ahead of
    `p0`, behind `p1`, within two chords; 2/3 gives the quadratic curve with control point
    `q`, which stays in the triangle of the three points), a tenth of the chord at least (a
    handle of nothing leaves the end's direction open). None where the lines are nearly
    parallel or meet elsewhere (a lane shifted sideways): the caller's own curve then."""
    chord = float(np.linalg.norm(p1 - p0))
    det = d0[0] * d1[1] - d0[1] * d1[0]
    if abs(det) <= 0.05:
        return None
    r = p1 - p0   # p0 + a d0 = p1 - b d1
    a, b = (r[0] * d1[1] - r[1] * d1[0]) / det, (d0[0] * r[1] - d0[1] * r[0]) / det
    if not (0 < a < 2 * chord and 0 < b < 2 * chord):
        return None
    return max(share * a, chord / 10), max(share * b, chord / 10)


def bernstein(t: np.ndarray) -> np.ndarray:
    """(N, 4) cubic Bernstein weights at parameters `t` (N,): a cubic Bezier's points are
    these @ its (4, 2) control points."""
    t = np.asarray(t, np.float64).reshape(-1, 1)
    return np.hstack([(1 - t) ** 3, 3 * (1 - t) ** 2 * t, 3 * (1 - t) * t**2, t**3])


__all__ = ["bernstein", "corner_handles"]
