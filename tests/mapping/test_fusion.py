"""Warp geometry, log-odds fusion, latest-wins vehicles and the tiled map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER
from hdmap.errors import ConfigError, CorruptFileError, FormatError, MissingFileError
from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig, confidence_weights, enough_evidence
from hdmap.mapping.tiles import TiledMap
from hdmap.mapping.warp import (
    cell_from_map_pixel,
    city_from_tile_pixel,
    city_SE3_bev,
    city_to_tile_pixel,
    footprint_polygon,
    tile_of,
    tile_patches,
)

GRID = BevGrid()
CAMERA = AV2_RING_FRONT_CENTER
CLASSES = ("drivable", "vehicle")


def cam_pose(yaw: float, x: float, y: float) -> SE3:
    return SE3.from_yaw(yaw, [x, y, 0.0]).compose(CAMERA.ego_SE3_cam)


def empty_bev() -> np.ndarray:
    return np.zeros((2, *GRID.shape), np.float32)


@given(st.floats(-np.pi, np.pi), st.floats(-500, 500), st.floats(-500, 500),
       st.integers(20, 230), st.integers(20, 230))
def test_a_bev_cell_lands_on_the_map_cell_at_its_city_position(yaw, x, y, row, col):
    config = FusionConfig(min_mean_weight=0.0)     # one far glimpse is enough evidence here
    fuser = Fuser.new_map(CLASSES, config)
    p = empty_bev()
    p[0, row - 2:row + 3, col - 2:col + 3] = 1.0      # a 5x5 block: its centre cell is exact
    pose = cam_pose(yaw, x, y)
    fuser.add(p, np.ones(GRID.shape, bool), pose, 0)
    raster = MapRaster.from_map(fuser.map, config)
    bev = GRID.cell_to_bev(np.array([[row, col]]))
    city = city_SE3_bev(pose).transform_points(np.c_[bev, [0.0]])[0, :2]
    # The map cell containing that city point is drivable (one frame: the evidence is
    # logit(1 - eps) times the range weight, at least 0.25).
    c = int(np.floor((city[0] - raster.left_m) / raster.resolution_m))
    r = int(np.floor((raster.top_m - city[1]) / raster.resolution_m))
    assert raster.probabilities[0, r, c] > 0.7
    mask = raster.mask("drivable")
    rows, cols = np.nonzero(mask)
    centre = raster.cell_centers_city(rows, cols).mean(axis=0)
    # Thresholding a resampled 5x5 block can add or drop an edge row or column.
    assert np.linalg.norm(centre - city) < 0.75 * raster.resolution_m


@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_tile_pixel_round_trip(x, y):
    key = tuple(tile_of(np.array([x, y]), 256, 0.15625))
    px = city_to_tile_pixel(np.array([[x, y]]), key, 256, 0.15625)
    assert np.all(px > -0.5 - 1e-6) and np.all(px < 255.5 + 1e-6)
    back = px[0] @ city_from_tile_pixel(key, 256, 0.15625)[:2, :2].T + city_from_tile_pixel(key, 256, 0.15625)[:2, 2]
    np.testing.assert_allclose(back, [x, y], atol=1e-6)


@given(st.floats(-np.pi, np.pi), st.floats(-100, 100), st.floats(-100, 100), st.sampled_from([64, 100, 256]),
       st.sampled_from([16, 64]), st.booleans())
@settings(max_examples=40, deadline=None)
def test_patches_are_disjoint_and_cover_every_map_cell_of_the_footprint(yaw, x, y, tile_px, band_px, partial):
    visible = GRID.visibility_mask(CAMERA)
    if partial:
        visible[:, :120] = False
    footprint = footprint_polygon(visible)
    cell_from_pixel = cell_from_map_pixel(GRID, cam_pose(yaw, x, y), 0.15625)
    patches = tile_patches(footprint, cell_from_pixel, tile_px, band_px)
    covered = set()
    for patch in patches:
        assert 0 <= patch.rows.start < patch.rows.stop <= tile_px and 0 <= patch.cols.start < patch.cols.stop <= tile_px
        assert patch.rows.stop - patch.rows.start <= band_px
        tx, ty = patch.key
        rows, cols = range(patch.rows.start, patch.rows.stop), range(patch.cols.start, patch.cols.stop)
        cells = {(tx * tile_px + col, -(ty + 1) * tile_px + row) for row in rows for col in cols}   # map pixels
        assert not cells & covered                                                  # disjoint
        covered |= cells
        # Its map: the block's pixel (0, 0) is the map pixel at its corner.
        corner = cell_from_pixel @ [tx * tile_px + patch.cols.start, -(ty + 1) * tile_px + patch.rows.start, 1.0]
        np.testing.assert_allclose(patch.src_from_dst[:, 2], corner[:2], atol=1e-9)
    # Every map cell whose centre maps into the footprint polygon is covered.
    polygon = (footprint[:, ::-1] - cell_from_pixel[:2, 2]) @ np.linalg.inv(cell_from_pixel[:2, :2]).T
    lo, hi = np.floor(polygon.min(0)).astype(int), np.ceil(polygon.max(0)).astype(int)
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    points = np.stack([xs.ravel(), ys.ravel()], axis=1)
    edges = np.roll(polygon, -1, axis=0) - polygon
    side = edges[:, 0] * (points[:, None, 1] - polygon[:, 1]) - edges[:, 1] * (points[:, None, 0] - polygon[:, 0])
    inside = (side >= -1e-9).all(axis=1) | (side <= 1e-9).all(axis=1)
    assert inside.sum() > 1000
    assert {tuple(p) for p in points[inside].tolist()} <= covered


def test_bev_frame_is_the_ground_projection_of_the_camera():
    pose = cam_pose(0.3, 10.0, -4.0)
    bev = city_SE3_bev(pose)
    assert bev.yaw_rad == pytest.approx(0.3, abs=0.02)   # the camera looks almost along the ego x
    np.testing.assert_allclose(bev.translation[:2], pose.translation[:2])
    assert bev.translation[2] == 0.0


def test_confidence_is_zero_outside_the_view_and_falls_with_range():
    visible = GRID.visibility_mask(CAMERA)
    w = confidence_weights(GRID, visible, FusionConfig())
    assert np.all(w[~visible] == 0)
    d = (256 - 0.5 - 5) * GRID.cell_forward_m                  # row 5, centre column: 39.1 m ahead
    assert w[200, 128] == 1.0                                    # 8.7 m ahead: full confidence
    assert w[5, 128] == pytest.approx(1 - 0.75 * (d - 10) / (np.hypot(40, 20) - 10), abs=0.01)


def random_frames(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    vis = GRID.visibility_mask(CAMERA)
    return [(rng.random((2, *GRID.shape), dtype=np.float32), vis, cam_pose(0.05 * i, 3.0 * i, 0.5 * i), i * 10**8)
            for i in range(n)]


def test_sums_do_not_depend_on_frame_order():
    frames = random_frames(6)
    a = Fuser.new_map(CLASSES, FusionConfig())
    b = Fuser.new_map(CLASSES, FusionConfig())
    for f in frames:
        a.add(*f)
    for f in reversed(frames):
        b.add(*f)
    assert set(a.map.tiles) == set(b.map.tiles)
    for key, tile in a.map.tiles.items():
        other = b.map.tiles[key]
        np.testing.assert_allclose(tile.logodds, other.logodds, atol=1e-4)
        np.testing.assert_allclose(tile.weight, other.weight, atol=1e-5)
        np.testing.assert_array_equal(tile.count, other.count)
        np.testing.assert_array_equal(tile.latest_t, other.latest_t)
        np.testing.assert_array_equal(tile.latest, other.latest)


def test_merging_two_halves_equals_the_whole():
    frames = random_frames(8, seed=1)
    whole, first, second = (Fuser.new_map(CLASSES, FusionConfig()) for _ in range(3))
    for f in frames:
        whole.add(*f)
    for f in frames[:4]:
        first.add(*f)
    for f in frames[4:]:
        second.add(*f)
    first.map.merge(second.map)
    for key, tile in whole.map.tiles.items():
        merged = first.map.tiles[key]
        np.testing.assert_allclose(merged.logodds, tile.logodds, atol=1e-4)
        np.testing.assert_array_equal(merged.count, tile.count)
        np.testing.assert_array_equal(merged.latest, tile.latest)


def test_a_vehicle_that_drives_off_leaves_no_ghost_and_a_parked_one_stays():
    """The ego waits 20 frames behind a car stopped 12 m ahead (a red light), then both
    drive off at 1 m per frame; a car is parked 25 m down the road on the right."""
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    vis = GRID.visibility_mask(CAMERA)
    bev_from_ego = GRID.ego_SE3_bev(CAMERA).inverse()
    parked = np.array([25.0, -4.0])
    stop = np.array([12.0, 0.3])
    frames = 36
    for i in range(frames):
        ego_x = float(max(0, i - 20))
        p = empty_bev()
        p[0] = 1.0
        for centre_city in (np.array([ego_x + 12.0, 0.3]), parked):
            centre_ego = np.array([centre_city[0] - ego_x, centre_city[1], 0.0])
            bev = bev_from_ego.transform_points(centre_ego[None])[0, :2]
            if bev[0] > 40:
                continue
            rc = GRID.bev_to_cell(np.array([[bev[0], bev[1]]]))[0].round().astype(int)
            p[1, max(rc[0] - 14, 0):rc[0] + 15, max(rc[1] - 6, 0):rc[1] + 7] = 1.0   # 4.5 x 2 m
        fuser.add(p, vis, cam_pose(0.0, ego_x, 0.0), i * 10**8)
    raster = MapRaster.from_map(fuser.map, FusionConfig())
    vehicle = raster.mask("vehicle")
    rows, cols = np.nonzero(vehicle)
    xy = raster.cell_centers_city(rows, cols)
    near_parked = np.linalg.norm(xy - parked, axis=1) < 3.0
    near_final = np.linalg.norm(xy - [frames - 21 + 12.0, 0.3], axis=1) < 3.0
    assert near_parked.sum() * raster.resolution_m ** 2 > 6.0        # the parked car is there
    assert np.all(near_parked | near_final)                           # no ghost where the car waited
    # Summed evidence alone would keep that ghost: 20 occupied frames outweigh the few
    # free ones seen after the car left.
    key = tuple(tile_of(stop, 256, 0.15625))
    local = np.floor(city_to_tile_pixel(stop[None], key, 256, 0.15625)[0] + 0.5).astype(int)
    assert fuser.map.tiles[key].logodds[local[1], local[0], 1] > 0


def test_memory_follows_the_visited_area_not_the_bounding_box():
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    vis = GRID.visibility_mask(CAMERA)
    p = empty_bev()
    for i in range(100):                   # an L: 1 km east, then 1 km north
        x, y, yaw = (i * 20.0, 0.0, 0.0) if i < 50 else (1000.0, (i - 50) * 20.0, np.pi / 2)
        fuser.add(p, vis, cam_pose(yaw, x, y), i)
    tiles = len(fuser.map.tiles)
    tx0, ty0, tx1, ty1 = fuser.map.bounds_tiles()
    assert tiles < 0.25 * (tx1 - tx0 + 1) * (ty1 - ty0 + 1)
    assert fuser.map.nbytes == tiles * fuser.map.tiles[next(iter(fuser.map.tiles))].nbytes


def test_map_state_round_trip_and_errors(tmp_path):
    fuser = Fuser.new_map(CLASSES, FusionConfig(), city="PIT")
    for f in random_frames(3):
        fuser.add(*f)
    fuser.map.logs.append("log-a")
    fuser.map.save(tmp_path / "state")
    loaded = TiledMap.load(tmp_path / "state")
    assert loaded.meta() == fuser.map.meta()
    for key, tile in fuser.map.tiles.items():
        np.testing.assert_array_equal(loaded.tiles[key].logodds, tile.logodds)
        np.testing.assert_array_equal(loaded.tiles[key].latest_t, tile.latest_t)
    with pytest.raises(MissingFileError):
        TiledMap.load(tmp_path / "nope")
    (tmp_path / "state" / "tiles.npz").write_bytes(b"broken")
    with pytest.raises(CorruptFileError, match="unreadable map state"):
        TiledMap.load(tmp_path / "state")
    other = Fuser.new_map(CLASSES, FusionConfig(), city="MIA").map
    with pytest.raises(FormatError, match="city differs"):
        loaded.merge(other)


def test_cells_with_too_little_evidence_stay_unobserved():
    config = FusionConfig(min_weight=2.5)
    fuser = Fuser.new_map(CLASSES, config)
    p = empty_bev()
    p[0] = 1.0
    vis = GRID.visibility_mask(CAMERA)
    for i in range(3):
        fuser.add(p, vis, cam_pose(0.0, 0.0, 0.0), i)
    raster = MapRaster.from_map(fuser.map, config, crop=False)
    near = GRID.cell_to_bev(np.array([[200, 128]]))        # weight 1 per frame: 3 >= 2.5
    far = GRID.cell_to_bev(np.array([[10, 128]]))          # weight ~0.4 per frame: 1.2 < 2.5
    for bev, seen in ((near, True), (far, False)):
        city = city_SE3_bev(cam_pose(0.0, 0.0, 0.0)).transform_points(np.c_[bev, [0.0]])[0, :2]
        c = int(np.floor((city[0] - raster.left_m) / raster.resolution_m))
        r = int(np.floor((raster.top_m - city[1]) / raster.resolution_m))
        assert raster.observed[r, c] == seen and np.isnan(raster.probabilities[0, r, c]) != seen


def test_exported_probabilities_are_clamped_and_unobserved_is_nan():
    fuser = Fuser.new_map(CLASSES, FusionConfig(clamp=2.0))
    p = empty_bev()
    p[0] = 1.0
    for i in range(20):
        fuser.add(p, GRID.visibility_mask(CAMERA), cam_pose(0.0, 0.0, 0.0), i)
    raster = MapRaster.from_map(fuser.map, FusionConfig(clamp=2.0), crop=False)
    seen = raster.observed
    assert np.nanmax(raster.probabilities[0]) == pytest.approx(1 / (1 + np.exp(-2.0)), abs=1e-6)
    assert np.all(np.isnan(raster.probabilities[:, ~seen]))
    assert raster.count[seen].max() == 20


def test_packaged_fusion_config_equals_the_defaults():
    from hdmap.cli.options import load_fusion_config

    assert load_fusion_config(None) == FusionConfig()


def city_cell(raster: MapRaster, pose: SE3, cell: tuple[int, int]) -> tuple[int, int]:
    """(row, col) of the raster cell under BEV cell `cell` of a camera at `pose`."""
    bev = GRID.cell_to_bev(np.array([cell]))
    city = city_SE3_bev(pose).transform_points(np.c_[bev, [0.0]])[0, :2]
    return (int(np.floor((raster.top_m - city[1]) / raster.resolution_m)),
            int(np.floor((city[0] - raster.left_m) / raster.resolution_m)))


def drive(every: int, config: FusionConfig, frames: int = 200, step_m: float = 2.0) -> Fuser:
    """A straight drive along x at `step_m` per frame, every `every`-th frame fused."""
    fuser = Fuser.new_map(CLASSES, config)
    p = empty_bev()
    p[0] = 1.0
    vis = GRID.visibility_mask(CAMERA)
    for i in range(0, frames, every):
        fuser.add(p, vis, cam_pose(0.0, step_m * i, 0.0), i)
    return fuser


def test_the_evidence_rule_does_not_depend_on_frame_spacing():
    areas = {}
    for every in (1, 5, 10):
        raster = MapRaster.from_map(drive(every, FusionConfig()).map, FusionConfig())
        areas[every] = raster.observed.sum() * raster.resolution_m ** 2
    assert areas[1] > 8000                                   # 400 m of road, about 30 m wide
    assert areas[5] == pytest.approx(areas[1], rel=0.05)
    assert areas[10] == pytest.approx(areas[1], rel=0.1)     # 20 m between frames
    # A minimum on the summed weight instead (the former rule) empties the sparse map.
    summed = FusionConfig(min_mean_weight=0.0, min_weight=4.0)
    with pytest.raises(FormatError, match="no cell of the map received enough evidence"):
        MapRaster.from_map(drive(10, summed).map, summed)


def test_repeated_far_glimpses_do_not_make_a_cell_observed():
    """One frame commits the near cells; twenty from the same spot still leave a cell seen
    only at the far edge (mean confidence about 0.4) unobserved."""
    pose = cam_pose(0.0, 0.0, 0.0)
    p = empty_bev()
    p[0] = 1.0
    vis = GRID.visibility_mask(CAMERA)
    for n in (1, 20):
        fuser = Fuser.new_map(CLASSES, FusionConfig())
        for i in range(n):
            fuser.add(p, vis, pose, i)
        raster = MapRaster.from_map(fuser.map, FusionConfig(), crop=False)
        assert raster.observed[city_cell(raster, pose, (200, 128))]
        assert not raster.observed[city_cell(raster, pose, (10, 128))]
        assert np.isnan(raster.probabilities[0][city_cell(raster, pose, (10, 128))])


def test_enough_evidence_needs_both_the_mean_and_the_sum():
    weight = np.array([0.0, 0.45, 0.6, 3.0, 6.0], np.float32)
    count = np.array([0, 1, 1, 10, 10], np.int32)
    np.testing.assert_array_equal(enough_evidence(weight, count, FusionConfig()), [False, False, True, False, True])
    np.testing.assert_array_equal(enough_evidence(weight, count, FusionConfig(min_weight=1.0)),
                                  [False, False, False, False, True])


def test_a_map_without_enough_evidence_is_an_error_not_an_empty_export():
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    vis = np.zeros(GRID.shape, bool)
    vis[:20, 100:156] = True                                 # only the far edge of the view
    fuser.add(empty_bev(), vis, cam_pose(0.0, 0.0, 0.0), 0)
    with pytest.raises(FormatError, match=r"no cell of the map received enough evidence: \d+ cells .* "
                                          r"seen by at most 1 frames each, and the best mean confidence"):
        MapRaster.from_map(fuser.map, FusionConfig())


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_probabilities_are_refused(bad):
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    p = empty_bev()
    p[1, 40, 17] = bad
    with pytest.raises(FormatError, match="1 of 131072 BEV probabilities are NaN or infinite"):
        fuser.add(p, GRID.visibility_mask(CAMERA), cam_pose(0.0, 0.0, 0.0), 0)
    assert not fuser.map.tiles and fuser.frames == 0          # nothing was written


def test_a_state_with_non_finite_sums_does_not_export():
    fuser = drive(10, FusionConfig(), frames=20)
    tile = next(iter(fuser.map.tiles.values()))
    tile.sums[3, 3, 0] = np.nan
    with pytest.raises(FormatError, match="NaN or infinite sums"):
        MapRaster.from_map(fuser.map, FusionConfig())


def test_a_frame_that_sees_nothing_changes_nothing():
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    fuser.add(np.full((2, *GRID.shape), 0.9, np.float32), np.zeros(GRID.shape, bool), cam_pose(0.0, 0.0, 0.0), 0)
    assert not fuser.map.tiles and fuser.frames == 1


def test_an_older_frame_after_a_merge_keeps_the_newer_merged_views():
    """The fuser skips the per-cell time comparison for frames newer than all it added to
    a tile; a merge brings newer times in, which it must notice."""
    frames = random_frames(3, seed=4)
    (p0, vis, pose, _), (p1, *_), (p2, *_) = frames
    fused, other, reference = (Fuser.new_map(CLASSES, FusionConfig()) for _ in range(3))
    fused.add(p0, vis, pose, 10)
    other.add(p1, vis, pose, 20)
    fused.map.merge(other.map)
    fused.add(p2, vis, pose, 15)
    for probabilities, t in ((p0, 10), (p1, 20), (p2, 15)):
        reference.add(probabilities, vis, pose, t)
    assert set(fused.map.tiles) == set(reference.map.tiles)
    for key, tile in reference.map.tiles.items():
        np.testing.assert_array_equal(fused.map.tiles[key].latest_t, tile.latest_t)
        np.testing.assert_array_equal(fused.map.tiles[key].latest, tile.latest)
        np.testing.assert_array_equal(fused.map.tiles[key].count, tile.count)
    assert any((tile.latest_t == 20).any() for tile in fused.map.tiles.values())


def test_a_bev_of_another_grid_is_refused():
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    with pytest.raises(FormatError, match=r"BEV \(128, 128\) .* expected the fusion grid's \(256, 256\)"):
        fuser.add(np.zeros((2, 128, 128), np.float32), np.ones((128, 128), bool), cam_pose(0.0, 0.0, 0.0), 0)


def test_layers_that_do_not_match_the_classes_are_refused():
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    with pytest.raises(FormatError, match="3 layers for map classes"):
        fuser.add(np.zeros((3, *GRID.shape), np.float32), GRID.visibility_mask(CAMERA), cam_pose(0.0, 0.0, 0.0), 0)


@pytest.mark.parametrize(("key", "value"), [("resolution_m", -0.1), ("tile_px", 0), ("eps", 0.0),
                                            ("far_weight", 1.5), ("min_mean_weight", 1.2), ("min_weight", -1.0),
                                            ("clamp", 0.0), ("threshold", 1.0)])
def test_bad_fusion_values_are_refused_by_name(key, value):
    with pytest.raises(ConfigError, match=f"fusion config: {key} = "):
        FusionConfig(**{key: value})
    with pytest.raises(ConfigError, match="priors.drivable"):
        FusionConfig(priors={"drivable": 1.0})


def test_a_bad_value_in_a_fusion_file_names_the_file(tmp_path):
    path = tmp_path / "fusion.toml"
    path.write_text("threshold = 2.0\n")
    from hdmap.cli.options import load_fusion_config

    with pytest.raises(ConfigError, match=r"fusion.toml: fusion config: threshold = 2.0; expected in \(0, 1\)"):
        load_fusion_config(str(path))


def test_two_cameras_of_one_moment_are_one_observation_of_the_vehicles():
    """Two views with the same time: where they overlap, the latest vehicle layer keeps
    the larger probability (a car either camera sees), not whichever came second; a later
    moment's view replaces it."""
    vis = GRID.visibility_mask(CAMERA)
    seen, unseen = empty_bev(), empty_bev()
    seen[1] = 0.9
    unseen[1] = 0.1
    pose = cam_pose(0.0, 0.0, 0.0)
    fuser = Fuser.new_map(CLASSES, FusionConfig())
    fuser.add(seen, vis, pose, 10**9)
    fuser.add(unseen, vis, pose, 10**9)           # the second camera of the moment
    tiles = list(fuser.map.tiles.values())
    assert sum(int((t.count == 2).sum()) for t in tiles) > 1000
    for tile in tiles:
        np.testing.assert_allclose(tile.latest[tile.count == 2, 0], 0.9, atol=1e-5)
    fuser.add(unseen, vis, pose, 2 * 10**9)       # the next moment: the newer view wins
    for tile in tiles:
        np.testing.assert_allclose(tile.latest[tile.count == 3, 0], 0.1, atol=1e-5)


def test_a_cameras_reliability_weights_its_evidence_not_its_coverage():
    vis = GRID.visibility_mask(CAMERA)
    p = empty_bev()
    p[0] = 0.9
    pose = cam_pose(0.0, 0.0, 0.0)
    full, half = (Fuser.new_map(CLASSES, FusionConfig(camera_weights=w)) for w in ({}, {"side": 0.5}))
    full.add(p, vis, pose, 0, "side")
    half.add(p, vis, pose, 0, "side")
    for key, tile in full.map.tiles.items():
        other = half.map.tiles[key]
        np.testing.assert_allclose(other.logodds[:, :, 0], 0.5 * tile.logodds[:, :, 0], atol=1e-5)
        np.testing.assert_array_equal(other.count, tile.count)
        np.testing.assert_allclose(other.weight, tile.weight)
    # Other cameras keep weight 1.
    other_camera = Fuser.new_map(CLASSES, FusionConfig(camera_weights={"side": 0.5}))
    other_camera.add(p, vis, pose, 0, "front")
    for key, tile in full.map.tiles.items():
        np.testing.assert_allclose(other_camera.map.tiles[key].logodds, tile.logodds)


@pytest.mark.parametrize("weights", [{"a": -1.0}, {"a": "1"}, {"a": True}, {"a": 5.0}])
def test_bad_camera_weights_are_refused(weights):
    with pytest.raises(ConfigError, match="camera_weights.a"):
        FusionConfig(camera_weights=weights)


def test_views_taking_turns_fuse_bit_for_bit_as_views_set_up_afresh():
    # A ring's cameras take turns through one fuser's reused layer buffers: nothing of one
    # view stays in them for the next, the map is that of a fresh fuser for every frame
    # (fresh buffers) on the same map, to the last bit.
    classes = ("drivable", "vehicle", "lane_white", "ped_crossing", "image_paint")
    rng = np.random.default_rng(3)
    full = GRID.visibility_mask(CAMERA)
    part = full.copy()
    part[:, :110] = False
    frames = [(rng.random((len(classes), *GRID.shape), dtype=np.float32), (full, part)[i % 2],
               cam_pose(0.3 * i, 2.0 * i, 0.5 * i), i // 2 * 10**8, ("ring_front_center", "ring_side_right")[i % 2])
              for i in range(8)]
    kept = Fuser.new_map(classes, FusionConfig())
    for frame in frames:
        kept.add(*frame)
    afresh = Fuser.new_map(classes, FusionConfig())
    for frame in frames:
        Fuser(afresh.map, FusionConfig()).add(*frame)
    assert kept.map.tiles.keys() == afresh.map.tiles.keys()
    for key, tile in kept.map.tiles.items():
        for name, array in tile.arrays().items():
            np.testing.assert_array_equal(array, afresh.map.tiles[key].arrays()[name], err_msg=f"{key} {name}")


def _whole_tiles_raster(tiled_map: TiledMap, config: FusionConfig) -> tuple[np.ndarray, np.ndarray]:
    """(probabilities, count) of `MapRaster.from_map` (uncropped) computed over every cell
    of every tile: the reference for its conversion of the observed cells' boxes only."""
    tx0, ty0, tx1, ty1 = tiled_map.bounds_tiles()
    n, c = tiled_map.tile_px, len(tiled_map.classes)
    probs = np.full((c, (ty1 - ty0 + 1) * n, (tx1 - tx0 + 1) * n), np.nan, np.float32)
    count = np.zeros(probs.shape[1:], np.int32)
    prior = np.log(np.float32(tiled_map.priors) / (1 - np.float32(tiled_map.priors)), dtype=np.float32)
    for (tx, ty), tile in tiled_map.tiles.items():
        block = (slice((ty1 - ty) * n, (ty1 - ty + 1) * n), slice((tx - tx0) * n, (tx - tx0 + 1) * n))
        seen = enough_evidence(tile.weight, tile.count, config)
        p = (1.0 / (1.0 + np.exp(-(np.clip(tile.logodds, -config.clamp, config.clamp) + prior)))).astype(np.float32)
        mean = tile.sums[:, :, c + 1:] / np.maximum(tile.weight, 1e-6)[:, :, None]
        p[:, :, tiled_map.dynamic_index] = np.minimum(tile.latest, mean)
        p[~seen] = np.nan
        probs[(slice(None), *block)] = p.transpose(2, 0, 1)
        count[block] = np.where(seen, tile.count, 0)
    return probs, count


def test_the_export_converts_the_observed_cells_boxes_as_it_would_whole_tiles():
    # Frames near tile corners leave tiles seen over a sliver, and one tile seen only by
    # far glimpses (no cell with enough evidence): every cell comes out as over whole tiles.
    config = FusionConfig(tile_px=64)
    fuser = Fuser.new_map(CLASSES, config)
    rng = np.random.default_rng(5)
    for i in range(6):
        fuser.add(rng.random((2, *GRID.shape), dtype=np.float32), GRID.visibility_mask(CAMERA),
                  cam_pose(rng.uniform(-np.pi, np.pi), *rng.uniform(-8, 8, 2) + 64 * config.resolution_m), i)
    assert any(not enough_evidence(t.weight, t.count, config).all() for t in fuser.map.tiles.values())
    raster = MapRaster.from_map(fuser.map, config, crop=False)
    probs, count = _whole_tiles_raster(fuser.map, config)
    np.testing.assert_array_equal(raster.probabilities, probs)
    np.testing.assert_array_equal(raster.count, count)
    assert raster.observed.sum() > 50_000
