"""Relative orientation by the coplanarity condition: exact data, Monte Carlo, a knocked rig, Karlsruhe.

Scenes: a stereo rig with K = 700 px (1280 x 720), 0.5 m baseline, points 3-30 m in
front. Noise is named and seeded; statistical checks are two-sided.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.relative_orientation import relative_orientation, sampson_residuals
from mri3d.quality.relative_orientation import calibration_check, pair_relative_orientation

F_PX = 700.0
SIZE = (1280, 720)
K = np.array([[F_PX, 0.0, 640.0], [0.0, F_PX, 360.0], [0.0, 0.0, 1.0]])
TRIALS = 300


def rig(rotvec=(0.0, 0.0, 0.0), t=(0.5, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def scene(T_left_from_right, n=120, seed=0):
    """Exact undistorted pixels of n points 3-30 m deep, spread over the left image."""
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(40, SIZE[0] - 40, n), rng.uniform(40, SIZE[1] - 40, n)])
    z = rng.uniform(3.0, 30.0, n)
    X_left = np.column_stack([uv, np.ones(n)]) @ np.linalg.inv(K).T * z[:, None]
    R, t = T_left_from_right[:3, :3], T_left_from_right[:3, 3]
    X_right = (X_left - t) @ R  # x_right = R'(x_left - t)
    p = X_right @ K.T
    return uv, p[:, :2] / p[:, 2:3]


# ---------- (a) synthetic ------------------------------------------------------------------------

TRUTH = rig((0.01, -0.02, 0.005), (0.5, 0.01, -0.02))


def start_near(T, rotvec=(0.004, 0.006, -0.003), dt=(0.0, 0.01, 0.01)):
    """A start off the truth, with the truth's baseline length (relative orientation has no scale)."""
    S = rig(rotvec) @ T
    t = T[:3, 3] + dt
    S[:3, 3] = t / np.linalg.norm(t) * np.linalg.norm(T[:3, 3])
    return S


def test_exact_data_recovers_the_truth():
    uv_l, uv_r = scene(TRUTH)
    ro = relative_orientation(K, K, uv_l, uv_r, start_near(TRUTH))
    assert np.abs(ro.T_left_from_right - TRUTH).max() < 1e-9
    assert ro.sigma0_px < 1e-9 and np.abs(ro.residuals).max() < 1e-9
    assert ro.inliers.all() and 1 <= ro.iterations <= 30
    assert ro.covariance.shape == (5, 5) and np.allclose(ro.covariance, ro.covariance.T)
    # the baseline length is the start's
    assert np.linalg.norm(ro.T_left_from_right[:3, 3]) == pytest.approx(np.linalg.norm(TRUTH[:3, 3]), abs=1e-12)


def test_sampson_residual_is_y_parallax_over_sqrt2_for_a_rectified_pair():
    uv_l, uv_r = scene(rig())
    uv_r = uv_r + [0.0, 0.7]  # y-parallax v_l - v_r = -0.7 px everywhere
    e = sampson_residuals(K, K, uv_l, uv_r, rig())
    assert np.allclose(e, -0.7 / np.sqrt(2), atol=1e-12)


def test_noise_sigma0_and_monte_carlo_covariance():
    sigma = 0.3
    uv_l, uv_r = scene(TRUTH)
    rng = np.random.default_rng(42)
    start = start_near(TRUTH)
    thetas, sigma0s, Qs = [], [], []
    for _ in range(TRIALS):
        ro = relative_orientation(K, K, uv_l + rng.normal(0, sigma, uv_l.shape),
                                  uv_r + rng.normal(0, sigma, uv_r.shape), start, sigma_px=sigma)
        thetas.append(Rotation.from_matrix(ro.T_left_from_right[:3, :3] @ TRUTH[:3, :3].T).as_rotvec())
        sigma0s.append(ro.sigma0_px)
        Qs.append(ro.covariance / ro.sigma0_px**2)  # cofactor (J'J)^-1, px^-2 rad^2
    sigma0s = np.array(sigma0s)
    # sigma0 of the Sampson residual estimates the per-coordinate noise; two-sided
    assert 0.27 < np.mean(sigma0s) < 0.33
    assert 0.85 * sigma < np.median(sigma0s) < 1.15 * sigma
    predicted = sigma * np.sqrt(np.diag(np.mean(Qs, axis=0))[:3])
    scatter = np.std(np.array(thetas), axis=0, ddof=1)
    ratio = scatter / predicted
    assert np.all((ratio > 0.85) & (ratio < 1.15)), ratio


# ---------- (b) a knocked rig --------------------------------------------------------------------

def test_knocked_rig_is_detected_and_recovered():
    """Truth: a rectified 0.5 m rig. Stored: its right camera tilted 0.3 deg about x."""
    truth = rig()
    knock = np.radians(0.3)
    stored = truth.copy()
    stored[:3, :3] = truth[:3, :3] @ Rotation.from_rotvec([knock, 0, 0]).as_matrix()
    uv_l, uv_r = scene(truth, n=200, seed=3)
    rng = np.random.default_rng(7)
    uv_l = uv_l + rng.normal(0, 0.3, uv_l.shape)
    uv_r = uv_r + rng.normal(0, 0.3, uv_r.shape)
    zero = np.zeros(5)
    report = calibration_check(K, zero, K, zero, SIZE, stored, uv_l, uv_r, rectified=True)

    y_stored = report["y_parallax_stored"]
    assert y_stored["median_abs_px"] == pytest.approx(F_PX * np.tan(knock), rel=0.15)  # ~3.7 px
    assert y_stored["rms_px"] > 3.0
    # the estimate undoes the knock: rotation change ~ -0.3 deg about x, within 3 sigma
    change, sig = np.array(report["rotation_change_deg"]), np.array(report["rotation_change_sigma_deg"])
    assert abs(change[0] + 0.3) < 3 * sig[0] and sig[0] < 0.02
    assert np.all(np.abs(change[1:]) < 3 * sig[1:] + 1e-6)
    # and the y-parallax falls back to the noise level (sqrt(2) * 0.3 px RMS)
    y_est = report["y_parallax_estimated"]
    assert y_est["rms_px"] < 0.6 and y_est["median_abs_px"] < 0.4
    assert 0.25 < report["sigma0_px"] < 0.35
    assert report["calibration_ok"] is False
    assert report["inliers"] >= 195

    # the stored truth passes
    good = calibration_check(K, zero, K, zero, SIZE, truth, uv_l, uv_r, rectified=True)
    assert good["calibration_ok"] is True and good["y_parallax_stored"]["rms_px"] < 0.6


def test_gross_mismatches_are_rejected():
    uv_l, uv_r = scene(TRUTH, n=150, seed=5)
    rng = np.random.default_rng(11)
    uv_l = uv_l + rng.normal(0, 0.3, uv_l.shape)
    uv_r = uv_r + rng.normal(0, 0.3, uv_r.shape)
    bad = np.arange(0, 150, 10)
    uv_r[bad, 1] += rng.choice([-1, 1], len(bad)) * rng.uniform(4, 9, len(bad))
    ro = relative_orientation(K, K, uv_l, uv_r, start_near(TRUTH), sigma_px=0.3)
    assert not ro.inliers[bad].any() and ro.inliers.sum() >= 130  # 135 good points, 3-sigma cut
    assert 0.25 < ro.sigma0_px < 0.35
    angle = np.linalg.norm(Rotation.from_matrix(ro.T_left_from_right[:3, :3] @ TRUTH[:3, :3].T).as_rotvec())
    assert angle < 5 * np.sqrt(np.trace(ro.covariance[:3, :3]))


# ---------- (c) real: Karlsruhe ------------------------------------------------------------------

def test_karlsruhe_stored_calibration_holds(karlsruhe_db):
    from mri3d.db.store import Store

    with Store(karlsruhe_db) as store:
        ids = [r["id"] for r in store.pair_ids()]
        reports = [pair_relative_orientation(store, i) for i in ids]
    assert len(reports) == 10
    for r in reports:
        assert r["tie_points"] > 500 and r["inliers"] > 0.8 * r["tie_points"]
        assert 0.15 < r["y_parallax_stored"]["median_abs_px"] < 0.35  # SOURCE.md: 0.26 px from SIFT
        assert r["y_parallax_stored"]["rms_px"] < 1.0
        assert r["calibration_ok"] is True
        change = np.array(r["rotation_change_deg"])
        # roll about the baseline (x) and kappa (z): the angles that make y-parallax directly
        assert abs(change[0]) < 0.1 and abs(change[2]) < 0.1
        # about the vertical (y) the coplanarity condition sees only an x*y saddle of the
        # y-parallax; the Karlsruhe images carry one worth ~0.2 deg (measured 0.18-0.26, every pair)
        assert abs(change[1]) < 0.3
        assert r["y_parallax_estimated"]["rms_px"] <= r["y_parallax_stored"]["rms_px"]
        assert 0.1 < r["sigma0_px"] < 0.3


# ---------- (d) refused --------------------------------------------------------------------------

def test_degenerate_and_malformed_input_refused():
    uv_l, uv_r = scene(TRUTH, n=20)
    with pytest.raises(DegenerateGeometry) as exc:
        relative_orientation(K, K, uv_l[:7], uv_r[:7], TRUTH)
    assert exc.value.code == "too_few_points"
    with pytest.raises(DegenerateGeometry) as exc:
        relative_orientation(K, K, uv_l, uv_r, start_near(TRUTH, rotvec=(0.05, 0.05, 0.05)), max_iter=1)
    assert exc.value.code == "not_converged"
    with pytest.raises(InvalidInput) as exc:
        relative_orientation(K, K, uv_l, uv_r[:-1], TRUTH)
    assert exc.value.field == "uv_right"
    with pytest.raises(InvalidInput) as exc:
        relative_orientation(K, K, uv_l, uv_r, np.eye(4))
    assert exc.value.field == "T_left_from_right_init"
    nan = uv_l.copy()
    nan[3, 0] = np.nan
    with pytest.raises(InvalidInput) as exc:
        relative_orientation(K, K, nan, uv_r, TRUTH)
    assert exc.value.code == "not_finite"


def test_relative_orientation_over_http_and_cli(karlsruhe_db):
    from click.testing import CliRunner

    from mri3d.api.app import create_app
    from mri3d.cli import main

    client = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()
    r = client.get("/api/v1/audit/relative-orientation/3")
    assert r.status_code == 200, r.get_json()
    body = r.get_json()
    assert body["calibration_ok"] is True and body["y_parallax_stored"]["median_abs_px"] < 0.5
    assert client.get("/api/v1/audit/relative-orientation/999").status_code == 404
    result = CliRunner().invoke(main, ["relative-orientation", "3", "--db", str(karlsruhe_db)])
    assert result.exit_code == 0 and "calibration ok: True" in result.output
