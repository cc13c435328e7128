"""`build city`: grouping by city, the same map whatever the engine, resume, failing logs,
and the windowed exports (a valid COG among them; vectors and lane graph the same as the
whole map's, lanes joined across the logs' seam)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
import shapely
from click.testing import CliRunner

from hdmap.build import BuildOptions, export_states
from hdmap.city import CityOptions, build_city, find_logs, group_by_city, start_ray
from hdmap.cli.city import EXIT_SOME_LOGS_FAILED
from hdmap.cli.main import cli
from hdmap.data import open_sequence
from hdmap.data.simulate.log import SimulationConfig, simulate_log
from hdmap.errors import ConfigError, FormatError
from hdmap.export import FORMATS

SMALL = dict(frames=20, fps=10.0, camera_scale=0.1, traffic=3)
ORIGIN = (40.44, -79.99)
SEED, OTHER_SEED = 21, 22


def options(formats=("geotiff",), **kw) -> CityOptions:
    return CityOptions(build=BuildOptions(bev_source="groundtruth", formats=formats, origin=ORIGIN), **kw)


def tif(path: Path) -> np.ndarray:
    with rasterio.open(path) as src:
        return src.read()


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A split of three drives through one world, and a drive through another."""
    root = tmp_path_factory.mktemp("city-logs")
    for k in (1, 2, 3):
        simulate_log(root / "split" / f"drive-{k}", SimulationConfig(seed=SEED, drive=k, **SMALL), preview=False)
    simulate_log(root / "other" / "drive-9", SimulationConfig(seed=OTHER_SEED, drive=1, **SMALL), preview=False)
    return root


@pytest.fixture(scope="module")
def local_city(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("city-local") / "out"
    report = build_city([logs / "split", logs / "other"], out, options(FORMATS, city=f"SIM-{SEED}"), progress=False)
    return out / f"SIM-{SEED}", report


@pytest.fixture(scope="module")
def ray_session():
    """Ray started as `RayEngine` starts it (`start_ray`)."""
    ray = pytest.importorskip("ray")
    start_ray()
    yield ray
    ray.shutdown()


def test_logs_are_grouped_by_city_and_others_left_out(local_city, logs):
    entries, unreadable = find_logs([logs / "split", logs / "other"])
    groups, left_out = group_by_city(entries)
    assert sorted(groups) == [f"SIM-{SEED}", f"SIM-{OTHER_SEED}"] and not unreadable and not left_out
    assert [e.log_id for e in groups[f"SIM-{SEED}"]] == ["drive-1", "drive-2", "drive-3"]
    city_dir, report = local_city
    assert list(report["cities"]) == [f"SIM-{SEED}"]
    assert report["left_out"] == [{"path": str((logs / "other" / "drive-9").absolute()), "log_id": "drive-9",
                                   "city": f"SIM-{OTHER_SEED}",
                                   "reason": f"of city SIM-{OTHER_SEED}; this run maps only --city SIM-{SEED}"}]
    summary = json.loads((city_dir / "summary.json").read_text())
    assert summary["output_kind"] == "city" and summary["logs"] == {"total": 3, "built": 3, "reused": 0, "failed": 0}
    # Every input log is in the city's summary: its own three, and the one left out.
    assert summary["left_out"] == report["left_out"] and summary["unreadable"] == [] and report["all_mapped"]
    assert summary["inputs"] == {"logs": 4, "mapped": 3, "failed": 0, "left_out": 1, "unreadable": 0,
                                 "all_mapped": True}
    assert sorted(p.name for p in (city_dir / "logs").iterdir()) == ["drive-1", "drive-2", "drive-3"]
    assert not (city_dir.parent / f"SIM-{OTHER_SEED}").exists()


def test_city_map_equals_hdmap_merge_of_the_logs_states(local_city, tmp_path):
    city_dir, report = local_city
    states = sorted((city_dir / "logs").iterdir())
    export_states(states, tmp_path / "merged", ("geotiff",))
    assert np.array_equal(tif(city_dir / "map.tif"), tif(tmp_path / "merged" / "map.tif"), equal_nan=True)
    summary = report["cities"][f"SIM-{SEED}"]
    assert summary["accuracy"]["drivable_iou"] > 0.97
    singles = [p["observed_area_m2"] for p in summary["per_log"]]
    assert summary["map"]["observed_area_m2"] > max(singles)


def test_windowed_exports_are_valid(local_city):
    city_dir, report = local_city
    path = city_dir / "map.tif"
    with rasterio.open(path) as src:
        assert src.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG"
        assert src.crs.to_epsg() == 32617 and src.descriptions == ("drivable", "vehicle", "observations")
        assert src.block_shapes[0] == (256, 256) and src.overviews(1)
        assert np.isnan(src.nodata)
    # GDAL's COG layout: the structural metadata at the start says the IFDs precede the data.
    head = path.read_bytes()[:1024]
    assert b"LAYOUT=IFDS_BEFORE_DATA" in head and b"KNOWN_INCOMPATIBLE_EDITION=NO" in head
    index = json.loads((city_dir / "tiles" / "index.json").read_text())
    assert index["scheme"] == "xyz" and index["tiles"] > 0 and index["zoom_min"] < index["zoom_max"]
    assert any((city_dir / "tiles" / str(index["zoom_max"])).rglob("*.png"))
    features = json.loads((city_dir / "map.geojson").read_text())["features"]
    assert any(f["properties"]["class"] == "drivable" for f in features)
    assert (city_dir / "map.png").stat().st_size > 0 and (city_dir / "map.rrd").stat().st_size > 0
    assert (city_dir / "map_state" / "map.json").is_file()
    # The vector formats among the defaults are written too (road edges: no lane classes here).
    vectors = json.loads((city_dir / "vectors.geojson").read_text())["features"]
    assert vectors and {f["properties"]["class"] for f in vectors} == {"road_edge"}
    outputs = report["cities"][f"SIM-{SEED}"]["outputs"]
    assert outputs["vectors"]["features"] == len(vectors) and outputs["osm"]["file"] == "map.osm"


def test_the_city_has_its_web_page_and_pmtiles(local_city):
    from tests.export.conftest import read_page_data

    city_dir, report = local_city
    outputs = report["cities"][f"SIM-{SEED}"]["outputs"]
    index = json.loads((city_dir / "tiles" / "index.json").read_text())
    assert outputs["web"]["file"] == "map.html" and (city_dir / "web" / "leaflet-1.9.4" / "leaflet.js").is_file()
    assert outputs["pmtiles"] == {"file": "map.pmtiles", "tiles": index["tiles"],
                                  "bytes": (city_dir / "map.pmtiles").stat().st_size}
    data = read_page_data(city_dir)
    assert data["crs"] == "EPSG:3857" and data["pmtiles"] == "map.pmtiles" and data["title"] == f"SIM-{SEED}"
    features = data["features"]["features"]
    paths = sorted(f["properties"]["log_id"] for f in features if f["properties"]["class"] == "trajectory")
    assert paths == sorted(p.name for p in (city_dir / "logs").iterdir()) and len(paths) == 3
    vectors = json.loads((city_dir / "vectors.geojson").read_text())["features"]
    assert [f for f in features if f["properties"]["class"] != "trajectory"] == vectors


# Two drives along one block of the world of SEED, towards each other (7 southbound from
# its north end, 11 northbound from its south end): their observed areas end 17 m apart.
SEAM_DRIVES = (7, 11)


@pytest.fixture(scope="module")
def hdmap_city(tmp_path_factory):
    """The two drives of SEAM_DRIVES mapped with lane lines and crossings, exporting only
    the vectors."""
    root = tmp_path_factory.mktemp("city-seam")
    for k in SEAM_DRIVES:
        simulate_log(root / "logs" / f"drive-{k}", SimulationConfig(seed=SEED, drive=k, **SMALL), preview=False)
    build = BuildOptions(bev_source="groundtruth", classes="hdmap", formats=("vectors", "osm"), origin=ORIGIN)
    report = build_city([root / "logs"], root / "out", CityOptions(build=build), progress=False)
    return root / "out" / f"SIM-{SEED}", report["cities"][f"SIM-{SEED}"]


def test_city_vectors_and_osm_read_back(hdmap_city):
    lanelet2 = pytest.importorskip("lanelet2")
    from hdmap.export.lanelet2 import projector
    from hdmap.geometry.geo import GeoReference

    city_dir, summary = hdmap_city
    outputs = summary["outputs"]
    collection = json.loads((city_dir / "vectors.geojson").read_text())
    assert collection["type"] == "FeatureCollection" and len(collection["features"]) == outputs["vectors"]["features"]
    classes = {f["properties"]["class"] for f in collection["features"]}
    assert {"lane_white", "lane_yellow", "ped_crossing", "road_edge"} <= classes
    lon, lat = np.array([xy for f in collection["features"] if f["geometry"]["type"] == "LineString"
                         for xy in f["geometry"]["coordinates"]]).T
    assert np.abs(lat - ORIGIN[0]).max() < 0.05 and np.abs(lon - ORIGIN[1]).max() < 0.05   # WGS84, near the origin
    loaded = lanelet2.io.load(str(city_dir / "map.osm"), projector(GeoReference.from_origin(*ORIGIN)))
    subtypes = [ll.attributes["subtype"] for ll in loaded.laneletLayer]
    assert subtypes.count("crosswalk") == outputs["osm"]["crosswalks"] > 0
    assert subtypes.count("road") == outputs["osm"]["lanelets"] == summary["lane_graph"]["lanelets"] > 0


def centerlines(path: Path) -> list[dict]:
    return [f for f in json.loads(path.read_text())["features"] if f["properties"]["class"] == "lane_centerline"]


def test_city_vectors_are_the_whole_maps_whatever_the_windows(hdmap_city, tmp_path):
    from hdmap.build import load_state
    from hdmap.export.raster import MapRaster
    from hdmap.export.vector import lane_features
    from hdmap.geometry.geo import GeoReference
    from hdmap.mapping.fusion import FusionConfig
    from hdmap.vectorize.evaluate import lane_graph_of
    from hdmap.vectorize.extract import vectorize_raster

    city_dir, summary = hdmap_city
    # Several windows (256 cells) across the city map, lines and crossings straddling their borders.
    assert max(summary["map"]["raster_px"]) > 2 * 256
    states = sorted((city_dir / "logs").iterdir())
    export_states(states, tmp_path / "merged", ("vectors",))
    elements = [f for f in json.loads((tmp_path / "merged" / "vectors.geojson").read_text())["features"]
                if f["properties"]["class"] != "lane_centerline"]
    city = json.loads((city_dir / "vectors.geojson").read_text())["features"]
    assert len(city) == summary["outputs"]["vectors"]["features"]
    assert [f for f in city if f["properties"]["class"] != "lane_centerline"] == elements
    # The city's lane graph is the whole merged map's, directions from each log's drive
    # (`hdmap merge` has no drives: its directions come from the lines alone).
    merged, _ = load_state(tmp_path / "merged")
    raster = MapRaster.from_map(merged, FusionConfig())
    drives = [open_sequence(Path(json.loads((s / "summary.json").read_text())["config"]["log"]),
                            require_images=False).trajectory.translations_m for s in states]
    graph = lane_graph_of(raster, vectorize_raster(raster), drives)
    whole = json.loads(json.dumps(lane_features(graph, GeoReference.from_origin(*ORIGIN))))
    assert centerlines(city_dir / "vectors.geojson") == whole and len(whole) == summary["lane_graph"]["lanelets"]
    assert summary["lane_graph"]["direction_rules"].get("ego", 0) > 0


def test_city_lane_graph_joins_the_logs_across_their_seam(hdmap_city):
    from hdmap.build import load_state
    from hdmap.export import lanelet2_check
    from hdmap.export.raster import MapRaster
    from hdmap.geometry.geo import GeoReference
    from hdmap.mapping.fusion import FusionConfig

    pytest.importorskip("lanelet2")
    city_dir, summary = hdmap_city
    areas = {s.name: MapRaster.from_map(load_state(s)[0], FusionConfig()).observed_region
             for s in sorted((city_dir / "logs").iterdir())}
    assert areas["drive-7"].distance(areas["drive-11"]) > 10   # the camera saw the gap from neither
    llmap, errors = lanelet2_check.load(city_dir / "map.osm", GeoReference.from_origin(*ORIGIN))
    rules = lanelet2_check.vehicle_rules()
    routing = lanelet2_check.routing_graph(llmap, rules)
    assert errors == [] and [i for i in lanelet2_check.validate(llmap, routing) if i.severity == "error"] == []

    def seen_by(lanelet) -> set[str]:
        xy = np.array([(p.x, p.y) for p in lanelet.centerline])
        return {log for log, area in areas.items() if shapely.contains_xy(area, xy[:, 0], xy[:, 1]).any()}

    roads = [ll for ll in llmap.laneletLayer if ll.attributes["subtype"] == "road"]
    seen = {ll.id: seen_by(ll) for ll in roads}
    # Lanelets that run from one log's area into the other's, both ways along the street (north-south).
    across = [ll for ll in roads if seen[ll.id] == set(areas)]
    assert {np.sign(ll.centerline[-1].y - ll.centerline[0].y) for ll in across} == {-1.0, 1.0}
    # A vehicle routes from lanes only drive 7 saw into lanes only drive 11 saw, and back.
    for a, b in (("drive-7", "drive-11"), ("drive-11", "drive-7")):
        assert any(routing.getRoute(x, y, 0, True) is not None for x in roads if seen[x.id] == {a}
                   for y in roads if seen[y.id] == {b}), f"no route from {a}'s lanes into {b}'s"
    lane_graph = summary["lane_graph"]
    assert lane_graph["lanelets"] == len(roads) and set(lane_graph["routes"]) == set(areas)
    assert all(route for route in lane_graph["routes"].values())   # each drive's route in the city map


def test_a_city_without_georeference_skips_the_vector_formats(logs, tmp_path, caplog):
    build = BuildOptions(bev_source="groundtruth", formats=("png", "vectors", "osm"))
    summary = build_city([logs / "split" / "drive-1"], tmp_path / "out", CityOptions(build=build),
                         progress=False)["cities"][f"SIM-{SEED}"]
    skipped = {"skipped": "no georeference; pass --origin LAT,LON"}
    assert summary["georeference"] is None
    assert summary["outputs"]["vectors"] == skipped and summary["outputs"]["osm"] == skipped
    assert not list((tmp_path / "out" / f"SIM-{SEED}").glob("*.osm")) and summary["outputs"]["png"] == "map.png"
    assert not (tmp_path / "out" / f"SIM-{SEED}" / "vectors.geojson").exists()
    assert any("vectors skipped" in r.getMessage() for r in caplog.records)
    assert any("osm skipped" in r.getMessage() for r in caplog.records)


def test_ray_gives_the_same_map_whatever_the_workers(local_city, logs, ray_session, tmp_path):
    city_dir, _ = local_city
    expected = tif(city_dir / "map.tif")
    for workers in (2, 1):
        out = tmp_path / f"ray-{workers}"
        report = build_city([logs / "split"], out, options(engine="ray", workers=workers), progress=False)
        summary = report["cities"][f"SIM-{SEED}"]
        assert summary["engine"] == "ray" and summary["workers"] == workers
        assert summary["threads_per_worker"] == 1
        assert np.array_equal(tif(out / f"SIM-{SEED}" / "map.tif"), expected, equal_nan=True)


def test_ray_workers_share_the_cores_as_any_process_does(ray_session):
    # Ray's default starts workers at nice 15, and beside busy processes they starved: beside
    # two on 2 cores a build took 66 s against 4.8 s at nice 0 (benchmarks/city_speed.py).
    niceness = ray_session.get(ray_session.remote(lambda: os.nice(0)).remote())
    assert niceness == os.nice(0)


def test_a_failing_log_is_retried_reported_and_the_others_mapped(logs, ray_session, tmp_path):
    split = tmp_path / "split"
    shutil.copytree(logs / "split", split)
    for jpg in (split / "drive-2").rglob("*.jpg"):
        jpg.write_bytes(b"not a jpeg")
    report = build_city([split], tmp_path / "out", options(engine="ray", workers=2), progress=False)
    summary = report["cities"][f"SIM-{SEED}"]
    assert summary["logs"] == {"total": 3, "built": 2, "reused": 0, "failed": 1}
    (failed,) = summary["failed"]
    assert failed["log_id"] == "drive-2" and failed["attempts"] == 2 and "no frame could be used" in failed["error"]
    assert json.loads((tmp_path / "out" / f"SIM-{SEED}" / "summary.json").read_text())["failed"] == [failed]
    assert summary["map"]["observed_area_m2"] > 0


def test_an_unreadable_log_is_listed_in_the_summary_and_the_exit_status_says_so(logs, tmp_path):
    split = tmp_path / "split"
    shutil.copytree(logs / "split", split)
    poses = split / "drive-3" / "city_SE3_egovehicle.feather"
    poses.write_bytes(poses.read_bytes()[:100])
    out = tmp_path / "out"
    result = CliRunner().invoke(cli, ["build", "city", str(split), "--out", str(out), "--bev-source", "groundtruth",
                                      "--formats", "geotiff", "--origin", ",".join(map(str, ORIGIN))])
    assert result.exit_code == EXIT_SOME_LOGS_FAILED == 3, result.output
    assert f"unreadable: {split / 'drive-3'}" in result.output and "not every log was mapped" in result.output
    summary = json.loads((out / f"SIM-{SEED}" / "summary.json").read_text())
    (unreadable,) = summary["unreadable"]
    assert unreadable["path"] == str(split / "drive-3") and "city_SE3_egovehicle.feather" in unreadable["error"]
    assert summary["inputs"] == {"logs": 3, "mapped": 2, "failed": 0, "left_out": 0, "unreadable": 1,
                                 "all_mapped": False}
    assert [p["log_id"] for p in summary["per_log"]] == ["drive-1", "drive-2"]


def test_a_city_none_of_whose_logs_maps_is_reported_and_the_others_mapped(logs, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(logs / "other", other)
    for jpg in other.rglob("*.jpg"):
        jpg.write_bytes(b"not a jpeg")
    out = tmp_path / "out"
    report = build_city([logs / "split", other], out, options(retries=0), progress=False)
    assert not report["all_mapped"]
    assert report["cities"][f"SIM-{SEED}"]["status"] == "mapped"
    failed = json.loads((out / f"SIM-{OTHER_SEED}" / "summary.json").read_text())
    assert failed["status"] == "failed" and failed["logs"] == {"total": 1, "built": 0, "reused": 0, "failed": 1}
    assert failed["failed"][0]["log_id"] == "drive-9" and "no frame could be used" in failed["failed"][0]["error"]
    with pytest.raises(FormatError, match="no log could be mapped"):
        build_city([other], tmp_path / "out2", options(retries=0), progress=False)


def test_a_killed_run_resumes_with_the_logs_it_finished(local_city, logs, tmp_path):
    city_dir, _ = local_city
    out = tmp_path / "out"
    command = [sys.executable, "-c", "from hdmap.cli.main import main; main()", "build", "city",
               str(logs / "split"), "--out", str(out), "--bev-source", "groundtruth", "--formats", "geotiff",
               "--origin", ",".join(map(str, ORIGIN)), "--json"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = out / f"SIM-{SEED}" / "logs" / "drive-1" / "summary.json"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert first.exists()
    report = build_city([logs / "split"], out, options(), progress=False)
    summary = report["cities"][f"SIM-{SEED}"]
    assert summary["logs"]["reused"] >= 1 and summary["logs"]["built"] == 3 - summary["logs"]["reused"]
    assert np.array_equal(tif(out / f"SIM-{SEED}" / "map.tif"), tif(city_dir / "map.tif"), equal_nan=True)
    assert not [p.name for p in out.rglob(".*") if p.name.endswith((".partial", ".lock", ".old"))]
    # Built with other options, a log's state is not reused.
    other = CityOptions(build=BuildOptions(bev_source="groundtruth", formats=("geotiff",), origin=ORIGIN, every=2))
    again = build_city([logs / "split"], out, other, progress=False)["cities"][f"SIM-{SEED}"]
    assert again["logs"]["built"] == 3


def test_a_log_reused_after_a_kill_that_followed_its_publishing_leaves_nothing_behind(local_city, logs, tmp_path):
    # A run killed between publishing a log and releasing its lock leaves the lock file (and
    # maybe the log's previous output, moved aside); the next run reuses the log and tidies.
    city_dir, _ = local_city
    out = tmp_path / "out"
    shutil.copytree(city_dir.parent, out)
    logs_dir = out / f"SIM-{SEED}" / "logs"
    (logs_dir / ".drive-1.lock").write_text("12345")
    (logs_dir / ".drive-2.old").mkdir()
    report = build_city([logs / "split"], out, options(), progress=False)
    assert report["cities"][f"SIM-{SEED}"]["logs"]["reused"] == 3
    assert not [p.name for p in out.rglob(".*") if p.name.endswith((".partial", ".lock", ".old"))]


def test_a_sigterm_while_ray_starts_is_held_and_given_to_our_handler_after():
    # `ray.init` installs its own SIGTERM handlers (Python's `sys.exit(15)`, and a C++ one
    # that dumps a stack and aborts): a SIGTERM while Ray started ended in exit 15 or 134,
    # or left Ray's processes running, instead of hdmap's clean-up (exit 143).
    pytest.importorskip("ray")
    import ray._private.utils as ray_utils

    from hdmap.city import RAY_NO_FAILURE_HANDLER, _sigterm_held

    received = []

    def ours(signum, frame):
        received.append(signum)

    env_before = os.environ.get(RAY_NO_FAILURE_HANDLER)
    before = signal.signal(signal.SIGTERM, ours)
    try:
        with _sigterm_held():
            ray_utils.set_sigterm_handler(lambda signum, frame: sys.exit(signum))   # as ray.init does
            assert os.environ[RAY_NO_FAILURE_HANDLER] == "1"      # no C++ handler in this process
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            assert received == []                                 # held, not lost
        time.sleep(0.05)
        assert received == [signal.SIGTERM]                       # then ours, once
        assert signal.getsignal(signal.SIGTERM) is ours and os.environ.get(RAY_NO_FAILURE_HANDLER) == env_before
    finally:
        signal.signal(signal.SIGTERM, before)


def test_bad_options_are_refused():
    with pytest.raises(ConfigError, match="--engine"):
        CityOptions(engine="spark")
    with pytest.raises(ConfigError, match="--workers"):
        CityOptions(engine="ray", workers=0)
    with pytest.raises(ConfigError, match="--address"):
        CityOptions(address="10.0.0.1:6379")
