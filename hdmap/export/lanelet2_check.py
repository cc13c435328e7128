"""What a Lanelet2 user finds in a written map: its validation issues, its routing graph
for vehicles, and the route along a drive.

The Python bindings of lanelet2 (1.2) lack `lanelet2_validation`, so `validate` runs its
checks here, with its names, severities and thresholds: `mapping.duplicated_points` and
`routing_graph.routing_graph_is_valid` are errors; `mapping.mandatory_tags`,
`mapping.bool_tags`, `mapping.unknown_tags`, `mapping.unknown_tag_value`,
`mapping.curvature_too_big` (a bound's curvature above 0.5 1/m) and
`mapping.points_too_close` (points closer than 5 cm) warnings. Loading issues (what
`lanelet2.io.loadRobust` reports) are errors too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdmap.errors import CorruptFileError
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.trajectory import Trajectory

MAX_CURVATURE_PER_M = 0.5
MIN_POINT_DISTANCE_M = 0.05
HEADING_TOLERANCE_DEG = 60.0   # a pose lies in a lanelet it drives along, not across

_BOOL_TAGS = ("one_way", "dynamic", "lane_change", "participant", "fallback", "temporary")
_KNOWN_TAGS = {
    "point": ("ele", "type", "subtype"),
    "line": ("type", "subtype", "lane_change", "width", "height", "temporary", "color"),
    "lanelet": ("type", "subtype", "one_way", "name", "region", "speed_limit", "location", "participant"),
}
_MANDATORY = {"line": ("type",), "lanelet": ("type", "subtype", "location")}
_LINE_SUBTYPES = ("dashed", "dashed_solid", "solid", "solid_dashed", "solid_solid")
_KNOWN_VALUES = {
    "line": {"type": ("arrow", "bike_marking", "bump", "curbstone", "door", "fence", "gate", "guard_rail",
                      "jersey_barrier", "keepout", "lift_gate", "line_thick", "line_thin", "pedestrian_marking", "rail",
                      "road_border", "stop_line", "symbol", "traffic_light", "traffic_sign", "trajectory", "virtual",
                      "visualization", "wall", "zebra", "zig-zag"),
             "line_thinsubtype": _LINE_SUBTYPES, "line_thicksubtype": _LINE_SUBTYPES, "virtualsubtype": ()},
    "lanelet": {"type": ("lanelet",),
                "subtype": ("bicycle_lane", "bus_lane", "crosswalk", "emergency_lane", "highway", "play_street", "rail",
                            "road", "shared_walkway", "stairs", "walkway"),
                "location": ("nonurban", "private", "urban")},
}
_BOOLS = ("yes", "no", "true", "false", "1", "0")


@dataclass(frozen=True)
class Issue:
    """One finding of `validate`: severity ("error" or "warning"), the check's name, the
    primitive's kind and id, and what is wrong."""

    severity: str
    check: str
    primitive: str
    id: int
    message: str


def load(path: Path, georef: GeoReference) -> tuple[object, list[Issue]]:
    """(the map, the issues lanelet2 met loading it) of an OSM file in the city frame.

    Raises:
        CorruptFileError: lanelet2 could not read the file at all.
    """
    from lanelet2.io import loadRobust

    from hdmap.export.lanelet2 import projector

    try:
        llmap, errors = loadRobust(str(path), projector(georef))
    except RuntimeError as err:
        raise CorruptFileError(f"{path}: not a Lanelet2 map lanelet2 can read ({err})") from err
    return llmap, [Issue("error", "io.load", "map", 0, str(e)) for e in errors]


def vehicle_rules():
    """Lanelet2's German traffic rules for vehicles (its only generic country rules)."""
    from lanelet2.traffic_rules import Locations, Participants, create

    return create(Locations.Germany, Participants.Vehicle)


def routing_graph(llmap, rules=None):
    """The `lanelet2.routing.RoutingGraph` of `llmap` for `rules` (vehicles if None)."""
    from lanelet2.routing import RoutingGraph

    return RoutingGraph(llmap, rules if rules is not None else vehicle_rules())


def validate(llmap, graph=None) -> list[Issue]:
    """The issues lanelet2_validation's checks find in `llmap` (see the module's
    description); `graph`: its vehicle routing graph where the caller has it."""
    issues = []
    for ls in llmap.lineStringLayer:
        ids = [p.id for p in ls]
        if any(a == b for a, b in zip(ids, ids[1:], strict=False)):
            issues.append(Issue("error", "mapping.duplicated_points", "line_string", ls.id,
                                "holds a point twice in succession"))
        issues += _tag_issues(ls.attributes, "line", ls.id)
    for ll in llmap.laneletLayer:
        issues += _tag_issues(ll.attributes, "lanelet", ll.id)
        for bound in (ll.leftBound, ll.rightBound):
            xy = np.array([[p.x, p.y] for p in bound])
            for k in np.flatnonzero(np.abs(_curvatures(xy)) > MAX_CURVATURE_PER_M):
                issues.append(Issue("warning", "mapping.curvature_too_big", "lanelet", ll.id,
                                    f"curvature at point {bound[int(k) + 1].id} is above {MAX_CURVATURE_PER_M} 1/m"))
    points = list(llmap.pointLayer)
    for p in points:
        issues += _tag_issues(p.attributes, "point", p.id)
    if len(points) > 1:
        from scipy.spatial import cKDTree

        xyz = np.array([[p.x, p.y, p.z] for p in points])
        tree = cKDTree(xyz[:, :2])
        _, nearest = tree.query(xyz[:, :2], k=2)
        for i, j in enumerate(nearest[:, 1]):
            if np.linalg.norm(xyz[i] - xyz[j]) < MIN_POINT_DISTANCE_M:
                issues.append(Issue("warning", "mapping.points_too_close", "point", points[i].id,
                                    f"closer than {MIN_POINT_DISTANCE_M} m to point {points[int(j)].id}"))
    graph = graph if graph is not None else routing_graph(llmap)
    issues += [Issue("error", "routing_graph.routing_graph_is_valid", "routing_graph", 0, str(e))
               for e in graph.checkValidity(False)]
    return issues


def _curvatures(xy: np.ndarray) -> np.ndarray:
    """Curvature of the circle through each three successive points (N - 2,)."""
    if len(xy) < 3:
        return np.zeros(0)
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    sides = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1) * np.linalg.norm(c - a, axis=1)
    return np.divide(2 * cross, sides, out=np.zeros(len(cross)), where=sides > 0)


def _tag_issues(attributes, kind: str, element_id: int) -> list[Issue]:
    tags = {k: attributes[k] for k in attributes.keys()}
    out = [Issue("warning", "mapping.mandatory_tags", kind, element_id, f"should have a {t} attribute")
           for t in _MANDATORY.get(kind, ()) if t not in tags]
    for key, value in tags.items():
        if not any(key.startswith(t) for t in _KNOWN_TAGS[kind]):
            out.append(Issue("warning", "mapping.unknown_tags", kind, element_id, f"{key} is not a known lanelet2 tag"))
        if any(key.startswith(t) for t in _BOOL_TAGS) and value.lower() not in _BOOLS:
            out.append(Issue("warning", "mapping.bool_tags", kind, element_id, f"{key}={value} is not a bool"))
        lookup = tags.get("type", "") + key if key == "subtype" and "type" in tags else key
        known = _KNOWN_VALUES.get(kind, {}).get(lookup)
        if known is not None and value not in known:
            out.append(Issue("warning", "mapping.unknown_tag_value", kind, element_id,
                             f"{value} is not a known value for {key}"))
    return out


def lanelets_at(llmap, rules, xy: np.ndarray, heading_rad: float, reach_m: float = 0.0) -> list:
    """The lanelets `rules` may pass that hold the point `xy` (or, where none does, lie
    within `reach_m` of it) and run within `HEADING_TOLERANCE_DEG` of `heading_rad` there,
    the nearest first, then the closest in heading."""
    from lanelet2.core import BasicPoint2d
    from lanelet2.geometry import findWithin2d

    point = BasicPoint2d(float(xy[0]), float(xy[1]))
    found = []
    for distance, ll in findWithin2d(llmap.laneletLayer, point, float(reach_m)):
        if not rules.canPass(ll):
            continue
        centre = np.array([[p.x, p.y] for p in ll.centerline])
        k = int(np.argmin(np.linalg.norm(centre - xy, axis=1)))
        d = centre[min(k + 1, len(centre) - 1)] - centre[max(k - 1, 0)]
        off = abs((np.arctan2(d[1], d[0]) - heading_rad + np.pi) % (2 * np.pi) - np.pi)
        if np.degrees(off) <= HEADING_TOLERANCE_DEG:
            found.append((round(float(distance), 3), off, ll.id, ll))
    if found and found[0][0] == 0.0:
        found = [f for f in found if f[0] == 0.0]
    return [ll for *_, ll in sorted(found, key=lambda f: f[:3])]


def drive_route(llmap, graph, rules, trajectory: Trajectory, reach_m: float = 0.0) -> list[int] | None:
    """Lanelet ids of the shortest route (lane changes included) from a lanelet holding
    the drive's first pose to one holding its last (`lanelets_at`, within `reach_m` where
    none holds it), or None when there is none."""
    ends = []
    for k in (0, -1):
        pose = trajectory.at(int(trajectory.timestamps_ns[k]))
        ends.append(lanelets_at(llmap, rules, pose.translation[:2], pose.yaw_rad, reach_m))
    for start in ends[0]:
        for end in ends[1]:
            if start.id == end.id:
                return [start.id]
            route = graph.getRoute(start, end, 0, True)
            if route is not None:
                return [ll.id for ll in route.shortestPath()]
    return None
