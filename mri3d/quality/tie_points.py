"""SIFT tie points between the two images of a stored pair, and their y-parallax.

The tie points are the matches of the one SIFT matcher (:func:`mri3d.vision.features.match`: RootSIFT,
Lowe's ratio test ``RATIO``, mutual check) between the features stored for each image at ingest
(``Store.get_features``); an image stored without features (``ingest --no-features``) has them
extracted from its file by :func:`mri3d.vision.features.extract`, the function ingest uses, so both
give the same tie points. Keypoints are in raw full-resolution pixels; each match is then mapped into the
pair's rectified frame, where the y-parallax of a tie point is ``v_left - v_right`` (pixels). Matches
far from the epipolar band (``max_abs_y_px``) are dropped as outliers before the statistics, and counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mri3d.catalog import check_id
from mri3d.db.store import Store
from mri3d.errors import NotFoundError
from mri3d.measure.rays import StoredCamera, load_camera, pair_rectification, read_gray
from mri3d.vision.features import MAX_FEATURES, MAX_SIDE_PX, RATIO, extract, match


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


def image_features(store: Store, camera: StoredCamera) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (N, 2) float32 raw full-resolution pixels, descriptors (N, 128) uint8) of a stored image:
    the stored features, else :func:`~mri3d.vision.features.extract` on its file (ingest's parameters)."""
    stored = store.get_features(camera.image_id)
    if stored is not None:
        return stored
    return extract(read_gray(camera), MAX_SIDE_PX, MAX_FEATURES)


def matched_pixels(features_left, features_right, ratio: float = RATIO) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2), (N, 2) float64 pixels of the matched keypoints (:func:`~mri3d.vision.features.match`)."""
    (kp_l, desc_l), (kp_r, desc_r) = features_left, features_right
    pairs = match(desc_l, desc_r, ratio)
    return (np.asarray(kp_l, float)[pairs[:, 0]].reshape(-1, 2),
            np.asarray(kp_r, float)[pairs[:, 1]].reshape(-1, 2))


def pair_tie_points(store: Store, pair_id: int, max_abs_y_px: float = 10.0, ratio: float = RATIO) -> TiePoints:
    """SIFT tie points of a stored pair in its rectified frame (see the module docstring); ``ratio`` is for
    benchmarks that sweep it (``bench/tie_points.py``), the service always uses ``RATIO``."""
    row = store.get_pair(check_id(pair_id, "pair_id"))
    if row is None:
        raise NotFoundError(f"no pair with id {pair_id}", "pair_id")
    left, right = load_camera(store, row["left_image_id"]), load_camera(store, row["right_image_id"])
    uv_l, uv_r = matched_pixels(image_features(store, left), image_features(store, right), ratio)
    rect = pair_rectification(left, right)
    if len(uv_l):
        rl, rr = rect.rect_from_raw("left", uv_l), rect.rect_from_raw("right", uv_r)
    else:
        rl = rr = np.zeros((0, 2))
    y = rl[:, 1] - rr[:, 1]
    keep = (np.abs(y) <= max_abs_y_px) & (rl[:, 0] - rr[:, 0] > -1.0)
    return TiePoints(int(row["id"]), uv_l[keep], uv_r[keep], rl[keep], rr[keep], y[keep], int(np.sum(~keep)),
                     float(rect.K_rect[1, 1]), float(rect.baseline_m))
