"""Peak memory of map building against route length (simulated drives of 0.5, 1, 2 km).

    python benchmarks/map_memory.py [--lengths 500 1000 2000]

Each length runs in a fresh process: a simulated city and a drive through it, and the
fusion of one BEV per metre (ground-truth BEVs rasterised from the city's map and
vehicles), then the export raster. Prints JSON: peak RSS, map state size, tiles, and
the visited area against the bounding box of the drive.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys


def run_one(length_m: float) -> dict:
    import numpy as np

    from hdmap.data.groundtruth import GroundTruthRasterizer, class_set
    from hdmap.data.simulate.log import AV2_RING_FRONT_CENTER, START_NS
    from hdmap.data.simulate.motion import drive, ego_trajectory, random_route
    from hdmap.data.simulate.world import WorldConfig, generate_world
    from hdmap.export.raster import MapRaster
    from hdmap.geometry.grid import BevGrid
    from hdmap.mapping.fusion import Fuser, FusionConfig

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rng = np.random.default_rng(1)
    world = generate_world(1, WorldConfig(grid_nodes=(9, 9)))
    ego = drive(random_route(world, rng, length_m + 50), 10.0)
    # One frame per metre of route (a real log at 10 Hz and 10 m/s).
    s = np.linspace(0, length_m, int(length_m) + 1)
    times_s = np.interp(s, ego.path.arc_length_m, ego.times_s)
    trajectory = ego_trajectory(ego, START_NS, float(times_s[-1]) + 0.2)
    camera = AV2_RING_FRONT_CENTER.scaled(0.25)
    grid = BevGrid()
    rasterizer = GroundTruthRasterizer(grid, camera, class_set("default"))
    vector_map = world.vector_map()
    fuser = Fuser.new_map(("drivable", "vehicle"), FusionConfig())
    xy = []
    for t_s in times_s:
        t = START_NS + int(t_s * 1e9)
        pose = trajectory.at(t)
        labels = rasterizer(pose, vector_map, None)
        fuser.add(labels.masks.astype(np.float32), labels.visible, pose.compose(camera.ego_SE3_cam), t)
        xy.append(pose.translation[:2])
    raster = MapRaster.from_map(fuser.map, FusionConfig())
    xy = np.array(xy)
    box = np.ptp(xy, axis=0) + 80.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"route_m": length_m, "frames": len(times_s), "tiles": len(fuser.map.tiles),
            "map_state_mb": round(fuser.map.nbytes / 1e6, 1),
            "visited_area_m2": round(float(raster.observed.sum() * raster.resolution_m ** 2)),
            "bounding_box_m2": round(float(box[0] * box[1])),
            "peak_rss_mb": round(peak / 1024, 1), "rss_before_mb": round(before / 1024, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=float, nargs="+", default=[500.0, 1000.0, 2000.0])
    parser.add_argument("--one", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(run_one(args.one)))
        return
    rows = []
    for length in args.lengths:
        out = subprocess.run([sys.executable, __file__, "--one", str(length)], check=True, capture_output=True,
                             text=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(json.dumps({"benchmark": "map_memory", "runs": rows}, indent=2))


if __name__ == "__main__":
    main()
