"""The fused paint across true lane lines, by style: is there a cue of a double line other
than its width? For every true line of a colour in a saved map, the fused probability is
sampled along its normal (+-1.2 m, 4 cm apart) every metre; at each station the width
above 0.3, 0.5, 0.7 and 0.9 and the peak; each line's median over its stations; then the
quartiles over the lines of each style. Prints JSON.

    python benchmarks/lane_profiles.py BUILD LOG [BUILD LOG ...] [--color yellow]

BUILD: an `hdmap build sequence` output folder of LOG (its map_state holds the fused map).
Stations the map did not observe, or where the paint nowhere reaches 0.5, are skipped.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.ndimage import map_coordinates
from shapely.geometry import LineString

from hdmap.build import load_state
from hdmap.config import from_dict
from hdmap.data import open_sequence
from hdmap.export.raster import MapRaster
from hdmap.mapping.fusion import FusionConfig
from hdmap.vectorize.truth import map_elements

LEVELS = (0.3, 0.5, 0.7, 0.9)
STEP_M = 0.04
OFFSETS_M = np.arange(-1.2, 1.2 + STEP_M / 2, STEP_M)
MIN_STATIONS = 3


def station_profiles(raster: MapRaster, layer: np.ndarray, line: LineString) -> np.ndarray:
    """(S, len(LEVELS) + 1): widths above each level and the peak, at the line's stations."""
    rows = []
    for s in np.arange(0.5, line.length - 0.5, 1.0):
        a, b = np.array(line.interpolate(s - 0.3).coords[0]), np.array(line.interpolate(s + 0.3).coords[0])
        tangent = (b - a) / (np.linalg.norm(b - a) + 1e-9)
        xy = np.array(line.interpolate(s).coords[0]) + OFFSETS_M[:, None] * np.array([-tangent[1], tangent[0]])
        col, row = ~raster.city_transform() * (xy[:, 0], xy[:, 1])   # pixel corners; samples sit at centres
        p = map_coordinates(layer, [row - 0.5, col - 0.5], order=1, cval=-1.0)
        if (p < 0).any() or p.max() < 0.5:
            continue
        rows.append([STEP_M * float((p > level).sum()) for level in LEVELS] + [float(p.max())])
    return np.array(rows).reshape(-1, len(LEVELS) + 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="BUILD LOG, repeated")
    parser.add_argument("--color", choices=("white", "yellow"), default="yellow")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("expected BUILD LOG pairs")
    per_style: dict[str, list[tuple[float, np.ndarray]]] = {}
    for build, log in zip(args.pairs[::2], args.pairs[1::2], strict=True):
        tiled_map, meta = load_state(build)
        raster = MapRaster.from_map(tiled_map, from_dict(FusionConfig, meta.get("fusion") or {}, str(build)))
        layer = np.nan_to_num(raster.probabilities[raster.classes.index(f"lane_{args.color}")], nan=-1.0)
        for truth in map_elements(open_sequence(log).vector_map).lane_lines:
            if truth.color != args.color:
                continue
            stations = station_profiles(raster, layer, LineString(truth.points_m))
            if len(stations) >= MIN_STATIONS:
                per_style.setdefault(truth.style, []).append((float(len(stations)), np.median(stations, axis=0)))
    names = [f"width_above_{level}_m" for level in LEVELS] + ["peak"]
    out = {}
    for style, lines in sorted(per_style.items()):
        medians = np.array([m for _, m in lines])
        out[style] = {"lines": len(lines), "stations": int(sum(n for n, _ in lines)),
                      **{name: np.round(np.quantile(medians[:, i], [0.25, 0.5, 0.75]), 3).tolist()
                         for i, name in enumerate(names)}}
    print(json.dumps({"color": args.color, "pairs": [str(p) for p in args.pairs], "styles": out}, indent=2))


if __name__ == "__main__":
    main()
