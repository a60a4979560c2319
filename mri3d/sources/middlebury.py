"""Describe a Middlebury 2014 stereo pair by an mri3d manifest, and read its ground truth.

A Middlebury folder holds ``im0.png``/``im1.png`` (rectified), ``calib.txt``
(``cam0``, ``cam1`` intrinsics in pixels, ``doffs`` = cx1 - cx0, ``baseline``
in millimetres) and ``disp0GT.pfm`` (left disparity, PFM rows bottom-to-top,
``inf`` unknown). Depth: ``Z = baseline * f / (d + doffs)``.

The pair has no georeference; the manifest places the left camera at a
stated origin, level and looking north (``R_enu_from_cam`` maps camera x to
east, z to north, y to down), so metric measurements can be checked.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from mri3d.errors import InputError

R_ENU_FROM_CAM_NORTH = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]


def read_calib(path: Path) -> dict:
    """cam0, cam1 (3x3), doffs (px), baseline_m, width, height from a Middlebury calib.txt."""
    values = {}
    for line in Path(path).read_text().splitlines():
        key, sep, value = line.partition("=")
        if sep:
            values[key.strip()] = value.strip()
    try:
        cams = {k: np.array([float(x) for x in re.split(r"[;\s]+", values[k].strip("[]")) if x]).reshape(3, 3)
                for k in ("cam0", "cam1")}
        return {**cams, "doffs": float(values["doffs"]), "baseline_m": float(values["baseline"]) / 1000.0,
                "width": int(values["width"]), "height": int(values["height"])}
    except (KeyError, ValueError) as exc:
        raise InputError(f"malformed Middlebury calibration: {exc}", str(path)) from exc


def read_pfm(path: Path) -> np.ndarray:
    """(H, W) float32 image from a 1-channel PFM (or .pfm.gz), top row first."""
    import gzip

    path = Path(path)
    if not path.exists() and path.with_name(path.name + ".gz").exists():
        path = path.with_name(path.name + ".gz")
    with (gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")) as fh:
        if fh.readline().strip() != b"Pf":
            raise InputError("not a 1-channel PFM file", str(path))
        width, height = map(int, fh.readline().split())
        scale = float(fh.readline())
        data = np.frombuffer(fh.read(), dtype="<f4" if scale < 0 else ">f4", count=width * height)
    return np.flipud(data.reshape(height, width)).astype(np.float32)


def manifest_from_pair(folder: str | Path, out_path: str | Path, origin=(44.0081, -73.1760, 100.0),
                       sigma_position_m: float = 0.001, sigma_attitude_deg: float = 0.001) -> dict:
    """A manifest storing the pair with a known (surveyed) pose at ``origin`` (lat, lon, h ellipsoidal)."""
    folder = Path(folder).resolve()
    calib = read_calib(folder / "calib.txt")
    rel = Path(os.path.relpath(folder, Path(out_path).resolve().parent))
    T_enu_from_left = [[*R_ENU_FROM_CAM_NORTH[i], 0.0] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    size = [calib["width"], calib["height"]]
    return {
        "format": "mri3d-manifest/1",
        "name": f"middlebury-{folder.name}",
        "origin": {"lat_deg": origin[0], "lon_deg": origin[1], "h_m": origin[2]},
        "notes": ["Middlebury 2014 (Scharstein et al., GCPR 2014): rectified pair, no georeference; the left "
                  "camera is placed at the origin, level, looking north."],
        "rig": {"name": f"middlebury-{folder.name}", "stereo": ["left", "right"], "cameras": {
            "left": {"K": calib["cam0"].tolist(), "size_px": size, "rectified": True,
                     "T_imu_from_cam": np.eye(4).tolist()},
            "right": {"K": calib["cam1"].tolist(), "size_px": size, "rectified": True,
                      "T_left_from_cam": [[1, 0, 0, calib["baseline_m"]], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
        }},
        "pairs": [{"frame": folder.name, "left": str(rel / "im0.png"), "right": str(rel / "im1.png"),
                   "T_enu_from_left": T_enu_from_left, "sigma_position_m": sigma_position_m,
                   "sigma_attitude_deg": sigma_attitude_deg}],
    }


def true_points_cam(folder: str | Path, uv_px: np.ndarray) -> np.ndarray:
    """(N, 3) true points in the left camera frame (metres) at left pixels (integer-valued u, v) from disp0GT."""
    folder = Path(folder)
    calib = read_calib(folder / "calib.txt")
    disp = read_pfm(folder / "disp0GT.pfm")
    uv = np.asarray(uv_px, dtype=float)
    d = disp[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    K = calib["cam0"]
    Z = calib["baseline_m"] * K[0, 0] / (d + calib["doffs"])
    X = (uv[:, 0] - K[0, 2]) * Z / K[0, 0]
    Y = (uv[:, 1] - K[1, 2]) * Z / K[1, 1]
    return np.column_stack([X, Y, Z])


def checkpoints_from_ground_truth(folder: str | Path, n: int, seed: int) -> dict:
    """A check-point specification (``mri3d accuracy`` JSON, ``"crs": "enu"``) of ``n`` seeded random left pixels.

    The pixels are non-occluded (mask0nocc.png 255), have a finite GT disparity, lie 20 px inside the image
    (90 px from the left edge, where the right image has no conjugate) and are textured (grey-level variance
    over a 15 x 15 window above 100); their true points come from :func:`true_points_cam`, in the pair's
    ENU frame of :func:`manifest_from_pair` (left camera at the origin, looking north).
    """
    import cv2

    folder = Path(folder)
    rng = np.random.default_rng(seed)
    mask = cv2.imread(str(folder / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    gray = cv2.imread(str(folder / "im0.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    texture = cv2.blur(gray**2, (15, 15)) - cv2.blur(gray, (15, 15)) ** 2
    disp = read_pfm(folder / "disp0GT.pfm")
    ok = (mask == 255) & np.isfinite(disp) & (texture > 100)
    ok[:20], ok[-20:], ok[:, :90], ok[:, -20:] = False, False, False, False
    v, u = np.nonzero(ok)
    pick = rng.choice(len(u), n, replace=False)
    uv = np.column_stack([u[pick], v[pick]]).astype(float)
    X_enu = true_points_cam(folder, uv) @ np.array(R_ENU_FROM_CAM_NORTH).T
    return {"crs": "enu", "points": [{"id": f"M{k:03d}", "xyz": X_enu[k].tolist(), "pair_id": 1,
                                      "left_px": uv[k].tolist()} for k in range(n)]}
