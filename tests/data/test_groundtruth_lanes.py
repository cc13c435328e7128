"""Ground truth of the HD-map classes: painted lane lines and pedestrian crossings."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from hdmap.data import argoverse2
from hdmap.data.groundtruth import DASH_GAP_M, DASH_M, GroundTruthRasterizer, class_set, painted_strokes
from hdmap.data.records import LaneMark, LaneSegment, VectorMap
from hdmap.data.simulate.render import lane_strokes
from hdmap.geometry.grid import BevGrid
from hdmap.geometry.se3 import SE3

GRID = BevGrid()
CELL = 40.0 / 256
HDMAP = class_set("hdmap")
NAMES = tuple(c.name for c in HDMAP)


def cells_inside(x_ranges, y_range) -> np.ndarray:
    """Cells whose centre lies in one of the BEV boxes, from the cell-centre formula written
    out: row r has its centre (256 - 0.5 - r) * cell ahead, column c (128 - 0.5 - c) * cell left."""
    r = np.arange(256)[:, None]
    c = np.arange(256)[None, :]
    x, y = (256 - 0.5 - r) * CELL, (128 - 0.5 - c) * CELL
    inside_x = np.zeros((256, 1), bool)
    for x0, x1 in x_ranges:
        inside_x |= (x > x0) & (x < x1)
    return inside_x & (y > y_range[0]) & (y < y_range[1])


def lane(mark: str, x0: float, x1: float, y: float = 0.0) -> LaneSegment:
    """A lane whose left boundary runs straight ahead of the camera (BEV x from x0 to x1 at
    BEV y = y; the simple camera's BEV frame is the ego frame shifted 1 m ahead)."""
    left = np.array([[x0 + 1.0, y, 0.0], [x1 + 1.0, y, 0.0]])
    right = left - [0.0, 3.5, 0.0]
    return LaneSegment(1, left, right, mark, "NONE")


def labels(simple_camera, vector_map: VectorMap, classes=HDMAP) -> dict[str, np.ndarray]:
    out = GroundTruthRasterizer(GRID, simple_camera, classes)(SE3.identity(), vector_map, None)
    return dict(zip(out.classes, out.masks, strict=True))


@pytest.mark.parametrize(("mark", "expected"), [
    ("DASHED_WHITE", ("white", ("dashed",), "dashed")),
    ("SOLID_YELLOW", ("yellow", ("solid",), "solid")),
    ("DOUBLE_SOLID_YELLOW", ("yellow", ("solid", "solid"), "double_solid")),
    ("DOUBLE_DASH_WHITE", ("white", ("dashed", "dashed"), "double_dashed")),
    ("DASH_SOLID_YELLOW", ("yellow", ("dashed", "solid"), "dashed_solid")),
    ("SOLID_DASH_WHITE", ("white", ("solid", "dashed"), "solid_dashed")),
])
def test_painted_mark_types_parse_into_colour_and_style(mark, expected):
    m = LaneMark.parse(mark)
    assert (m.color, m.lines, m.style) == expected


@pytest.mark.parametrize("mark", ["NONE", "UNKNOWN", "SOLID_BLUE", ""])
def test_unpainted_mark_types_draw_nothing(mark):
    assert LaneMark.parse(mark) is None


def test_solid_line_straight_ahead_labels_the_two_centre_columns(simple_camera):
    # The line at y = 0 runs between columns 127 and 128 (centres at -+0.078 m); the
    # 0.3125 m label band holds those two centres and no other (next ones at -+0.234 m).
    got = labels(simple_camera, VectorMap([], [lane("SOLID_WHITE", 5.0, 20.0)]))
    expected = cells_inside([(5.0, 20.0)], (-CELL, CELL))
    assert np.array_equal(got["lane_white"], expected)
    assert set(np.flatnonzero(got["lane_white"].any(0))) == {127, 128}
    assert not got["lane_yellow"].any() and not got["ped_crossing"].any() and not got["drivable"].any()


def test_dashed_line_labels_3_m_dashes_every_9_m(simple_camera):
    got = labels(simple_camera, VectorMap([], [lane("DASHED_YELLOW", 2.0, 38.0)]))
    dashes = [(2.0 + k * (DASH_M + DASH_GAP_M), 5.0 + k * (DASH_M + DASH_GAP_M)) for k in range(4)]
    assert dashes[-1] == (29.0, 32.0)
    assert np.array_equal(got["lane_yellow"], cells_inside(dashes, (-CELL, CELL)))
    assert not got["lane_white"].any()


def test_double_line_labels_both_stripes_four_columns_wide(simple_camera):
    # Stripes at -+0.12 m, each labelled 0.15625 m either side: |y| < 0.276 m.
    got = labels(simple_camera, VectorMap([], [lane("DOUBLE_SOLID_YELLOW", 5.0, 20.0)]))
    assert np.array_equal(got["lane_yellow"], cells_inside([(5.0, 20.0)], (-0.12 - CELL, 0.12 + CELL)))
    assert set(np.flatnonzero(got["lane_yellow"].any(0))) == {126, 127, 128, 129}


def test_dashed_type_labels_a_dashed_line_whole_and_a_solid_one_not_at_all(simple_camera):
    # lane_dashed is the line's type: the dashed line's band from end to end, gaps included,
    # of either colour; the solid line beside it (BEV y = 3 m) has none.
    got = labels(simple_camera, VectorMap([], [lane("DASHED_YELLOW", 2.0, 38.0), lane("SOLID_WHITE", 2.0, 38.0, 3.0)]),
                 class_set("hdmap_dash"))
    assert np.array_equal(got["lane_dashed"], cells_inside([(2.0, 38.0)], (-CELL, CELL)))
    assert got["lane_yellow"].sum() < got["lane_dashed"].sum() / 2     # the paint has its gaps
    assert got["lane_white"].any() and not (got["lane_dashed"] & got["lane_white"]).any()


def test_dashed_type_of_a_solid_dash_double_line_is_its_dashed_stripe_alone(simple_camera):
    # SOLID_DASH_WHITE: the solid stripe left (+0.12 m), the dashed one right (-0.12 m).
    got = labels(simple_camera, VectorMap([], [lane("SOLID_DASH_WHITE", 5.0, 20.0)]), class_set("hdmap_dash"))
    assert np.array_equal(got["lane_dashed"], cells_inside([(5.0, 20.0)], (-0.12 - CELL, -0.12 + CELL)))
    assert set(np.flatnonzero(got["lane_dashed"].any(0))) == {128, 129}


def test_crossing_labels_the_area_between_its_edges(simple_camera):
    edge1 = np.array([[11.0, -3.0, 0.0], [11.0, 3.0, 0.0]])   # BEV x = 10
    edge2 = np.array([[14.0, -3.0, 0.0], [14.0, 3.0, 0.0]])   # BEV x = 13
    got = labels(simple_camera, VectorMap([], [], [(edge1, edge2)]))
    assert np.array_equal(got["ped_crossing"], cells_inside([(10.0, 13.0)], (-3.0, 3.0)))


def test_the_simulator_paints_what_the_labels_draw():
    for mark in ("DASHED_WHITE", "SOLID_WHITE", "DOUBLE_SOLID_YELLOW", "DASHED_YELLOW", "DASH_SOLID_YELLOW", "NONE"):
        a, b = painted_strokes(lane(mark, 0.0, 30.0)), lane_strokes(lane(mark, 0.0, 30.0))
        assert len(a) == len(b)
        assert all(np.array_equal(x[0], y[0]) and x[1:] == y[1:] for x, y in zip(a, b, strict=True))


def test_intersection_lanes_are_painted_as_the_map_marks_them():
    lane_in_junction = LaneSegment(2, np.array([[0.0, 0, 0], [10.0, 0, 0]]), np.array([[0.0, -3, 0], [10.0, -3, 0]]),
                                   "SOLID_WHITE", "NONE", is_intersection=True)
    assert len(lane_strokes(lane_in_junction)) == 1


def test_argoverse2_reader_keeps_the_mark_types(av2_vector_map):
    marks = {s.left_mark_type for s in av2_vector_map.lane_segments} | \
            {s.right_mark_type for s in av2_vector_map.lane_segments}
    assert {"SOLID_WHITE", "SOLID_YELLOW", "DASHED_WHITE", "NONE"} <= marks
    assert len(av2_vector_map.pedestrian_crossings) == 11


def test_real_log_lines_land_on_the_map_lines(av2_log, av2_vector_map, av2_camera):
    # A frame of the shared log: every labelled lane cell lies within the label band
    # (plus half a cell diagonal) of a painted stripe of the map.
    trajectory = argoverse2.read_trajectory(av2_log)
    city_SE3_ego = trajectory.at(int(trajectory.timestamps_ns[len(trajectory) // 2]))  # noqa: N806
    rasterizer = GroundTruthRasterizer(GRID, av2_camera, HDMAP)
    out = rasterizer(city_SE3_ego, av2_vector_map, None)
    lanes = out.masks[NAMES.index("lane_white")] | out.masks[NAMES.index("lane_yellow")]
    assert lanes.sum() > 50
    rows, cols = np.nonzero(lanes)
    ego = GRID.ego_SE3_bev(av2_camera).transform_points(
        np.column_stack([GRID.cell_to_bev(np.column_stack([rows, cols])), np.zeros(len(rows))]))
    city = city_SE3_ego.transform_points(ego)[:, :2]
    painted = [LineString(xy) for s in av2_vector_map.lane_segments for xy, _, _ in painted_strokes(s)]
    d = shapely.distance(shapely.points(city), shapely.union_all(painted))
    assert d.max() < 0.3125 / 2 + CELL * 0.75
