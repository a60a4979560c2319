"""SIFT features and the one SIFT matcher: keypoints and descriptors stored per image, RootSIFT at match time.

Every SIFT match in mri3d goes through :func:`match`: the tie points of audits and relative orientation
(:mod:`mri3d.quality.tie_points`), the stereo landmarks and the relocalisation of a photo
(:mod:`mri3d.relocalize`). Only :func:`extract` creates a SIFT detector.

``extract`` runs SIFT on a copy of the image downscaled so its longer side is at
most ``max_side_px`` and returns keypoints in FULL-resolution raw pixels
((u, v) = (column, row), centre of the top-left pixel at (0, 0)), so the stored
keypoints can be used with the stored camera directly. The descriptors are
OpenCV's SIFT descriptors rounded to uint8 (what is stored); ``match`` applies
the RootSIFT normalisation (L1-normalise, square root; Arandjelovic &
Zisserman 2012) to both sides before Lowe's ratio test (``RATIO``) and a mutual check.

``RATIO`` = 0.8 (Lowe 2004's own threshold), for relocalisation and tie points alike. Relocalisation
was measured with 0.8 (a stricter ratio leaves fewer inliers, and photos seen from afar are refused for
too few inliers; not re-measured at 0.75). On the 40 Karlsruhe pairs (``bench/tie_points.py``, section
``ratio_sweep``) 0.75 keeps 6 % fewer tie points and lowers the drive's median |y-parallax| from 0.248
to 0.239 px and its RMS median from 0.69 to 0.63 px: the ratio sets how many near-epipolar mismatches
stay in, so the audit's y-parallax is an upper bound on the calibration's, slightly looser at 0.8; no
pair's verdict changes (none above 1 px RMS at either).

OpenCV's SIFT gives a keypoint with several dominant orientations once per orientation: 31-36 % of its
keypoints share their pixel with another (measured on the Karlsruhe and synthetic images). They are one
measurement of one image point, not independent ones, so ``extract`` keeps only the strongest
(largest response) keypoint of each pixel position (``unique_positions``); counted twice they would make a
pose's covariance too small, and a match to the second copy adds nothing.
"""

from __future__ import annotations

import cv2
import faiss
import numpy as np

MAX_SIDE_PX = 1600
MAX_FEATURES = 4000
RATIO = 0.8          # Lowe's ratio test of every SIFT match (see the module docstring)


def extract(gray_image: np.ndarray, max_side_px: int = MAX_SIDE_PX,
            max_features: int = MAX_FEATURES) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (N, 2) float32 in full-resolution pixels, descriptors (N, 128) uint8 SIFT)."""
    img = np.asarray(gray_image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    h, w = img.shape[:2]
    scale = min(1.0, float(max_side_px) / max(w, h))
    small = img
    if scale < 1.0:
        small = cv2.resize(img, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    sx, sy = w / small.shape[1], h / small.shape[0]
    sift = cv2.SIFT_create(nfeatures=int(max_features))
    kps, desc = sift.detectAndCompute(small, None)
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    keep = unique_positions(np.array([k.pt for k in kps], np.float64), np.array([k.response for k in kps]))
    kps, desc = [kps[i] for i in keep], desc[keep]
    pts = np.array([k.pt for k in kps], np.float64)
    full = np.column_stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5]).astype(np.float32)
    return full, np.clip(np.rint(desc), 0, 255).astype(np.uint8)


def unique_positions(pts: np.ndarray, response: np.ndarray, tolerance_px: float = 0.01) -> np.ndarray:
    """Ascending indices of the keypoints to keep: of those within ``tolerance_px`` of one position (pixels
    of the image they were detected in; OpenCV's copies are at exactly the same position), the one with the
    largest ``response`` (the first on a tie)."""
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort((np.arange(len(pts)), -np.asarray(response, float)))     # strongest first
    cells = np.round(np.asarray(pts, float)[order] / tolerance_px).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(order[first])


def root_sift(desc: np.ndarray) -> np.ndarray:
    """(N, 128) float32 RootSIFT: sqrt of the L1-normalised descriptor (unit L2 norm)."""
    d = np.asarray(desc, np.float32)
    return np.sqrt(d / (d.sum(axis=1, keepdims=True) + 1e-7))


def match(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = RATIO) -> np.ndarray:
    """(M, 2) int index pairs (i in a, j in b): RootSIFT, Lowe's ratio test a -> b and the mutual best match b -> a.

    Exact nearest neighbours by FAISS (BLAS inner products of the unit RootSIFT vectors: squared
    distance 2 - 2 cos), about three times faster than OpenCV's brute-force matcher on two cores.
    """
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    a, b = np.ascontiguousarray(root_sift(desc_a)), np.ascontiguousarray(root_sift(desc_b))
    d_ab, i_ab = faiss.knn(a, b, 2)
    _, i_ba = faiss.knn(b, a, 1)
    d_ab = np.sqrt(np.clip(d_ab, 0, None))
    rows = np.arange(len(a))
    keep = (d_ab[:, 0] < ratio * d_ab[:, 1]) & (i_ba[i_ab[:, 0], 0] == rows)
    return np.column_stack([rows[keep], i_ab[keep, 0]]).astype(np.int64)
