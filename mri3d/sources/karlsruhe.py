"""Describe a Karlsruhe stereo sequence (KIT/MRT, 2010) by an mri3d manifest.

The sequence folder holds ``calib.txt`` (raw and rectified calibration; the
images are rectified and cropped to ``roi``, so ``P1_roi``/``P2_roi`` apply),
``<name>_Images/I1_%06d.png`` (left), ``I2_%06d.png`` (right) and
``insdata.txt``: one GPS/INS row per frame, ``timestamp_ns lat lon alt x y z
roll col9 yaw``. Its attitude is rough and partly corrupt (col9 carries a
~2.04 rad offset, yaw jumps by the same amount near frame 97), so the
manifest takes the attitude from the GNSS track. Facts not stated by the
source are assumptions written into the manifest's ``notes``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.rotations import Ry

# Forward-looking camera on a body with x forward, y left, z up.
R_IMU_FROM_FORWARD_CAM = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]
# The rig looks down at the road: the road plane fitted to stereo points of frames 0, 4, ..., 36 lies
# 5.07 +- 0.18 deg (std over the frames) below the optical axis and 1.571 +- 0.011 m below the left camera
# (bench/karlsruhe_road_plane.py reproduces it). The source states no boresight; this is ours.
BORESIGHT_PITCH_DOWN_DEG = 5.07
CAMERA_HEIGHT_ABOVE_ROAD_M = 1.571


def read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for k, line in enumerate(path.read_text().splitlines()):
        key, sep, values = line.partition(":")
        if not sep or key == "calib_time":
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()])
        except ValueError as exc:
            raise InputError(f"line {k + 1} is not numeric", f"{path.name}:{key.strip()}") from exc
    for key, size in (("P1_roi", 12), ("P2_roi", 12), ("roi", 4)):
        if key not in out or out[key].size != size:
            raise InputError(f"needs {size} numbers", f"{path.name}:{key}")
    return out


def manifest_from_sequence(seq_dir: str | Path, out_path: str | Path, frames: list[int] | None = None,
                           geoid_grid: str | None = None) -> dict:
    """A manifest (as a dict) for the sequence in ``seq_dir``, with paths relative to ``out_path``'s folder."""
    seq_dir = Path(seq_dir).resolve()
    images = next(seq_dir.glob("*_Images"), None)
    if images is None or not (images / "insdata.txt").is_file():
        raise InputError(f"{seq_dir} has no *_Images/insdata.txt", "sequence")
    calib = read_calib(seq_dir / "calib.txt")
    P1, P2 = calib["P1_roi"].reshape(3, 4), calib["P2_roi"].reshape(3, 4)
    roi = calib["roi"]
    size = [int(round(roi[1] - roi[0] + 1)), int(round(roi[3] - roi[2] + 1))]
    baseline_m = -P2[0, 3] / P2[0, 0]
    rows = [line.split() for line in (images / "insdata.txt").read_text().splitlines() if line.strip()]
    available = sorted(int(p.stem.split("_")[1]) for p in images.glob("I1_*.png"))
    frames = available if frames is None else frames
    rel = Path(os.path.relpath(images, Path(out_path).resolve().parent))
    pairs = [{"frame": f"{f:06d}", "time_s": f"{rows[f][0][:-9]}.{rows[f][0][-9:]}", "source_time": rows[f][0],
              "left": str(rel / f"I1_{f:06d}.png"), "right": str(rel / f"I2_{f:06d}.png")} for f in frames]
    camera = {"size_px": size, "dist": [0, 0, 0, 0, 0], "rectified": True}
    R_imu_from_cam = (Ry(np.radians(BORESIGHT_PITCH_DOWN_DEG)) @ np.array(R_IMU_FROM_FORWARD_CAM)).tolist()
    trajectory = {
        "format": "csv", "path": str(rel / "insdata.txt"), "delimiter": "whitespace", "header": False,
        "columns": {"time": 0, "lat_deg": 1, "lon_deg": 2, "h_m": 3}, "time_unit": "ns",
        "height_datum": "EGM96", "attitude": "track", "track": {"baseline_m": 5.0, "sigma_relative_m": 0.05},
        "sigma_position_m": [1.0, 1.0, 2.0], "sigma_attitude_deg": [3.0, 1.0, 1.0],
    }
    if geoid_grid:
        trajectory["geoid_grid"] = os.path.relpath(Path(geoid_grid).resolve(), Path(out_path).resolve().parent)
    return {
        "format": "mri3d-manifest/1",
        "name": seq_dir.name,
        "time_scale": "unix_utc",
        "notes": [
            "Karlsruhe sequence (KIT/MRT, Geiger et al.): rectified gray stereo, rough GPS/INS.",
            "Assumed: altitude is above mean sea level (EGM96), like KITTI's OXTS.",
            "Assumed: cameras at the GPS/INS origin (lever arm unknown, sigma 1 m).",
            f"Estimated here: the rig looks {BORESIGHT_PITCH_DOWN_DEG} deg down from the road plane "
            "(bench/karlsruhe_road_plane.py); boresight sigma 0.3 deg.",
            "Attitude from the GNSS track: the source's pitch and yaw columns are corrupt.",
        ],
        "rig": {
            "name": f"{seq_dir.name}-stereo",
            "stereo": ["left", "right"],
            "cameras": {
                "left": {**camera, "K": P1[:, :3].tolist(),
                         "T_imu_from_cam": [[*R_imu_from_cam[i], 0.0] for i in range(3)] + [[0, 0, 0, 1]],
                         "sigma_lever_arm_m": [1.0, 1.0, 1.0], "sigma_boresight_deg": [0.3, 0.3, 0.3]},
                "right": {**camera, "K": P2[:, :3].tolist(),
                          "T_left_from_cam": [[1, 0, 0, baseline_m], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
            },
        },
        "trajectory": trajectory,
        "pairs": pairs,
    }
