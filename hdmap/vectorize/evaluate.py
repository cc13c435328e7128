"""Scoring vector elements against the log's own map, inside the observed area: of a
fused map (whole-map AP), and of single frames each made into a one-frame map by the same
fusion and export code (per-frame AP, the protocol of the field's benchmarks)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdmap.data.groundtruth import DRIVABLE, LANE_CLASSES, LANE_WHITE, LANE_YELLOW, PED_CROSSING
from hdmap.data.records import VectorMap
from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.geometry.se3 import SE3
from hdmap.geometry.trajectory import Trajectory
from hdmap.mapping.fusion import Fuser, FusionConfig, enough_evidence
from hdmap.mapping.tiles import TiledMap
from hdmap.vectorize.areas import cells_at, clipped
from hdmap.vectorize.elements import MapVectors
from hdmap.vectorize.extract import vectorize_raster
from hdmap.vectorize.lanegraph import LaneGraph, build_lane_graph
from hdmap.vectorize.lines import LaneReading, LineSettings
from hdmap.vectorize.metric import graph_lane_curves, lane_graph_score, pooled_vector_ap, truth_lane_curves
from hdmap.vectorize.truth import map_elements

# Which metric classes a map's layers can produce.
_SOURCES = {"lane_white": LANE_WHITE, "lane_yellow": LANE_YELLOW, "ped_crossing": PED_CROSSING, "road_edge": DRIVABLE}

MAX_FRAMES = 20  # frames scored per log by the per-frame AP: enough for a stable mean, cheap to vectorize


@dataclass(frozen=True)
class VectorPair:
    """A map's (or a frame's) elements and the truth, both clipped to its observed region.

    Attributes:
        predicted: the extracted elements.
        truth: the log map's elements of the classes the map can produce.
        observed_area_m2: the area of the region.
    """

    predicted: MapVectors
    truth: MapVectors
    observed_area_m2: float


@dataclass(frozen=True, eq=False)
class BevFrame:
    """One frame's BEV as it is fused (`Fuser.add`'s arguments), kept to score it alone.

    Attributes:
        index: position of the frame in its sequence.
        probabilities: (C, H, W) float32 class probabilities on the BevGrid.
        visible: (H, W) bool, cells inside the camera's field of view.
        city_SE3_cam: the camera pose.
        timestamp_ns: the frame's time.
    """

    index: int
    probabilities: np.ndarray
    visible: np.ndarray
    city_SE3_cam: SE3
    timestamp_ns: int


def metric_classes(layers: tuple[str, ...]) -> tuple[str, ...]:
    """The metric classes (`hdmap.vectorize.metric.CLASSES`) a map of `layers` can produce."""
    return tuple(cls for cls, layer in _SOURCES.items() if layer in layers)


def sampled_frames(count: int, every: int = 1, max_frames: int = MAX_FRAMES) -> list[int]:
    """Sequence indices of at most `max_frames` frames evenly spaced among the `count`
    frames `Sequence.frames(every=every)` visits, first and last included."""
    positions = np.unique(np.linspace(0, count - 1, min(max_frames, count)).round().astype(int))
    return [int(k) * every for k in positions]


def map_pair(raster: MapRaster, truth: MapVectors, vectors: MapVectors | None = None,
             settings: LineSettings | LaneReading | None = None) -> VectorPair:
    """`raster`'s elements (`vectors`, extracted with `settings` when not given) and the
    map's (`truth`, of `map_elements`), both clipped to the raster's observed region; truth
    of classes the raster has no layer for is left out."""
    keep = metric_classes(raster.classes)
    if "lane_white" not in keep and "lane_yellow" not in keep:
        truth = MapVectors([], truth.crossings, truth.road_edges)
    if "ped_crossing" not in keep:
        truth = MapVectors(truth.lane_lines, [], truth.road_edges)
    region = raster.observed_region
    vectors = vectors if vectors is not None else vectorize_raster(raster, settings)
    return VectorPair(clipped(vectors, region), clipped(truth, region, edges=True), region.area)


def score_pairs(pairs: list[VectorPair], classes: tuple[str, ...]) -> dict[str, Any]:
    """`hdmap.vectorize.metric.pooled_vector_ap` of `pairs` for the metric `classes`,
    plus `observed_area_m2`, the pairs' regions summed."""
    result = pooled_vector_ap([(p.predicted, p.truth) for p in pairs], classes=classes)
    result["observed_area_m2"] = round(sum(p.observed_area_m2 for p in pairs), 1)
    return result


def map_vector_ap(raster: MapRaster, vector_map: VectorMap, vectors: MapVectors | None = None,
                  truth: MapVectors | None = None) -> dict[str, Any]:
    """Whole-map Chamfer AP (`hdmap.vectorize.metric.vector_ap`) of `raster`'s elements
    (`vectors`, extracted when not given) against `vector_map` (`truth`: its
    `map_elements`, built when not given), both clipped to the observed region. Classes
    the raster has no layer for are left out."""
    truth = truth if truth is not None else map_elements(vector_map)
    return score_pairs([map_pair(raster, truth, vectors)], metric_classes(raster.classes))


def observed_raster(tiled_map: TiledMap, config: FusionConfig) -> MapRaster | None:
    """`MapRaster.from_map`, or None where no cell has enough evidence (nothing to score)."""
    if not any(enough_evidence(t.weight, t.count, config).any() for t in tiled_map.tiles.values()):
        return None
    return MapRaster.from_map(tiled_map, config)


def frame_pair(frame: BevFrame, classes: tuple[str, ...], truth: MapVectors, config: FusionConfig,
               settings: LineSettings | LaneReading | None = None, views: dict | None = None) -> VectorPair:
    """One frame made into a one-frame map (fused with `config` and vectorised with
    `settings`, as the whole map is) and `map_pair` of it against `truth` (`map_elements`).
    A frame without a cell of enough evidence observed nothing: its pair is empty.
    `views`: the fusion's view cache, shared by the frames of one camera (`Fuser`)."""
    fuser = Fuser.new_map(classes, config, views=views)
    fuser.add(frame.probabilities, frame.visible, frame.city_SE3_cam, frame.timestamp_ns)
    raster = observed_raster(fuser.map, config)
    return VectorPair(MapVectors(), MapVectors(), 0.0) if raster is None else map_pair(raster, truth, settings=settings)


def frame_pairs(frames: list[BevFrame], classes: tuple[str, ...], truth: MapVectors,
                config: FusionConfig,
                settings: LineSettings | LaneReading | None = None) -> list[VectorPair]:
    """`frame_pair` of each frame."""
    views: dict = {}
    return [frame_pair(frame, classes, truth, config, settings, views) for frame in frames]


def frame_vector_ap(frames: list[BevFrame], classes: tuple[str, ...], vector_map: VectorMap,
                    config: FusionConfig, truth: MapVectors | None = None,
                    settings: LineSettings | LaneReading | None = None) -> dict[str, Any]:
    """Per-frame Chamfer AP: `frame_pairs` pooled (`hdmap.vectorize.metric.pooled_vector_ap`).

    Args:
        frames: the frames scored (e.g. those of `sampled_frames`).
        classes: the layers of their probabilities.
        vector_map: the log's map.
        config: the fusion parameters of the whole map.
        truth: `map_elements(vector_map)` where the caller has it (built when not given).
        settings: lane-line extraction of the whole map (`LaneReading`, or one `LineSettings`; defaults if None).

    Returns:
        The keys of `map_vector_ap` (`observed_area_m2` summed over the frames), plus
        `frames` (`frames_scored`).
    """
    truth = truth if truth is not None else map_elements(vector_map)
    return score_frames(frame_pairs(frames, classes, truth, config, settings), [f.index for f in frames], classes)


def score_frames(pairs: list[VectorPair], indices: list[int], classes: tuple[str, ...]) -> dict[str, Any]:
    """`frame_vector_ap`'s result from the frames' pairs (`frame_pair`) and their indices."""
    result = score_pairs(pairs, metric_classes(classes))
    result["frames"] = {"count": len(indices), "indices": list(indices)}
    return result


def frames_scored(frames: list[BevFrame]) -> dict[str, Any]:
    """Which frames a per-frame AP scored: {"count", "indices"}."""
    return {"count": len(frames), "indices": [f.index for f in frames]}


ROUTE_REACH_M = 25.0   # how far from a lanelet a drive's end pose may lie: the camera maps the road ahead of it


def lane_graph_of(raster: MapRaster, vectors: MapVectors | None,
                  trajectories: list[np.ndarray] | None = None) -> LaneGraph | None:
    """The lane graph (`hdmap.vectorize.lanegraph`) of a map with lane-line layers and its
    vector elements, directions from the drives' `trajectories`, lanes carried on to the
    edge of its observed region; None for a map without lane lines."""
    if vectors is None or not set(LANE_CLASSES.values()) & set(raster.classes):
        return None
    drivable = None
    if DRIVABLE in raster.classes:
        above = raster.mask(DRIVABLE)
        transform = raster.city_transform()

        def drivable(xy: np.ndarray) -> np.ndarray:
            rows, cols, inside = cells_at(np.asarray(xy, np.float64).reshape(-1, 2), transform, above.shape)
            out = np.zeros(len(rows), bool)
            out[inside] = above[rows[inside], cols[inside]]
            return out

    return build_lane_graph(vectors, trajectories, raster.observed_region, drivable)


def lane_graph_summary(raster: MapRaster, graph: LaneGraph, vector_map: VectorMap | None = None,
                       osm: Path | None = None, georef: GeoReference | None = None,
                       trajectory: Trajectory | None = None) -> dict[str, Any]:
    """What a build says of its lane graph: lanelet counts, the rules that gave their
    directions, its score against the log's lanes on the observed area
    (`hdmap.vectorize.metric.lane_graph_score`, None without a map), and the vehicle route
    along the drive in the written `osm` file read back with lanelet2 (lanelet ids, from the
    lanelet at or within `ROUTE_REACH_M` of the first pose to the one at the last; None
    where there is none; absent without the file)."""
    rules: dict[str, int] = {}
    for lane in graph.lanes:
        rules[lane.rule] = rules.get(lane.rule, 0) + 1
    out: dict[str, Any] = {"lanelets": len(graph.lanes),
                           "junction_lanelets": sum(lane.turn_direction is not None for lane in graph.lanes),
                           "direction_rules": dict(sorted(rules.items()))}
    if vector_map is not None:
        out["score"] = lane_graph_score(graph_lane_curves(graph), truth_lane_curves(vector_map),
                                        raster.observed_region)
    if osm is not None and georef is not None and trajectory is not None:
        from hdmap.export import lanelet2_check

        llmap, _ = lanelet2_check.load(osm, georef)
        rules_ll = lanelet2_check.vehicle_rules()
        out["route"] = lanelet2_check.drive_route(llmap, lanelet2_check.routing_graph(llmap, rules_ll), rules_ll,
                                                  trajectory, ROUTE_REACH_M)
        out["route_reach_m"] = ROUTE_REACH_M
    return out
