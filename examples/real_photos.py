"""The shipped weights on the two real Argoverse 1 photographs: a picture of what they see.

    python examples/real_photos.py [--out examples/real_photos.png]

The photographs (../shared/data/av1/images/ring_front_center_*.jpg, 1920 x 1200) have no
log of their own; they are placed with the ring_front_center calibration of the Argoverse 1
test log (same vehicle fleet), used as published (Argoverse images are already undistorted),
resampled into the network's input camera and predicted. There is no ground truth for them:
the picture shows photograph | the input the network sees | its BEV (drivable grey, vehicles
blue, cells outside the view dimmed).
Both photographs come from the argoverse-api documentation and carry its drawn overlays
(lidar points, cuboids, lane lines), which the network also sees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from hdmap.data import open_sequence
from hdmap.predict import Predictor
from hdmap.visualize import bev_to_rgb

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "av1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "examples" / "real_photos.png")
    args = parser.parse_args()
    camera = open_sequence(SHARED / "tracking" / "1", "ring_front_center").camera
    predictor = Predictor(backend="torch")
    rows = []
    for path in sorted((SHARED / "images").glob("ring_front_center_*.jpg")):
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        rgb = bgr[:, :, ::-1]
        if rgb.shape[1::-1] != camera.size:
            raise SystemExit(f"{path}: {rgb.shape[1]}x{rgb.shape[0]}, expected {camera.size}")
        net_input = predictor.warp(np.ascontiguousarray(rgb), camera)
        probabilities = predictor.probabilities([net_input])[0]
        bev = bev_to_rgb(probabilities, predictor.classes, predictor.warp.visible(predictor.grid, camera))
        h = 256
        photo = cv2.resize(np.ascontiguousarray(rgb), (round(rgb.shape[1] * h / rgb.shape[0]), h),
                           interpolation=cv2.INTER_AREA)
        gap = np.full((h, 4, 3), 255, np.uint8)
        rows.append(np.concatenate([photo, gap, cv2.resize(net_input, (h, h)), gap, bev], axis=1))
    picture = np.concatenate([np.concatenate([r, np.full((4, r.shape[1], 3), 255, np.uint8)]) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), picture[:, :, ::-1])
    print(args.out)


if __name__ == "__main__":
    main()
