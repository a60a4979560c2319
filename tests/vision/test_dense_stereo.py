"""Tests for mri3d.vision.dense_stereo (SGBM dense disparity, LR check, WLS, points with colour).

Oracles: the Middlebury 2014 Motorcycle ground truth (fixtures/middlebury/motorcycle: disp0GT.pfm,
mask0nocc.png 255 = non-occluded, calib.txt), mri3d.sources.middlebury.true_points_cam, a synthetic plane
shifted by an exact 20 px, and the Middlebury 2006 Aloe pair (fixtures/opencv_aloe)
shipped with OpenCV's samples (aloeGT.png: full-size pixel disparity, 0 = unknown).

Measured (opencv-contrib 5.1.0, num_disparities=80, block 5, LR 1 px), printed with ``pytest -s``:
Motorcycle no WLS: valid on 96.1 % of non-occluded GT pixels; of those 94.7 % within 1 px,
96.8 % within 2 px, median |error| 0.177 px = 6.8 mm of depth. WLS (same mask): 91.4 % / 94.5 %,
median 0.196 px = 7.8 mm. The LR check drops ~14 k pixels whose median error is ~1 px (41 % above
2 px) against 0.18 px (3 % above 2 px) for the kept ones. WLS fill: 100 % coverage, 89.5 % / 93.1 %.
Synthetic plane at 20 px: median 20.000, 94 % valid. Aloe (full size, num_disparities=224, GT
integer-valued, no occlusion mask): 83.7 % valid, 94.7 % / 98.1 %, median 0.19 px; WLS 92.5 % / 96.9 %.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import FIXTURES

from mri3d.sources.middlebury import read_calib, read_pfm, true_points_cam
from mri3d.vision.dense_stereo import DenseResult, dense_disparity, points_from_disparity

MOTORCYCLE = FIXTURES / "middlebury" / "motorcycle"
ALOE = FIXTURES / "opencv_aloe"  # the same three files as ../shared/data/opencv_samples_stereo/samples/data


def _stats(result: DenseResult, gt: np.ndarray, mask: np.ndarray, f=None, B=None, doffs=0.0) -> dict:
    v = result.valid & mask
    err = np.abs(result.disparity_px - gt)[v]
    out = {"coverage": v.sum() / mask.sum(), "within1": np.mean(err <= 1.0), "within2": np.mean(err <= 2.0),
           "median_px": float(np.median(err))}
    if f is not None:
        z_true = f * B / (gt[v] + doffs)
        z_est = f * B / (result.disparity_px[v] + doffs)
        out["median_mm"] = float(np.median(np.abs(z_est - z_true)) * 1000.0)
    return out


@pytest.fixture(scope="module")
def moto():
    left = cv2.imread(str(MOTORCYCLE / "im0.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(MOTORCYCLE / "im1.png"), cv2.IMREAD_COLOR)
    gt = read_pfm(MOTORCYCLE / "disp0GT.pfm")
    mask = (cv2.imread(str(MOTORCYCLE / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE) == 255) & np.isfinite(gt)
    calib = read_calib(MOTORCYCLE / "calib.txt")
    return left, right, gt, mask, calib


@pytest.fixture(scope="module")
def moto_results(moto):
    left, right, *_ = moto
    return {"plain": dense_disparity(left, right, num_disparities=80, count_uniqueness=True),
            "wls": dense_disparity(left, right, num_disparities=80, wls=True),
            "nolr": dense_disparity(left, right, num_disparities=80, lr_check_px=None)}


def test_result_shape_and_stats(moto, moto_results):
    left, *_ = moto
    r = moto_results["plain"]
    assert r.disparity_px.shape == left.shape[:2] and r.disparity_px.dtype == np.float32
    assert r.valid.dtype == bool and r.valid.shape == left.shape[:2]
    assert np.all(np.isnan(r.disparity_px[~r.valid])) and np.all(np.isfinite(r.disparity_px[r.valid]))
    s = r.stats
    assert s["valid"] == int(r.valid.sum())
    assert s["dropped_uniqueness"] > 0 and s["dropped_speckle"] > 0 and s["dropped_lr_check"] > 0
    assert s["after_uniqueness"] - s["dropped_speckle"] - s["dropped_lr_check"] == s["valid"]
    assert abs(s["matcher_valid"] - s["dropped_uniqueness"] - s["after_uniqueness"]) < 0.01 * s["pixels"]


def test_the_uniqueness_count_costs_a_run_but_changes_nothing(moto, moto_results):
    """Without count_uniqueness (the default: no third SGBM run) the disparity is the same, the count None."""
    left, right, *_ = moto
    r = dense_disparity(left, right, num_disparities=80)
    assert r.stats["dropped_uniqueness"] is None and r.stats["matcher_valid"] is None
    np.testing.assert_array_equal(r.disparity_px, moto_results["plain"].disparity_px)


def test_motorcycle_accuracy_without_wls(moto, moto_results):
    _, _, gt, mask, calib = moto
    st = _stats(moto_results["plain"], gt, mask, calib["cam0"][0, 0], calib["baseline_m"], calib["doffs"])
    print("\nMotorcycle SGBM+LR:", st)
    # measured 0.961 / 0.947 / 0.968 / 0.177 px / 6.8 mm
    assert 0.93 <= st["coverage"] <= 0.99
    assert 0.92 <= st["within1"] <= 0.98
    assert 0.95 <= st["within2"] <= 0.99
    assert 0.10 <= st["median_px"] <= 0.25
    assert 4.0 <= st["median_mm"] <= 9.0


def test_motorcycle_accuracy_with_wls(moto, moto_results):
    _, _, gt, mask, calib = moto
    plain = _stats(moto_results["plain"], gt, mask, calib["cam0"][0, 0], calib["baseline_m"], calib["doffs"])
    st = _stats(moto_results["wls"], gt, mask, calib["cam0"][0, 0], calib["baseline_m"], calib["doffs"])
    print("\nMotorcycle SGBM+LR+WLS:", st)
    # measured 0.961 / 0.914 / 0.945 / 0.196 px / 7.8 mm: WLS does not improve pixel accuracy here
    assert st["coverage"] == pytest.approx(plain["coverage"])  # same mask
    assert 0.88 <= st["within1"] <= 0.95
    assert 0.92 <= st["within2"] <= 0.97
    assert 0.12 <= st["median_px"] <= 0.28
    assert st["within1"] < plain["within1"]


def test_motorcycle_wls_fill_is_dense(moto):
    left, right, gt, mask, _ = moto
    r = dense_disparity(left, right, num_disparities=80, wls=True, wls_fill=True)
    st = _stats(r, gt, mask)
    print("\nMotorcycle WLS fill:", st, r.stats["wls_filled"])
    assert st["coverage"] >= 0.99
    assert st["within2"] >= 0.90


def test_lr_check_drops_mostly_wrong_pixels(moto, moto_results):
    _, _, gt, mask, _ = moto
    nolr, plain = moto_results["nolr"], moto_results["plain"]
    dropped = nolr.valid & ~plain.valid & mask
    kept = plain.valid & mask
    err_dropped = np.abs(nolr.disparity_px - gt)[dropped]
    err_kept = np.abs(plain.disparity_px - gt)[kept]
    print(f"\nLR check: dropped {dropped.sum()} (median err {np.median(err_dropped):.3f}, >2px "
          f"{np.mean(err_dropped > 2):.3f}, mean {err_dropped.mean():.2f}); kept median "
          f"{np.median(err_kept):.3f}, >2px {np.mean(err_kept > 2):.3f}")
    assert dropped.sum() > 1000
    assert np.median(err_dropped) > 3 * np.median(err_kept)
    assert np.mean(err_dropped > 2) > 5 * np.mean(err_kept > 2)
    assert np.mean(err_dropped) > 5 * np.mean(err_kept)
    # and it improves the kept set
    assert _stats(plain, gt, mask)["within2"] > _stats(nolr, gt, mask)["within2"]


def test_points_match_true_points_at_gt(moto):
    left, _, gt, _mask, calib = moto
    K, B, doffs = calib["cam0"], calib["baseline_m"], calib["doffs"]
    disp = np.where(np.isfinite(gt), gt, np.nan)
    pts, rgb, uv = points_from_disparity(disp, K, B, left, cx_offset_px=doffs)
    assert pts.shape[0] == np.isfinite(gt).sum() == rgb.shape[0] == uv.shape[0]
    truth = true_points_cam(MOTORCYCLE, uv)
    # true_points_cam adds doffs to the float32 GT in float32 (NumPy 2 rules): agreement to float32 precision
    np.testing.assert_allclose(pts, truth, rtol=2e-7, atol=1e-9)
    # exact (1e-9 m) when fed the disparity whose float64 sum with doffs is the oracle's float32 sum
    d_same_sum = np.where(np.isfinite(gt), (gt + np.float32(doffs)).astype(np.float64) - doffs, np.nan)
    pts_exact, _, uv_exact = points_from_disparity(d_same_sum, K, B, cx_offset_px=doffs)
    np.testing.assert_array_equal(uv_exact, uv)
    np.testing.assert_allclose(pts_exact, truth, rtol=0, atol=1e-9)
    # and exact against the formula in float64
    u, v = uv[:, 0], uv[:, 1]
    Z = K[0, 0] * B / (gt[v.astype(int), u.astype(int)].astype(np.float64) + doffs)
    ref = np.column_stack([(u - K[0, 2]) * Z / K[0, 0], (v - K[1, 2]) * Z / K[1, 1], Z])
    np.testing.assert_allclose(pts, ref, rtol=0, atol=1e-9)
    u, v = uv[:, 0].astype(int), uv[:, 1].astype(int)
    np.testing.assert_array_equal(rgb, left[v, u][:, ::-1])  # BGR -> RGB
    # stride and grey colours
    gray = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
    p2, c2, uv2 = points_from_disparity(disp, calib["cam0"], calib["baseline_m"], gray,
                                        cx_offset_px=calib["doffs"], stride=4)
    assert np.all(uv2 % 4 == 0)
    np.testing.assert_allclose(p2, true_points_cam(MOTORCYCLE, uv2), atol=1e-9)
    assert np.all(c2[:, 0] == c2[:, 1]) and np.all(c2[:, 0] == gray[uv2[:, 1].astype(int), uv2[:, 0].astype(int)])


def test_points_from_estimated_disparity(moto, moto_results):
    left, _, _gt, mask, calib = moto
    r = moto_results["plain"]
    pts, _rgb, uv = points_from_disparity(r.disparity_px, calib["cam0"], calib["baseline_m"], left,
                                         cx_offset_px=calib["doffs"], stride=2)
    u, v = uv[:, 0].astype(int), uv[:, 1].astype(int)
    sel = mask[v, u]
    dz = np.abs(pts[sel, 2] - true_points_cam(MOTORCYCLE, uv[sel])[:, 2])
    assert np.median(dz) < 0.01  # metres


def test_synthetic_plane_shift_20px():
    rng = np.random.default_rng(7)
    H, W = 240, 320
    tex = rng.integers(0, 256, (H // 2, (W + 40) // 2), dtype=np.uint8)
    tex = cv2.resize(tex, ((W + 40), H), interpolation=cv2.INTER_CUBIC)
    tex = cv2.GaussianBlur(tex, (3, 3), 0.7)
    left = np.ascontiguousarray(tex[:, 0:W])
    right = np.ascontiguousarray(tex[:, 20:20 + W])  # right(u - 20) = tex(u) = left(u): disparity +20
    r = dense_disparity(left, right, num_disparities=64)
    d = r.disparity_px[r.valid]
    print(f"\nplane: valid {r.valid.mean():.3f} median {np.median(d):.4f}")
    assert r.valid.mean() > 0.8
    assert abs(np.median(d) - 20.0) < 0.1
    assert np.mean(np.abs(d - 20.0) < 0.5) > 0.95
    pts, _, _ = points_from_disparity(np.full((H, W), 20.0), np.array([[500.0, 0, 160], [0, 500, 120], [0, 0, 1]]),
                                      0.2)
    np.testing.assert_allclose(pts[:, 2], 500 * 0.2 / 20.0)


def test_aloe():
    left = cv2.imread(str(ALOE / "aloeL.jpg"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(ALOE / "aloeR.jpg"), cv2.IMREAD_COLOR)
    gt_raw = cv2.imread(str(ALOE / "aloeGT.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    mask = gt_raw > 0
    gt = np.where(mask, gt_raw, np.nan)
    r = dense_disparity(left, right, num_disparities=224)
    st = _stats(r, gt, mask)
    print("\nAloe SGBM+LR:", st, r.stats)
    wst = _stats(dense_disparity(left, right, num_disparities=224, wls=True), gt, mask)
    print("Aloe SGBM+LR+WLS:", wst)
    # measured 0.837 / 0.947 / 0.981 / 0.19 px (GT is integer-valued); WLS 0.925 / 0.969 / 0.25 px
    assert 0.78 <= st["coverage"] <= 0.92
    assert 0.90 <= st["within1"] <= 0.98
    assert 0.95 <= st["within2"] <= 0.995
    assert st["median_px"] <= 0.35
    assert wst["within1"] < st["within1"]
