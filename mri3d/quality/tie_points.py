"""SIFT tie points between the two images of a stored pair, and their y-parallax.

Keypoints are matched with Lowe's ratio test and a mutual check, in the raw
images; each match is then mapped into the pair's rectified frame, where the
y-parallax of a tie point is ``v_left - v_right`` (pixels). Matches far from
the epipolar band (``max_abs_y_px``) are dropped as outliers before the
statistics, and counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mri3d.catalog import check_id
from mri3d.db import records
from mri3d.db.store import Store
from mri3d.errors import NotFoundError
from mri3d.measure.rays import load_camera, pair_rectification, read_gray

RATIO = 0.75


@dataclass(frozen=True)
class TiePoints:
    """Tie points of one pair: raw pixels (N, 2) in each image, rectified pixels, y-parallax (N,) in pixels."""

    pair_id: int
    uv_left_px: np.ndarray
    uv_right_px: np.ndarray
    uv_left_rect: np.ndarray
    uv_right_rect: np.ndarray
    y_parallax_px: np.ndarray
    outliers: int
    f_rect_px: float
    baseline_m: float

    @property
    def depth_m(self) -> np.ndarray:
        """(N,) depth along the rectified optical axis from the disparity, metres (inf where d <= 0)."""
        d = self.uv_left_rect[:, 0] - self.uv_right_rect[:, 0]
        with np.errstate(divide="ignore"):
            return np.where(d > 0, self.f_rect_px * self.baseline_m / d, np.inf)

    def statistics(self) -> dict:
        """Median, RMS and largest |y-parallax| (pixels, and metres at each point's depth)."""
        y = self.y_parallax_px
        if len(y) == 0:
            return {"tie_points": 0, "outliers": self.outliers}
        y_m = np.abs(y) * np.where(np.isfinite(self.depth_m), self.depth_m, np.nan) / self.f_rect_px
        return {"tie_points": int(len(y)), "outliers": self.outliers,
                "median_abs_px": float(np.median(np.abs(y))), "rms_px": float(np.sqrt(np.mean(y**2))),
                "max_abs_px": float(np.max(np.abs(y))), "mean_px": float(np.mean(y)),
                "median_abs_m": float(np.nanmedian(y_m)) if np.any(np.isfinite(y_m)) else None,
                "rms_m": float(np.sqrt(np.nanmean(y_m**2))) if np.any(np.isfinite(y_m)) else None}


def sift_matches(left: np.ndarray, right: np.ndarray, max_features: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2), (N, 2) matched keypoint pixels: plain SIFT (L2), ratio test and mutual check."""
    sift = cv2.SIFT_create(nfeatures=max_features)
    kl, dl = sift.detectAndCompute(left, None)
    kr, dr = sift.detectAndCompute(right, None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(dl, dr, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(dr, dl)}
    good = [m for m, n in (p for p in forward if len(p) == 2)
            if m.distance < RATIO * n.distance and backward.get(m.trainIdx) == m.queryIdx]
    uv_l = np.array([kl[m.queryIdx].pt for m in good]).reshape(-1, 2)
    uv_r = np.array([kr[m.trainIdx].pt for m in good]).reshape(-1, 2)
    return uv_l, uv_r


def pair_tie_points(store: Store, pair_id: int, max_abs_y_px: float = 10.0) -> TiePoints:
    """SIFT tie points of a stored pair in its rectified frame (see module docstring)."""
    row = records.get_pair(store.db, check_id(pair_id, "pair_id"))
    if row is None:
        raise NotFoundError(f"no pair with id {pair_id}", "pair_id")
    left, right = load_camera(store, row["left_image_id"]), load_camera(store, row["right_image_id"])
    uv_l, uv_r = sift_matches(read_gray(left), read_gray(right))
    rect = pair_rectification(left, right)
    if len(uv_l):
        rl, rr = rect.rect_from_raw("left", uv_l), rect.rect_from_raw("right", uv_r)
    else:
        rl = rr = np.zeros((0, 2))
    y = rl[:, 1] - rr[:, 1]
    keep = (np.abs(y) <= max_abs_y_px) & (rl[:, 0] - rr[:, 0] > -1.0)
    return TiePoints(int(row["id"]), uv_l[keep], uv_r[keep], rl[keep], rr[keep], y[keep], int(np.sum(~keep)),
                     float(rect.K_rect[1, 1]), float(rect.baseline_m))
