"""Whole-map vector AP of maps fused from ground-truth BEVs, and its place in summary.json."""

from __future__ import annotations

import json

import numpy as np

from hdmap.build import BuildOptions, build_sequence
from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.export.raster import MapRaster
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.vectorize.evaluate import map_vector_ap


def test_groundtruth_bevs_of_a_simulated_log_give_a_near_perfect_vector_map(sim_log):
    sequence = open_sequence(sim_log)
    classes = class_set("hdmap")
    fuser = Fuser.new_map(tuple(c.name for c in classes), FusionConfig())
    for frame, labels in labelled_frames(sequence, classes, every=2):
        fuser.add(labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam, frame.timestamp_ns)
    result = map_vector_ap(MapRaster.from_map(fuser.map, FusionConfig()), sequence.vector_map)
    assert set(result["classes"]) == {"lane_white", "lane_yellow", "ped_crossing", "road_edge"}
    assert result["classes"]["lane_white"]["truth"] > 0 and result["classes"]["road_edge"]["truth"] > 0
    assert result["mean_ap"] >= 0.9
    attrs = result["lane_attributes"]
    assert attrs["placement_m"] < 0.2 and attrs["color_accuracy"] == 1.0 and attrs["style_accuracy"] >= 0.9


def test_summary_reports_road_edge_ap_for_todays_class_set(sim_log, tmp_path):
    out = tmp_path / "out"
    build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", formats=("png",), every=2), progress=False)
    summary = json.loads((out / "summary.json").read_text())
    ap = summary["vector_ap"]
    assert set(ap["classes"]) == {"road_edge"}
    assert ap["mean_ap"] >= 0.9 and ap["thresholds_m"] == [0.5, 1.0, 1.5]
