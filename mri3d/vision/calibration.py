"""Stereo rig calibration from chessboard image pairs (Rovira-Mas sec. 2), OpenCV underneath.

For every left/right view: the chessboard's inner corners (``cv2.findChessboardCorners``, then
``cv2.cornerSubPix`` in an 11 x 11 window to 0.001 px); a view whose board is not found in either image,
or whose images differ in size from the first view's, is dropped and named with the reason. Each camera is
calibrated alone (``cv2.calibrateCameraExtended``: K, the 5 distortion coefficients k1 k2 p1 p2 k3 and
their formal 1-sigmas from the Jacobian), then the stereo extrinsics with the intrinsics held
(``cv2.stereoCalibrateExtended``, ``CALIB_FIX_INTRINSIC``). A view whose stereo RMS exceeds both 0.5 px and
three times the median is dropped (a misdetected or blurred board) and everything is fitted again once.

``T_left_from_right`` maps right-camera coordinates (OpenCV axes, metres) into the left camera's: OpenCV's
(R, T) maps left into right, so T_left_from_right = [R' | -R' T]. Its sigmas (baseline length, translation,
rotation) come from the jackknife over the views (every view left out once, all three calibrations
redone), which includes the intrinsics' uncertainty. The rectified y-parallax of every corner
(``cv2.stereoRectify`` with the result) says how well the pair will rectify.

The rig is written as a manifest's ``rig`` section uses it (``cameras.left``/``cameras.right`` with ``K``,
``dist``, ``size_px``; the right camera placed by ``T_left_from_cam``). The left camera's mount on the
vehicle (``T_imu_from_cam``: lever arm and boresight) is not something a chessboard can give: add it.
"""

from __future__ import annotations

import glob
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mri3d.errors import InputError

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-3)
MAX_VIEW_RMS_PX = 0.5
"""A view is dropped when its stereo RMS exceeds this and three times the median of the views."""


@dataclass(frozen=True)
class Pattern:
    columns: int          # inner corners per row
    rows: int             # inner corners per column
    square_m: float

    @classmethod
    def parse(cls, text: str, square_m: float) -> "Pattern":
        try:
            c, r = (int(v) for v in str(text).lower().split("x"))
        except ValueError:
            raise InputError("must be COLUMNSxROWS of inner corners, e.g. 9x6", "pattern") from None
        if c < 3 or r < 3:
            raise InputError("needs at least 3 x 3 inner corners", "pattern")
        if not (isinstance(square_m, (int, float)) and math.isfinite(square_m) and 0 < square_m <= 10):
            raise InputError("must be the square's side in metres, in (0, 10]", "square_m")
        return cls(c, r, float(square_m))

    def object_points(self) -> np.ndarray:
        """(n, 3) float32 corner positions on the board, metres (z = 0), row by row as OpenCV returns them."""
        grid = np.zeros((self.columns * self.rows, 3), np.float32)
        grid[:, :2] = np.mgrid[0:self.columns, 0:self.rows].T.reshape(-1, 2) * self.square_m
        return grid


def find_corners(gray: np.ndarray, pattern: Pattern) -> np.ndarray | None:
    """(n, 1, 2) float32 subpixel inner corners, or None when the board is not found."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (pattern.columns, pattern.rows), flags=flags)
    if not found:
        return None
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), SUBPIX_CRITERIA)


def pair_files(left_glob: str, right_glob: str) -> list[tuple[Path, Path]]:
    """Left and right files paired in sorted order; their counts must agree."""
    left, right = sorted(glob.glob(left_glob)), sorted(glob.glob(right_glob))
    if not left:
        raise InputError(f"matches no file: {left_glob!r}", "left")
    if not right:
        raise InputError(f"matches no file: {right_glob!r}", "right")
    if len(left) != len(right):
        raise InputError(f"{len(left)} left and {len(right)} right images: they are paired in sorted order, so "
                         "the counts must agree", "right")
    return [(Path(a), Path(b)) for a, b in zip(left, right)]


def detect(pairs: list[tuple[Path, Path]], pattern: Pattern) -> tuple[list[dict], tuple[int, int] | None]:
    """Each view with its corners (``corners_left``/``corners_right``) or the reason it is dropped."""
    views, size = [], None
    for left, right in pairs:
        view = {"left": str(left), "right": str(right)}
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in (left, right)]
        if any(img is None for img in images):
            bad = [str(p) for p, img in zip((left, right), images) if img is None]
            views.append({**view, "used": False, "reason": f"cannot be read as an image: {', '.join(bad)}"})
            continue
        shapes = {img.shape for img in images}
        this = (images[0].shape[1], images[0].shape[0])
        if len(shapes) != 1 or (size is not None and this != size):
            views.append({**view, "used": False,
                          "reason": f"image size {[img.shape[::-1] for img in images]} differs from {size}"})
            continue
        corners = [find_corners(img, pattern) for img in images]
        missing = [side for side, c in zip(("left", "right"), corners) if c is None]
        if missing:
            views.append({**view, "used": False, "reason": f"board {pattern.columns}x{pattern.rows} not found in the "
                                                           f"{' and '.join(missing)} image"})
            continue
        size = size or this
        views.append({**view, "used": True, "corners_left": corners[0], "corners_right": corners[1]})
    return views, size


def _fit(views: list[dict], pattern: Pattern, size: tuple[int, int]) -> dict:
    obj = [pattern.object_points()] * len(views)
    left = [v["corners_left"] for v in views]
    right = [v["corners_right"] for v in views]
    out = {}
    for side, points in (("left", left), ("right", right)):
        rms, K, d, _, _, std, _, per_view = cv2.calibrateCameraExtended(obj, points, size, None, None)
        out[side] = {"rms": rms, "K": K, "dist": d.ravel()[:5], "std": std.ravel(), "per_view": per_view.ravel()}
    rms, _, _, _, _, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, left, right, out["left"]["K"], out["left"]["dist"], out["right"]["K"], out["right"]["dist"], size,
        None, None, flags=cv2.CALIB_FIX_INTRINSIC)
    out["stereo"] = {"rms": rms, "R": R, "T": T.ravel(), "per_view": np.asarray(per_view).reshape(len(views), -1)}
    return out


def _T_left_from_right(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T
    return out


def _y_parallax(fit: dict, views: list[dict], size) -> np.ndarray:
    L, Rt = fit["left"], fit["right"]
    R1, R2, P1, P2, *_ = cv2.stereoRectify(L["K"], L["dist"], Rt["K"], Rt["dist"], size, fit["stereo"]["R"],
                                           fit["stereo"]["T"].reshape(3, 1), alpha=0)
    dy = []
    for v in views:
        yl = cv2.undistortPoints(v["corners_left"], L["K"], L["dist"], R=R1, P=P1).reshape(-1, 2)[:, 1]
        yr = cv2.undistortPoints(v["corners_right"], Rt["K"], Rt["dist"], R=R2, P=P2).reshape(-1, 2)[:, 1]
        dy.append(yl - yr)
    return np.concatenate(dy)


def _jackknife(views: list[dict], pattern: Pattern, size) -> dict:
    """Jackknife 1-sigmas of the stereo extrinsics (every view left out once, all calibrations redone)."""
    n = len(views)
    baselines, translations, rotations = [], [], []
    for k in range(n):
        fit = _fit(views[:k] + views[k + 1:], pattern, size)
        T = _T_left_from_right(fit["stereo"]["R"], fit["stereo"]["T"])
        baselines.append(np.linalg.norm(T[:3, 3]))
        translations.append(T[:3, 3])
        rotations.append(cv2.Rodrigues(T[:3, :3])[0].ravel())

    def sigma(values) -> np.ndarray:
        a = np.asarray(values, float)
        return np.sqrt((n - 1) / n * ((a - a.mean(axis=0)) ** 2).sum(axis=0))

    return {"baseline_m": float(sigma(baselines)), "t_left_from_right_m": sigma(translations).tolist(),
            "rotation_deg": np.degrees(sigma(rotations)).tolist(), "method": f"jackknife over {n} views"}


def calibrate(left_glob: str, right_glob: str, pattern: Pattern, jackknife: bool = True,
              name: str = "stereo-rig") -> dict:
    """The stereo rig from chessboard pairs (module docstring); a JSON-able report with the manifest rig."""
    views, size = detect(pair_files(left_glob, right_glob), pattern)
    used = [v for v in views if v["used"]]
    if len(used) < 3:
        raise InputError(f"the board was found in both images of {len(used)} view(s); at least 3 are needed "
                         f"({'; '.join(v['left'] + ': ' + v['reason'] for v in views if not v['used'])})", "left")
    fit = _fit(used, pattern, size)
    per_view = np.sqrt(np.mean(fit["stereo"]["per_view"] ** 2, axis=1))
    limit = max(MAX_VIEW_RMS_PX, 3.0 * float(np.median(per_view)))
    worst = [v for v, e in zip(used, per_view) if e > limit]
    for v, e in zip(used, per_view):
        if e > limit:
            v.update(used=False, reason=f"stereo reprojection RMS {e:.2f} px > {limit:.2f} px (0.5 px and 3 x the "
                                        "median of the views): a misdetected or blurred board")
    if worst:
        used = [v for v in used if v["used"]]
        if len(used) < 3:
            raise InputError("fewer than 3 views are left after dropping the inconsistent ones", "left")
        fit = _fit(used, pattern, size)
    T_lr = _T_left_from_right(fit["stereo"]["R"], fit["stereo"]["T"])
    dy = _y_parallax(fit, used, size)
    report_views = []
    k = 0
    for v in views:
        item = {"left": v["left"], "right": v["right"], "used": v["used"]}
        if v["used"]:
            item.update(rms_left_px=float(fit["left"]["per_view"][k]), rms_right_px=float(fit["right"]["per_view"][k]),
                        rms_stereo_px=float(np.sqrt(np.mean(fit["stereo"]["per_view"][k] ** 2))))
            k += 1
        else:
            item["reason"] = v["reason"]
        report_views.append(item)

    def camera(side: str) -> dict:
        return {"K": fit[side]["K"].tolist(), "dist": fit[side]["dist"].tolist(), "size_px": list(size)}

    def intrinsic_sigmas(side: str) -> dict:
        s = fit[side]["std"]
        return {"fx_px": float(s[0]), "fy_px": float(s[1]), "cx_px": float(s[2]), "cy_px": float(s[3]),
                "dist": s[4:9].tolist()}

    return {
        "rig": {"name": name, "stereo": ["left", "right"], "cameras": {
            "left": camera("left"), "right": {**camera("right"), "T_left_from_cam": T_lr.tolist()}}},
        "T_left_from_right": T_lr.tolist(),
        "baseline_m": float(np.linalg.norm(T_lr[:3, 3])),
        "rms_px": {"left": float(fit["left"]["rms"]), "right": float(fit["right"]["rms"]),
                   "stereo": float(fit["stereo"]["rms"])},
        "rectified_y_parallax_px": {"median_abs": float(np.median(np.abs(dy))),
                                    "p95_abs": float(np.percentile(np.abs(dy), 95)), "max_abs": float(np.abs(dy).max()),
                                    "corners": int(dy.size)},
        "sigmas": {"left": intrinsic_sigmas("left"), "right": intrinsic_sigmas("right"),
                   **({"extrinsics": _jackknife(used, pattern, size)} if jackknife and len(used) >= 4 else {})},
        "pattern": {"inner_corners": [pattern.columns, pattern.rows], "square_m": pattern.square_m},
        "views": report_views, "views_used": len(used), "views_dropped": len(views) - len(used),
        "note": "add the left camera's mount on the vehicle (T_imu_from_cam: lever arm and boresight) to "
                "rig.cameras.left before using it in a manifest; a chessboard cannot give it",
    }
