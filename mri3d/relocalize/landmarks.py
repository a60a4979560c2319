"""3D landmarks of the stored images: SIFT matches between posed images, triangulated in ENU.

For the two images of a stereo pair (and, for photo sets, an image and its nearest posed
neighbours) the RootSIFT ratio-test + mutual matches (:mod:`mri3d.vision.features`) are kept when
they satisfy the epipolar constraint of the STORED poses (symmetric distance to the
epipolar lines below ``EPIPOLAR_PX`` feature pixels), then intersected by least squares
(:func:`mri3d.adjustment.intersection.intersect_two_views`); points behind a camera, with an
intersection angle below ``MIN_ANGLE_DEG`` or a ray residual above ``RAY_RESIDUAL_PX`` are
dropped.

Each landmark carries its image-noise covariance sigma^2 (A'A)^-1, with sigma estimated from
the pair's own residuals (two rays, one redundant observation per point: the sum of the four
squared residuals is sigma^2 chi^2(1), whose median is 0.455 sigma^2), never below
``SIGMA_FLOOR_PX``. The covariance is the full 3 x 3 of the intersection, so a far point's sigma
along its ray is the stereo depth sigma Z^2 / (f B) sqrt(2) sigma: with the Karlsruhe rig (f = 645 px,
B = 0.57 m) and 0.3 px, 1.8 m at 40 m (tests/relocalize/test_relocalize.py pins it against that formula and
against synthetic truth); :mod:`mri3d.relocalize.query` propagates it into the pose. What the residuals do
not show: they measure the error across the epipolar line only, and for a rectified pair that is the
y-parallax; an error along the line (the disparity) is assumed to be the same size. The error of the
stored poses themselves is common to all landmarks of an image and is added when a photo is
relocalised, not here. The keypoints are unique per pixel (:func:`mri3d.vision.features.extract`), so no two
landmarks of an image are one measurement.

A landmark is stored with every image that observed it, indexed by that image's keypoint;
when an image gets a landmark for the same keypoint from two partners, the one with the
smaller covariance trace is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mri3d.adjustment.intersection import intersect_two_views
from mri3d.frames.rotations import skew
from mri3d.vision.features import RATIO, match
from mri3d.vision.rectification import undistorted_pixels

EPIPOLAR_PX = 2.0        # largest symmetric epipolar distance of a match, feature pixels
MIN_ANGLE_DEG = 0.2      # smallest intersection angle
RAY_RESIDUAL_PX = 2.0    # largest ray residual after the intersection, feature pixels
SIGMA_FLOOR_PX = 0.3     # smallest image noise assumed, feature pixels
_CHI2_1_MEDIAN = 0.4549364


@dataclass(frozen=True)
class View:
    """A posed image as the landmark builder needs it (StoredCamera has the same fields)."""

    K: np.ndarray
    dist: np.ndarray
    T_enu_from_cam: np.ndarray
    size_px: tuple[int, int]


@dataclass(frozen=True)
class TwoViewLandmarks:
    index_a: np.ndarray      # (n,) keypoint indices in image a
    index_b: np.ndarray      # (n,) keypoint indices in image b
    xyz_enu: np.ndarray      # (n, 3) metres
    covariance: np.ndarray   # (n, 3, 3) m^2, image noise only
    sigma_px: float          # the image noise used, full-resolution pixels
    matches: int             # ratio-test + mutual matches before the epipolar test


def feature_scale(size_px, max_side_px: int) -> float:
    """Full-resolution pixels per feature pixel (features are extracted on a downscaled copy)."""
    return max(1.0, max(size_px) / float(max_side_px))


def epipolar_distance_px(view_a: View, view_b: View, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """(n,) larger of the two distances (pixels) of undistorted matches to each other's epipolar line."""
    T_enu_from_a = np.asarray(view_a.T_enu_from_cam, float)
    T_enu_from_b = np.asarray(view_b.T_enu_from_cam, float)
    R_b_from_a = T_enu_from_b[:3, :3].T @ T_enu_from_a[:3, :3]
    t_b_from_a = T_enu_from_b[:3, :3].T @ (T_enu_from_a[:3, 3] - T_enu_from_b[:3, 3])   # centre of a in b, metres
    tx = skew(t_b_from_a)
    F = np.linalg.inv(np.asarray(view_b.K, float)).T @ tx @ R_b_from_a @ np.linalg.inv(np.asarray(view_a.K, float))
    ha = np.column_stack([uv_a, np.ones(len(uv_a))])
    hb = np.column_stack([uv_b, np.ones(len(uv_b))])
    lb, la = ha @ F.T, hb @ F                        # lines in b and in a
    alg = np.abs((hb * lb).sum(1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.maximum(alg / np.hypot(lb[:, 0], lb[:, 1]), alg / np.hypot(la[:, 0], la[:, 1]))


def two_view_landmarks(view_a: View, view_b: View, features_a, features_b, max_side_px: int,
                       ratio: float = RATIO) -> TwoViewLandmarks:
    """Landmarks seen by two posed images; ``features_*`` are (keypoints (N, 2), descriptors (N, 128))."""
    (kp_a, desc_a), (kp_b, desc_b) = features_a, features_b
    pairs = match(desc_a, desc_b, ratio)
    empty = TwoViewLandmarks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                             np.zeros((0, 3, 3)), 0.0, int(len(pairs)))
    if len(pairs) == 0 or np.linalg.norm(view_a.T_enu_from_cam[:3, 3] - view_b.T_enu_from_cam[:3, 3]) < 1e-6:
        return empty
    scale = max(feature_scale(view_a.size_px, max_side_px), feature_scale(view_b.size_px, max_side_px))
    uv_a = undistorted_pixels(kp_a[pairs[:, 0]].astype(float), view_a.K, view_a.dist)
    uv_b = undistorted_pixels(kp_b[pairs[:, 1]].astype(float), view_b.K, view_b.dist)
    keep = epipolar_distance_px(view_a, view_b, uv_a, uv_b) < EPIPOLAR_PX * scale
    if not np.any(keep):
        return empty
    pairs, uv_a, uv_b = pairs[keep], uv_a[keep], uv_b[keep]
    X, cov1, res, angle, depth = intersect_two_views(view_a.K, view_a.T_enu_from_cam, uv_a,
                                                     view_b.K, view_b.T_enu_from_cam, uv_b, sigma_px=1.0)
    ray = np.linalg.norm(res, axis=2).max(axis=1)
    good = (np.all(depth > 0, axis=1) & (angle >= MIN_ANGLE_DEG) & (ray < RAY_RESIDUAL_PX * scale)
            & np.all(np.isfinite(X), axis=1))
    if not np.any(good):
        return empty
    ss = (res[good] ** 2).sum(axis=(1, 2))
    sigma = max(SIGMA_FLOOR_PX * scale, float(np.sqrt(np.median(ss) / _CHI2_1_MEDIAN)))
    return TwoViewLandmarks(pairs[good, 0], pairs[good, 1], X[good], cov1[good] * sigma ** 2, sigma,
                            int(len(keep)))


class LandmarkSet:
    """Landmarks gathered per image while pairings are added; the smaller covariance wins per keypoint."""

    def __init__(self):
        self.by_image: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}

    def load(self, image_id: int, stored) -> None:
        """Start image ``image_id`` from its stored (indices, xyz, cov) or None."""
        entry = self.by_image.setdefault(int(image_id), {})
        if stored is not None:
            for i, x, c in zip(*stored):
                entry[int(i)] = (x, c)

    def add(self, image_id: int, keypoint_index, xyz, cov) -> None:
        entry = self.by_image.setdefault(int(image_id), {})
        for i, x, c in zip(keypoint_index, xyz, cov):
            old = entry.get(int(i))
            if old is None or np.trace(c) < np.trace(old[1]):
                entry[int(i)] = (x, c)

    def add_pairing(self, image_a: int, image_b: int, found: TwoViewLandmarks) -> None:
        self.add(image_a, found.index_a, found.xyz_enu, found.covariance)
        self.add(image_b, found.index_b, found.xyz_enu, found.covariance)

    def arrays(self, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        entry = self.by_image.get(int(image_id), {})
        idx = np.array(sorted(entry), np.int64)
        if not len(idx):
            return idx, np.zeros((0, 3)), np.zeros((0, 3, 3))
        return idx, np.array([entry[i][0] for i in idx]), np.array([entry[i][1] for i in idx])
