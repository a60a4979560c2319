"""Stereo rectification of a pair: maps between each camera's raw pixels and one common rectified frame.

In the rectified frame both cameras share the camera matrix ``K_rect`` and
the orientation (rows are epipolar lines: a point has the same v in both
images and disparity ``u_left - u_right > 0``). Frames and names follow
DESIGN.md: ``R_rect_from_left`` rotates left-camera coordinates (OpenCV
``cam``: x right, y down, z forward) into the rectified frame. Pixels are
(u, v) = (column, row), the centre of the top-left pixel at (0, 0).

Two cases:

- *Identity*: both cameras are flagged rectified, have zero distortion and
  the same K (to 1e-6 px), and ``T_left_from_right`` is a pure translation
  along +x (rotation and y, z offsets below 1e-6, relative for the offsets).
  Every map is then the identity and :meth:`PairRectification.rectify_image`
  returns the image object itself: nothing is resampled.
- Otherwise ``cv2.stereoRectify`` (Bouguet) with the cameras' distortion,
  ``CALIB_ZERO_DISPARITY`` (one principal point for both, so ``K_rect`` is
  shared) and ``alpha=0``: the rectified images are scaled so that every
  rectified pixel is valid (no black border for the correlation window to
  run into), at the price of cutting off some of the raw periphery.
  ``rect_from_raw`` of a raw pixel in that periphery lies outside the
  rectified image; matching there is refused by :mod:`mri3d.vision.stereo_match`.

OpenCV's ``stereoRectify`` takes ``R, T`` with ``x_right = R x_left + T``,
i.e. ``T_right_from_left = inv(T_left_from_right)``.

Points are exact to the distortion model: raw -> rectified undistorts with
OpenCV's iteration run to convergence, then polished by Gauss-Newton on
``cv2.projectPoints`` until it reproduces the raw pixel to 1e-9 px; a raw
pixel where the model cannot be inverted (beyond the model's fold-over) is
refused. Images are resampled with ``cv2.remap`` on float maps; note that
OpenCV quantises the interpolation positions to 1/32 px (at most 1/64 px of
position error in the rectified image).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mri3d.errors import GeometryError, InputError
from mri3d.frames.rotations import invert_T, is_rotation

IDENTITY_TOL = 1e-6
"""Tolerance of the identity case: K entries (px), rotation entries, y/z offset relative to the baseline."""

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
_POLISH_TOL_PX = 1e-9
_REFUSE_TOL_PX = 1e-4


@dataclass(frozen=True, eq=False)
class PairRectification:
    """Maps between each camera's raw pixels and a common rectified frame (OpenCV stereoRectify)."""

    K_rect: np.ndarray           # (3,3) the rectified camera matrix shared by both (P1[:, :3])
    baseline_m: float            # |t| of T_left_from_right (its unit: metres in mri3d)
    R_rect_from_left: np.ndarray  # (3,3) rotation left camera -> rectified (OpenCV R1)
    R_rect_from_right: np.ndarray  # (3,3) rotation right camera -> rectified (OpenCV R2)
    size_px: tuple[int, int]     # (width, height) of the raw and of the rectified images
    identity: bool               # the inputs were already rectified: the maps are exact identities
    K_left: np.ndarray           # (3,3) the raw cameras' models, as given
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    _maps: dict = field(default_factory=dict, init=False, repr=False)  # side -> cv2.remap maps

    # ---- points ---------------------------------------------------------------------------

    def _side(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if side == "left":
            return self.K_left, self.dist_left, self.R_rect_from_left
        if side == "right":
            return self.K_right, self.dist_right, self.R_rect_from_right
        raise InputError("must be 'left' or 'right'", "side")

    def rect_from_raw(self, side: str, uv_px) -> np.ndarray:
        """(N, 2) rectified pixels of raw pixels of camera ``side``: undistort, rotate, apply K_rect."""
        K, dist, R = self._side(side)
        uv = _points(uv_px)
        if self.identity:
            return uv
        xy = _normalized_from_raw(uv, K, dist)
        rays = np.column_stack([xy, np.ones(len(xy))]) @ R.T
        return _pixels(rays, self.K_rect)

    def raw_from_rect(self, side: str, uv_px) -> np.ndarray:
        """(N, 2) raw pixels of camera ``side`` of rectified pixels (the inverse: distort with its model)."""
        K, dist, R = self._side(side)
        uv = _points(uv_px)
        if self.identity:
            return uv
        rays_rect = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(self.K_rect).T
        rays_cam = rays_rect @ R  # R^T applied to row vectors
        if np.any(rays_cam[:, 2] <= 0):
            raise GeometryError("a rectified pixel maps to a ray behind the camera", "uv_px")
        return _project(rays_cam[:, :2] / rays_cam[:, 2:3], K, dist)

    def undistorted_from_raw(self, side: str, uv_px) -> np.ndarray:
        """(N, 2) ideal pinhole pixels of camera ``side`` (its own K, no distortion) of raw pixels."""
        K, dist, _ = self._side(side)
        uv = _points(uv_px)
        if self.identity or not np.any(dist):
            return uv
        return _pixels(_normalized_from_raw(uv, K, dist), K)

    # ---- images ---------------------------------------------------------------------------

    def rectify_image(self, side: str, image, interpolation: int = cv2.INTER_LANCZOS4) -> np.ndarray:
        """The rectified image of camera ``side`` (``cv2.remap``; the maps are cached per side).

        In the identity case the image object itself is returned, not a copy. Otherwise the
        border is replicated (with alpha = 0 every rectified pixel lies inside the raw image;
        only the interpolation kernel reaches past its edge) and Lanczos is the default:
        OpenCV's INTER_CUBIC (a = -0.75) displaces smooth texture by up to 0.05 px, Lanczos
        by about 0.01 px (measured on shifted synthetic textures).
        """
        K, dist, R = self._side(side)
        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
            raise InputError("must be a (H, W) or (H, W, C) numpy image", "image")
        w, h = self.size_px
        if image.shape[1] != w or image.shape[0] != h:
            raise InputError(f"is {image.shape[1]} x {image.shape[0]} px, the camera's is {w} x {h}", "image")
        if self.identity:
            return image
        maps = self._maps.get(side)
        if maps is None:
            maps = cv2.initUndistortRectifyMap(K, dist, R, self.K_rect, (w, h), cv2.CV_32FC1)
            self._maps[side] = maps
        return cv2.remap(image, maps[0], maps[1], interpolation, borderMode=cv2.BORDER_REPLICATE)


def _same_rows(K_l: np.ndarray, K_r: np.ndarray, tol: float) -> bool:
    """Equal fx, fy, skew and cy: the images share rows; they may differ in cx (Middlebury's doffs), which
    shifts columns only and is absorbed by the disparity."""
    same = np.ones((3, 3), bool)
    same[0, 2] = False
    return bool(np.allclose(K_l[same], K_r[same], rtol=0, atol=tol))


def rectification_for_pair(K_left, dist_left, K_right, dist_right, size_px, T_left_from_right,
                           rectified: bool) -> PairRectification:
    """The rectification of a stereo pair.

    ``K_*`` (3, 3) and ``dist_*`` (OpenCV coefficients) of each camera, ``size_px``
    (width, height) of both raw images, ``T_left_from_right`` (4, 4): right-camera
    coordinates into left-camera coordinates; the right camera must sit to the
    right (+x of the left camera). ``rectified``: both images are already
    rectified (the identity case applies if the geometry agrees, see the module
    docstring; otherwise the pair is rectified from its geometry anyway).
    """
    K_l, d_l = _check_camera(K_left, dist_left, "left")
    K_r, d_r = _check_camera(K_right, dist_right, "right")
    try:
        w, h = (int(x) for x in size_px)
    except (TypeError, ValueError):
        raise InputError("must be (width, height)", "size_px") from None
    if w <= 0 or h <= 0:
        raise InputError("width and height must be positive", "size_px")
    T = np.asarray(T_left_from_right, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3]) \
            or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError("must be a finite rigid 4x4 transform", "T_left_from_right")
    c = T[:3, 3]  # the right camera's centre in left-camera coordinates
    baseline = float(np.linalg.norm(c))
    if baseline <= 0:
        raise InputError("the two cameras coincide (zero baseline)", "T_left_from_right")
    if not (c[0] > 0 and c[0] > abs(c[1])):
        raise InputError(f"the right camera must lie to the right of the left one, mostly along +x "
                         f"(its centre is at {np.round(c, 6).tolist()} in the left camera frame)",
                         "T_left_from_right")

    tol = IDENTITY_TOL
    if (bool(rectified) and not np.any(d_l) and not np.any(d_r)
            and _same_rows(K_l, K_r, tol)
            and np.allclose(T[:3, :3], np.eye(3), rtol=0, atol=tol)
            and abs(c[1]) <= tol * baseline and abs(c[2]) <= tol * baseline):
        return PairRectification(K_rect=K_l.copy(), baseline_m=baseline, R_rect_from_left=np.eye(3),
                                 R_rect_from_right=np.eye(3), size_px=(w, h), identity=True,
                                 K_left=K_l, dist_left=d_l, K_right=K_r, dist_right=d_r)

    T_right_from_left = invert_T(T)
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        K_l, d_l, K_r, d_r, (w, h), T_right_from_left[:3, :3].copy(), T_right_from_left[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=(w, h))
    if not (P2[0, 3] < 0 and abs(P2[1, 3]) <= 1e-9 * abs(P2[0, 3])):
        raise InputError("the pair does not rectify to a horizontal (left-right) pair", "T_left_from_right")
    if not np.allclose(P1[:3, :3], P2[:3, :3], rtol=1e-12, atol=1e-9):
        raise GeometryError("stereoRectify gave the two cameras different rectified matrices", "T_left_from_right")
    return PairRectification(K_rect=np.array(P1[:3, :3]), baseline_m=baseline, R_rect_from_left=np.array(R1),
                             R_rect_from_right=np.array(R2), size_px=(w, h), identity=False,
                             K_left=K_l, dist_left=d_l, K_right=K_r, dist_right=d_r)


# ---- helpers --------------------------------------------------------------------------------


def _check_camera(K, dist, side: str) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 \
            or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError("must be a finite [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", f"K_{side}")
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=float).reshape(-1)
    if len(d) not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise InputError("must be 4, 5, 8, 12 or 14 finite OpenCV distortion coefficients", f"dist_{side}")
    return K, d


def _points(uv_px) -> np.ndarray:
    try:
        uv = np.array(uv_px, dtype=float)
    except (TypeError, ValueError):
        raise InputError("must be (N, 2) pixels", "uv_px") from None
    if uv.ndim == 1 and uv.shape == (2,):
        uv = uv[None]
    if uv.ndim != 2 or uv.shape[1] != 2 or not np.all(np.isfinite(uv)):
        raise InputError("must be (N, 2) finite pixels", "uv_px")
    return uv


def _pixels(rays: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels of rays (N, 3) or normalised points (N, 2) through a pinhole K."""
    if rays.shape[1] == 2:
        rays = np.column_stack([rays, np.ones(len(rays))])
    if np.any(rays[:, 2] <= 0):
        raise GeometryError("a point maps to a ray behind the rectified camera", "uv_px")
    p = rays @ K.T
    return p[:, :2] / p[:, 2:3]


def _project(xy: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Raw pixels of normalised undistorted points (N, 2) through the camera's distortion model."""
    obj = np.column_stack([xy, np.ones(len(xy))]).reshape(-1, 1, 3)
    out, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, dist)
    return out.reshape(-1, 2)


def _jacobian(xy: np.ndarray, K: np.ndarray, dist: np.ndarray, eps: float = 1e-7):
    """d raw pixel / d normalised point (N, 2, 2) by central differences, and its determinant."""
    Jx = (_project(xy + [eps, 0], K, dist) - _project(xy - [eps, 0], K, dist)) / (2 * eps)
    Jy = (_project(xy + [0, eps], K, dist) - _project(xy - [0, eps], K, dist)) / (2 * eps)
    J = np.stack([Jx, Jy], axis=2)
    return J, J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]


def _normalized_from_raw(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) normalised undistorted coordinates of raw pixels, exact to the distortion model."""
    if not np.any(dist):
        return (uv - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    xy = xy.astype(float)
    # Gauss-Newton polish: distort(xy) = uv, Jacobian by central differences of projectPoints.
    for _ in range(10):
        r = _project(xy, K, dist) - uv
        J, det = _jacobian(xy, K, dist)
        if np.max(np.abs(r)) < _POLISH_TOL_PX:
            break
        ok = np.abs(det) > 1e-12
        step = np.zeros_like(xy)
        step[ok] = np.linalg.solve(J[ok], r[ok][:, :, None])[:, :, 0]
        xy = xy - step
    r = np.abs(_project(xy, K, dist) - uv).max(axis=1)
    _, det = _jacobian(xy, K, dist)
    # det <= 0: the solution lies beyond the fold of the distortion polynomial (not the real ray).
    bad = ~((r < _REFUSE_TOL_PX) & (det > 0))
    if np.any(bad):
        k = int(np.argmax(bad))
        raise GeometryError(f"the distortion model cannot be inverted at {int(bad.sum())} of {len(uv)} pixels "
                            f"(e.g. {uv[k].round(2).tolist()}: residual {r[k]:.2g} px); outside the calibrated "
                            "field of view?", "uv_px")
    return xy


def undistorted_pixels(uv_px, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(N, 2) ideal pinhole pixels (same K, no distortion) of raw pixels, exact to the distortion model."""
    uv = _points(uv_px)
    dist = np.asarray(dist, float).ravel()
    if not np.any(dist):
        return uv
    return _pixels(_normalized_from_raw(uv, np.asarray(K, float), dist), np.asarray(K, float))
