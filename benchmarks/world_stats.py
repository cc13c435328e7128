"""How simulated road layouts compare with a real Argoverse 2 map.

    python benchmarks/world_stats.py [--worlds 6] [--out world_stats] [--av2-log DIR]

Measures, the same way for every source (from the map archive's drivable areas and lane
segments, plus a drive): carriageway width across each lane, lanes per direction, lane
width, junction arms and the angles between neighbouring arms, the drivable share of the
40 x 40 m BEV every 5 m along a drive and the share of that drivable area left of the ego
(the BEV's left half: a network learns where road lies beside it), the painted share of
each lane's two boundaries (0, 0.5 or 1; junction lanes left out), whether each painted
white line between two vehicle lanes is solid (1) or dashed (0), and whether each yellow
line between two opposing lanes is one solid line (1) or dashed or double (0). Sources: N
"grid" worlds, N "varied" worlds, N "detailed" worlds (all driven by the simulator's own
routes) and the real log's map with its own poses. Writes `stats.json`, `stats.md` (a
table of medians and ranges) and `stats.png` (histograms: grid blue, varied orange,
detailed green, Argoverse 2 black) into `--out`; prints the statistics as JSON (stats.json's
content) on stdout and the table on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from hdmap.data import argoverse2
from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
from hdmap.data.records import LaneMark, VectorMap
from hdmap.data.simulate.features import generate_detailed_world
from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, START_NS
from hdmap.data.simulate.motion import drive, ego_trajectory, random_route
from hdmap.data.simulate.world import World, generate_varied_world, generate_world
from hdmap.geometry.grid import BevGrid

AV2_LOG = Path(__file__).resolve().parents[1] / "../shared/data/av2/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
METRICS = ("road_width_m", "lanes_per_direction", "lane_width_m", "junction_arms", "arm_angle_deg",
           "drivable_fraction", "drivable_left_share", "painted_boundaries", "solid_lane_lines", "solid_centre_lines")


def _resampled(line: np.ndarray, n: int = 12) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    t = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])])


def cross_sections(vector_map: VectorMap, step_m: float = 10.0) -> dict[str, list[float]]:
    """Carriageway width, lanes per direction and lane width across the road lanes."""
    drivable = unary_union([Polygon(a[:, :2]).buffer(0) for a in vector_map.drivable_areas])
    lanes = [la for la in vector_map.lane_segments if not la.is_intersection and la.lane_type == "VEHICLE"]
    pairs = [(_resampled(la.left_boundary_m[:, :2]), _resampled(la.right_boundary_m[:, :2])) for la in lanes]
    centres = [(a + b) / 2 for a, b in pairs]
    widths = [float(np.median(np.linalg.norm(a - b, axis=1))) for a, b in pairs]
    lines = [LineString(c) for c in centres]
    out: dict[str, list[float]] = {"road_width_m": [], "lanes_per_direction": [], "lane_width_m": widths,
                                   "painted_boundaries": [(LaneMark.parse(la.left_mark_type) is not None) / 2
                                                          + (LaneMark.parse(la.right_mark_type) is not None) / 2
                                                          for la in lanes]}
    out["solid_lane_lines"] = solid_lane_lines(lanes)
    out["solid_centre_lines"] = solid_centre_lines(lanes)
    for c in centres:
        line = LineString(c)
        for s in np.arange(step_m / 2, line.length, step_m):
            p = np.asarray(line.interpolate(s).coords[0])
            q = np.asarray(line.interpolate(min(s + 0.5, line.length)).coords[0])
            d = (q - p) / max(np.linalg.norm(q - p), 1e-9)
            normal = np.array([-d[1], d[0]])
            cut = drivable.intersection(LineString([p - 40 * normal, p + 40 * normal]))
            piece = next((g for g in getattr(cut, "geoms", [cut]) if g.distance(shapely.Point(p)) < 1e-6), None)
            if piece is None or piece.is_empty:
                continue
            out["road_width_m"].append(float(piece.length))
            same = 0
            for other, oc in zip(lines, centres, strict=True):
                if other.intersects(piece):
                    j = int(np.argmin(np.linalg.norm(oc - p, axis=1)))
                    od = oc[min(j + 1, len(oc) - 1)] - oc[max(j - 1, 0)]
                    same += float(od @ d) > 0.5 * np.linalg.norm(od)
            out["lanes_per_direction"].append(float(max(same, 1)))
    return out


def shared_marks(lanes: list) -> list[str]:
    """The mark type of each boundary two of `lanes` share (its ends, either way round, are
    both lanes' boundary ends): the lines between two lanes, of one direction or opposing."""
    marks: dict[tuple, list[str]] = {}
    for la in lanes:
        for line, mark in ((la.left_boundary_m, la.left_mark_type), (la.right_boundary_m, la.right_mark_type)):
            ends = np.round(line[[0, -1], :2], 1)
            marks.setdefault(min(tuple(ends.ravel()), tuple(ends[::-1].ravel())), []).append(mark)
    return [m[0] for m in marks.values() if len(m) == 2]


def solid_lane_lines(lanes: list) -> list[float]:
    """1 for each solid and 0 for each dashed white line between two of `lanes`."""
    return [float(m == "SOLID_WHITE") for m in shared_marks(lanes) if m in ("SOLID_WHITE", "DASHED_WHITE")]


def solid_centre_lines(lanes: list) -> list[float]:
    """1 for each single solid and 0 for each dashed or double yellow line between two of
    `lanes` (two opposing lanes: a yellow line parts the directions)."""
    return [float(m == "SOLID_YELLOW") for m in shared_marks(lanes) if "YELLOW" in m]


def junction_arms(vector_map: VectorMap, centres: np.ndarray, radii: np.ndarray) -> dict[str, list[float]]:
    """Arms of each junction: drivable runs on a circle a little outside the junction
    (runs split by less than 10 m, a median, count as one arm), and the angles between
    neighbouring arms."""
    drivable = unary_union([Polygon(a[:, :2]).buffer(0) for a in vector_map.drivable_areas])
    out: dict[str, list[float]] = {"junction_arms": [], "arm_angle_deg": []}
    theta = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    for c, r in zip(centres, radii, strict=True):
        rho = r + 6.0
        pts = c + rho * np.column_stack([np.cos(theta), np.sin(theta)])
        inside = shapely.contains_xy(drivable, pts[:, 0], pts[:, 1])
        if inside.all() or not inside.any():
            continue
        start = int(np.argmin(inside))  # begin the scan off the road
        runs, gap, cur = [], 0, []
        for k in range(720):
            i = (start + k) % 720
            if inside[i]:
                if cur and gap * rho * 2 * np.pi / 720 >= 10.0:
                    runs.append(cur)
                    cur = []
                cur.append(theta[i])
                gap = 0
            elif cur:
                gap += 1
        if cur:
            runs.append(cur)
        step = rho * 2 * np.pi / 720
        arms = [np.angle(np.mean(np.exp(1j * np.asarray(run)))) for run in runs if len(run) * step >= 4.0]
        if len(arms) < 2:
            continue
        out["junction_arms"].append(float(len(arms)))
        a = np.sort(np.asarray(arms))
        out["arm_angle_deg"].extend(np.degrees(np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))).tolist())
    return out


def drivable_shares(vector_map: VectorMap, poses) -> dict[str, list[float]]:
    """Per pose, the drivable share of the BEV and the share of its drivable cells left of
    the ego (BEV columns left of the centre line)."""
    grid = BevGrid()
    gt = GroundTruthRasterizer(grid, AV2_RING_FRONT_CENTER, class_set("default"))
    fraction, left = [], []
    for p in poses:
        drivable = gt(p, vector_map, None).masks[0]
        fraction.append(float(drivable.mean()))
        if drivable.any():
            left.append(float(drivable[:, :grid.cols // 2].sum() / drivable.sum()))
    return {"drivable_fraction": fraction, "drivable_left_share": left}


def _poses_every(trajectory, step_m: float = 5.0) -> list:
    xy = trajectory.translations_m[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    idx = np.searchsorted(s, np.arange(0, s[-1], step_m))
    return [trajectory.at(int(trajectory.timestamps_ns[i])) for i in idx]


def world_stats(world: World, seed: int) -> dict[str, list[float]]:
    vm = world.vector_map()
    stats = cross_sections(vm)
    radii = np.array([world.node_reach_m(k) for k in range(len(world.nodes))])
    stats.update(junction_arms(vm, world.nodes, radii))
    route = drive(random_route(world, np.random.default_rng(seed), 400.0), 10.0)
    traj = ego_trajectory(route, START_NS, route.duration_s, 10.0)
    stats.update(drivable_shares(vm, _poses_every(traj)))
    return stats


def av2_stats(log_dir: Path) -> dict[str, list[float]]:
    vm = argoverse2.read_vector_map(argoverse2.find_map_file(log_dir))
    stats = cross_sections(vm)
    # Junctions: groups of intersection lanes (their boundaries within 3 m of each other).
    shapes = unary_union([Polygon(np.vstack([la.left_boundary_m[:, :2], la.right_boundary_m[::-1, :2]])).buffer(3.0)
                          for la in vm.lane_segments if la.is_intersection])
    centres, radii = [], []
    for g in getattr(shapes, "geoms", [shapes]):
        c = np.asarray(g.centroid.coords[0])
        centres.append(c)
        radii.append(float(np.linalg.norm(np.asarray(g.exterior.coords) - c, axis=1).max()) - 3.0)
    stats.update(junction_arms(vm, np.asarray(centres), np.asarray(radii)))
    traj = argoverse2.read_trajectory(log_dir)
    stats.update(drivable_shares(vm, _poses_every(traj)))
    return stats


def _merge(items: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    return {m: [v for it in items for v in it.get(m, [])] for m in METRICS}


def _summary(values: list[float]) -> str:
    if not values:
        return "-"
    v = np.asarray(values)
    return (f"{np.median(v):.2f} [{np.percentile(v, 5):.2f}, {np.percentile(v, 95):.2f}] "
            f"mean {v.mean():.2f} n={len(v)}")


def table(sources: dict[str, dict[str, list[float]]]) -> str:
    names = list(sources)
    rows = ["| metric (median [p5, p95] mean n) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for m in METRICS:
        rows.append(f"| {m} | " + " | ".join(_summary(sources[n][m]) for n in names) + " |")
    return "\n".join(rows)


COLOURS = {"grid": (200, 90, 20), "varied": (20, 130, 240), "detailed": (40, 160, 40), "av2": (0, 0, 0)}  # BGR


def picture(sources: dict[str, dict[str, list[float]]], path: Path) -> None:
    """Normalised histograms per metric, one panel each, drawn with OpenCV."""
    w, h, pad = 420, 240, 40
    panels = []
    for m in METRICS:
        img = np.full((h, w, 3), 255, np.uint8)
        values = [v for s in sources.values() for v in s[m]]
        lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
        if hi <= lo:
            hi = lo + 1.0
        bins = np.linspace(lo, hi, 25)
        for name, s in sources.items():
            if not s[m]:
                continue
            hist, _ = np.histogram(s[m], bins)
            hist = hist / hist.max()
            xs = pad + (bins - lo) / (hi - lo) * (w - 2 * pad)
            pts = [(xs[0], h - pad)]
            for k, v in enumerate(hist):
                y = h - pad - v * (h - 2 * pad)
                pts += [(xs[k], y), (xs[k + 1], y)]
            pts.append((xs[-1], h - pad))
            cv2.polylines(img, [np.round(np.array(pts)).astype(np.int32)], False, COLOURS.get(name, (0, 160, 0)), 2)
        cv2.line(img, (pad, h - pad), (w - pad, h - pad), (0, 0, 0), 1)
        cv2.putText(img, m, (pad, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for x, label in ((pad, f"{lo:.2f}"), (w - pad - 40, f"{hi:.2f}")):
            cv2.putText(img, label, (x, h - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    legend = np.full((40, 3 * w, 3), 255, np.uint8)
    for k, (name, colour) in enumerate(COLOURS.items()):
        cv2.putText(legend, name, (pad + k * 160, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, colour, 2, cv2.LINE_AA)
    panels += [np.full((h, w, 3), 255, np.uint8)] * (-len(panels) % 3)
    sheet = np.vstack([legend] + [np.hstack(panels[k:k + 3]) for k in range(0, len(panels), 3)])
    cv2.imwrite(str(path), sheet)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=6, help="simulated worlds per layout")
    parser.add_argument("--out", type=Path, default=Path("world_stats"))
    parser.add_argument("--av2-log", type=Path, default=AV2_LOG)
    args = parser.parse_args()
    sources = {
        "grid": _merge([world_stats(generate_world(s), s) for s in range(args.worlds)]),
        "varied": _merge([world_stats(generate_varied_world(s), s) for s in range(args.worlds)]),
        "detailed": _merge([world_stats(generate_detailed_world(s), s) for s in range(args.worlds)]),
        "av2": _merge([av2_stats(args.av2_log.resolve())]),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "stats.json").write_text(json.dumps(sources))
    md = table(sources)
    (args.out / "stats.md").write_text(md + "\n")
    picture(sources, args.out / "stats.png")
    print(md, file=sys.stderr)
    print(json.dumps(sources, indent=1))


if __name__ == "__main__":
    main()
