"""Vectorisation of synthetic rasters: dashed, solid and double lines, a line across a
tile border, crossings, road edges; determinism."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from hdmap.export.raster import MapRaster
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3
from hdmap.mapping.fusion import Fuser, FusionConfig
from hdmap.vectorize.areas import EDGE_MARGIN_M, EDGE_TOLERANCE_M, cell_polygons, clipped, lines_of
from hdmap.vectorize.elements import MapVectors, RoadEdge
from hdmap.vectorize.extract import vectorize_raster

R = 0.15625
CLASSES = ("drivable", "vehicle", "lane_white", "lane_yellow", "ped_crossing")


def raster_of(layers: dict[str, np.ndarray], shape=(160, 640), observed: np.ndarray | None = None) -> MapRaster:
    """A MapRaster with its top-left corner at city (0, 100 m); row 0 north."""
    probs = np.zeros((len(CLASSES), *shape), np.float32)
    for name, mask in layers.items():
        probs[CLASSES.index(name)] = mask
    count = np.ones(shape, np.int32) if observed is None else observed.astype(np.int32)
    probs[:, count == 0] = np.nan
    return MapRaster(probs, count, CLASSES, R, 0.0, 100.0)


def east_band(shape, row0: int, width: int, spans: list[tuple[int, int]]) -> np.ndarray:
    m = np.zeros(shape, np.float32)
    for c0, c1 in spans:
        m[row0:row0 + width, c0:c1] = 1.0
    return m


def row_y(row: float) -> float:
    return 100.0 - row * R


def test_dashed_line_is_one_dashed_line_across_its_gaps():
    # 3 m dashes (19 cells) every 9 m (58 cells), two cells wide, along row 80.
    spans = [(20 + k * 58, 39 + k * 58) for k in range(10)]
    v = vectorize_raster(raster_of({"lane_white": east_band((160, 640), 79, 2, spans)}))
    assert len(v.lane_lines) == 1
    ln = v.lane_lines[0]
    assert (ln.color, ln.style, ln.cls) == ("white", "dashed", "lane_white")
    xs = ln.points_m[:, 0]
    assert xs.min() < 20 * R + 0.5 and xs.max() > spans[-1][1] * R - 0.5   # spans the whole line
    assert np.abs(ln.points_m[:, 1] - row_y(80)).max() < 0.1              # on the band's centre


def test_solid_line_is_solid_and_yellow_stays_yellow():
    v = vectorize_raster(raster_of({"lane_yellow": east_band((160, 640), 79, 2, [(20, 600)])}))
    assert [(ln.color, ln.style) for ln in v.lane_lines] == [("yellow", "solid")]
    assert LineString(v.lane_lines[0].points_m).length == pytest.approx(580 * R, abs=0.5)


def test_double_line_as_one_wide_band_is_double():
    # Two stripes 0.24 m apart blur into a band 3-4 cells wide.
    v = vectorize_raster(raster_of({"lane_yellow": east_band((160, 640), 78, 4, [(20, 600)])}))
    assert [(ln.color, ln.style) for ln in v.lane_lines] == [("yellow", "double_solid")]


def _labelled(stripes: list[np.ndarray], shape=(160, 640)) -> np.ndarray:
    """Cells of `stripes` (city x/y centre lines) labelled as the ground truth labels paint:
    a LANE_LABEL_WIDTH_M band around each, cell centres inside."""
    from rasterio import features

    from hdmap.data.groundtruth import LANE_LABEL_WIDTH_M
    shapes = [LineString(xy).buffer(LANE_LABEL_WIDTH_M / 2, cap_style="flat") for xy in stripes]
    transform = raster_of({}, shape).city_transform()
    return features.rasterize(shapes, out_shape=shape, transform=transform).astype(np.float32)


@pytest.mark.parametrize("heading_deg", [0.0, 20.0, 35.0, 45.0])
def test_ground_truth_labels_read_single_and_double_at_any_heading(heading_deg):
    # The labels are two cells wide for one stripe and about 3.5 for a double line; read
    # obliquely, a single band measures up to about 0.31 m, and was once taken for a double.
    from hdmap.data.groundtruth import DOUBLE_OFFSET_M, offset_polyline
    t = np.radians(heading_deg)
    centre = np.array([10.0, 88.0]) + np.outer(np.linspace(0.0, 80.0, 161), [np.cos(t), np.sin(t)])
    centre = centre[(centre[:, 0] < 95.0) & (centre[:, 1] < 98.0)]
    single = vectorize_raster(raster_of({"lane_white": _labelled([centre])}))
    assert [ln.style for ln in single.lane_lines] == ["solid"]
    double = _labelled([offset_polyline(centre, DOUBLE_OFFSET_M), offset_polyline(centre, -DOUBLE_OFFSET_M)])
    assert [ln.style for ln in vectorize_raster(raster_of({"lane_yellow": double})).lane_lines] == ["double_solid"]


def test_double_line_as_two_resolved_stripes_is_one_double_line_between_them():
    # Two 1-cell stripes with one empty cell between (0.31 m apart), the upper one dashed.
    m = east_band((160, 640), 80, 1, [(20, 600)])
    m += east_band((160, 640), 78, 1, [(20 + k * 58, 39 + k * 58) for k in range(10)])
    v = vectorize_raster(raster_of({"lane_yellow": m}))
    assert len(v.lane_lines) == 1
    ln = v.lane_lines[0]
    assert ln.is_double and ln.color == "yellow"
    assert np.abs(ln.points_m[:, 1] - row_y(79.5)).max() < 0.12          # midway between the stripes
    # Seen along the line (eastwards: the solid stripe is south, on the right).
    assert ln.style in ("dashed_solid", "solid_dashed")
    heading_east = ln.points_m[-1, 0] > ln.points_m[0, 0]
    assert ln.style == ("dashed_solid" if heading_east else "solid_dashed")


def test_separate_parallel_lines_a_lane_apart_are_not_joined_or_doubled():
    m = east_band((160, 640), 40, 2, [(20 + k * 58, 39 + k * 58) for k in range(10)])
    m += east_band((160, 640), 62, 2, [(20, 600)])  # 3.4 m south
    v = vectorize_raster(raster_of({"lane_white": m}))
    assert sorted(ln.style for ln in v.lane_lines) == ["dashed", "solid"]


def _fused_line(tile_px: int) -> MapRaster:
    """A solid white line 30 m long fused from one BEV frame into tiles of `tile_px`."""
    grid = BevGrid()
    probs = np.zeros((len(CLASSES), *grid.shape), np.float32)
    probs[2, 40:230, 127:129] = 1.0     # straight ahead of the camera
    probs[0] = 1.0
    visible = np.ones(grid.shape, bool)
    fuser = Fuser.new_map(CLASSES, FusionConfig(tile_px=tile_px))
    # Camera on the ground at city (37, 13), looking north-east: crosses 10 m and 40 m tile borders.
    cam = SE3.from_yaw(np.radians(40.0), [37.0, 13.0, 0.0]).compose(
        SE3(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 0.0]))
    fuser.add(probs, visible, cam, 0)
    return MapRaster.from_map(fuser.map, FusionConfig(tile_px=tile_px))


def test_a_line_across_tile_borders_is_one_line_whatever_the_tiling():
    lines = {}
    for tile_px in (64, 256):
        v = vectorize_raster(_fused_line(tile_px))
        assert len(v.lane_lines) == 1 and v.lane_lines[0].style == "solid"
        lines[tile_px] = v.lane_lines[0].points_m
    xy = lines[64]
    # It crosses tile borders of the 10 m (64-cell) tiling.
    assert len(set(np.floor(xy[:, 0] / 10.0))) > 1 and len(set(np.floor(xy[:, 1] / 10.0))) > 1
    assert LineString(xy).length == pytest.approx(190 * R, abs=0.6)
    assert LineString(xy).hausdorff_distance(LineString(lines[256])) < 1e-6


def test_crossing_is_a_polygon_with_two_long_edges():
    m = np.zeros((160, 640), np.float32)
    m[40:60, 100:180] = 1.0                  # 12.5 m x 3.1 m
    v = vectorize_raster(raster_of({"ped_crossing": m}))
    assert len(v.crossings) == 1
    c = v.crossings[0]
    poly = c.polygon()
    assert poly.area == pytest.approx(80 * 20 * R * R, rel=0.05) and poly.exterior.is_ccw
    (strip,) = c.strips()
    a, b = strip
    assert np.linalg.norm(a[1] - a[0]) == pytest.approx(12.5, abs=0.3)
    assert np.dot(a[1] - a[0], b[1] - b[0]) > 0          # both edges run the same way
    assert c.score == pytest.approx(1.0)


def test_ring_of_crossings_around_a_junction_gives_one_strip_per_side():
    m = np.zeros((160, 640), np.float32)
    m[20:140, 200:220] = m[20:140, 300:320] = 1.0
    m[20:40, 200:320] = m[120:140, 200:320] = 1.0
    (c,) = vectorize_raster(raster_of({"ped_crossing": m})).crossings
    assert len(c.holes_m) == 1
    assert len(c.strips()) == 4


def test_road_edges_follow_the_drivable_outline_inside_the_observed_area():
    drivable = np.zeros((160, 640), np.float32)
    drivable[50:110, :] = 1.0                # an east-west road, 9.4 m wide
    observed = np.zeros((160, 640), bool)
    observed[:, 100:500] = True              # the map saw 62.5 m of it
    v = vectorize_raster(raster_of({"drivable": drivable}, observed=observed))
    assert len(v.road_edges) == 2
    ys = sorted(float(np.mean(e.points_m[:, 1])) for e in v.road_edges)
    assert ys == pytest.approx([row_y(110), row_y(50)], abs=0.05)
    for e in v.road_edges:                   # the ends of the observed area are not edges
        assert LineString(e.points_m).length == pytest.approx(400 * R - 2 * (EDGE_MARGIN_M - EDGE_TOLERANCE_M),
                                                              abs=0.2)
    assert not v.lane_lines and not v.crossings


def test_an_edge_on_the_ragged_boundary_of_the_observed_area_stays_one_edge_in_map_and_truth():
    # The road's far side was seen only 2-5 cells (0.3-0.8 m) beyond its edge, in ragged
    # steps: the observed region (shrunk by 0.5 m) runs on both sides of the edge.
    drivable = np.zeros((160, 640), np.float32)
    drivable[50:110, :] = 1.0
    observed = np.zeros((160, 640), bool)
    beyond = np.random.default_rng(3).integers(2, 6, size=640 // 8).repeat(8)
    for col in range(100, 500):
        observed[:110 + beyond[col], col] = True
    raster = raster_of({"drivable": drivable}, observed=observed)
    region = raster.observed_region
    edge = LineString([(0.0, row_y(110)), (640 * R, row_y(110))])
    assert len(lines_of(shapely.intersection(edge, region))) > 3    # cut by the region alone
    south = [e for e in vectorize_raster(raster).road_edges if np.mean(e.points_m[:, 1]) < row_y(80)]
    truth = clipped(MapVectors(road_edges=[RoadEdge(np.asarray(edge.coords))]), region, edges=True).road_edges
    for edges in (south, truth):
        assert len(edges) == 1
        assert LineString(edges[0].points_m).length == pytest.approx(400 * R, abs=1.0)


def test_vectorisation_is_deterministic():
    m = east_band((160, 640), 79, 2, [(20 + k * 58, 39 + k * 58) for k in range(10)])
    rng = np.random.default_rng(0)
    noisy = np.clip(m + rng.uniform(0, 0.6, m.shape).astype(np.float32), 0, 1)
    a, b = (vectorize_raster(raster_of({"lane_white": noisy})) for _ in range(2))
    assert len(a.lane_lines) == len(b.lane_lines)
    assert all(np.array_equal(x.points_m, y.points_m) and x.style == y.style
               for x, y in zip(a.lane_lines, b.lane_lines, strict=True))
    assert shapely.equals_exact(LineString(a.lane_lines[0].points_m), LineString(b.lane_lines[0].points_m), 0)


def test_cell_polygons_are_in_cell_coordinates_without_a_georeference_warning():
    mask = np.zeros((5, 6), bool)
    mask[1:3, 0:2] = True
    with warnings.catch_warnings():
        warnings.simplefilter("error")       # rasterio warns about an identity transform
        at_origin = cell_polygons(mask)
        shifted = cell_polygons(mask, row0=2, col0=3)
    assert [p.bounds for p in at_origin] == [(0.0, 1.0, 2.0, 3.0)]
    assert [p.bounds for p in shifted] == [(3.0, 3.0, 5.0, 5.0)]


IMAGE_CLASSES = (*CLASSES, "image_paint")


def _with_image_paint(network: np.ndarray, image: np.ndarray, color: str = "white") -> MapRaster:
    """A raster whose network layer of `color` is `network` and whose `image_paint` layer is
    `image` (0.5 where the camera saw nothing)."""
    probs = np.zeros((len(IMAGE_CLASSES), *network.shape), np.float32)
    probs[IMAGE_CLASSES.index(f"lane_{color}")] = network
    probs[IMAGE_CLASSES.index("image_paint")] = image
    return MapRaster(probs, np.ones(network.shape, np.int32), IMAGE_CLASSES, R, 0.0, 100.0)


SHAPE = (160, 640)
UNBROKEN = east_band(SHAPE, 79, 2, [(20, 600)])                         # how the network paints both
DASHES = east_band(SHAPE, 79, 2, [(20 + k * 58, 39 + k * 58) for k in range(10)])   # 3 m every 9 m


def _image(paint: np.ndarray, background: float = 0.05) -> np.ndarray:
    return np.where(paint > 0, 0.95, background).astype(np.float32)


def test_an_unbroken_network_line_is_dashed_where_the_camera_saw_dashes():
    v = vectorize_raster(_with_image_paint(UNBROKEN, _image(DASHES)))
    assert [(ln.color, ln.style) for ln in v.lane_lines] == [("white", "dashed")]
    # The same layers, the camera seeing the paint unbroken: solid.
    v = vectorize_raster(_with_image_paint(UNBROKEN, _image(UNBROKEN)))
    assert [(ln.color, ln.style) for ln in v.lane_lines] == [("white", "solid")]


def test_image_paint_a_cell_off_the_network_line_still_counts():
    # The camera's dashes two cells (0.31 m) south of the network's band: within the search.
    v = vectorize_raster(_with_image_paint(UNBROKEN, _image(np.roll(DASHES, 2, axis=0))))
    assert [ln.style for ln in v.lane_lines] == ["dashed"]


def test_a_gappy_network_line_seen_solid_by_the_camera_is_solid():
    v = vectorize_raster(_with_image_paint(DASHES, _image(UNBROKEN), color="yellow"))
    assert [(ln.color, ln.style) for ln in v.lane_lines] == [("yellow", "solid")]


def test_where_the_camera_saw_too_little_the_network_rules_decide():
    # Only the first fifth of the line seen (dashes there): the network's unbroken band reads solid.
    image = np.full(SHAPE, 0.5, np.float32)
    image[:, :140] = _image(DASHES)[:, :140]
    v = vectorize_raster(_with_image_paint(UNBROKEN, image))
    assert [ln.style for ln in v.lane_lines] == ["solid"]
    # And with the rule off, dashes seen all along change nothing either.
    from hdmap.vectorize.lines import LineSettings

    off = LineSettings(image_dashed_below=0.0, image_solid_above=1.0)
    v = vectorize_raster(_with_image_paint(UNBROKEN, _image(DASHES)), off)
    assert [ln.style for ln in v.lane_lines] == ["solid"]


def test_image_paint_along_measures_coverage_and_what_was_seen():
    from rasterio.transform import Affine

    from hdmap.vectorize.areas import array_sampler
    from hdmap.vectorize.lines import image_paint_along

    t = Affine(R, 0.0, 0.0, 0.0, -R, 100.0)
    line = np.array([[20 * R, row_y(80)], [600 * R, row_y(80)]])
    cover, seen, dash = image_paint_along(line, array_sampler(_image(DASHES), 0.5), t)
    assert seen == 1.0
    assert 0.3 < cover < 0.45            # 3 m of every 9 m, each dash lengthened by the cell
    assert 2.9 < dash < 3.4
    cover, seen, dash = image_paint_along(line, array_sampler(_image(UNBROKEN), 0.5), t)
    assert cover > 0.99 and seen == 1.0 and dash > 90
    cover, seen, dash = image_paint_along(line, array_sampler(np.full(SHAPE, 0.5, np.float32), 0.5), t)
    assert np.isnan(cover) and seen == 0.0
    # Off the raster counts as unseen.
    cover, seen, _ = image_paint_along(line + [0.0, 200.0], array_sampler(_image(UNBROKEN), 0.5), t)
    assert np.isnan(cover) and seen == 0.0


def test_specks_of_a_faint_line_are_no_dashes():
    # The camera saw the line but only specks of paint on it (2 cells every 2 m): not dashed.
    specks = east_band(SHAPE, 79, 2, [(20 + k * 13, 22 + k * 13) for k in range(44)])
    v = vectorize_raster(_with_image_paint(UNBROKEN, _image(specks)))
    assert [ln.style for ln in v.lane_lines] == ["solid"]
    # The same rule for a line only the camera saw: pieces of 0.8 m every 2.5 m are a faint
    # solid line, not dashes (3 m every 9 m).
    pieces = east_band(SHAPE, 79, 2, [(20 + k * 16, 25 + k * 16) for k in range(35)])
    assert [(ln.color, ln.style) for ln in vectorize_raster(_camera_raster(_image(pieces))).lane_lines] == [
        ("white", "solid")]


def test_bad_image_rule_settings_are_refused():
    from hdmap.errors import ConfigError
    from hdmap.vectorize.lines import LineSettings

    with pytest.raises(ConfigError, match="image_dashed_below"):
        LineSettings(image_dashed_below=0.95, image_solid_above=0.9)
    with pytest.raises(ConfigError, match="image_seen_share"):
        LineSettings(image_seen_share=1.5)


def _zebra() -> tuple[np.ndarray, np.ndarray, shapely.Polygon]:
    """(network crossing, image paint, true crossing): zebra stripes 3 cells wide every 6
    across rows 40-117, cols 256-274; the network's crossing 6 cells (0.94 m) east of it
    and 4 cells larger each side across the road."""
    image = np.full(SHAPE, 0.05, np.float32)
    for r in range(40, 118, 6):
        image[r:r + 3, 256:275] = 0.95
    network = np.zeros(SHAPE, np.float32)
    network[36:124, 262:281] = 0.9
    true = shapely.box(256 * R, row_y(118 - 1 + 0.5) - 0.5 * R, 275 * R, row_y(40))
    return network, image, true


def _crossing_raster(network: np.ndarray, image: np.ndarray | None) -> MapRaster:
    classes = IMAGE_CLASSES if image is not None else CLASSES
    probs = np.zeros((len(classes), *SHAPE), np.float32)
    probs[classes.index("ped_crossing")] = network
    if image is not None:
        probs[classes.index("image_paint")] = image
    return MapRaster(probs, np.ones(SHAPE, np.int32), classes, R, 0.0, 100.0)


def test_a_crossing_the_camera_saw_lies_on_its_stripes():
    network, image, true = _zebra()
    (seen,) = vectorize_raster(_crossing_raster(network, image)).crossings
    assert shapely.centroid(seen.polygon()).distance(shapely.centroid(true)) < 0.2
    assert abs(seen.polygon().area / true.area - 1.0) < 0.15
    # Without the camera's paint the network's crossing stays, a metre off.
    (alone,) = vectorize_raster(_crossing_raster(network, None)).crossings
    assert shapely.centroid(alone.polygon()).distance(shapely.centroid(true)) > 0.8
    # Nor where the camera did not look.
    (unseen,) = vectorize_raster(_crossing_raster(network, np.full(SHAPE, 0.5, np.float32))).crossings
    assert unseen.polygon().equals_exact(alone.polygon(), 1e-9)


def test_stripes_far_from_any_network_crossing_are_no_crossing():
    network, image, _ = _zebra()
    network[:] = 0.0
    network[36:124, 500:520] = 0.9       # the network's only crossing, 35 m east of the stripes
    crossings = vectorize_raster(_crossing_raster(network, image)).crossings
    assert crossings == []               # seen, and no stripes there: none


def test_snapped_crossings_are_the_same_whatever_the_windows():
    network, image, _ = _zebra()
    raster = _crossing_raster(network, image)
    whole = vectorize_raster(raster).crossings
    windowed = vectorize_raster(raster, window_px=48).crossings
    assert len(whole) == len(windowed) == 1
    assert whole[0].polygon().equals_exact(windowed[0].polygon(), 1e-9)


def _camera_raster(image: np.ndarray, network_white: np.ndarray | None = None) -> MapRaster:
    """All drivable; the network's white paint `network_white` (none if None); `image` the
    image paint."""
    probs = np.zeros((len(IMAGE_CLASSES), *SHAPE), np.float32)
    probs[IMAGE_CLASSES.index("drivable")] = 0.9
    if network_white is not None:
        probs[IMAGE_CLASSES.index("lane_white")] = network_white
    probs[IMAGE_CLASSES.index("image_paint")] = image
    return MapRaster(probs, np.ones(SHAPE, np.int32), IMAGE_CLASSES, R, 0.0, 100.0)


def test_a_line_only_the_camera_saw_is_a_white_line_of_its_own():
    from hdmap.vectorize.lines import CAMERA_LINE_SCORE

    v = vectorize_raster(_camera_raster(_image(UNBROKEN)))
    assert [(ln.color, ln.style, ln.score) for ln in v.lane_lines] == [("white", "solid", CAMERA_LINE_SCORE)]
    ln = v.lane_lines[0]
    assert np.abs(ln.points_m[:, 1] - row_y(80)).max() < 0.1              # on the paint's centre
    assert ln.points_m[:, 0].min() < 21 * R + 0.5 and ln.points_m[:, 0].max() > 599 * R - 0.5
    (dashed,) = vectorize_raster(_camera_raster(_image(DASHES))).lane_lines
    assert (dashed.color, dashed.style) == ("white", "dashed")


def test_the_camera_adds_no_line_beside_the_networks_nor_for_blobs():
    # The network's own line, with the camera's paint on it: one line, the network's.
    v = vectorize_raster(_camera_raster(_image(UNBROKEN), network_white=UNBROKEN))
    assert len(v.lane_lines) == 1 and v.lane_lines[0].score > 0.5
    # A car roof (1.6 m wide) and a 2 m stub: no line.
    blobs = np.zeros(SHAPE, np.float32)
    blobs[60:70, 100:130] = 1.0
    blobs[100:102, 300:313] = 1.0
    assert vectorize_raster(_camera_raster(_image(blobs))).lane_lines == []
    # Paint off the road is no lane line.
    off_road = _camera_raster(_image(UNBROKEN))
    off_road.probabilities[IMAGE_CLASSES.index("drivable")] = 0.1
    assert vectorize_raster(off_road).lane_lines == []


def test_camera_lines_are_the_same_whatever_the_windows():
    raster = _camera_raster(_image(DASHES))
    whole, windowed = vectorize_raster(raster).lane_lines, vectorize_raster(raster, window_px=48).lane_lines
    assert len(whole) == len(windowed) == 1
    np.testing.assert_allclose(whole[0].points_m, windowed[0].points_m)
