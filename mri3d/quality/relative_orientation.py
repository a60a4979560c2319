"""Is a stored stereo calibration still good? Relative orientation from the pair's own tie points.

Rovira-Mas warns that a knocked rig loses its calibration; Liu et al. use the
y-parallax of tie points as the quality figure of a pair. For a stored pair:

1. SIFT tie points (:func:`mri3d.quality.tie_points.pair_tie_points`), raw pixels, undistorted
   with each camera's stored K and distortion;
2. the relative orientation by the coplanarity condition
   (:func:`mri3d.adjustment.relative_orientation.relative_orientation`), started from the stored
   ``T_left_from_right`` and keeping its baseline length;
3. the y-parallax (``v_left - v_right`` in the rectified frame, pixels) of the inlier tie
   points under the STORED calibration (the pair's own rectification, as
   :func:`mri3d.measure.rays.pair_rectification` builds it) and under the ESTIMATED one
   (``rectification_for_pair`` with the estimated ``T_left_from_right``, ``rectified=False``,
   the stored K and distortion). Both statistics are over the same inlier set.

Verdict: ``calibration_ok`` is false only when the stored calibration's y-parallax RMS
exceeds ``threshold_px`` (default 1.0 px) AND the estimated calibration is clearly better:
its RMS is at most ``IMPROVEMENT_RATIO`` (one half) of the stored one. Otherwise true.

Rotation change: ``rotation_change_deg`` is the rotation vector of
``R_est R_stored'`` in the left camera frame (x right, y down, z forward), degrees; its
sigmas are those of theta in the adjustment's covariance. Baseline direction change:
the angle between the estimated and the stored unit baselines (degrees) and its
components along the tangent basis (b1 ~ +y down, b2 ~ +z forward for a side-by-side rig).
"""

from __future__ import annotations

import cv2
import numpy as np

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.relative_orientation import relative_orientation
from mri3d.catalog import check_id
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.measure.rays import load_camera
from mri3d.quality.tie_points import pair_tie_points
from mri3d.vision.rectification import rectification_for_pair, undistorted_pixels

THRESHOLD_PX = 1.0
IMPROVEMENT_RATIO = 0.5
SIGMA_PX = 0.5  # a-priori tie-point noise per coordinate (weights only; sigma0 is reported)


def pair_relative_orientation(store: Store, pair_id: int, threshold_px: float = THRESHOLD_PX) -> dict:
    """JSON-ready relative-orientation check of a stored pair (see the module docstring)."""
    row = store.get_pair(check_id(pair_id, "pair_id"))
    if row is None:
        raise NotFoundError(f"no pair with id {pair_id}", "pair_id")
    left, right = load_camera(store, row["left_image_id"]), load_camera(store, row["right_image_id"])
    ties = pair_tie_points(store, pair_id)
    T_stored = np.linalg.inv(left.T_enu_from_cam) @ right.T_enu_from_cam
    report = calibration_check(left.K, left.dist, right.K, right.dist, left.size_px, T_stored,
                               ties.uv_left_px, ties.uv_right_px, left.rectified and right.rectified,
                               threshold_px)
    return {"pair_id": int(row["id"]), **report}


def calibration_check(K_left, dist_left, K_right, dist_right, size_px, T_left_from_right_stored,
                      uv_left_raw, uv_right_raw, rectified: bool = False,
                      threshold_px: float = THRESHOLD_PX) -> dict:
    """The report of :func:`pair_relative_orientation` from plain arrays (raw pixels, stored calibration)."""
    if not (np.isfinite(threshold_px) and threshold_px > 0):
        raise InputError("must be a finite number > 0 (pixels)", "threshold_px")
    uv_l = np.asarray(uv_left_raw, float).reshape(-1, 2)
    uv_r = np.asarray(uv_right_raw, float).reshape(-1, 2)
    T_stored = np.asarray(T_left_from_right_stored, float)
    rect_stored = rectification_for_pair(K_left, dist_left, K_right, dist_right, size_px, T_stored, rectified)
    try:
        ro = relative_orientation(K_left, K_right, undistorted_pixels(uv_l, K_left, dist_left),
                                  undistorted_pixels(uv_r, K_right, dist_right), T_stored, sigma_px=SIGMA_PX)
    except DegenerateGeometry as exc:
        raise GeometryError(exc.reason, "tie_points") from exc
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc
    T_est = ro.T_left_from_right
    try:
        rect_est = rectification_for_pair(K_left, dist_left, K_right, dist_right, size_px, T_est, False)
    except InputError as exc:
        raise GeometryError(f"the estimated relative orientation does not rectify: {exc.reason}",
                            "tie_points") from exc

    keep = ro.inliers
    y_stored = _y_parallax(rect_stored, uv_l[keep], uv_r[keep])
    y_est = _y_parallax(rect_est, uv_l[keep], uv_r[keep])
    s_stored, s_est = _stats(y_stored), _stats(y_est)

    R_change = T_est[:3, :3] @ T_stored[:3, :3].T
    rotvec = cv2.Rodrigues(R_change)[0].ravel()
    d_stored = T_stored[:3, 3] / np.linalg.norm(T_stored[:3, 3])
    d_est = T_est[:3, 3] / np.linalg.norm(T_est[:3, 3])
    B = ro.baseline_basis
    sig = ro.sigmas
    ok = not (s_stored["rms_px"] > threshold_px and s_est["rms_px"] <= IMPROVEMENT_RATIO * s_stored["rms_px"])
    return {
        "tie_points": len(uv_l),
        "inliers": int(keep.sum()),
        "y_parallax_stored": s_stored,
        "y_parallax_estimated": s_est,
        "rotation_change_deg": np.degrees(rotvec).tolist(),
        "rotation_change_sigma_deg": np.degrees(sig[:3]).tolist(),
        "rotation_change_angle_deg": float(np.degrees(np.linalg.norm(rotvec))),
        "baseline_direction_change_deg": float(np.degrees(np.arccos(np.clip(d_stored @ d_est, -1, 1)))),
        "baseline_direction_change_components_deg": np.degrees(B.T @ (d_est - d_stored)).tolist(),
        "baseline_direction_sigma_deg": np.degrees(sig[3:]).tolist(),
        "baseline_basis_left": B.T.tolist(),
        "T_left_from_right_estimated": T_est.tolist(),
        "covariance_rad2": ro.covariance.tolist(),
        "covariance_parameters": ["theta_x", "theta_y", "theta_z", "alpha_1", "alpha_2"],
        "sigma0_px": ro.sigma0_px,
        "residual": "Sampson distance, pixels (y-parallax / sqrt(2) for a rectified pair)",
        "iterations": ro.iterations,
        "threshold_px": float(threshold_px),
        "calibration_ok": bool(ok),
        "rule": f"calibration_ok is false only if the stored y-parallax RMS > {threshold_px:g} px and the "
                f"estimated RMS <= {IMPROVEMENT_RATIO:g} x the stored RMS",
    }


def _y_parallax(rect, uv_l, uv_r) -> np.ndarray:
    if len(uv_l) == 0:
        return np.zeros(0)
    return rect.rect_from_raw("left", uv_l)[:, 1] - rect.rect_from_raw("right", uv_r)[:, 1]


def _stats(y: np.ndarray) -> dict:
    return {"median_abs_px": float(np.median(np.abs(y))), "rms_px": float(np.sqrt(np.mean(y**2))),
            "max_abs_px": float(np.max(np.abs(y))), "mean_px": float(np.mean(y))}
