"""The Karlsruhe rig's pitch and height over the road, from stereo alone (no pose involved).

Dense SGBM disparity of every 4th pair, 3D points of the road area in left-camera coordinates
(Z = f B / d), an iteratively reweighted plane fit Y = a X + b Z + c: the road lies
atan(-b) below the optical axis and c below the camera. Prints JSON. Needs ../shared/data.
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SEQ = ROOT.parent / "shared/data/karlsruhe_2010_03_09_drive_0023/2010_03_09_drive_0023"


def main() -> int:
    sys.path.insert(0, str(ROOT))
    from mri3d.sources.karlsruhe import read_calib

    if not SEQ.exists():
        print(json.dumps({"error": f"{SEQ} not found"}))
        return 1
    P2 = read_calib(SEQ / "calib.txt")["P2_roi"].reshape(3, 4)
    f, cx, cy, B = P2[0, 0], P2[0, 2], P2[1, 2], -P2[0, 3] / P2[0, 0]
    images = SEQ / "2010_03_09_drive_0023_Images"
    frames = []
    for k in range(0, 40, 4):
        left = cv2.imread(str(images / f"I1_{k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(images / f"I2_{k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=7, P1=8 * 49, P2=32 * 49,
                                     uniquenessRatio=10)
        d = sgbm.compute(left, right).astype(np.float32) / 16.0
        v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
        road = (d > 5) & (v > 260) & (u > 500) & (u < 1000)  # the lane ahead of the car
        Z = f * B / d[road]
        P = np.column_stack([(u[road] - cx) * Z / f, (v[road] - cy) * Z / f, Z])[Z < 20][::5]
        A = np.column_stack([P[:, 0], P[:, 2], np.ones(len(P))])
        keep = np.ones(len(P), bool)
        for _ in range(5):
            coef, *_ = np.linalg.lstsq(A[keep], P[keep, 1], rcond=None)
            r = P[:, 1] - A @ coef
            keep = np.abs(r) < max(0.05, 2.5 * np.std(r[keep]))
        a, b, c = coef
        frames.append({"frame": k, "points": int(keep.sum()), "pitch_down_deg": float(np.degrees(np.arctan(-b))),
                       "roll_deg": float(np.degrees(np.arctan(a))), "height_m": float(c)})
    arr = np.array([[fr["pitch_down_deg"], fr["roll_deg"], fr["height_m"]] for fr in frames])
    print(json.dumps({"frames": frames, "median": dict(zip(("pitch_down_deg", "roll_deg", "height_m"),
                                                           np.median(arr, axis=0).tolist())),
                      "std": dict(zip(("pitch_down_deg", "roll_deg", "height_m"), arr.std(axis=0).tolist()))},
                     indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
