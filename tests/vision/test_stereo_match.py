"""Tests for mri3d.vision.stereo_match (one-point matching along the epipolar line) and mri3d.vision.rectification.

Oracles are independent of the modules: the Middlebury 2014 Motorcycle ground-truth
disparity and vertical disparity (fixtures/middlebury/motorcycle, read by the PFM
reader below), the Middlebury 2006 Aloe pair's integer GT disparity
(fixtures/opencv_aloe, held out from the sigma calibration), images shifted by a
known amount with cv2.warpAffine, synthetic images composed with known integer
disparities, synthetic cameras projecting known 3D points with cv2.projectPoints,
and (when ../shared/data is there) the OpenCV chessboard stereo set.

The numbers measured on Motorcycle are asserted with a margin and printed
(``pytest -s``) so that a report can quote them.
"""

from __future__ import annotations

import gzip
import hashlib
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import FIXTURES, shared

from mri3d.errors import GeometryError, InputError
from mri3d.frames.rotations import Rx, Ry, Rz, invert_T, make_T
from mri3d.vision import stereo_match
from mri3d.vision.rectification import PairRectification, rectification_for_pair
from mri3d.vision.stereo_match import Match, match_point

MOTORCYCLE = FIXTURES / "middlebury" / "motorcycle"
ALOE = FIXTURES / "opencv_aloe"
SEED = 20140924  # the test sample; bench/calibrate_matcher.py fitted the sigma constants on seed 1 of Motorcycle


# ---- Middlebury files ------------------------------------------------------------------------


def read_pfm(path: Path) -> np.ndarray:
    """A PFM image as float32 (H, W) or (H, W, 3), top row first; ``.gz`` files are decompressed.

    PFM: a text header ``Pf`` (grey) or ``PF`` (colour), ``width height``, a scale
    whose sign gives the byte order (negative: little-endian), then the rows
    **bottom to top**.
    """
    data = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    header = re.match(rb"(P[fF])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if header is None:
        raise ValueError(f"{path}: not a PFM file")
    channels = 3 if header.group(1) == b"PF" else 1
    w, h, scale = int(header.group(2)), int(header.group(3)), float(header.group(4))
    values = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4", count=w * h * channels, offset=header.end())
    image = values.reshape((h, w, channels) if channels == 3 else (h, w))
    return np.ascontiguousarray(image[::-1]).astype(np.float32)


def read_calib(path: Path) -> dict:
    out = {}
    for line in path.read_text().splitlines():
        key, value = line.split("=", 1)
        if value.startswith("["):
            out[key] = np.array([[float(x) for x in row.split()] for row in value.strip("[]").split(";")])
        else:
            out[key] = float(value)
    return out


@pytest.fixture(scope="module")
def motorcycle():
    return {
        "left": cv2.imread(str(MOTORCYCLE / "im0.png"), cv2.IMREAD_COLOR),
        "right": cv2.imread(str(MOTORCYCLE / "im1.png"), cv2.IMREAD_COLOR),
        "d": read_pfm(MOTORCYCLE / "disp0GT.pfm"),
        "dy": read_pfm(MOTORCYCLE / "disp0GTy.pfm.gz"),
        "mask": cv2.imread(str(MOTORCYCLE / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE),
        "calib": read_calib(MOTORCYCLE / "calib.txt"),
    }


TEXTURED_STD = 8.0  # "textured" sample pixels: weighted grey-level std of the 15 x 15 window (fixed, not the matcher's)


def weighted_std(gray: np.ndarray, u: int, v: int, window: int = 15) -> float:
    hw = window // 2
    w = stereo_match.gaussian_mask(window, window / 4.0).astype(float) ** 2
    t = gray[v - hw:v + hw + 1, u - hw:u + hw + 1].astype(float)
    m = (w * t).sum() / w.sum()
    return float(np.sqrt((w * (t - m) ** 2).sum() / w.sum()))


@pytest.fixture(scope="module")
def motorcycle_run(motorcycle):
    """match_point at 300 seeded random textured, non-occluded left pixels, against the ground truth."""
    mb = motorcycle
    gray = cv2.cvtColor(mb["left"], cv2.COLOR_BGR2GRAY)
    ok = (mb["mask"] == 255) & np.isfinite(mb["d"]) & np.isfinite(mb["dy"])
    ok[:8], ok[-8:], ok[:, :8], ok[:, -8:] = False, False, False, False
    vs, us = np.nonzero(ok)
    rng = np.random.default_rng(SEED)
    rows, refused = [], []
    for k in rng.permutation(len(us)):
        u, v = int(us[k]), int(vs[k])
        if weighted_std(gray, u, v) < TEXTURED_STD:
            continue
        try:
            m = match_point(mb["left"], mb["right"], (u, v), max_disparity_px=mb["calib"]["ndisp"])
        except GeometryError as exc:
            refused.append(exc.reason)
        else:
            rows.append((u, v, m.disparity_px, mb["d"][v, u], m.y_parallax_px, -mb["dy"][v, u], m.sigma_px,
                         m.sigma_noise_px, m.score, m.second_score))
        if len(rows) + len(refused) == 300:
            break
    r = np.array(rows)
    return {"u": r[:, 0], "v": r[:, 1], "err": r[:, 2] - r[:, 3], "y": r[:, 4], "y_gt": r[:, 5],
            "sigma": r[:, 6], "sigma_noise": r[:, 7], "score": r[:, 8], "second": r[:, 9], "refused": refused}


# ---- the fixture and its conventions ---------------------------------------------------------


def test_pfm_reader_and_middlebury_conventions(motorcycle):
    # the compressed fixture is the upstream file byte for byte (SOURCE.md)
    raw = gzip.decompress((MOTORCYCLE / "disp0GTy.pfm.gz").read_bytes())
    assert hashlib.sha256(raw).hexdigest() == "7c3d7db15381d258a9df20f6b5dd8764ccb166f40195db9d3dfc2f238c7c5e1e"
    d, dy, mask = motorcycle["d"], motorcycle["dy"], motorcycle["mask"]
    assert d.shape == dy.shape == mask.shape == (497, 741)
    finite = np.isfinite(d)
    assert finite.mean() == pytest.approx(0.979, abs=0.002)          # SOURCE.md: 97.9 % finite
    assert d[finite].min() == pytest.approx(9.18, abs=0.01) and d[finite].max() == pytest.approx(62.88, abs=0.01)
    assert set(np.unique(mask)) == {0, 128, 255}
    c = motorcycle["calib"]
    assert c["doffs"] == pytest.approx(c["cam1"][0, 2] - c["cam0"][0, 2], abs=1e-3)
    # Row order and sign: the conjugate of left (u, v) is right (u - d, v + dy) for the images as given.
    left = cv2.cvtColor(motorcycle["left"], cv2.COLOR_BGR2GRAY).astype(np.float32)
    right = cv2.cvtColor(motorcycle["right"], cv2.COLOR_BGR2GRAY).astype(np.float32)
    good = (mask == 255) & finite & np.isfinite(dy)
    vv, uu = np.mgrid[0:497, 0:741].astype(np.float32)

    def residual(disp, dv=0.0):
        mx = uu - np.where(good, disp, 0).astype(np.float32)
        my = vv + np.where(good, dv, 0).astype(np.float32)
        return float(np.mean((cv2.remap(right, mx, my, cv2.INTER_CUBIC) - left)[good] ** 2))

    as_read = residual(d)
    assert as_read < 0.2 * residual(-d)                               # u - d, not u + d
    assert as_read < 0.2 * residual(np.ascontiguousarray(d[::-1]))    # PFM rows bottom to top: flipped
    assert residual(d, dy) < residual(d) < residual(d, -dy)           # v_right = v_left + dy
    assert np.median(-dy[good]) == pytest.approx(c["dyavg"], abs=0.02)


# ---- Middlebury accuracy, y-parallax and sigma -----------------------------------------------


def test_middlebury_disparity_accuracy(motorcycle_run):
    r = motorcycle_run
    err = np.abs(r["err"])
    n = len(err) + len(r["refused"])
    within_half, within_one, median = (err < 0.5).mean(), (err < 1.0).mean(), float(np.median(err))
    refusal_rate = len(r["refused"]) / n
    reasons = {}
    for reason in r["refused"]:
        key = reason.split(":")[0].split(" (")[0][:40]
        reasons[key] = reasons.get(key, 0) + 1
    print(f"\nMotorcycle: {len(err)} matched of {n}; within 0.5 px {within_half:.3f}, within 1 px {within_one:.3f}, "
          f"median |error| {median:.3f} px, signed median {np.median(r['err']):+.3f} px; refused {refusal_rate:.3f}: "
          f"{reasons}")
    # This seeded sample gives 0.942 within 1 px, 2 answers > 3 px off and 42 % refused; without the shifted
    # windows (max_shift_curvature_px=None) 0.908, 7 and 38 %; before the second-window and left-right checks,
    # with min_score 0.8 and max_ambiguity 0.9: 0.915 and 45 % refused. The blunders are where the window
    # straddles a depth edge.
    assert within_one >= 0.925
    assert np.sum(err > 3) <= 3
    assert within_half >= 0.72
    assert median < 0.2
    assert abs(np.median(r["err"])) < 0.08     # other seeds: +0.02 .. +0.07 px (GT or method: below sigma / 3)
    assert refusal_rate < 0.45
    assert np.all(r["score"] >= stereo_match.MIN_SCORE)
    assert np.all(r["second"] / r["score"] <= stereo_match.MAX_AMBIGUITY)


def test_middlebury_y_parallax_against_gt(motorcycle_run):
    r = motorcycle_run
    good = np.abs(r["err"]) < 1.0
    y, y_gt = r["y"][good], r["y_gt"][good]
    rms_diff = float(np.sqrt(np.mean((y - y_gt) ** 2)))
    corr = float(np.corrcoef(y, y_gt)[0, 1])
    print(f"\nMotorcycle y-parallax: median measured {np.median(y):.3f} px vs GT {np.median(y_gt):.3f} px, "
          f"mean difference {np.mean(y - y_gt):+.3f} px, RMS difference {rms_diff:.3f} px, correlation {corr:.2f} "
          f"(GT std {np.std(y_gt):.3f} px)")
    # The residual vertical parallax of the pair (~0.24 px) is measured; point by point the GT varies by
    # only 0.05 px (std), less than the match noise, so the correlation is small and not asserted on.
    # standard error of the median difference ~0.03 px (RMS 0.28 px over ~150 points); other seeds: +0.02..+0.04
    assert np.median(y) == pytest.approx(np.median(y_gt), abs=0.06)
    assert 0.15 < np.median(y) < 0.35
    assert rms_diff < 0.3


def test_middlebury_sigma_is_calibrated(motorcycle_run):
    r = motorcycle_run
    good = np.abs(r["err"]) < 1.0            # sigma describes correct matches; blunders are counted above
    z = r["err"][good] / r["sigma"][good]
    rms_z = float(np.sqrt(np.mean(z ** 2)))
    robust_all = float(1.4826 * np.median(np.abs(r["err"] / r["sigma"])))
    rms_white = float(np.sqrt(np.mean((r["err"][good] / r["sigma_noise"][good]) ** 2)))
    # sigma must also rank the points: the better half by sigma has the smaller errors
    low = r["sigma"][good] <= np.median(r["sigma"][good])
    rms_low, rms_high = (float(np.sqrt(np.mean(r["err"][good][m] ** 2))) for m in (low, ~low))
    print(f"\nMotorcycle sigma: RMS(error/sigma_px) {rms_z:.3f} on |error| < 1 px ({good.sum()} matches), "
          f"1.4826 MAD over all {robust_all:.3f}; white-noise sigma alone: RMS {rms_white:.2f}; median sigma_px "
          f"{np.median(r['sigma']):.3f}; RMS error {rms_low:.3f} px (lower-sigma half) vs {rms_high:.3f} px")
    assert 0.7 <= rms_z <= 1.4
    assert rms_low < rms_high
    assert np.all(r["sigma"] >= stereo_match.SIGMA_FLOOR_PX)
    assert rms_white > 3                     # the white-noise figure alone is far too optimistic on real images


# ---- synthetic shifts ------------------------------------------------------------------------


def band_limited_texture(rng, shape=(240, 400), blur_px=1.5) -> np.ndarray:
    t = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape), (0, 0), blur_px)
    return 128.0 + 40.0 * t / t.std()


def shifted(image: np.ndarray, du: float, dv: float) -> np.ndarray:
    """The image moved by (du, dv) px: content at (u, v) appears at (u + du, v + dv).

    Shifts are multiples of 1/32 px, where cv2.warpAffine's interpolation positions are exact. Lanczos:
    OpenCV's INTER_CUBIC (a = -0.75) itself moves a smooth texture by up to 0.05 px.
    """
    M = np.float64([[1, 0, du], [0, 1, dv]])
    return cv2.warpAffine(image, M, image.shape[1::-1], flags=cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("disparity, dy", [(12.25, 0.0), (20.5, 0.125), (7.875, -0.375), (31.03125, 0.25)])
def test_synthetic_subpixel_shift_recovered(disparity, dy):
    rng = np.random.default_rng(int(disparity * 32))
    left = band_limited_texture(rng).astype(np.float32)
    right = shifted(left, -disparity, -dy)
    errors = []
    for u in range(60, 380, 40):
        for v in range(30, 220, 40):
            m = match_point(left, right, (u, v), max_disparity_px=40)
            errors.append((m.disparity_px - disparity, m.y_parallax_px - dy))
            assert np.allclose(m.uv_right_rect, [u - m.disparity_px, v - m.y_parallax_px])
            assert m.score > 0.99 and m.second_score < m.score
    errors = np.abs(np.array(errors))
    assert errors.max() < 0.05, errors.max(axis=0)
    assert errors.mean() < 0.01


def test_subpixel_left_pixel_and_colour():
    rng = np.random.default_rng(7)
    left = band_limited_texture(rng)
    right = shifted(left, -15.5, 0.0)
    a = match_point(left, right, (200, 120), max_disparity_px=30)
    b = match_point(left, right, (200.3, 119.8), max_disparity_px=30)   # same window, offset carried over
    assert b.disparity_px == pytest.approx(a.disparity_px, abs=1e-12)
    assert np.allclose(b.uv_right_rect - a.uv_right_rect, [0.3, -0.2], atol=1e-12)
    # colour (BGR) images are matched in grey
    def colour(g):
        return np.clip(np.dstack([g, 0.8 * g + 20, 1.1 * g - 10]), 0, 255).astype(np.uint8)

    c = match_point(colour(left), colour(right), (200, 120), max_disparity_px=30)
    assert c.disparity_px == pytest.approx(15.5, abs=0.05)


def test_white_noise_sigma_matches_forstner():
    """With independent white noise in both images the white-noise sigma alone is right (RMS z ~ 1)."""
    rng = np.random.default_rng(11)
    z, sig = [], []
    for _ in range(3):
        base = band_limited_texture(rng, blur_px=1.0)
        d, dy = 12 + rng.integers(0, 32) / 32, rng.integers(-8, 8) / 32
        right = shifted(base, -d, -dy)
        left_n = (base + rng.normal(0, 5.0, base.shape)).astype(np.float32)
        right_n = (right + rng.normal(0, 5.0, base.shape)).astype(np.float32)
        for u in range(50, 380, 30):
            for v in range(25, 220, 30):
                m = match_point(left_n, right_n, (u, v), max_disparity_px=30)
                z.append((m.disparity_px - d) / m.sigma_noise_px)
                sig.append((m.sigma_noise_px, m.sigma_px))
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.8 <= rms <= 1.3, rms
    sig = np.array(sig)
    assert np.all(sig[:, 1] >= sig[:, 0])  # the reported sigma adds the real-image terms


# ---- refusals and bad input ------------------------------------------------------------------


def refusal(*args, **kwargs) -> str:
    with pytest.raises(GeometryError) as info:
        match_point(*args, **kwargs)
    assert info.value.field == "uv_left_rect"
    return info.value.reason


def test_refuses_flat_region():
    rng = np.random.default_rng(3)
    left = band_limited_texture(rng)
    left[80:160, 100:250] = 128.0 + rng.normal(0, 0.5, (80, 150))   # grey with sensor-like noise
    right = shifted(left, -10.0, 0.0)
    reason = refusal(left, right, (180, 120), max_disparity_px=30)
    assert "too little texture" in reason and "min_texture" in reason


def test_refuses_repetitive_stripes():
    u = np.arange(400)
    stripes = np.tile(128 + 60 * np.sin(2 * np.pi * u / 9.0), (240, 1))
    stripes += np.random.default_rng(4).normal(0, 1.0, stripes.shape)
    right = shifted(stripes, -14.0, 0.0)
    reason = refusal(stripes, right, (200, 120), max_disparity_px=40)
    assert "ambiguous" in reason and "second peak" in reason


def test_refuses_window_outside_image():
    rng = np.random.default_rng(5)
    left = band_limited_texture(rng)
    right = shifted(left, -10.0, 0.0)
    assert "not inside" in refusal(left, right, (3.0, 100.0))
    assert "not inside" in refusal(left, right, (200.0, 236.0))
    assert "outside the 400 x 240 left image" in refusal(left, right, (500.0, 100.0))


def test_refuses_match_outside_disparity_range():
    rng = np.random.default_rng(6)
    left = band_limited_texture(rng)
    right = shifted(left, -35.0, 0.0)                   # true disparity 35
    reason = refusal(left, right, (200, 120), min_disparity_px=0, max_disparity_px=20)
    assert "edge of the search range" in reason or "weak match" in reason
    assert match_point(left, right, (200, 120), max_disparity_px=50).disparity_px == pytest.approx(35, abs=0.05)


def test_refuses_weak_match():
    rng = np.random.default_rng(8)
    left = band_limited_texture(rng)
    right = band_limited_texture(rng)                   # unrelated image
    with pytest.raises(GeometryError):
        match_point(left, right, (200, 120), max_disparity_px=40)


@pytest.mark.parametrize("kwargs, field", [
    ({"window_px": 14}, "window_px"), ({"window_px": 1}, "window_px"), ({"band_px": -1}, "band_px"),
    ({"min_disparity_px": 10, "max_disparity_px": 5}, "max_disparity_px"), ({"min_score": 0}, "min_score"),
    ({"max_ambiguity": 1.5}, "max_ambiguity"), ({"min_texture": float("nan")}, "min_texture"),
])
def test_bad_arguments(kwargs, field):
    img = band_limited_texture(np.random.default_rng(9))
    with pytest.raises(InputError) as info:
        match_point(img, img, (200, 120), **kwargs)
    assert info.value.field == field


def test_bad_images_and_pixels():
    img = band_limited_texture(np.random.default_rng(10))
    for bad in ([[1, 2], [3, 4]], np.zeros((10, 10, 2)), img.astype(np.int64)):
        with pytest.raises(InputError):
            match_point(bad, img, (5, 5))
    for uv in ((np.nan, 3.0), (1.0, 2.0, 3.0), "x"):
        with pytest.raises(InputError):
            match_point(img, img, uv)


def test_match_is_frozen():
    left = band_limited_texture(np.random.default_rng(12))
    m = match_point(left, shifted(left, -9.0, 0.0), (200, 120), max_disparity_px=20)
    assert isinstance(m, Match)
    with pytest.raises(AttributeError):
        m.score = 1.0


# ---- rectification ---------------------------------------------------------------------------

W, H = 640, 480
K_L = np.array([[500.0, 0, 318.0], [0, 502.0, 243.0], [0, 0, 1]])
K_R = np.array([[508.0, 0, 326.0], [0, 506.0, 237.0], [0, 0, 1]])
DIST_L = np.array([-0.2, 0.03, 0.001, -0.0005, 0.0])
DIST_R = np.array([-0.2, 0.02, -0.0008, 0.0006, 0.0])
R_LEFT_FROM_RIGHT = Rz(0.01) @ Ry(0.03) @ Rx(-0.02)
T_LEFT_FROM_RIGHT = make_T(R_LEFT_FROM_RIGHT, np.array([0.30, 0.01, -0.02]))


def project(X_cam: np.ndarray, K, dist) -> np.ndarray:
    uv, _ = cv2.projectPoints(X_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return uv.reshape(-1, 2)


@pytest.fixture(scope="module")
def synthetic_pair():
    """Random 3D points seen by two distorted, mutually rotated cameras (raw pixels of both)."""
    rng = np.random.default_rng(2)
    # directions within the undistortable field (|x/z|, |y/z| < 0.6), depths 3-10 m, in the left camera
    n = 400
    z = rng.uniform(3, 10, n)
    X = np.column_stack([rng.uniform(-0.55, 0.55, n) * z, rng.uniform(-0.45, 0.45, n) * z, z])
    T_right_from_left = invert_T(T_LEFT_FROM_RIGHT)
    X_right = X @ T_right_from_left[:3, :3].T + T_right_from_left[:3, 3]
    uv_l, uv_r = project(X, K_L, DIST_L), project(X_right, K_R, DIST_R)
    inside = np.all((uv_l > 0) & (uv_l < [W, H]) & (uv_r > 0) & (uv_r < [W, H]), axis=1) & (X_right[:, 2] > 0)
    rect = rectification_for_pair(K_L, DIST_L, K_R, DIST_R, (W, H), T_LEFT_FROM_RIGHT, rectified=False)
    return rect, X[inside], uv_l[inside], uv_r[inside]


def test_rectified_rows_are_equal(synthetic_pair):
    rect, X, uv_l, uv_r = synthetic_pair
    assert not rect.identity and len(X) > 200
    a, b = rect.rect_from_raw("left", uv_l), rect.rect_from_raw("right", uv_r)
    assert np.abs(a[:, 1] - b[:, 1]).max() < 1e-6
    assert np.all(a[:, 0] - b[:, 0] > 0)                         # positive disparities
    # disparity -> depth in the rectified frame: Z = f B / d
    Z_rect = (X @ rect.R_rect_from_left.T)[:, 2]
    assert np.allclose(rect.K_rect[0, 0] * rect.baseline_m / (a[:, 0] - b[:, 0]), Z_rect, rtol=1e-9)
    assert rect.baseline_m == pytest.approx(np.linalg.norm([0.30, 0.01, -0.02]))
    assert rect.K_rect[0, 1] == 0 and rect.K_rect[0, 0] == rect.K_rect[1, 1]
    for R in (rect.R_rect_from_left, rect.R_rect_from_right):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    # the rectified frames of the two cameras differ by the stereo rotation only
    assert np.allclose(rect.R_rect_from_left @ R_LEFT_FROM_RIGHT, rect.R_rect_from_right, atol=1e-12)


def test_raw_rect_round_trip(synthetic_pair):
    rect, _, uv_l, uv_r = synthetic_pair
    for side, uv in (("left", uv_l), ("right", uv_r)):
        assert np.abs(rect.raw_from_rect(side, rect.rect_from_raw(side, uv)) - uv).max() < 1e-6
    grid = np.stack(np.meshgrid(np.linspace(0, W - 1, 9), np.linspace(0, H - 1, 7)), -1).reshape(-1, 2)
    for side in ("left", "right"):
        assert np.abs(rect.rect_from_raw(side, rect.raw_from_rect(side, grid)) - grid).max() < 1e-6


def test_undistorted_from_raw(synthetic_pair):
    rect, X, uv_l, _ = synthetic_pair
    ideal = (X / X[:, 2:3]) @ K_L.T
    assert np.abs(rect.undistorted_from_raw("left", uv_l) - ideal[:, :2]).max() < 1e-6


def test_rectify_image_agrees_with_the_point_maps(synthetic_pair):
    rect = synthetic_pair[0]
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float32)
    for side in ("left", "right"):
        ramp_u = rect.rectify_image(side, uu, interpolation=cv2.INTER_LINEAR)   # value = raw u at each pixel
        ramp_v = rect.rectify_image(side, vv, interpolation=cv2.INTER_LINEAR)
        p = np.array([[50.0, 40.0], [320.0, 240.0], [600.0, 430.0], [100.0, 400.0]])
        raw = rect.raw_from_rect(side, p)
        got = np.column_stack([ramp_u[p[:, 1].astype(int), p[:, 0].astype(int)],
                               ramp_v[p[:, 1].astype(int), p[:, 0].astype(int)]])
        assert np.abs(got - raw).max() < 1 / 32          # remap's 1/32 px position quantisation
    assert rect.rectify_image("left", uu) is not uu
    assert set(rect._maps) == {"left", "right"}          # maps are computed once per side


def test_alpha_zero_leaves_no_invalid_pixels(synthetic_pair):
    """alpha = 0: every pixel of the rectified images comes from inside the raw image."""
    rect = synthetic_pair[0]
    u, v = np.arange(W, dtype=float), np.arange(H, dtype=float)
    edge = np.concatenate([np.column_stack([u, 0 * u]), np.column_stack([u, 0 * u + H - 1]),
                           np.column_stack([0 * v, v]), np.column_stack([0 * v + W - 1, v])])
    for side in ("left", "right"):
        raw = rect.raw_from_rect(side, edge)
        assert raw.min() > -0.5 and np.all(raw.max(axis=0) < [W - 0.5, H - 0.5])
        assert np.abs(raw - [W / 2, H / 2]).max(axis=0).min() > 0.4 * H   # and not a tiny crop either


def test_identity_case_returns_inputs_and_does_not_resample():
    K = np.array([[700.0, 0, 320.0], [0, 700.0, 240.0], [0, 0, 1]])
    T = make_T(np.eye(3), np.array([0.54, 0.0, 0.0]))
    rect = rectification_for_pair(K, np.zeros(5), K.copy(), np.zeros(5), (W, H), T, rectified=True)
    assert isinstance(rect, PairRectification) and rect.identity
    assert np.array_equal(rect.K_rect, K) and rect.baseline_m == pytest.approx(0.54)
    assert np.array_equal(rect.R_rect_from_left, np.eye(3)) and np.array_equal(rect.R_rect_from_right, np.eye(3))
    uv = np.array([[10.25, 20.5], [600.0, 470.125]])
    for side in ("left", "right"):
        for f in (rect.rect_from_raw, rect.raw_from_rect, rect.undistorted_from_raw):
            assert np.array_equal(f(side, uv), uv)
    image = np.random.default_rng(0).integers(0, 255, (H, W), dtype=np.uint8)
    assert rect.rectify_image("left", image) is image and rect.rectify_image("right", image) is image
    # below the tolerance still the identity; above it, or not flagged, rectified from the geometry
    T_tiny = make_T(Rz(1e-8), np.array([0.54, 1e-9, 0.0]))
    assert rectification_for_pair(K, np.zeros(5), K, np.zeros(5), (W, H), T_tiny, True).identity
    T_rot = make_T(Rz(1e-3), np.array([0.54, 0.0, 0.0]))
    assert not rectification_for_pair(K, np.zeros(5), K, np.zeros(5), (W, H), T_rot, True).identity
    assert not rectification_for_pair(K, np.zeros(5), K, np.zeros(5), (W, H), T, False).identity
    K2 = K.copy()
    K2[0, 2] += 5.0  # a different cx only (Middlebury's doffs) shifts columns: still the identity
    assert rectification_for_pair(K, np.zeros(5), K2, np.zeros(5), (W, H), T, True).identity
    K3 = K.copy()
    K3[1, 2] += 5.0  # a different cy would misalign rows: not the identity
    assert not rectification_for_pair(K, np.zeros(5), K3, np.zeros(5), (W, H), T, True).identity


def test_already_rectified_pair_rectified_from_geometry_is_near_identity():
    K = np.array([[700.0, 0, 320.0], [0, 700.0, 240.0], [0, 0, 1]])
    T = make_T(np.eye(3), np.array([0.54, 0.0, 0.0]))
    rect = rectification_for_pair(K, np.zeros(5), K, np.zeros(5), (W, H), T, rectified=False)
    assert np.allclose(rect.R_rect_from_left, np.eye(3), atol=1e-12)
    uv = np.array([[100.0, 100.0], [500.0, 400.0]])
    a, b = rect.rect_from_raw("left", uv), rect.rect_from_raw("right", uv)
    assert np.allclose(a, b) and np.abs(a[:, 1] - uv[:, 1]).max() < 5   # alpha=0 only rescales slightly


def test_rectification_bad_input():
    K = np.array([[700.0, 0, 320.0], [0, 700.0, 240.0], [0, 0, 1]])
    z = np.zeros(5)
    cases = [
        ((K, z, K, z, (W, H), make_T(np.eye(3), [-0.5, 0, 0]), False), "T_left_from_right"),  # right is left
        ((K, z, K, z, (W, H), make_T(np.eye(3), [0.0, 0.5, 0]), False), "T_left_from_right"),  # vertical
        ((K, z, K, z, (W, H), np.eye(4), False), "T_left_from_right"),                        # no baseline
        ((K, z, K, z, (W, H), np.ones((4, 4)), False), "T_left_from_right"),
        ((np.eye(2), z, K, z, (W, H), make_T(np.eye(3), [0.5, 0, 0]), False), "K_left"),
        ((K, z, K, np.zeros(3), (W, H), make_T(np.eye(3), [0.5, 0, 0]), False), "dist_right"),
        ((K, z, K, z, (0, H), make_T(np.eye(3), [0.5, 0, 0]), False), "size_px"),
    ]
    for args, field in cases:
        with pytest.raises(InputError) as info:
            rectification_for_pair(*args)
        assert info.value.field == field, args
    rect = rectification_for_pair(K, z, K, z, (W, H), make_T(np.eye(3), [0.5, 0, 0]), True)
    with pytest.raises(InputError):
        rect.rect_from_raw("middle", [[1.0, 2.0]])
    with pytest.raises(InputError):
        rect.rect_from_raw("left", [[1.0, np.nan]])
    with pytest.raises(InputError):
        rect.rectify_image("left", np.zeros((H + 1, W), np.uint8))


def test_raw_pixel_beyond_the_distortion_fold_is_refused():
    K = np.array([[300.0, 0, 320.0], [0, 300.0, 240.0], [0, 0, 1]])
    dist = np.array([-0.4, 0.0, 0.0, 0.0, 0.0])    # r_distorted peaks at 0.61: raw corners are unreachable
    rect = rectification_for_pair(K, dist, K, dist, (W, H), make_T(Ry(0.02), [0.5, 0, 0]), False)
    with pytest.raises(GeometryError) as info:
        rect.rect_from_raw("left", [[0.0, 0.0]])
    assert "cannot be inverted" in info.value.reason


# ---- real data from ../shared/data (skipped without it) ----------------------------------------


@pytest.mark.shared_data
def test_chessboard_stereo_rig_rectifies_to_equal_rows():
    """OpenCV's chessboard stereo set: calibrate, rectify, and the corners share their rectified rows."""
    data = shared("opencv_samples_stereo", "samples", "data")
    board = np.zeros((54, 3), np.float32)
    board[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    obj, pts_l, pts_r = [], [], []
    for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14):
        views = []
        for side in ("left", "right"):
            img = cv2.imread(str(data / f"{side}{i:02d}.jpg"), cv2.IMREAD_GRAYSCALE)
            found, corners = cv2.findChessboardCorners(img, (9, 6))
            assert found
            views.append(cv2.cornerSubPix(img, corners, (11, 11), (-1, -1), criteria))
        obj.append(board)
        pts_l.append(views[0])
        pts_r.append(views[1])
    _, K1, d1, _, _ = cv2.calibrateCamera(obj, pts_l, (W, H), None, None)
    _, K2, d2, _, _ = cv2.calibrateCamera(obj, pts_r, (W, H), None, None)
    rms, K1, d1, K2, d2, R, T, _, _ = cv2.stereoCalibrate(obj, pts_l, pts_r, K1, d1, K2, d2, (W, H),
                                                          flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    assert rms < 0.6
    T_left_from_right = invert_T(make_T(R, T.ravel()))
    rect = rectification_for_pair(K1, d1.ravel(), K2, d2.ravel(), (W, H), T_left_from_right, rectified=False)
    dy = np.concatenate([rect.rect_from_raw("left", a.reshape(-1, 2))[:, 1]
                         - rect.rect_from_raw("right", b.reshape(-1, 2))[:, 1] for a, b in zip(pts_l, pts_r)])
    raw_dy = np.concatenate([(a - b).reshape(-1, 2)[:, 1] for a, b in zip(pts_l, pts_r)])
    print(f"\nchessboard rig: calibration RMS {rms:.3f} px; corner y-parallax raw RMS "
          f"{np.sqrt(np.mean(raw_dy ** 2)):.2f} px -> rectified median |dy| {np.median(np.abs(dy)):.3f} px, "
          f"95 % {np.percentile(np.abs(dy), 95):.3f} px")
    assert np.median(np.abs(dy)) < 0.15 and np.percentile(np.abs(dy), 95) < 0.6
    assert np.sqrt(np.mean(raw_dy ** 2)) > 5            # it really was not rectified


# ---- consistency checks and the held-out calibration -------------------------------------------


def old_behaviour(**kwargs) -> dict:
    """The matcher's settings before the consistency checks (issue 10): checks off, old thresholds."""
    return {"min_score": 0.8, "max_ambiguity": 0.9, "check_window_px": None, "max_lr_diff_px": None,
            "max_shift_curvature_px": None, **kwargs}


# (u, v) on Motorcycle where the window straddles a depth edge (GT disparities 31.6-45.9, 33.2-50.4 and
# 56.6-62.4 px inside the 15 x 15 window) and the match without the checks is 4-12 px off the GT.
MOTORCYCLE_EDGE_BLUNDERS = [(176, 347), (240, 345), (457, 191)]


@pytest.mark.parametrize("uv", MOTORCYCLE_EDGE_BLUNDERS)
def test_depth_edge_blunder_on_motorcycle_is_refused(motorcycle, uv):
    mb = motorcycle
    u, v = uv
    window_gt = mb["d"][v - 7:v + 8, u - 7:u + 8]
    assert np.nanmax(window_gt) - np.nanmin(window_gt) > 5       # the GT says: a depth edge in the window
    assert mb["mask"][v, u] == 255                                # and the pixel itself is visible in both
    ndisp = mb["calib"]["ndisp"]
    before = match_point(mb["left"], mb["right"], uv, max_disparity_px=ndisp, **old_behaviour())
    assert abs(before.disparity_px - mb["d"][v, u]) > 3          # a blunder passed before ...
    assert abs(before.disparity_px - mb["d"][v, u]) > 5 * before.sigma_px   # ... with a small sigma
    reason = refusal(mb["left"], mb["right"], uv, max_disparity_px=ndisp)
    assert "window sizes disagree" in reason and "9 x 9 px" in reason


def look_alike_pair(seed: int = 31):
    """Left image with two copies of one patch (a clean one and a faded, noisy one), right image with one.

    The background has disparity 10. The clean copy, centred on left (300, 120), is at right (230, 120)
    (disparity 70). The faded copy, centred on left (250, 120), would be at right (240, 120), where the
    clean copy covers it: its true conjugate is hidden, and any answer for it is a blunder.
    """
    rng = np.random.default_rng(seed)
    left = band_limited_texture(rng, (240, 400))
    right = shifted(left, -10.0, 0.0)
    patch = band_limited_texture(rng, (41, 41), blur_px=1.5)
    left[100:141, 280:321] = patch
    left[100:141, 230:271] = 128.0 + 0.8 * (patch - 128.0) + rng.normal(0, 4.0, patch.shape)
    right[100:141, 210:251] = patch
    return left.astype(np.float32), right.astype(np.float32)


def test_left_right_check_refuses_a_look_alike():
    left, right = look_alike_pair()
    clean = match_point(left, right, (300, 120), max_disparity_px=100)
    assert clean.disparity_px == pytest.approx(70.0, abs=0.1)           # the true conjugate is found
    before = match_point(left, right, (250, 120), max_disparity_px=100, **old_behaviour())
    assert before.disparity_px == pytest.approx(20.0, abs=0.5)          # the faded copy took the clean one's
    # conjugate (a blunder: its own is hidden), with a small sigma
    assert before.sigma_px < 0.5
    reason = refusal(left, right, (250, 120), max_disparity_px=100, check_window_px=None)
    assert "left-right inconsistent" in reason and "70." in reason       # back-matched onto the clean copy
    assert refusal(left, right, (250, 120), max_disparity_px=100)        # and refused with all checks on


def test_check_arguments():
    img = band_limited_texture(np.random.default_rng(9))
    for kwargs, field in (({"check_window_px": 8}, "check_window_px"), ({"check_window_px": 15}, "check_window_px"),
                          ({"max_lr_diff_px": 0}, "max_lr_diff_px"), ({"max_lr_diff_px": "x"}, "max_lr_diff_px")):
        with pytest.raises(InputError) as info:
            match_point(img, img, (200, 120), **kwargs)
        assert info.value.field == field


def test_aloe_fixture_is_the_upstream_file():
    digests = {"aloeL.jpg": "cce5736808efe80d9f04b118dbb978c344d4345672b332718c3e039a3eeb8eee",
               "aloeR.jpg": "9b23100df31a846bc6e6a6545563b2b4120b948c9835c7d36cde00af77f4503e",
               "aloeGT.png": "39ce4f3cb48d797d1091c5152f93361d8104298c337f8a1c134d87dda3442c04"}
    for name, digest in digests.items():
        assert hashlib.sha256((ALOE / name).read_bytes()).hexdigest() == digest     # SOURCE.md


def test_sigma_holds_out_of_sample_on_aloe():
    """Constants fitted on Motorcycle only; on Aloe (never used to fit) ~95 % of answers within 1.96 sigma."""
    left = cv2.imread(str(ALOE / "aloeL.jpg"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(ALOE / "aloeR.jpg"), cv2.IMREAD_COLOR)
    gt = cv2.imread(str(ALOE / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(float)   # integer px, 0 = unknown
    h, w = gt.shape
    ok = gt > 0
    ok[:20], ok[-20:], ok[:, :20], ok[:, -20:] = False, False, False, False
    vs, us = np.nonzero(ok)
    rng = np.random.default_rng(SEED)
    err, sigma, tried = [], [], 0
    for k in rng.choice(len(us), 300, replace=False):
        u, v = int(us[k]), int(vs[k])
        tried += 1
        try:
            m = match_point(left, right, (u, v), max_disparity_px=255)
        except GeometryError:
            continue
        err.append(m.disparity_px - gt[v, u])
        sigma.append(m.sigma_px)
    err, sigma = np.array(err), np.array(sigma)
    sigma_gt = np.sqrt(sigma ** 2 + 1 / 12)                 # + the GT's integer rounding (uniform, 1/12 px^2)
    z = err / sigma_gt
    inlier = np.abs(err) <= 3
    coverage = float(np.mean(np.abs(z) <= 1.96))
    rms_inlier = float(np.sqrt(np.mean(z[inlier] ** 2)))
    print(f"\nAloe (held out): answered {len(err)} of {tried}; |error| > 3 px {1 - inlier.mean():.3f}, > 1 px "
          f"{np.mean(np.abs(err) > 1):.3f}; coverage at 1.96 sigma {coverage:.3f}; RMS(z) for |error| <= 3 px "
          f"{rms_inlier:.3f}; median sigma_px {np.median(sigma):.3f}")
    # bench/calibrate_matcher.py (1000 other pixels): coverage 0.96, RMS(z) 1.0, blunders 0.3 %, 62 % answered
    assert 0.90 <= coverage <= 0.99
    assert 0.75 <= rms_inlier <= 1.3
    assert np.mean(~inlier) < 0.02
    assert len(err) / tried > 0.5


def step_edge_pair(seed: int = 21):
    """A strongly textured foreground slab (disparity 30, left columns 200-319) before a faint background (10).

    Composed with integer disparities (exact), then blurred (sigma 0.8 px) with white noise (2 grey
    levels) and 8-bit rounding, independently in both images. Returns left, right, true disparity per left
    column, and the columns whose true conjugate is hidden in the right image (none are used).
    """
    rng = np.random.default_rng(seed)
    h, w, d_bg, d_fg, c0, c1 = 200, 480, 10, 30, 200, 320
    bg = 128.0 + 0.3 * (band_limited_texture(rng, (h, w + 40)) - 128.0)      # grey-level std 12
    fg = band_limited_texture(rng, (h, w + 40), blur_px=1.2)                  # std 40
    left = bg[:, :w].copy()
    left[:, c0:c1] = fg[:, c0:c1]
    x = np.arange(w)
    right = bg[:, x + d_bg]
    on_fg = (x + d_fg >= c0) & (x + d_fg < c1)
    right[:, on_fg] = fg[:, (x + d_fg)[on_fg]]

    def camera(img):
        noisy = cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0, 2.0, img.shape)
        return np.clip(np.round(noisy), 0, 255).astype(np.uint8)

    truth = np.where((x >= c0) & (x < c1), d_fg, d_bg).astype(float)
    hidden = (x >= c0 - (d_fg - d_bg)) & (x < c0)
    edge_distance = np.minimum(np.abs(x - c0 + 0.5), np.abs(x - c1 + 0.5)) - 0.5   # px from the nearest edge
    return camera(left), camera(right), truth, hidden, edge_distance


def test_synthetic_step_edge_sigma_and_blunders():
    """Known truth with a depth edge, blur and noise: errors beyond 1 px only where the window straddles it."""
    left, right, truth, hidden, edge_distance = step_edge_pair()
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(400):
        u, v = int(rng.integers(60, 430)), int(rng.integers(20, 180))
        if hidden[u]:
            continue
        try:
            m = match_point(left, right, (u, v), max_disparity_px=60)
        except GeometryError:
            continue
        rows.append((m.disparity_px - truth[u], m.sigma_px, edge_distance[u]))
    err, sigma, dist = np.array(rows).T
    bad = np.abs(err) > 1
    print(f"\nstep edge: {len(err)} answers, {bad.sum()} more than 1 px off (at {np.unique(dist[bad])} px from the "
          f"edge); coverage at 1.96 sigma {np.mean(np.abs(err) <= 1.96 * sigma):.3f}, away from the edge "
          f"{np.mean(np.abs(err[dist > 7]) <= 1.96 * sigma[dist > 7]):.3f}")
    assert len(err) > 200
    assert np.all(dist[bad] <= 7)                  # only windows (15 px) straddling the edge go wrong
    far = dist > 7
    assert np.mean(np.abs(err[far]) <= 1.96 * sigma[far]) >= 0.95
    assert np.mean(np.abs(err) <= 1.96 * sigma) >= 0.9


# ---- shifted windows: depth-edge "fattening" --------------------------------------------------


def without_shifted_windows(**kwargs) -> dict:
    """The matcher as the colleague's version (issue 10 part 2) left it: every check but the shifted windows."""
    return {"max_shift_curvature_px": None, **kwargs}


# Motorcycle pixels (found at the 1000 seeded pixels of bench/calibrate_matcher.py, seed 1) where the 15 x 15
# window, the 9 x 9 window and the back-match all agree on a wrong disparity: GT error 4.7-32 px, > 5 sigma.
MOTORCYCLE_FATTENING = [(460, 350), (654, 318), (54, 111), (267, 103), (192, 159), (273, 370), (335, 405)]


@pytest.mark.parametrize("uv", MOTORCYCLE_FATTENING)
def test_fattening_blunder_on_motorcycle_is_refused(motorcycle, uv):
    mb = motorcycle
    u, v = uv
    ndisp = mb["calib"]["ndisp"]
    window_gt = mb["d"][v - 7:v + 8, u - 7:u + 8]
    assert mb["mask"][v, u] == 255 and np.isfinite(mb["d"][v, u])        # visible in both images
    assert np.nanmax(window_gt) - mb["d"][v, u] > 3                      # a nearer surface inside the window
    old = match_point(mb["left"], mb["right"], uv, max_disparity_px=ndisp, **without_shifted_windows())
    error = old.disparity_px - mb["d"][v, u]
    assert error > 3 and error > 5 * old.sigma_px                         # it passed every other check, wrong
    # ... with the disparity of a nearer surface inside the window (fattening), not a random one
    assert np.nanmin(np.abs(window_gt - old.disparity_px)) < 1.0 and old.disparity_px > mb["d"][v, u]
    reason = refusal(mb["left"], mb["right"], uv, max_disparity_px=ndisp)
    assert "near a depth edge" in reason and "9 x 9 px windows shifted by" in reason


def test_shifted_windows_on_a_synthetic_depth_edge():
    """Known truth: background pixels 0-3 px beside a strongly textured foreground get the foreground's disparity
    from every other check; the shifted windows refuse them, and answer the pixels away from the edge."""
    left, right, truth, hidden, edge_distance = step_edge_pair()
    ndisp = 60
    near_bg = [(u, v) for u in range(320, 324) for v in range(20, 180, 8)]     # background, right of the slab
    assert np.all(truth[[u for u, _ in near_bg]] == 10) and not hidden[320:324].any()
    fattened, refused_reasons, new_answers = 0, [], []
    for u, v in near_bg:
        try:
            old = match_point(left, right, (u, v), max_disparity_px=ndisp, **without_shifted_windows())
        except GeometryError:
            old = None
        if old is not None and abs(old.disparity_px - truth[u]) > 3:
            assert old.disparity_px == pytest.approx(30, abs=1.5)           # the foreground's disparity
            assert abs(old.disparity_px - truth[u]) > 5 * old.sigma_px
            fattened += 1
            refused_reasons.append(refusal(left, right, (u, v), max_disparity_px=ndisp))
        else:
            try:
                new_answers.append(match_point(left, right, (u, v), max_disparity_px=ndisp).disparity_px - truth[u])
            except GeometryError:
                pass
    print(f"\nsynthetic edge: {fattened} of {len(near_bg)} background pixels 0-3 px from the edge got the "
          f"foreground's disparity without the shifted windows; now refused: {len(refused_reasons)}; other answers "
          f"there: {len(new_answers)}")
    assert fattened >= 30                                      # the defect is there without the check (40 of 80)
    assert all("near a depth edge" in r for r in refused_reasons)
    assert np.all(np.abs(new_answers) <= 1)                    # nothing answered near the edge is a blunder
    # away from the edges (>= 9 px: no shifted window reaches across) the pixels are answered, and right
    rng = np.random.default_rng(8)
    far = [(int(u), int(rng.integers(20, 180))) for u in rng.integers(60, 430, 300)
           if edge_distance[u] >= 9 and not hidden[u]][:60]
    errors, far_reasons, old_answered = [], [], 0
    for u, v in far:
        try:
            match_point(left, right, (u, v), max_disparity_px=ndisp, **without_shifted_windows())
            old_answered += 1
        except GeometryError:
            pass
        try:
            errors.append(match_point(left, right, (u, v), max_disparity_px=ndisp).disparity_px - truth[u])
        except GeometryError as exc:
            far_reasons.append(exc.reason)
    assert len(far) >= 50 and len(errors) >= 0.8 * len(far)
    assert len(errors) == old_answered                         # the shifted windows refuse nothing there
    assert not any("near a depth edge" in r for r in far_reasons)
    assert np.all(np.abs(errors) < 1)


def test_shifted_windows_accept_a_slanted_surface():
    """A plane whose disparity changes by 0.35 px per row (a road seen from a car): the shifted windows' second
    difference is ~0 (up to the match noise of a sheared window), so the slant alone is not refused."""
    rng = np.random.default_rng(17)
    h, w = 240, 400
    tex = band_limited_texture(rng, (h, w + 120))
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    disparity = (10.0 + 0.35 * vv).astype(np.float32)                    # 10 .. 94 px down the image
    left = tex[:, 60:60 + w].astype(np.float32)
    # right(u - d(v), v) = left(u, v): right(x, v) = tex(x + d(v) + 60, v)
    right = cv2.remap(tex.astype(np.float32), uu + disparity + 60, vv, cv2.INTER_CUBIC)
    curvatures, spreads, same = [], [], 0
    for v in range(40, 200, 20):
        for u in range(150, 380, 40):
            try:
                old = match_point(left, right, (u, v), max_disparity_px=120, **without_shifted_windows())
            except GeometryError:
                old = None
            try:
                m = match_point(left, right, (u, v), max_disparity_px=120)
            except GeometryError as exc:
                assert "near a depth edge" not in exc.reason
                same += old is None
                continue
            same += old is not None
            curvatures.append(m.shift_curvature_px)
            # the windows +-4 rows away see disparities 2.8 px apart; their second difference is ~0
            spreads.append(abs(m.disparity_px - (10.0 + 0.35 * v)))
    print(f"\nslanted plane: {len(curvatures)} answers of 48, largest second difference {max(curvatures):.2f} px, "
          f"|error| median {np.median(spreads):.2f} px")
    assert same == 48 and len(curvatures) >= 40            # no answer lost to the shifted windows
    assert np.median(curvatures) < 1.0 and max(curvatures) < stereo_match.MAX_SHIFT_CURVATURE_PX


def test_shifted_window_arguments():
    img = band_limited_texture(np.random.default_rng(9))
    for kwargs, field in (({"max_shift_curvature_px": 0}, "max_shift_curvature_px"),
                          ({"max_shift_curvature_px": "x"}, "max_shift_curvature_px"),
                          ({"shift_window_px": 8}, "shift_window_px"), ({"shift_px": 5}, "shift_px"),
                          ({"shift_px": 0}, "shift_px")):
        with pytest.raises(InputError) as info:
            match_point(img, img, (200, 120), **kwargs)
        assert info.value.field == field


# ---- the separable masked NCC (WeightedSums, PairSums) -----------------------------------------


def sliding_reference(strip: np.ndarray, template: np.ndarray, mask) -> np.ndarray:
    """The float64 reference: _weighted_ncc_of_patches on every window of the strip (no OpenCV)."""
    h, w = template.shape
    patches = np.lib.stride_tricks.sliding_window_view(strip.astype(np.float64), (h, w))
    n_r, n_c = patches.shape[:2]
    return stereo_match._valid_ncc(stereo_match._weighted_ncc_of_patches(patches.reshape(-1, h, w), template, mask)
                                   .reshape(n_r, n_c))


@pytest.mark.parametrize("window, sigma", [(15, 15 / 4), (9, 9 / 4), (11, 11 / 4), (13, 13 / 4), (15, 0.0)])
def test_weighted_sums_ncc_equals_the_float64_reference_and_opencv(motorcycle, window, sigma):
    """On real Motorcycle texture: the separable NCC agrees with the float64 reference to 5e-6 (float32 storage of
    the means and the correlation) and with OpenCV's masked TM_CCOEFF_NORMED to 5e-4 (OpenCV's own float32 DFTs are
    up to 2.6e-4 off the reference here), for the whole region and any sub-range of centres."""
    left = cv2.cvtColor(motorcycle["left"], cv2.COLOR_BGR2GRAY)
    right = cv2.cvtColor(motorcycle["right"], cv2.COLOR_BGR2GRAY)
    hw = window // 2
    mask = stereo_match.gaussian_mask(window, sigma)
    rows, cols = (300, 306), (200, 500)
    sums = stereo_match.WeightedSums(right, rows, cols, window, sigma)
    for u, v in [(420, 303), (610, 250), (350, 120)]:
        template = left[v - hw:v + hw + 1, u - hw:u + hw + 1].astype(np.float32)
        got = sums.ncc(template, rows, cols)
        strip = right[rows[0] - hw:rows[1] + hw + 1, cols[0] - hw:cols[1] + hw + 1].astype(np.float32)
        reference = sliding_reference(strip, template, mask)
        opencv = stereo_match._valid_ncc(cv2.matchTemplate(strip, template, cv2.TM_CCOEFF_NORMED, mask=mask))
        assert got.shape == reference.shape == (7, 301)
        np.testing.assert_allclose(got, reference, rtol=0, atol=5e-6)
        np.testing.assert_allclose(got, opencv, rtol=0, atol=5e-4)
        part = sums.ncc(template, (302, 304), (260, 330))
        np.testing.assert_allclose(part, reference[2:5, 60:131], rtol=0, atol=5e-6)


def test_weighted_sums_whole_image_and_flat_windows():
    """Whole-image sums answer like strip sums; windows in a saturated patch score -1 (OpenCV: NaN/inf -> -1)."""
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (80, 200)).astype(np.uint8), (5, 5), 1.5)
    image[30:60, 80:130] = 255
    whole = stereo_match.WeightedSums(image, None, None, 9, 9 / 4)
    assert whole.rows == (4, 75) and whole.cols == (4, 195)
    template = image[10:19, 20:29].astype(np.float32)
    rows, cols = (40, 50), (60, 150)
    strip = image[36:55, 56:155].astype(np.float32)
    reference = sliding_reference(strip, template, stereo_match.gaussian_mask(9, 9 / 4))
    got = whole.ncc(template, rows, cols)
    np.testing.assert_allclose(got, reference, rtol=0, atol=5e-6)
    flat = got[:, 90 - 60:121 - 60]        # centres whose window lies inside the saturated patch
    assert np.all(flat == -1.0)
    assert np.all(reference[:, 90 - 60:121 - 60] == -1.0)   # the reference divides by zero there too
    assert (got > -1).sum() > 0.5 * got.size


def test_pair_sums_do_not_change_the_match(motorcycle):
    """match_point with the pair's PairSums gives the same answers and refusals as without, at 60 seeded pixels;
    positions and sigmas within what the subpixel refinement's stopping rule (steps < 1e-3 px) leaves open."""
    left, right = motorcycle["left"], motorcycle["right"]
    sums = stereo_match.PairSums(left, right)
    rng = np.random.default_rng(SEED + 1)
    answered = 0
    for u, v in zip(rng.integers(20, left.shape[1] - 20, 60), rng.integers(20, left.shape[0] - 20, 60)):
        outcomes = []
        for s in (None, sums):
            try:
                outcomes.append(match_point(left, right, (int(u), int(v)), max_disparity_px=270, sums=s))
            except GeometryError as exc:
                outcomes.append(exc.reason)
        plain, fast = outcomes
        assert type(plain) is type(fast)
        if isinstance(plain, Match):
            answered += 1
            np.testing.assert_allclose(fast.uv_right_rect, plain.uv_right_rect, rtol=0, atol=2e-3)
            assert fast.sigma_px == pytest.approx(plain.sigma_px, rel=2e-3)
        else:
            assert fast.split(":")[0] == plain.split(":")[0]
    assert answered >= 20


def test_pair_sums_of_other_images_are_refused(motorcycle):
    sums = stereo_match.PairSums(motorcycle["left"], motorcycle["right"])
    with pytest.raises(InputError) as exc:
        match_point(motorcycle["left"].copy(), motorcycle["right"], (400, 300), max_disparity_px=270, sums=sums)
    assert exc.value.field == "sums"
    assert sums.get("right", 15, 15 / 4) is not None and sums.get("right", 15, 2.0) is None
    h, w = motorcycle["left"].shape[:2]
    spline = 8 * (h + 2 * stereo_match._Resampler.PAD) * (w + 2 * stereo_match._Resampler.PAD)  # float64 coefficients
    assert sums.memory_bytes() == sum(4 * h * w + 2 * 4 * (h - 2 * hw) * (w - 2 * hw) for hw in (7, 7, 4)) + spline


@pytest.mark.parametrize("centre", [(40, 30), (7, 7), (72, 52)])
def test_resampled_windows_are_scipys_cubic_spline(centre):
    """The refinement's separable B-spline windows equal scipy's map_coordinates (order 3, mirror), also where
    the region is clipped by the image border and taps reach past it."""
    from scipy import ndimage

    rng = np.random.default_rng(5)
    image = rng.uniform(0, 255, (60, 80)).astype(np.float32)
    x0, y0 = centre
    resampler = stereo_match._Resampler(image, x0, y0, 15)
    region = image[max(y0 - 15, 0):y0 + 16, max(x0 - 15, 0):x0 + 16].astype(np.float64)
    coeffs = ndimage.spline_filter(region, order=3, mode="mirror")
    for _ in range(20):
        xs = x0 + rng.uniform(-1.5, 1.5) + np.array([-0.5, 0.0, 0.5])
        ys = y0 + rng.uniform(-1.5, 1.5) + np.array([-0.5, 0.0, 0.5])
        windows = resampler.grid(xs, ys, 7)
        g = np.arange(-7, 8)
        for a, y in enumerate(ys):
            for b, x in enumerate(xs):
                rows, cols = np.meshgrid(y - resampler.r0 + g, x - resampler.c0 + g, indexing="ij")
                expected = ndimage.map_coordinates(coeffs, [rows, cols], order=3, mode="mirror", prefilter=False)
                np.testing.assert_allclose(windows[a, b], expected, rtol=0, atol=1e-9)


# ---- the fast paths of the match, against their plain references -------------------------


def test_template_ncc_equals_the_float64_reference_also_for_flat_windows():
    """The refinement's expanded NCC (one matrix product for all windows) equals _weighted_ncc_of_patches to 1e-10;
    a flat window is NaN in both (then -1 through _valid_ncc)."""
    rng = np.random.default_rng(SEED)
    mask = stereo_match.gaussian_mask(15, 15 / 4)
    template = rng.uniform(20, 230, (15, 15)).astype(np.float32)
    patches = rng.uniform(0, 255, (9, 15, 15))
    patches[3] = 117.0                                             # flat: saturated or blank
    patches[5] = 0.2 * patches[5] + template                       # correlated: a high score
    reference = stereo_match._weighted_ncc_of_patches(patches, template, mask)
    got = stereo_match._TemplateNCC(template, mask).ncc(patches.reshape(9, -1))
    assert np.isnan(got[3]) and not np.isfinite(reference[3])
    keep = np.arange(9) != 3
    np.testing.assert_allclose(got[keep], reference[keep], rtol=0, atol=1e-10)
    assert got[5] > 0.9


def test_quadratic_peak_closed_form_equals_the_linear_algebra():
    """The 2 x 2 closed form gives the step -H^-1 g, [(-H)^-1]_uu and the peak value that np.linalg gives."""
    rng = np.random.default_rng(SEED)
    u, v = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0])
    for _ in range(50):
        du, dv = rng.uniform(-0.5, 0.5, 2)
        a, b, c = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(-0.04, 0.04)
        f = 0.95 - a * (u - du) ** 2 - b * (v - dv) ** 2 - c * (u - du) * (v - dv)
        step, c_uu, rho = stereo_match._quadratic_peak(f, 0.95)
        H = np.array([[f[1, 2] - 2 * f[1, 1] + f[1, 0], 0.25 * (f[2, 2] - f[2, 0] - f[0, 2] + f[0, 0])],
                      [0.25 * (f[2, 2] - f[2, 0] - f[0, 2] + f[0, 0]), f[2, 1] - 2 * f[1, 1] + f[0, 1]]])
        g = np.array([0.5 * (f[1, 2] - f[1, 0]), 0.5 * (f[2, 1] - f[0, 1])])
        np.testing.assert_allclose(step, -np.linalg.solve(H, g), rtol=0, atol=1e-12)
        np.testing.assert_allclose(step, (du, dv), rtol=0, atol=1e-12)     # a quadratic: the fit is exact
        assert c_uu == pytest.approx(np.linalg.inv(-H)[0, 0], rel=1e-12)
        assert rho == pytest.approx(min(1.0, f[1, 1] + 0.5 * g @ step), abs=1e-14)
    with pytest.raises(GeometryError, match="not a 2D maximum"):
        stereo_match._quadratic_peak(0.9 - 0.1 * u ** 2, 0.9)         # a ridge along v: undetermined


def test_ambiguity_is_the_best_sample_outside_the_peak_lobe():
    """_check_ambiguity returns the largest profile value outside the monotone lobe around the peak (the plain
    definition, computed here with masks), on random profiles."""
    rng = np.random.default_rng(SEED)
    for _ in range(300):
        profile = np.round(rng.uniform(-1, 1, int(rng.integers(3, 40))), 2)   # ties included
        j = int(np.argmax(profile))
        lo = hi = j
        while lo > 0 and profile[lo - 1] < profile[lo]:
            lo -= 1
        while hi < len(profile) - 1 and profile[hi + 1] < profile[hi]:
            hi += 1
        outside = (np.arange(len(profile)) < lo) | (np.arange(len(profile)) > hi)
        expected = float(profile[outside].max()) if outside.any() else -1.0
        score = float(profile[j])
        if score <= 0:
            continue
        try:
            assert stereo_match._check_ambiguity(profile, j, score, 0, 1.0) == expected
        except GeometryError:
            assert expected / score > 1.0
        if expected / score > 0.5:
            with pytest.raises(GeometryError, match=f"second peak {expected:.3f} at disparity "
                                                   f"{-int(np.flatnonzero(outside & (profile == expected))[0])} px"):
                stereo_match._check_ambiguity(profile, j, score, 0, 0.5)


def test_whole_image_resampler_is_scipys_spline_of_the_whole_image():
    """The pair's resampler (coefficients of the whole right image, made once) equals map_coordinates on the whole
    image's spline, near the border too."""
    from scipy import ndimage

    rng = np.random.default_rng(6)
    image = rng.uniform(0, 255, (50, 70)).astype(np.float32)
    resampler = stereo_match._Resampler.whole_image(image)
    coeffs = ndimage.spline_filter(image.astype(np.float64), order=3, mode="mirror")
    g = np.arange(-4, 5)
    for x0, y0 in ((35.3, 25.7), (5.2, 5.9), (64.6, 44.1)):
        xs, ys = x0 + np.array([-0.5, 0.0, 0.5]), y0 + np.array([-0.5, 0.0, 0.5])
        windows = resampler.grid(xs, ys, 4)
        for a, y in enumerate(ys):
            for b, x in enumerate(xs):
                rows, cols = np.meshgrid(y + g, x + g, indexing="ij")
                expected = ndimage.map_coordinates(coeffs, [rows, cols], order=3, mode="mirror", prefilter=False)
                np.testing.assert_allclose(windows[a, b], expected, rtol=0, atol=1e-9)
