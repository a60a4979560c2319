"""Dense disparity of a rectified pair and 3D points with colour (Rovira-Mas, "Global 3D terrain maps").

Conventions (as :mod:`mri3d.vision.rectification` and the Middlebury fixture's SOURCE.md): pixels are
(u, v) = (column, row), the left pixel (u, v) has its conjugate at right pixel (u - d, v), d > 0.
``cx_offset_px`` is Middlebury's ``doffs`` = cx_right - cx_left: the images are matched as given
(it does not enter the matching), it only enters the depth ``Z = f B / (d + cx_offset_px)``; 0 for
a pair rectified to one common K (:class:`mri3d.vision.rectification.PairRectification`).

Matching: OpenCV ``StereoSGBM`` (``MODE_SGBM_3WAY``, P1 = 8 c bs^2, P2 = 32 c bs^2, c the number of
channels), its own left-right check disabled (``disp12MaxDiff = -1``), then, each step counted in
``stats``:

1. the matcher's uniqueness test (``uniquenessRatio``, 10 %): ``after_uniqueness`` is the count kept.
   With ``count_uniqueness=True`` a second run of the same matcher with ratio 0 (``matcher_valid``)
   gives ``dropped_uniqueness``, the pixels it keeps and this one does not (the two runs are not
   strictly nested); off by default, as it costs a third SGBM run (both are None then);
2. speckle removal (``cv2.filterSpeckles``: blobs under ``speckle_window`` px that differ by more
   than ``speckle_range`` px from their surround);
3. a left-right consistency check: the right disparity comes from
   ``cv2.ximgproc.createRightMatcher`` (same parameters, mirrored search), and a left pixel is
   dropped where ``|d_L(u, v) - d_R(u - d_L, v)| > lr_check_px`` (``d_R`` taken positive; the
   right pixel rounded to the nearest column) or where the right disparity is invalid.

The images are padded by ``min_disparity + num_disparities`` columns (edge replication) before
matching, so that the left border band of the left disparity and the right border band of the right
disparity (where OpenCV returns nothing) get estimates too: on the left for the left matcher, on the
right for the right matcher (``wls`` gets both maps widened to one size with invalid columns);
without the right matcher's padding the left-right check would drop every left pixel whose conjugate
lies in the right image's last ``num_disparities`` columns. A left pixel whose conjugate falls left of
the right image is dropped by the left-right check.

``wls=True`` runs ``cv2.ximgproc.createDisparityWLSFilter`` (lambda 2000, sigma_color 1.0; the
OpenCV sample's 8000 / 1.5 smooths more and is worse on Motorcycle) on the raw left and right
disparities: the returned values are the filtered ones; the valid mask stays that of steps 1-3
unless ``wls_fill=True``, which marks every pixel the filter fills as valid (a dense map).
Where it helps: *coverage* (a hole-free map, e.g. for a terrain surface or meshing) and smoothness
of the points. Where it does not: pixel accuracy. On Motorcycle, on the same valid pixels, it
lowers the fraction within 1 px (0.947 -> ~0.92) and raises the median error (0.18 -> ~0.20 px);
the holes it fills are right within 2 px only about half the time (numbers in
``tests/vision/test_dense_stereo.py``). For measurement use ``wls=False``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mri3d.errors import InputError


@dataclass(frozen=True)
class DenseResult:
    disparity_px: np.ndarray   # (H, W) float32 left disparity in rectified pixels, NaN where invalid
    valid: np.ndarray          # (H, W) bool
    stats: dict                # counts: valid, dropped by uniqueness, speckles, left-right check, ...


def _gray_or_bgr(image, name: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or img.size == 0:
        raise InputError(f"{name} image must be (H, W) grey or (H, W, 3) BGR, got shape {img.shape}", name)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.dtype != np.uint8:
        if np.issubdtype(img.dtype, np.floating) and np.nanmax(img) <= 1.0:
            img = img * 255.0
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _matcher(min_disparity: int, num_disparities: int, block_size: int, channels: int, uniqueness: int):
    return cv2.StereoSGBM_create(
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=block_size,
        P1=8 * channels * block_size ** 2, P2=32 * channels * block_size ** 2,
        disp12MaxDiff=-1, preFilterCap=63, uniquenessRatio=uniqueness,
        speckleWindowSize=0, speckleRange=0, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def dense_disparity(left_rect, right_rect, min_disparity: int = 0, num_disparities: int = 128,
                    block_size: int = 5, lr_check_px: float = 1.0, wls: bool = False,
                    cx_offset_px: float = 0.0, uniqueness_ratio: int = 10, speckle_window: int = 100,
                    speckle_range_px: float = 2.0, wls_lambda: float = 2000.0,
                    wls_sigma: float = 1.0, wls_fill: bool = False, count_uniqueness: bool = False) -> DenseResult:
    """Left disparity (px, NaN where invalid) of a rectified pair by SGBM + uniqueness + speckles + LR check.

    ``lr_check_px=None`` (or inf) switches the left-right check off. ``cx_offset_px`` is not used in
    matching (see the module docstring); it is recorded in ``stats`` for :func:`points_from_disparity`.
    """
    left = _gray_or_bgr(left_rect, "left")
    right = _gray_or_bgr(right_rect, "right")
    if left.shape != right.shape:
        raise InputError(f"left {left.shape} and right {right.shape} images differ in shape", "right")
    if num_disparities <= 0 or num_disparities % 16:
        raise InputError(f"num_disparities must be a positive multiple of 16, got {num_disparities}",
                         "num_disparities")
    if block_size < 1 or block_size % 2 == 0:
        raise InputError(f"block_size must be odd and >= 1, got {block_size}", "block_size")
    H, W = left.shape[:2]
    channels = 1 if left.ndim == 2 else 3
    pad = max(0, min_disparity + num_disparities)

    def padded(image, before: int, after: int):
        return np.pad(image, [(0, 0), (before, after)] + ([(0, 0)] if image.ndim == 3 else []), mode="edge")

    left_p, right_p = padded(left, pad, 0), padded(right, pad, 0)

    matcher = _matcher(min_disparity, num_disparities, block_size, channels, uniqueness_ratio)
    invalid16 = (min_disparity - 1) * 16
    d16 = matcher.compute(left_p, right_p)
    d16_left = d16.copy() if wls else None  # before speckle removal, for WLS
    ok_uniq = d16[:, pad:pad + W] > invalid16
    ok_raw = None
    if count_uniqueness:
        d_raw = _matcher(min_disparity, num_disparities, block_size, channels, 0).compute(left_p, right_p)
        ok_raw = d_raw[:, pad:pad + W] > invalid16
    if speckle_window > 0:
        cv2.filterSpeckles(d16, invalid16, speckle_window, round(speckle_range_px * 16))
    d_left = d16[:, pad:pad + W]
    ok_speckle = d_left > invalid16

    valid = ok_speckle.copy()
    stats = {"pixels": H * W, "matcher_valid": None if ok_raw is None else int(ok_raw.sum()),
             "dropped_uniqueness": None if ok_raw is None else int((ok_raw & ~ok_uniq).sum()),
             "after_uniqueness": int(ok_uniq.sum()),
             "dropped_speckle": int((ok_uniq & ~ok_speckle).sum()),
             "dropped_lr_check": 0, "lr_check_px": lr_check_px, "wls": bool(wls),
             "cx_offset_px": float(cx_offset_px), "min_disparity": min_disparity,
             "num_disparities": num_disparities, "block_size": block_size}
    disp = d_left.astype(np.float32) / 16.0

    need_right = wls or (lr_check_px is not None and np.isfinite(lr_check_px))
    if need_right:
        right_matcher = cv2.ximgproc.createRightMatcher(matcher)
        dr16 = right_matcher.compute(padded(right, 0, pad), padded(left, 0, pad))  # right column u_r at u_r
    if lr_check_px is not None and np.isfinite(lr_check_px):
        u = np.arange(W, dtype=np.float32)[None, :]           # every pixel at once; only valid ones count
        ur = np.rint(u - disp).astype(np.intp)
        good = (ur >= 0) & (ur < dr16.shape[1])                  # not left of the right image
        np.maximum(ur, 0, out=ur)
        np.minimum(ur, dr16.shape[1] - 1, out=ur)
        back16 = np.take_along_axis(dr16, ur, axis=1)          # the right view's disparity where u lands (1/16 px)
        good &= back16 > (right_matcher.getMinDisparity() - 1) * 16
        # d_R = -back16 / 16 is positive: right (u_r, v) <-> left (u_r + d_R, v); |d_L - d_R| as float32
        good &= np.abs(disp + back16.astype(np.float32) / 16.0) <= lr_check_px
        stats["dropped_lr_check"] = int((valid & ~good).sum())
        valid &= good
    if wls:
        wls_filter = cv2.ximgproc.createDisparityWLSFilter(matcher)
        wls_filter.setLambda(wls_lambda)
        wls_filter.setSigmaColor(wls_sigma)
        # the filter takes both maps and the guide at one size: each map widened by the other's padding
        invalid = np.int16(invalid16)
        d_l = np.pad(d16_left, [(0, 0), (0, pad)], constant_values=invalid)
        d_r = np.pad(dr16, [(0, 0), (pad, 0)], constant_values=invalid)
        guide = padded(left, pad, pad)
        filtered = wls_filter.filter(d_l, guide, disparity_map_right=d_r)[:, pad:pad + W]
        disp = filtered.astype(np.float32) / 16.0
        stats["wls_dense_fraction"] = float((filtered > invalid16).mean())
        if wls_fill:
            valid = (filtered > invalid16) & np.isfinite(disp)
            stats["wls_filled"] = int((valid & ~ok_speckle).sum())
    stats["valid"] = int(valid.sum())
    disp = np.where(valid, disp, np.nan).astype(np.float32)
    return DenseResult(disparity_px=disp, valid=valid, stats=stats)


def points_from_disparity(disparity_px, K_rect, baseline_m: float, image_bgr_or_gray=None,
                          cx_offset_px: float = 0.0, stride: int = 1):
    """(N,3) points in the rectified left camera frame (m), (N,3) uint8 RGB colours, (N,2) pixels (u, v).

    ``Z = f B / (d + cx_offset_px)``, ``X = (u - cx) Z / f``, ``Y = (v - cy) Z / fy``; only pixels with a
    finite disparity and ``d + cx_offset_px > 0`` on the grid ``u, v = 0, stride, 2 stride, ...``.
    Colours: the image's pixel (BGR -> RGB, grey replicated); zeros when no image is given.
    """
    d = np.asarray(disparity_px, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"disparity must be (H, W), got shape {d.shape}", "disparity_px")
    K = np.asarray(K_rect, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"K_rect must be 3x3, got shape {K.shape}", "K_rect")
    if not (np.isfinite(baseline_m) and baseline_m > 0):
        raise InputError(f"baseline_m must be positive, got {baseline_m}", "baseline_m")
    stride = int(stride)
    if stride < 1:
        raise InputError(f"stride must be >= 1, got {stride}", "stride")
    ds = d[::stride, ::stride] + cx_offset_px
    keep = np.isfinite(ds) & (ds > 0)
    rows, cols = np.nonzero(keep)                         # row-major, as the grid's pixels come
    u = (cols * stride).astype(np.float64)
    v = (rows * stride).astype(np.float64)
    Z = K[0, 0] * baseline_m / ds[keep]
    X = (u - K[0, 2]) * Z / K[0, 0]
    Y = (v - K[1, 2]) * Z / K[1, 1]
    points = np.column_stack([X, Y, Z])
    uv = np.column_stack([u, v])
    if image_bgr_or_gray is None:
        colours = np.zeros((len(u), 3), np.uint8)
    else:
        img = _gray_or_bgr(image_bgr_or_gray, "image")
        if img.shape[:2] != d.shape:
            raise InputError(f"image {img.shape[:2]} and disparity {d.shape} differ in size", "image")
        px = img[::stride, ::stride][keep]
        colours = np.repeat(px[:, None], 3, axis=1) if img.ndim == 2 else px[:, ::-1]
    return points, np.ascontiguousarray(colours, dtype=np.uint8), uv
