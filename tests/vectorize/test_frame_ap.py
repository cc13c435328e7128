"""Per-frame vector AP: single frames made into one-frame maps, pooled; in summary.json."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from rasterio.errors import NotGeoreferencedWarning

from hdmap.build import BuildOptions, build_sequence
from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.mapping.fusion import FusionConfig
from hdmap.vectorize.evaluate import MAX_FRAMES, BevFrame, frame_pairs, frame_vector_ap, map_elements, sampled_frames

HDMAP_CLASSES = tuple(c.name for c in class_set("hdmap"))


@pytest.fixture(scope="module")
def sim_frames(sim_log) -> tuple[list[BevFrame], object]:
    """The sampled frames of the simulated log with ground-truth BEVs of the "hdmap"
    classes, and the log's map."""
    sequence = open_sequence(sim_log)
    sampled = set(sampled_frames(sequence.count()))
    frames = [BevFrame(frame.index, labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam,
                       frame.timestamp_ns)
              for frame, labels in labelled_frames(sequence, class_set("hdmap")) if frame.index in sampled]
    return frames, sequence.vector_map


def test_sampled_frames_are_evenly_spaced_bounded_and_on_the_every_grid():
    assert sampled_frames(60) == [0, 3, 6, 9, 12, 16, 19, 22, 25, 28, 31, 34, 37, 40, 43, 47, 50, 53, 56, 59]
    assert len(sampled_frames(10_000)) == MAX_FRAMES
    assert sampled_frames(5, every=3) == [0, 3, 6, 9, 12]             # fewer frames than the cap: all of them
    assert sampled_frames(100, every=10, max_frames=3) == [0, 500, 990]
    assert sampled_frames(0) == []


def test_groundtruth_frames_score_high_against_their_own_truth(sim_frames):
    frames, vector_map = sim_frames
    result = frame_vector_ap(frames, HDMAP_CLASSES, vector_map, FusionConfig())
    assert result["frames"] == {"count": len(frames), "indices": [f.index for f in frames]}
    assert result["pairs"] == len(frames) == MAX_FRAMES
    assert set(result["classes"]) == {"lane_white", "lane_yellow", "ped_crossing", "road_edge"}
    assert all(v["truth"] > 0 for v in result["classes"].values())
    assert result["mean_ap"] > 0.8
    # Each frame is scored inside its own view (at most the 40 m x 40 m grid), not the map's.
    areas = [p.observed_area_m2 for p in frame_pairs(frames, HDMAP_CLASSES, map_elements(vector_map), FusionConfig())]
    assert all(100.0 < a < 1600.0 for a in areas)


def test_frames_that_predict_nothing_score_0_on_the_same_truth(sim_frames):
    frames, vector_map = sim_frames
    empty = [BevFrame(f.index, np.zeros_like(f.probabilities), f.visible, f.city_SE3_cam, f.timestamp_ns)
             for f in frames]
    result = frame_vector_ap(empty, HDMAP_CLASSES, vector_map, FusionConfig())
    truth = frame_vector_ap(frames, HDMAP_CLASSES, vector_map, FusionConfig())
    assert result["mean_ap"] == 0.0
    for cls, v in result["classes"].items():
        assert v["predicted"] == 0 and v["truth"] == truth["classes"][cls]["truth"]


def test_a_frame_that_sees_nothing_is_counted_but_scores_nothing(sim_frames):
    frames, vector_map = sim_frames
    f = frames[0]
    blind = BevFrame(f.index, f.probabilities, np.zeros_like(f.visible), f.city_SE3_cam, f.timestamp_ns)
    result = frame_vector_ap([blind], HDMAP_CLASSES, vector_map, FusionConfig())
    assert result["frames"]["count"] == 1 and result["mean_ap"] is None and result["observed_area_m2"] == 0.0


def test_build_summary_reports_the_per_frame_ap_beside_the_whole_map(sim_log, tmp_path):
    out = tmp_path / "out"
    build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", formats=("png",), every=3), progress=False)
    summary = json.loads((out / "summary.json").read_text())
    whole, frames = summary["vector_ap"], summary["per_frame_vector_ap"]
    assert set(frames) == set(whole) | {"frames"}
    assert set(frames["classes"]) == set(whole["classes"]) == {"road_edge"}   # the default class set
    assert frames["frames"]["indices"] == sampled_frames(open_sequence(sim_log).count(3), 3)
    assert frames["mean_ap"] > 0.8 and whole["mean_ap"] > 0.8
    assert frames["classes"]["road_edge"]["truth"] > whole["classes"]["road_edge"]["truth"]  # one set per frame


def test_a_model_build_reports_the_per_frame_ap_too(sim_log, tmp_path):
    # The per-frame AP is traced on an export thread beside the map's elements: rasterio
    # tracing both at once warned of a missing georeference (in 2 of 3 such builds). Any
    # such warning is caught here, but the one hdmap filters out (`hdmap.vectorize.areas`).
    with warnings.catch_warnings(record=True) as caught:
        warnings.filterwarnings("always", category=NotGeoreferencedWarning, append=True)
        summary = build_sequence(sim_log, tmp_path / "out", BuildOptions(every=10, formats=("png",)), progress=False)
    assert not [(w.filename, str(w.message)) for w in caught if issubclass(w.category, NotGeoreferencedWarning)]
    frames = summary["per_frame_vector_ap"]
    assert frames["frames"] == {"count": 4, "indices": [0, 10, 20, 30]}
    assert frames["classes"]["road_edge"]["predicted"] > 0 and 0.0 <= frames["mean_ap"] <= 1.0


def test_importing_the_tracer_traces_once_on_the_importing_thread():
    # GDAL >= 3.11 warns once, on a process's first trace, inside its driver lock; two
    # threads tracing first at once can deadlock there (rasterio issue 3611). The import
    # spends that first trace, so the export threads never make it.
    script = """
import threading
from rasterio import features
calls = []
real = features.shapes
def counted(*args, **kwargs):
    calls.append(threading.current_thread() is threading.main_thread())
    return real(*args, **kwargs)
features.shapes = counted
import hdmap.vectorize.areas
print(calls)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "[True]"


def test_the_rasterio_filter_hides_only_the_leaked_warning_of_rasterios_own_modules():
    # rasterio silences this warning of its in-memory datasets inside catch_warnings, which
    # is not thread-safe: from several threads it leaks from features or warp.
    from hdmap.vectorize.areas import quiet_rasterio_warnings

    leaked = "Dataset has no geotransform, gcps, or rpcs. The identity matrix will be returned."
    identity = "The given matrix is equal to Affine.identity or its flipped counterpart. GDAL may ignore ..."
    shown = {}
    for module in ("rasterio.features", "rasterio.warp", "hdmap.export.png"):
        with warnings.catch_warnings(record=True) as caught:
            warnings.resetwarnings()
            warnings.simplefilter("always")
            quiet_rasterio_warnings()
            for message in (leaked, identity, "another warning"):
                warnings.warn_explicit(message, NotGeoreferencedWarning, "x.py", 1, module=module)
        shown[module] = [str(w.message) for w in caught]
    assert shown == {"rasterio.features": ["another warning"], "rasterio.warp": ["another warning"],
                     "hdmap.export.png": [leaked, identity, "another warning"]}
