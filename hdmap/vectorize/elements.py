"""Vector HD-map elements: lane lines, pedestrian crossings and road edges (city metres)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

LANE_STYLES = ("solid", "dashed", "double_solid", "double_dashed", "solid_dashed", "dashed_solid")
ROAD_EDGE = "road_edge"


@dataclass(frozen=True, eq=False)
class LaneLine:
    """A painted lane line.

    Attributes:
        points_m: (N, 2) float64 city x/y along the line (for double lines, their middle).
        color: "white" or "yellow".
        style: one of `LANE_STYLES` (Argoverse 2's mark types, spelled as in DESIGN.md).
        score: confidence in [0, 1] (mean fused probability along the paint; 1 for truth).
    """

    points_m: np.ndarray
    color: str
    style: str
    score: float = 1.0

    @property
    def cls(self) -> str:
        return f"lane_{self.color}"

    @property
    def is_double(self) -> bool:
        return self.style not in ("solid", "dashed")


@dataclass(frozen=True, eq=False)
class Crossing:
    """A pedestrian crossing: one connected painted area. Crossings that overlap (Argoverse
    2 draws the four crossings of a junction overlapping at the corners) are one area,
    with a hole in the middle when they close a ring.

    Attributes:
        polygon_m: (N, 2) float64 exterior ring, counter-clockwise, not closed.
        holes_m: (M, 2) interior rings, clockwise, not closed.
        score: confidence in [0, 1].
    """

    polygon_m: np.ndarray
    score: float = 1.0
    holes_m: tuple[np.ndarray, ...] = ()

    def polygon(self) -> shapely.Polygon:
        return shapely.Polygon(self.polygon_m, list(self.holes_m))

    def strips(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The crossing as strips, each as its two long sides ((2, 2) segments running the
        same way: Argoverse 2's edge1/edge2, a Lanelet2 crosswalk's bounds). A ring of
        crossings around a junction is cut into one strip per side of its hole: the part
        beyond each side of the hole's minimum rotated rectangle (corners go to both)."""
        poly = self.polygon()
        if not self.holes_m:
            return [_long_sides(poly)]
        hole = np.asarray(shapely.Polygon(self.holes_m[0]).minimum_rotated_rectangle.exterior.coords)[:4]
        centre = hole.mean(axis=0)
        far = 10.0 * float(np.ptp(np.asarray(self.polygon_m), axis=0).max() + 1.0)
        out = []
        for k in range(4):
            a, b = hole[k], hole[(k + 1) % 4]
            u = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
            n = np.array([-u[1], u[0]])
            if float(n @ (a - centre)) < 0:
                n = -n
            half = shapely.Polygon([a - far * u, b + far * u, b + far * u + far * n, a - far * u + far * n])
            for piece in getattr(poly.intersection(half), "geoms", [poly.intersection(half)]):
                if piece.geom_type == "Polygon" and piece.area >= 1.0:
                    out.append(_long_sides(piece))
        return out


def _long_sides(poly: shapely.Polygon) -> tuple[np.ndarray, np.ndarray]:
    box = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    sides = np.linalg.norm(box - np.roll(box, -1, axis=0), axis=1)
    k = int(np.argmax(sides[:2]))  # sides k and k + 2 are the long ones
    return np.stack([box[k], box[k + 1]]), np.stack([box[(k + 3) % 4], box[(k + 2) % 4]])


@dataclass(frozen=True, eq=False)
class RoadEdge:
    """A road edge: part of the boundary of the drivable area.

    Attributes:
        points_m: (N, 2) float64 city x/y.
        score: confidence in [0, 1].
    """

    points_m: np.ndarray
    score: float = 1.0


@dataclass(frozen=True, eq=False)
class MapVectors:
    """The vector elements of one map, in a deterministic order."""

    lane_lines: list[LaneLine] = field(default_factory=list)
    crossings: list[Crossing] = field(default_factory=list)
    road_edges: list[RoadEdge] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.lane_lines) + len(self.crossings) + len(self.road_edges)
