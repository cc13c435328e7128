"""An Argoverse 2 vector map as a routable Lanelet2 map (`hdmap convert LOG --to lanelet2`).

- Every lane segment is a lanelet whose id is the segment's id: VEHICLE lanes
  `subtype=road` (`participant:vehicle=yes`, `participant:bicycle=yes`: American roads
  admit both), BUS lanes `subtype=bus_lane` (`participant:vehicle:bus=yes`), BIKE lanes
  `subtype=bicycle_lane` (`participant:bicycle=yes`); all `location=urban`, `one_way=yes`
  (Argoverse 2 lanes have one direction), and lanes inside an intersection carry
  `turn_direction` (straight, left, right: `turn_direction`).
- Boundaries: a boundary stored by two lanes (Argoverse 2 stores a shared one twice, once
  reversed between opposite lanes) is one line string, used as it is by the lane it runs
  along and inverted by the lane it runs against: neighbours in one direction share the
  same line string in the same direction, which is how Lanelet2 finds `leftOf`/`rightOf`
  and lane changes. Boundary end points within `CORNER_M` are one point, so a lane and its
  successor share their end points by identity (Lanelet2's `follows` compares the point
  objects).
- Line types from the mark types (`hdmap.data.records.LaneMark`): `type=line_thin` with
  `subtype` solid, dashed, solid_solid, dashed_solid, solid_dashed (`dashed_dashed` for a
  double dashed line, which Lanelet2's list lacks) and `color`; NONE (and marks of other
  colours) `type=virtual`. Lanelet2 reads lane changes from these: dashed both ways,
  dashed_solid to the right, solid_dashed to the left (seen along the line string), solid,
  solid_solid and virtual none.
- Crossings: crosswalk lanelets (`subtype=crosswalk`, `one_way=no`) whose bounds are
  Argoverse 2's `edge1`/`edge2` (`type=virtual`), both running the same way.
- Heights are the map's z; x/y are city metres, the local frame of a `UtmProjector` at the
  city origin (`hdmap.export.lanelet2.projector`), so the file carries WGS84 positions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hdmap.data.records import LaneMark, VectorMap
from hdmap.errors import ConfigError, FormatError, MissingFileError
from hdmap.export.lanelet2 import SUBTYPES, write_lanelet_map
from hdmap.geometry.geo import GeoReference
from hdmap.vectorize.lanegraph import segment_centerline, turn_direction

CORNER_M = 0.05        # boundary end points this close are one point (Lanelet2's validator warns below 5 cm)

LANE_TAGS = {
    "VEHICLE": {"subtype": "road", "participant:vehicle": "yes", "participant:bicycle": "yes"},
    "BUS": {"subtype": "bus_lane", "participant:vehicle:bus": "yes"},
    "BIKE": {"subtype": "bicycle_lane", "participant:bicycle": "yes"},
}


def line_tags(mark_type: str) -> dict[str, str]:
    """Lanelet2 line-string tags of an Argoverse 2 mark type."""
    mark = LaneMark.parse(mark_type)
    if mark is None:
        return {"type": "virtual"}
    return {"type": "line_thin", "subtype": SUBTYPES[mark.style], "color": mark.color}


@dataclass(frozen=True, eq=False)
class ConvertedMap:
    """A vector map as Lanelet2 primitives.

    Attributes:
        lanelet_map: the `lanelet2.core.LaneletMap`.
        lanelets: lane segment id -> its lanelet.
        crosswalks: the crosswalk lanelets, in the order of the map's crossings.
        shared_boundaries: line strings that bound two lanelets or more.
    """

    lanelet_map: object
    lanelets: dict[int, object]
    crosswalks: list[object]
    shared_boundaries: int

    def counts(self) -> dict[str, int]:
        subtypes: dict[str, int] = {}
        for ll in self.lanelets.values():
            subtypes[ll.attributes["subtype"]] = subtypes.get(ll.attributes["subtype"], 0) + 1
        return {"lanelets": len(self.lanelets), **dict(sorted(subtypes.items())), "crosswalks": len(self.crosswalks),
                "line_strings": len(self.lanelet_map.lineStringLayer), "shared_boundaries": self.shared_boundaries}


class _Builder:
    """The points of every boundary, those within `CORNER_M` of each other (transitively)
    one point object, and line strings made once and handed out by identity."""

    def __init__(self, first_id: int, polylines: list[np.ndarray]):
        from lanelet2.core import Point3d

        xyz = np.concatenate(polylines) if polylines else np.zeros((0, 3))
        groups = np.arange(len(xyz))
        for a, b in sorted(cKDTree(xyz[:, :2]).query_pairs(CORNER_M)) if len(xyz) > 1 else []:
            ga, gb = groups[a], groups[b]
            if ga != gb:
                groups[groups == max(ga, gb)] = min(ga, gb)
        self._next = first_id
        made: dict[int, object] = {}
        for g in groups:   # each group's point at its first member's position, ids in input order
            if int(g) not in made:
                made[int(g)] = Point3d(self.new_id(), *map(float, xyz[g]))
        points = [made[int(g)] for g in groups]
        bounds = np.cumsum([0] + [len(p) for p in polylines])
        self._polylines = [points[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
        self._lines: dict[tuple[int, ...], object] = {}
        self.shared: set[int] = set()

    def new_id(self) -> int:
        self._next += 1
        return self._next - 1

    def line(self, index: int, tags: dict[str, str]):
        """The line string of polyline number `index`: the one made for the same points
        before (inverted if they ran the other way), else a new one with `tags`."""
        from lanelet2.core import AttributeMap, LineString3d

        points = [p for k, p in enumerate(self._polylines[index]) if k == 0 or p.id != self._polylines[index][k - 1].id]
        key = tuple(p.id for p in points)
        if len(key) < 2:
            raise ValueError("a boundary shorter than CORNER_M")
        for candidate, inverted in ((key, False), (key[::-1], True)):
            if candidate in self._lines:
                self.shared.add(self._lines[candidate].id)
                return self._lines[candidate].invert() if inverted else self._lines[candidate]
        self._lines[key] = LineString3d(self.new_id(), points, AttributeMap(tags))
        return self._lines[key]


def convert_vector_map(vector_map: VectorMap) -> ConvertedMap:
    """The Lanelet2 map of an Argoverse 2 vector map (see the module's description).

    Raises:
        FormatError: a lane boundary or crossing edge is shorter than `CORNER_M`.
    """
    from lanelet2.core import AttributeMap, Lanelet, LaneletMap

    lanes = sorted(vector_map.lane_segments, key=lambda s: s.id)
    crossings = [crosswalk_bounds(np.asarray(e1, np.float64), np.asarray(e2, np.float64))
                 for e1, e2 in vector_map.pedestrian_crossings]
    polylines = [np.asarray(b, np.float64).reshape(-1, 3)
                 for pair in [(s.left_boundary_m, s.right_boundary_m) for s in lanes] + crossings for b in pair]
    builder = _Builder(max([s.id for s in lanes], default=0) + 1, polylines)
    out = LaneletMap()
    lanelets = {}
    try:
        for i, lane in enumerate(lanes):
            left = builder.line(2 * i, line_tags(lane.left_mark_type))
            right = builder.line(2 * i + 1, line_tags(lane.right_mark_type))
            tags = {"type": "lanelet", **LANE_TAGS.get(lane.lane_type.upper(), LANE_TAGS["VEHICLE"]),
                    "location": "urban", "one_way": "yes"}
            if lane.is_intersection:
                tags["turn_direction"] = turn_direction(segment_centerline(lane))
            lanelets[lane.id] = Lanelet(lane.id, left, right, AttributeMap(tags))
            out.add(lanelets[lane.id])
        crosswalks = []
        for k in range(len(crossings)):
            bounds = [builder.line(2 * len(lanes) + 2 * k + j, {"type": "virtual"}) for j in (0, 1)]
            crosswalks.append(Lanelet(builder.new_id(), *bounds, AttributeMap(
                {"type": "lanelet", "subtype": "crosswalk", "location": "urban", "one_way": "no"})))
            out.add(crosswalks[-1])
    except ValueError as err:
        raise FormatError(f"{vector_map.source}: {err} ({CORNER_M} m): expected lanes and crossings "
                          "with ends apart") from err
    return ConvertedMap(out, lanelets, crosswalks, len(builder.shared))


def crosswalk_bounds(edge1: np.ndarray, edge2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A crossing's two edges as (left, right) bounds running the same way."""
    if np.dot(edge1[-1, :2] - edge1[0, :2], edge2[-1, :2] - edge2[0, :2]) < 0:
        edge2 = edge2[::-1]
    d = edge1[-1, :2] - edge1[0, :2]
    offset = edge1[:, :2].mean(axis=0) - edge2[:, :2].mean(axis=0)
    return (edge1, edge2) if d[0] * offset[1] - d[1] * offset[0] > 0 else (edge2, edge1)


def write_converted(vector_map: VectorMap, path: Path, georef: GeoReference) -> ConvertedMap:
    """Convert `vector_map` and write it to `path` (OSM XML, via a temporary file).

    Raises:
        OutputError: lanelet2 could not write the file.
    """
    converted = convert_vector_map(vector_map)
    write_lanelet_map(converted.lanelet_map, Path(path), georef)
    return converted


def convert_log(log: Path, out: Path, origin: tuple[float, float] | None = None) -> dict:
    """Write the vector map of the Argoverse 2 log `log` to `out` as Lanelet2, read the file
    back with lanelet2 and say what a Lanelet2 user finds in it.

    Args:
        log: an Argoverse 2 log folder (its `map/log_map_archive_*.json`; its poses, where
            present, give the drive whose route is looked up).
        out: the OSM file to write.
        origin: (lat, lon) of the city origin, for a city without a known one (a simulated log).

    Returns:
        `counts` (`ConvertedMap.counts`); `successor_links` (the map's successor links between
        lanelets a vehicle may pass) and `following` (those that are `following` relations in
        lanelet2's vehicle routing graph of the file); `lane_changes` (the graph's left and
        right relations); `drive_route` (lanelet ids from the first pose to the last, None
        without one or without poses); `errors` and `warnings` (`lanelet2_check.validate`, by check).

    Raises:
        MissingFileError: the log has no map archive.
        FormatError, CorruptFileError: the map archive is damaged.
        ConfigError: the city has no known origin and none was given.
        OutputError: the file could not be written.
    """
    from hdmap.data import argoverse2
    from hdmap.export import lanelet2_check

    log, out = Path(log), Path(out)
    map_file = argoverse2.find_map_file(log)
    if map_file is None:
        raise MissingFileError(f"{log}: no map/log_map_archive_*.json; expected an Argoverse 2 log with its map")
    city = argoverse2.map_city(map_file)
    georef = GeoReference.from_origin(*origin) if origin else GeoReference.for_city(city or "")
    if georef is None:
        raise ConfigError(f"{map_file}: city {city!r} has no known origin; pass --origin LAT,LON")
    vector_map = argoverse2.read_vector_map(map_file)
    converted = write_converted(vector_map, out, georef)
    llmap, issues = lanelet2_check.load(out, georef)
    rules = lanelet2_check.vehicle_rules()
    graph = lanelet2_check.routing_graph(llmap, rules)
    issues += lanelet2_check.validate(llmap, graph)
    passable = {ll.id: ll for ll in llmap.laneletLayer if rules.canPass(ll)}
    links = [(s.id, j) for s in vector_map.lane_segments for j in s.successors if s.id in passable and j in passable]
    following = {i: {ll.id for ll in graph.following(passable[i])} for i, _ in links}
    route = None
    if (log / argoverse2.POSES_FILE).is_file():
        route = lanelet2_check.drive_route(llmap, graph, rules, argoverse2.read_trajectory(log))
    by_check: dict[str, dict[str, int]] = {"error": {}, "warning": {}}
    for issue in issues:
        by_check[issue.severity][issue.check] = by_check[issue.severity].get(issue.check, 0) + 1
    return {"file": str(out), "city": city, "epsg": georef.epsg, "counts": converted.counts(),
            "successor_links": len(links), "following": sum(j in following[i] for i, j in links),
            "lane_changes": sum(len(graph.lefts(ll)) + len(graph.rights(ll)) for ll in passable.values()),
            "drive_route": route, "errors": by_check["error"], "warnings": by_check["warning"]}
