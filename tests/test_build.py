"""`build sequence` end to end: geometry with ground-truth BEVs, every export read back,
merging, and bad input."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rasterio
import rerun as rr
import shapely
import torch
from click.testing import CliRunner
from shapely.geometry import shape

from hdmap.build import BuildOptions, build_sequence, export_states, load_state
from hdmap.cli.main import cli
from hdmap.data import open_sequence
from hdmap.data.groundtruth import class_set, labelled_frames
from hdmap.errors import ConfigError, CorruptFileError, FormatError, MissingFileError
from hdmap.export.raster import MapRaster
from hdmap.geometry.geo import GeoReference
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.mapping.paint import IMAGE_PAINT
from hdmap.model import FTVP
from hdmap.model.checkpoint import save_checkpoint
from tests.conftest import AV2_LOG

ORIGIN = (40.44, -79.99)


@pytest.fixture(scope="module")
def built(sim_log, tmp_path_factory):
    out = tmp_path_factory.mktemp("build") / "map"
    summary = build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", origin=ORIGIN), progress=False)
    return out, summary


def test_groundtruth_build_reproduces_the_drivable_area(built):
    out, summary = built
    assert summary["frames"] == {"total": 40, "considered": 40, "used": 40, "skipped": 0, "skipped_by_kind": {}}
    assert summary["accuracy"]["drivable_iou"] >= 0.97
    assert summary["map"]["class_area_m2"]["drivable"] > 500
    assert json.loads((out / "summary.json").read_text())["accuracy"] == summary["accuracy"]
    assert not list(out.parent.glob(".*partial*"))


def test_geotiff_is_a_cog_in_utm_with_named_bands(built, sim_log):
    out, _ = built
    georef = GeoReference.from_origin(*ORIGIN)
    with rasterio.open(out / "map.tif") as src:
        assert src.crs.to_epsg() == 32617
        assert src.descriptions == ("drivable", "vehicle", "observations")
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.overviews(1) and src.profile["tiled"]
        assert np.isnan(src.nodata)
        drivable, count = src.read(1), src.read(3)
        transform = src.transform
    observed = np.isfinite(count)
    assert np.all(np.isnan(drivable[~observed])) and np.all(count[observed] >= 1)
    # Drivable cells sit inside the log's drivable polygons, in UTM.
    polygons = shapely.unary_union([shapely.Polygon(georef.city_to_utm(a[:, :2]))
                                    for a in open_sequence(sim_log).vector_map.drivable_areas])
    rows, cols = np.nonzero(observed & (np.nan_to_num(drivable) > 0.5))
    xs, ys = rasterio.transform.xy(transform, rows, cols)
    inside = shapely.contains_xy(polygons, np.asarray(xs), np.asarray(ys))
    assert inside.mean() > 0.99


def test_geojson_is_valid_wgs84(built):
    out, _ = built
    data = json.loads((out / "map.geojson").read_text())
    assert data["type"] == "FeatureCollection"
    kinds = {f["properties"]["class"] for f in data["features"]}
    assert kinds == {"drivable", "vehicle"}
    for feature in data["features"]:
        geom = shape(feature["geometry"])
        assert geom.is_valid and geom.geom_type == "Polygon"
        assert geom.exterior.is_ccw                                     # RFC 7946 winding
        lon, lat = geom.centroid.x, geom.centroid.y
        assert abs(lat - ORIGIN[0]) < 0.01 and abs(lon - ORIGIN[1]) < 0.01
    cars = [f for f in data["features"] if f["properties"]["class"] == "vehicle"]
    assert all(1.0 <= f["properties"]["area_m2"] for f in cars)


def test_png_map_and_xyz_tiles(built):
    out, _ = built
    import cv2

    image = cv2.imread(str(out / "map.png"))
    assert image is not None and image.shape[1] > 230
    index = json.loads((out / "tiles" / "index.json").read_text())
    assert index["scheme"] == "xyz" and index["crs"] == "EPSG:3857"
    z = index["zoom_max"]
    tiles = list((out / "tiles" / str(z)).glob("*/*.png"))
    assert len(tiles) > 0
    # The tile holding the origin's neighbourhood is where the slippy-map formula says.
    x_numbers = {int(p.parent.name) for p in tiles}
    lat, lon = ORIGIN
    n = 2 ** z
    expected_x = int((lon + 180) / 360 * n)
    assert min(x_numbers) - 3 <= expected_x <= max(x_numbers) + 3
    assert (out / "tiles" / str(index["zoom_min"])).is_dir()


def test_rrd_reads_back_with_rerun(built):
    out, _ = built
    reader = rr.chunk.RrdReader(out / "map.rrd")
    entities: dict[str, int] = {}
    for chunk in reader.stream().to_chunks():
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
    camera = "ring_front_center"
    for entity in ("/world/ego_vehicle", f"/world/ego_vehicle/{camera}", "/bev", f"/bev/{camera}", "/map/stitched",
                   "/world/map", "/world/trajectory", "/geo/trajectory"):
        assert entity in entities, entity
    assert entities[f"/bev/{camera}"] == 40           # one BEV per frame
    assert not any(e.startswith("/world/live") for e in entities)     # the growing map is for live streams
    assert reader.blueprints()


def test_merging_two_halves_of_a_log_equals_the_whole(sim_log, tmp_path):
    sequence = open_sequence(sim_log)
    classes = class_set("default")
    frames = list(labelled_frames(sequence, classes))
    config = FusionConfig()
    whole, first, second = (Fuser.new_map(("drivable", "vehicle"), config, city="SIM") for _ in range(3))
    for k, (frame, labels) in enumerate(frames):
        args = (labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam, frame.timestamp_ns)
        whole.add(*args)
        (first if k < len(frames) // 2 else second).add(*args)
    first.map.save(tmp_path / "a")
    second.map.save(tmp_path / "b")
    whole.map.save(tmp_path / "whole")
    export_states([tmp_path / "a", tmp_path / "b"], tmp_path / "merged", ("png",))
    merged, _ = load_state(tmp_path / "merged")
    reference, _ = load_state(tmp_path / "whole")
    assert set(merged.tiles) == set(reference.tiles)
    for key, tile in reference.tiles.items():
        np.testing.assert_allclose(merged.tiles[key].logodds, tile.logodds, atol=1e-4)
        np.testing.assert_array_equal(merged.tiles[key].count, tile.count)
        np.testing.assert_array_equal(merged.tiles[key].latest, tile.latest)


@pytest.mark.usefixtures("each_backend")
def test_model_build_with_a_checkpoint(sim_log, tmp_path, grid_model_config):
    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    save_checkpoint(weights, FTVP(grid_model_config), epoch=0, metrics={})
    out = tmp_path / "map"
    summary = build_sequence(sim_log, out, BuildOptions(weights=weights, every=8, formats=("png", "geotiff")),
                             progress=False)
    assert summary["frames"]["used"] == 5
    assert "per_frame" in summary and 0.0 <= summary["accuracy"]["drivable_iou"] <= 1.0
    assert summary["outputs"]["geotiff"]["crs"] is None          # a "SIM-5" city has no georeference
    assert sorted(p.name for p in out.iterdir()) == ["map.png", "map.tif", "map_state", "summary.json"]


def test_a_network_with_lane_lines_maps_the_paint_the_camera_sees(sim_log, tmp_path, grid_model_config):
    """Beside the network's layers the map holds `image_paint`: the camera's own view of the
    paint, high on the log's painted lines, low on the asphalt, whatever the (untrained)
    network says."""
    from dataclasses import replace

    from hdmap.data.groundtruth import map_class_shapes

    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    save_checkpoint(weights, FTVP(replace(grid_model_config, classes="hdmap")), epoch=0, metrics={})
    out = tmp_path / "map"
    summary = build_sequence(sim_log, out, BuildOptions(weights=weights, every=2, formats=("png",)), progress=False)
    assert summary["timings_s"]["image_paint"] > 0
    tiled_map, meta = load_state(out)
    assert tiled_map.classes == ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing", "image_paint")
    raster = MapRaster.from_map(tiled_map, FusionConfig())
    paint = raster.probabilities[raster.classes.index("image_paint")]
    vector_map = open_sequence(sim_log).vector_map
    painted = [g for name in ("lane_white", "lane_yellow") for g in map_class_shapes(vector_map, name)]
    lines = shapely.unary_union(painted)
    road = shapely.unary_union([shapely.Polygon(a[:, :2]) for a in vector_map.drivable_areas])
    rows, cols = np.nonzero(np.isfinite(paint) & (paint != 0.5))
    xs, ys = rasterio.transform.xy(raster.city_transform(), rows, cols)
    on_line = shapely.contains_xy(lines, np.asarray(xs), np.asarray(ys))
    off_paint = shapely.contains_xy(road.difference(lines.buffer(1.0)), np.asarray(xs), np.asarray(ys))
    assert on_line.sum() > 200 and off_paint.sum() > 10_000
    values = paint[rows, cols]
    assert np.median(values[on_line]) > 0.9
    assert np.median(values[off_paint]) < 0.1


def test_bad_weights_fail_cleanly(sim_log, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    out = tmp_path / "map"
    with pytest.raises(CorruptFileError, match="bad.pt"):
        build_sequence(sim_log, out, BuildOptions(weights=bad), progress=False)
    assert not out.exists() and not list(tmp_path.glob(".map*"))


def test_a_build_that_fails_in_its_loop_stops_its_threads_at_once(sim_log, tmp_path, monkeypatch):
    import threading

    add = Fuser.add

    def full_disk_on_the_third_frame(self, *args, **kwargs):
        if self.frames == 2:
            raise OSError(28, "No space left on device")
        return add(self, *args, **kwargs)

    monkeypatch.setattr(Fuser, "add", full_disk_on_the_third_frame)
    with pytest.raises(OSError, match="no space left") as caught:
        build_sequence(sim_log, tmp_path / "map", BuildOptions(bev_source="groundtruth", formats=("png",)),
                       progress=False)
    # While the error (and with it the build's frames) is still held, as a CLI or a test
    # runner holds it, the reader and the writer have already ended.
    assert caught.traceback
    assert [t.name for t in threading.enumerate() if t.name in ("hdmap-reader", "hdmap-writer")] == []
    assert not (tmp_path / "map").exists()


def test_empty_log_and_missing_log(sim_log, tmp_path):
    empty = tmp_path / "empty"
    shutil.copytree(sim_log, empty)
    for image in (empty / "sensors" / "cameras" / "ring_front_center").glob("*.jpg"):
        image.unlink()
    out = tmp_path / "map"
    with pytest.raises(FormatError, match="no images"):
        build_sequence(empty, out, BuildOptions(bev_source="groundtruth"), progress=False)
    assert not out.exists()
    with pytest.raises(MissingFileError):
        build_sequence(tmp_path / "nope", out, BuildOptions(bev_source="groundtruth"), progress=False)


def test_frames_without_poses_are_skipped_and_counted(sim_log, tmp_path):
    log = tmp_path / "log"
    shutil.copytree(sim_log, log)
    images = sorted((log / "sensors" / "cameras" / "ring_front_center").glob("*.jpg"))
    # Two images far after the last pose: no pose for them.
    last = int(images[-1].stem)
    for k in (1, 2):
        shutil.copyfile(images[-1], images[-1].with_name(f"{last + k * 10**10}.jpg"))
    summary = build_sequence(log, tmp_path / "map", BuildOptions(bev_source="groundtruth", formats=("png",)),
                             progress=False)
    assert summary["frames"]["skipped"] == 2 and summary["frames"]["used"] == 40
    assert all("pose" in s["reason"] for s in summary["skipped"])


def test_groundtruth_needs_a_map_or_annotations(sim_log, tmp_path):
    log = tmp_path / "log"
    shutil.copytree(sim_log, log)
    shutil.rmtree(log / "map")
    (log / "annotations.feather").unlink()
    with pytest.raises(FormatError, match="needs a log with a map or annotations"):
        build_sequence(log, tmp_path / "map", BuildOptions(bev_source="groundtruth"), progress=False)


def _twin_log(sim_log: Path, tmp_path: Path) -> Path:
    """The same drive under another log id (sim-5-again), in the same city."""
    twin = tmp_path / "sim-5-again"
    shutil.copytree(sim_log, twin)
    archive = next((twin / "map").glob("log_map_archive_*.json"))
    archive.rename(archive.with_name(archive.name.replace("sim-5____", "sim-5-again____")))
    return twin


def test_cli_build_export_merge(sim_log, tmp_path):
    runner = CliRunner()
    out = tmp_path / "a"
    result = runner.invoke(cli, ["build", "sequence", str(sim_log), "--bev-source", "groundtruth", "--out", str(out),
                                 "--formats", "png,geojson", "--origin", "40.44,-79.99", "--every", "2"])
    assert result.exit_code == 0, result.output
    assert "drivable IoU against the log's map" in result.output
    assert (out / "map.geojson").is_file() and not (out / "map.tif").exists()
    result = runner.invoke(cli, ["export", str(out), "--out", str(tmp_path / "b"), "--formats", "geotiff"])
    assert result.exit_code == 0, result.output
    with rasterio.open(tmp_path / "b" / "map.tif") as src:
        assert src.crs.to_epsg() == 32617                       # the origin travels with the state
    # A state and its own re-export hold the same log: merging them would count it twice.
    result = runner.invoke(cli, ["merge", str(out), str(tmp_path / "b"), "--out", str(tmp_path / "c"),
                                 "--formats", "png"])
    assert result.exit_code == 1 and "both contain log(s) sim-5" in result.output
    assert f"{tmp_path / 'b'}: cannot merge maps" in result.output           # the state at fault is named
    # The same drive under another log id (same city) merges: its evidence adds up.
    twin = _twin_log(sim_log, tmp_path)
    result = runner.invoke(cli, ["build", "sequence", str(twin), "--bev-source", "groundtruth", "--out",
                                 str(tmp_path / "t"), "--formats", "png", "--origin", "40.44,-79.99", "--every", "2"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(cli, ["merge", str(out), str(tmp_path / "t"), "--out", str(tmp_path / "c"),
                                 "--formats", "png"])
    assert result.exit_code == 0, result.output
    merged, _ = load_state(tmp_path / "c")
    single, _ = load_state(out)
    key = next(iter(single.tiles))
    np.testing.assert_allclose(merged.tiles[key].logodds, 2 * single.tiles[key].logodds, rtol=1e-5, atol=1e-5)
    result = runner.invoke(cli, ["build", "sequence", str(sim_log), "--formats", "pdf", "--out", str(tmp_path / "d")])
    assert result.exit_code == 1 and "unknown formats" in result.output
    result = runner.invoke(cli, ["view", str(out)])
    assert result.exit_code == 1 and "no recording" in result.output


def test_a_merge_keeps_the_drives_and_takes_its_lane_directions_from_them(sim_log, tmp_path):
    runner = CliRunner()
    twin = _twin_log(sim_log, tmp_path)
    common = ["--bev-source", "groundtruth", "--classes", "hdmap", "--every", "2", "--formats", "png",
              "--origin", "40.44,-79.99"]
    for log, out in ((sim_log, "a"), (twin, "b")):
        result = runner.invoke(cli, ["build", "sequence", str(log), "--out", str(tmp_path / out), *common])
        assert result.exit_code == 0, result.output
    # Ground-truth BEVs: the map's lane lines lie on the log's paint.
    line = next(x for x in result.output.splitlines() if "lane lines within 1 m of the log's paint" in x)
    assert float(line.rsplit("F1 ", 1)[1]) >= 0.9
    _, meta = load_state(tmp_path / "a")
    xy = open_sequence(sim_log).trajectory.translations_m[:, :2]
    np.testing.assert_allclose(meta["drives"]["sim-5"], xy, atol=0.006)      # kept to the centimetre
    result = runner.invoke(cli, ["merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"),
                                 "--formats", "vectors"])
    assert result.exit_code == 0, result.output
    _, merged_meta = load_state(tmp_path / "m")
    assert sorted(merged_meta["drives"]) == ["sim-5", "sim-5-again"]          # a merge of merges keeps them
    features = json.loads((tmp_path / "m" / "vectors.geojson").read_text())["features"]
    rules = Counter(f["properties"]["direction_rule"] for f in features
                    if f["properties"]["class"] == "lane_centerline")
    assert rules["ego"] >= 1, rules                 # the lanes the ego drove, decided by its drive
    summary = json.loads((tmp_path / "m" / "summary.json").read_text())
    assert summary["lane_graph"]["lanelets"] == sum(rules.values())
    assert summary["lane_graph"]["direction_rules"] == dict(sorted(rules.items()))


def test_a_build_without_the_camera_paint_merges_with_one_that_has_it(sim_log, tmp_path):
    runner = CliRunner()
    twin = _twin_log(sim_log, tmp_path)
    common = ["--weights", "cpu_hdmap", "--every", "4", "--formats", "png"]
    assert runner.invoke(cli, ["build", "sequence", str(sim_log), "--out", str(tmp_path / "p"), *common]).exit_code == 0
    result = runner.invoke(cli, ["build", "sequence", str(twin), "--out", str(tmp_path / "n"), "--no-image-paint",
                                 *common])
    assert result.exit_code == 0, result.output
    painted, _ = load_state(tmp_path / "p")
    plain, _ = load_state(tmp_path / "n")
    assert IMAGE_PAINT in painted.classes and plain.classes == tuple(c for c in painted.classes if c != IMAGE_PAINT)
    result = runner.invoke(cli, ["merge", str(tmp_path / "n"), str(tmp_path / "p"), "--out", str(tmp_path / "m"),
                                 "--formats", "png,vectors"])
    assert result.exit_code == 0, result.output
    merged, _ = load_state(tmp_path / "m")
    assert merged.classes == painted.classes and sorted(merged.logs) == ["sim-5", "sim-5-again"]
    paint = painted.classes.index(IMAGE_PAINT)
    for key, tile in painted.tiles.items():       # the paint is the painted build's alone
        assert merged.tiles[key].logodds[:, :, paint].tobytes() == tile.logodds[:, :, paint].tobytes()


@pytest.mark.skipif(not AV2_LOG.exists(), reason="shared AV2 log not available")
def test_av2_log_groundtruth_build_matches_the_map_in_utm(tmp_path):
    from hdmap.data.simulate.log import render_real_log

    log = tmp_path / "av2"
    render_real_log(AV2_LOG, log, camera_scale=0.125, fps=10.0, preview=False)
    out = tmp_path / "map"
    summary = build_sequence(log, out, BuildOptions(bev_source="groundtruth", formats=("geotiff",)), progress=False)
    assert summary["accuracy"]["drivable_iou"] >= 0.95
    sequence = open_sequence(log)
    georef = GeoReference.for_city(sequence.city)
    with rasterio.open(out / "map.tif") as src:
        assert src.crs.to_epsg() == georef.epsg
        drivable, count, transform = src.read(1), src.read(3), src.transform
    truth = shapely.make_valid(shapely.unary_union(
        [shapely.Polygon(georef.city_to_utm(a[:, :2])) for a in sequence.vector_map.drivable_areas]))
    observed = np.isfinite(count)
    rows, cols = np.nonzero(observed)
    xs, ys = (np.asarray(v) for v in rasterio.transform.xy(transform, rows, cols))
    inside = shapely.contains_xy(truth, xs, ys)
    predicted = np.nan_to_num(drivable[rows, cols]) > 0.5
    wrong = predicted != inside
    # Every disagreement lies within 0.5 m of a map polygon edge.
    distance = shapely.distance(truth.boundary, shapely.points(np.c_[xs[wrong], ys[wrong]]))
    assert wrong.mean() < 0.02 and (distance.max() if len(distance) else 0.0) < 0.5


def test_moving_vehicles_do_not_smear_in_a_simulated_log(sim_log):
    """Each moving vehicle shows up at most about once in the fused map, not as a streak
    along the way it drove; parked ones stay."""
    from collections import defaultdict

    from hdmap.export.raster import MapRaster

    sequence = open_sequence(sim_log)
    frames = list(labelled_frames(sequence, class_set("default")))
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig(), city="SIM")
    footprints = defaultdict(list)
    for frame, labels in frames:
        fuser.add(labels.masks.astype(np.float32), labels.visible, frame.city_SE3_cam, frame.timestamp_ns)
        city = sequence.annotations.city_cuboids_at(frame.timestamp_ns)
        for track, footprint in zip(city.track_ids, city.footprints_xy(), strict=True):
            footprints[track].append(shapely.Polygon(footprint))
    raster = MapRaster.from_map(fuser.map, FusionConfig())
    rows, cols = np.nonzero(raster.mask("vehicle"))
    xy = raster.cell_centers_city(rows, cols)
    cell = raster.resolution_m ** 2
    moving = {t: f for t, f in footprints.items()
              if np.linalg.norm(np.ptp([p.centroid.coords[0] for p in f], axis=0)) > 5.0}
    assert len(moving) >= 3
    checked = 0
    for polygons in moving.values():
        swept = shapely.unary_union(polygons)
        shown = shapely.contains_xy(swept, xy[:, 0], xy[:, 1]).sum() * cell
        one_car = polygons[0].area
        if shown > 0:
            checked += 1
        assert shown <= 1.5 * one_car, f"{shown:.1f} m2 of vehicle along a {swept.area:.0f} m2 sweep"
    parked = [f for t, f in footprints.items() if t not in moving]
    assert parked and checked >= 1
    seen_parked = shapely.unary_union([f[0] for f in parked])
    assert shapely.contains_xy(seen_parked, xy[:, 0], xy[:, 1]).sum() * cell > 0.5 * 10.0


def test_builds_are_deterministic(sim_log, tmp_path):
    options = BuildOptions(bev_source="groundtruth", formats=("geotiff",), every=4)
    a = build_sequence(sim_log, tmp_path / "a", options, progress=False)
    b = build_sequence(sim_log, tmp_path / "b", options, progress=False)
    assert a["map"] == b["map"] and a["accuracy"] == b["accuracy"]
    state = "map_state/tiles.npz"
    with np.load(tmp_path / "a" / state) as x, np.load(tmp_path / "b" / state) as y:
        assert sorted(x.files) == sorted(y.files)
        for name in x.files:
            np.testing.assert_array_equal(x[name], y[name])


@pytest.mark.usefixtures("each_backend")
def test_argoverse1_log_builds_with_the_model(av1_log, tmp_path, grid_model_config):
    torch.manual_seed(0)
    weights = tmp_path / "w.pt"
    save_checkpoint(weights, FTVP(grid_model_config), epoch=0, metrics={})
    summary = build_sequence(av1_log, tmp_path / "map", BuildOptions(weights=weights, formats=("geotiff", "rrd")),
                             progress=False)
    assert summary["format"] == "argoverse1" and summary["frames"]["used"] == summary["frames"]["total"]
    assert "accuracy" not in summary                      # Argoverse 1 logs carry no map
    with rasterio.open(tmp_path / "map" / "map.tif") as src:
        assert src.crs.to_epsg() == 32617                 # PIT


def example_log():
    from tests.conftest import PROJECT_ROOT

    return PROJECT_ROOT / "examples" / "sim-0042"


@pytest.fixture(scope="module")
def example_every_1(tmp_path_factory):
    out = tmp_path_factory.mktemp("every") / "1"
    return build_sequence(example_log(), out, BuildOptions(bev_source="groundtruth", formats=("geotiff",)),
                          progress=False)


@pytest.mark.parametrize("every", [5, 10])
def test_sparse_frames_map_a_comparable_area_of_the_example(example_every_1, every, tmp_path):
    """`--every 10` used to export an empty map (and `--every 5` 9 m2) from the example."""
    summary = build_sequence(example_log(), tmp_path / "map",
                             BuildOptions(bev_source="groundtruth", formats=("geotiff",), every=every), progress=False)
    assert summary["frames"]["used"] == 100 // every
    full = example_every_1["map"]["observed_area_m2"]
    assert full > 3500
    assert summary["map"]["observed_area_m2"] > 0.8 * full
    assert summary["map"]["class_area_m2"]["drivable"] > 0.8 * example_every_1["map"]["class_area_m2"]["drivable"]
    assert summary["accuracy"]["drivable_iou"] >= 0.99


def test_a_build_that_maps_nothing_fails_and_says_why(tmp_path):
    strict = FusionConfig(min_weight=1e6)                 # more than any log can give
    out = tmp_path / "map"
    with pytest.raises(FormatError, match=r"no cell of the map received enough evidence: \d+ cells in \d+ tiles "
                                          r"seen by at most \d+ frames each"):
        build_sequence(example_log(), out, BuildOptions(bev_source="groundtruth", every=10, fusion=strict),
                       progress=False)
    assert not out.exists() and list(tmp_path.iterdir()) == []
    toml = tmp_path / "strict.toml"
    toml.write_text("min_weight = 1e6\n")
    result = CliRunner().invoke(cli, ["build", "sequence", str(example_log()), "--bev-source", "groundtruth",
                                      "--every", "10", "--fusion", str(toml), "--out", str(out)])
    assert result.exit_code == 1 and "no cell of the map received enough evidence" in result.output
    assert not out.exists()


@pytest.mark.usefixtures("each_backend")
def test_the_argoverse1_test_log_maps_cells_not_nan(av1_log, tmp_path):
    """Its 4 frames at 3 poses gave each cell at most 2 views: the former minimum summed
    confidence (4) left every cell NaN, with exit 0."""
    summary = build_sequence(av1_log, tmp_path / "map", BuildOptions(formats=("geotiff",)), progress=False)
    assert summary["map"]["observed_area_m2"] > 100
    with rasterio.open(tmp_path / "map" / "map.tif") as src:
        drivable = src.read(1)
    assert np.isfinite(drivable).sum() * 0.15625 ** 2 == pytest.approx(summary["map"]["observed_area_m2"])


def test_an_empty_union_reports_the_iou_as_absent(tmp_path, capsys):
    from hdmap.build import drivable_accuracy
    from hdmap.cli.build import print_report
    from hdmap.data.records import VectorMap
    from hdmap.export.raster import MapRaster

    raster = MapRaster(np.zeros((2, 8, 8), np.float32), np.ones((8, 8), np.int32), ("drivable", "vehicle"),
                       0.5, 0.0, 4.0)
    accuracy = drivable_accuracy(raster, VectorMap([]))    # nothing drivable in the map or the truth
    assert accuracy["drivable_iou"] is None and accuracy["observed_cells"] == 64
    far_away = VectorMap([np.array([[100.0, 100.0, 0.0], [101.0, 100.0, 0.0], [101.0, 101.0, 0.0],
                                    [100.0, 101.0, 0.0]])])
    assert drivable_accuracy(raster, far_away)["drivable_iou"] is None
    raster.probabilities[0, :4] = 1.0                      # drivable where the truth has none: IoU 0
    assert drivable_accuracy(raster, VectorMap([]))["drivable_iou"] == 0.0
    summary = {"log_id": "x", "frames": {"used": 1, "skipped": 0}, "map": {"observed_area_m2": 16.0,
               "class_area_m2": {"drivable": 0.0}}, "accuracy": {"drivable_iou": None},
               "per_frame": {"drivable_iou_mean": None}, "outputs": {}}
    print_report(summary, tmp_path)
    assert "drivable IoU against the log's map: n/a (mean per-frame n/a)" in capsys.readouterr().out


def test_groundtruth_build_with_the_hdmap_classes_maps_lane_lines_and_crossings(sim_log, tmp_path):
    out = tmp_path / "map"
    summary = build_sequence(sim_log, out, BuildOptions(bev_source="groundtruth", classes="hdmap", origin=ORIGIN,
                                                        formats=("vectors",)), progress=False)
    assert set(summary["map"]["class_area_m2"]) == {c.name for c in class_set("hdmap")}
    assert summary["map"]["class_area_m2"]["lane_white"] > 0
    assert summary["config"]["classes"] == "hdmap"
    features = json.loads((out / "vectors.geojson").read_text())["features"]
    kinds = {f["properties"]["class"] for f in features}
    assert {"lane_white", "road_edge"} <= kinds
    # The default set has no lane layers, so the same log gives road edges only.
    default = build_sequence(sim_log, tmp_path / "default", BuildOptions(bev_source="groundtruth", origin=ORIGIN,
                                                                         formats=("vectors",)), progress=False)
    assert "lane_white" not in default["map"]["class_area_m2"]


def test_classes_are_refused_with_a_network_or_unknown(sim_log, tmp_path):
    with pytest.raises(ConfigError, match="only for --bev-source groundtruth"):
        BuildOptions(classes="hdmap")
    with pytest.raises(ConfigError, match="unknown class set 'roads'"):
        BuildOptions(bev_source="groundtruth", classes="roads")
    result = CliRunner().invoke(cli, ["build", "sequence", str(sim_log), "--classes", "hdmap",
                                      "--out", str(tmp_path / "m")])
    assert result.exit_code == 1 and "only for --bev-source groundtruth" in result.output
    assert not (tmp_path / "m").exists()


def test_networks_in_flight_side_by_side_give_the_same_map_as_one_at_a_time(tmp_path):
    """`streams`: frames run through ONNX Runtime two at a time, fused in frame order."""
    pytest.importorskip("onnxruntime")
    maps = {}
    for streams in (1, 2):
        options = BuildOptions(streams=streams, threads=2, backend="onnx", formats=("geotiff",), every=5)
        summary = build_sequence(example_log(), tmp_path / f"s{streams}", options, progress=False)
        assert summary["frames"]["used"] == 20
        with np.load(tmp_path / f"s{streams}" / "map_state/tiles.npz") as z:
            maps[streams] = {name: z[name] for name in z.files}
    assert sorted(maps[1]) == sorted(maps[2])
    for name in maps[1]:
        np.testing.assert_array_equal(maps[1][name], maps[2][name])


def test_streams_must_be_a_positive_whole_number():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="streams"):
            BuildOptions(streams=bad)


def test_a_build_with_no_weights_named_maps_the_hdmap_elements(sim_log, tmp_path):
    """The default weights of a map are the HD-map ones (`MAP_WEIGHTS`): lane lines,
    crossings and map.osm without --weights; cpu_default is asked for by name."""
    out = tmp_path / "map"
    summary = build_sequence(sim_log, out, BuildOptions(every=10, formats=("osm",), origin=ORIGIN), progress=False)
    assert summary["config"]["weights"].endswith("cpu_hdmap.pt")
    assert {"lane_white", "lane_yellow", "ped_crossing"} <= set(summary["map"]["class_area_m2"])
    assert (out / "map.osm").stat().st_size > 0
    fast = build_sequence(sim_log, tmp_path / "fast", BuildOptions(weights="cpu_default", every=10, formats=("png",)),
                          progress=False)
    assert sorted(fast["map"]["class_area_m2"]) == ["drivable", "vehicle"]
