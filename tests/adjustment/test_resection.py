"""Space resection: exact data, gtsam as a peer, Monte Carlo against the predicted covariance.

Scenes follow Liu et al.'s indoor test: one camera 5.5-7.5 m from 9 or 18 well-spread
control points, in an ENU frame far from its origin (so digits are at stake). Noise is
named and seeded; statistical checks are two-sided, with bounds several Monte Carlo
standard errors wide.
"""

import cv2
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.resection import resect, robust_start

ORIGIN = np.array([1234.5, -5678.9, 251.3])  # ENU metres
SIGMA_PX = 0.5
TRIALS = 1500


# ---------- scenes and independent helpers ----------------------------------------------------

def K_of(f=1200.0, cx=960.0, cy=540.0, fy=None, skew=0.0):
    return np.array([[f, skew, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def camera(tilt=(0.02, -0.03, 0.05)):
    """T_world_from_cam looking north (+n), x east, y down, slightly rotated; near ORIGIN."""
    R = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    R = Rotation.from_rotvec(tilt).as_matrix() @ R
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, ORIGIN + [0.3, -0.2, 1.4]
    return T


def control(n, seed=0, T=None):
    """n points spread over 5 m x 3 m x 2 m, 5.5-7.5 m in front of the camera (Liu's indoor test)."""
    T = camera() if T is None else T
    rng = np.random.default_rng(seed)
    local = np.column_stack([rng.uniform(-2.5, 2.5, n), rng.uniform(5.5, 7.5, n), rng.uniform(-1.5, 1.5, n)])
    # local (east offset, range north, up offset) about the camera centre
    return T[:3, 3] + local


def project_cv(K, T, X):
    """Independent projection through cv2.projectPoints."""
    R_cw = T[:3, :3].T  # points taken about the centre, so the translation is zero
    uv, _ = cv2.projectPoints(np.ascontiguousarray(X - T[:3, 3]), cv2.Rodrigues(R_cw)[0],
                              np.zeros(3), K, None)
    return uv.reshape(-1, 2)


def pose_error(T_hat, T):
    """(dc (3,), theta (3,)) with R_hat = Exp(theta) R: world centre, world-left rotation."""
    dtheta = Rotation.from_matrix(T_hat[:3, :3] @ T[:3, :3].T).as_rotvec()
    return np.concatenate([T_hat[:3, 3] - T[:3, 3], dtheta])


def perturbed(T, dc=(0.3, -0.2, 0.25), dtheta=(0.03, -0.04, 0.02)):
    P = T.copy()
    P[:3, :3] = Rotation.from_rotvec(dtheta).as_matrix() @ T[:3, :3]
    P[:3, 3] = T[:3, 3] + dc
    return P


# ---------- 1. exact data -----------------------------------------------------------------------

@pytest.mark.parametrize("n", [9, 18])
def test_exact_data_recovers_pose_from_perturbed_start_and_robust_start(n):
    K, T = K_of(), camera()
    X = control(n, seed=n)
    uv = project_cv(K, T, X)
    assert np.all((uv > 0) & (uv < [1920, 1080]))
    for start in (perturbed(T), None):
        r = resect(K, uv, X, T_init=start)
        e = pose_error(r.T_world_from_cam, T)
        assert np.abs(e[:3]).max() < 1e-9 and np.abs(e[3:]).max() < 1e-9
        assert np.abs(r.residuals_px).max() < 1e-8
        assert r.sigma0_px < 1e-8 and r.blunders == [] and r.focal_px is None
        assert r.redundancy.sum() == pytest.approx(2 * n - 6, abs=1e-9)
    T0 = robust_start(K, uv, X)
    assert np.abs(pose_error(T0, T)).max() < 1e-6


def test_four_coplanar_targets_suffice():
    """A facade with 4 targets (the minimum) is not degenerate: exact recovery, dof = 2."""
    K, T = K_of(), camera()
    X = T[:3, 3] + np.array([[-2.0, 6.0, -1.0], [2.0, 6.0, -1.0], [2.0, 6.0, 1.0], [-2.0, 6.0, 1.0]])
    uv = project_cv(K, T, X)
    for start in (perturbed(T), None):
        r = resect(K, uv, X, T_init=start)
        assert np.abs(pose_error(r.T_world_from_cam, T)).max() < 1e-9
        assert r.redundancy.sum() == pytest.approx(2.0, abs=1e-9)


# ---------- 2. Monte Carlo: sigma0 and covariance -----------------------------------------------

@pytest.mark.parametrize("n", [9, 18])
def test_monte_carlo_sigma0_and_covariance_match_scatter(n):
    K, T = K_of(), camera()
    X = control(n, seed=n)
    uv = project_cv(K, T, X)
    P = _a_priori_covariance(K, T, X, SIGMA_PX)  # independent of the code under test
    rng = np.random.default_rng(20261213 + n)
    errors, s0sq, nees_post = [], [], []
    for _ in range(TRIALS):
        r = resect(K, uv + rng.normal(0.0, SIGMA_PX, uv.shape), X, sigma_px=SIGMA_PX, T_init=T)
        e = pose_error(r.T_world_from_cam, T)
        errors.append(e)
        s0sq.append(r.sigma0**2)
        nees_post.append(e @ np.linalg.solve(r.covariance, e))
    errors = np.array(errors)
    dof = 2 * n - 6
    assert np.mean(s0sq) == pytest.approx(1.0, rel=0.10)
    ratio = np.sqrt(np.mean(errors**2, axis=0) / np.diag(P))
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    nees = np.einsum("ti,ij,tj->t", errors, np.linalg.inv(P), errors)
    assert np.mean(nees) == pytest.approx(6.0, rel=0.10)
    # with the a-posteriori covariance, NEES/6 is F(6, dof): mean 6 dof / (dof - 2)
    assert np.mean(nees_post) == pytest.approx(6.0 * dof / (dof - 2), rel=0.10)
    print(f"n={n}: mean sigma0^2 {np.mean(s0sq):.4f}, RMS/predicted {np.round(ratio, 3)}, "
          f"NEES {np.mean(nees):.3f} (a priori), {np.mean(nees_post):.3f} (a posteriori, "
          f"expected {6.0 * dof / (dof - 2):.3f})")


def _a_priori_covariance(K, T, X, sigma_px):
    """sigma_px^2 (A'A)^-1 at the truth by central differences of an independent projection."""
    def residual(p):
        Tp = perturbed(T, p[:3], p[3:])
        return project_cv(K, Tp, X).ravel()
    h = 1e-6
    A = np.column_stack([(residual(h * e) - residual(-h * e)) / (2 * h) for e in np.eye(6)])
    return sigma_px**2 * np.linalg.inv(A.T @ A)


def test_dops_are_the_unit_weight_covariance_by_finite_differences():
    K, T = K_of(), camera()
    X = control(9, seed=9)
    r = resect(K, project_cv(K, T, X), X, T_init=T)
    Q = _a_priori_covariance(K, T, X, 1.0)
    assert r.dop["XDOP"] == pytest.approx(np.sqrt(Q[0, 0]), rel=1e-5)
    assert r.dop["PDOP"] == pytest.approx(np.sqrt(np.trace(Q[:3, :3])), rel=1e-5)
    assert r.dop["kappaDOP"] == pytest.approx(np.degrees(np.sqrt(Q[5, 5])), rel=1e-5)
    assert r.dop["ADOP"] == pytest.approx(np.degrees(np.sqrt(np.trace(Q[3:, 3:]))), rel=1e-5)


# ---------- 3. gtsam as a peer ------------------------------------------------------------------

def test_dops_and_pose_equal_gtsam_after_the_adjoint():
    K, T = K_of(fy=1195.0, skew=0.5), camera()
    X = control(12, seed=3)
    rng = np.random.default_rng(7)
    uv = project_cv(K, T, X) + rng.normal(0.0, 1.0, (12, 2))
    ours = resect(K, uv, X, sigma_px=1.0, T_init=perturbed(T))

    cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    pixel = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    fixed = gtsam.noiseModel.Isotropic.Sigma(3, 1e-7)  # control points held by strong priors
    x0 = gtsam.symbol("x", 0)
    for j in range(12):
        lj = gtsam.symbol("l", j)
        graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*uv[j]), pixel, x0, lj, cal))
        graph.add(gtsam.PriorFactorPoint3(lj, gtsam.Point3(*X[j]), fixed))
        values.insert(lj, gtsam.Point3(*X[j]))
    values.insert(x0, gtsam.Pose3(perturbed(T)))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    pose = result.atPose3(x0)
    assert np.abs(pose_error(ours.T_world_from_cam, pose.matrix())).max() < 1e-6

    S_body = gtsam.Marginals(graph, result).marginalCovariance(x0)  # (omega, v) in the camera frame
    # gtsam retracts T' = T Exp(omega, v): R' = R Exp(omega) = Exp(R omega) R and, to first
    # order, t' = t + R v. So (dc, theta) = J (omega, v) with J = [[0, R], [R, 0]].
    R = pose.rotation().matrix()
    J = np.block([[np.zeros((3, 3)), R], [R, np.zeros((3, 3))]])
    S_ours = J @ S_body @ J.T
    Q = ours.covariance / ours.sigma0**2  # unit-weight (A'A)^-1 since sigma_px = 1
    assert np.abs(Q - S_ours).max() < 1e-6 * np.abs(Q).max()
    d = np.sqrt(np.diag(S_ours))
    assert ours.dop["XDOP"] == pytest.approx(d[0], rel=1e-6)
    assert ours.dop["YDOP"] == pytest.approx(d[1], rel=1e-6)
    assert ours.dop["ZDOP"] == pytest.approx(d[2], rel=1e-6)
    assert ours.dop["PDOP"] == pytest.approx(np.sqrt(np.sum(d[:3]**2)), rel=1e-6)
    for name, k in (("omegaDOP", 3), ("phiDOP", 4), ("kappaDOP", 5)):
        assert ours.dop[name] == pytest.approx(np.degrees(d[k]), rel=1e-6)
    assert ours.dop["ADOP"] == pytest.approx(np.degrees(np.sqrt(np.sum(d[3:]**2))), rel=1e-6)
    # the conversion matters: gtsam's raw diagonal, read in our order, is far off
    naive = np.sqrt(np.diag(S_body))
    assert abs(naive[3] / d[0] - 1) > 0.2 or abs(naive[5] / d[2] - 1) > 0.2


# ---------- 4. DOP against the number of points -------------------------------------------------

def test_dops_fall_with_more_points():
    K, T = K_of(), camera()
    dops = {}
    for n in (9, 18):
        X = control(n, seed=n)
        dops[n] = resect(K, project_cv(K, T, X), X, T_init=T).dop
    assert dops[18]["PDOP"] < dops[9]["PDOP"] and dops[18]["ADOP"] < dops[9]["ADOP"]
    print(f"9 points: {dops[9]}\n18 points: {dops[18]}")

    # the same 9 points observed twice: exactly 1/sqrt(2)
    X9 = control(9, seed=9)
    X18 = np.vstack([X9, X9])
    d9 = resect(K, project_cv(K, T, X9), X9, T_init=T).dop
    d18 = resect(K, project_cv(K, T, X18), X18, T_init=T).dop
    for key in ("PDOP", "ADOP", "XDOP", "kappaDOP"):
        assert d18[key] == pytest.approx(d9[key] / np.sqrt(2), rel=1e-9)

    # the same spread, n growing: DOP * sqrt(n) roughly constant (averaged over scenes)
    scaled = {}
    for n in (9, 36, 144, 576):
        p, a = [], []
        for seed in range(10):
            X = control(n, seed=1000 * n + seed)
            d = resect(K, project_cv(K, T, X), X, T_init=T).dop
            p.append(d["PDOP"] * np.sqrt(n))
            a.append(d["ADOP"] * np.sqrt(n))
        scaled[n] = (np.mean(p), np.mean(a))
    ref = scaled[576]
    for n in (36, 144):
        assert scaled[n][0] == pytest.approx(ref[0], rel=0.15)
        assert scaled[n][1] == pytest.approx(ref[1], rel=0.15)
    print("PDOP*sqrt(n), ADOP*sqrt(n):", {n: tuple(round(v, 4) for v in s) for n, s in scaled.items()})


# ---------- 5. data snooping --------------------------------------------------------------------

def test_injected_blunder_is_found_and_false_alarms_match_alpha():
    K, T = K_of(), camera()
    n = 18
    X = control(n, seed=n)
    uv = project_cv(K, T, X)
    ranges = np.linalg.norm(X - T[:3, 3], axis=1)
    k = int(np.argmin(np.abs(ranges - 6.0)))  # Liu's point 18: at 6 m range
    assert abs(ranges[k] - 6.0) < 0.3
    ray = (X[k] - T[:3, 3]) / ranges[k]
    across = np.cross(ray, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    X_bad = X.copy()
    X_bad[k] += 0.085 * across  # the control coordinate is wrong by 8.5 cm across the ray

    rng = np.random.default_rng(18)
    found, largest = 0, []
    for _ in range(300):
        r = resect(K, uv + rng.normal(0.0, SIGMA_PX, uv.shape), X_bad, sigma_px=SIGMA_PX, T_init=T)
        found += bool(r.blunders) and r.blunders[0] == k
        largest.append(np.abs(r.standardized_residuals[k]).max())
    assert found == 300

    clean_trials, exceed, components, w_all = 0, 0, 0, []
    for _ in range(TRIALS):
        r = resect(K, uv + rng.normal(0.0, SIGMA_PX, uv.shape), X, sigma_px=SIGMA_PX, T_init=T)
        clean_trials += r.blunders == []
        w = r.standardized_residuals.ravel()
        exceed += int(np.sum(np.abs(w) > 3.29))
        components += w.size
        w_all.append(w)
    expected = 0.001 * components  # 27 for 1500 trials x 36 components
    assert 0.4 * expected < exceed < 2.0 * expected
    assert clean_trials / TRIALS > 0.9
    assert np.var(np.concatenate(w_all)) == pytest.approx(1.0, rel=0.05)
    print(f"blunder point {k} at {ranges[k]:.2f} m: first in blunders in {found}/300 trials, "
          f"median |w| {np.median(largest):.1f}; clean: {clean_trials}/{TRIALS} trials with no flag, "
          f"{exceed} of {components} components over 3.29 (expected {expected:.1f})")


# ---------- 6. focal length ---------------------------------------------------------------------

def test_focal_length_recovered_exactly_and_within_three_sigma():
    K_true, T = K_of(1200.0, fy=1206.0), camera()
    K_start = K_true.copy()
    K_start[:2, :2] *= 1000.0 / 1200.0
    X = control(12, seed=12)
    uv = project_cv(K_true, T, X)
    for start in (perturbed(T), None):
        r = resect(K_start, uv, X, T_init=start, estimate_focal=True)
        assert r.focal_px == pytest.approx(1200.0, abs=1e-6)
        assert np.abs(pose_error(r.T_world_from_cam, T)).max() < 1e-9
        assert r.redundancy.sum() == pytest.approx(2 * 12 - 7, abs=1e-9)

    rng = np.random.default_rng(1200)
    z = []
    for trial in range(400):
        r = resect(K_start, uv + rng.normal(0.0, SIGMA_PX, uv.shape), X, sigma_px=SIGMA_PX,
                   T_init=T, estimate_focal=True)
        z.append((r.focal_px - 1200.0) / r.focal_sigma_px)
        if trial == 0:
            assert abs(z[0]) < 3.0
    z = np.array(z)
    assert np.mean(np.abs(z) > 3.0) < 0.02
    # z is t-distributed with 17 dof (sigma0 estimated): RMS sqrt(17/15) = 1.065
    assert np.sqrt(np.mean(z**2)) == pytest.approx(np.sqrt(17 / 15), rel=0.12)
    print(f"focal: sigma_f {r.focal_sigma_px:.2f} px, RMS z {np.sqrt(np.mean(z**2)):.3f}")


# ---------- 7. refusals -------------------------------------------------------------------------

def test_refusals_carry_codes():
    K, T = K_of(), camera()
    X = control(9, seed=9)
    uv = project_cv(K, T, X)
    with pytest.raises(DegenerateGeometry) as e:
        resect(K, uv[:3], X[:3], T_init=T)
    assert e.value.code == "too_few_points"
    with pytest.raises(DegenerateGeometry) as e:
        resect(K, uv[:4], X[:4], T_init=T, estimate_focal=True)
    assert e.value.code == "too_few_points"
    with pytest.raises(DegenerateGeometry) as e:
        robust_start(K, uv[:3], X[:3])
    assert e.value.code == "too_few_points"

    line = T[:3, 3] + np.outer(np.linspace(5.5, 7.5, 6), [0.3, 1.0, 0.1])
    for offset in (0.0, 1e-9):
        Xl = line.copy()
        Xl[2, 2] += offset
        with pytest.raises(DegenerateGeometry) as e:
            resect(K, project_cv(K, T, Xl), Xl, T_init=T)
        assert e.value.code == "collinear_points"

    bad = uv.copy()
    bad[4, 1] = np.nan
    with pytest.raises(InvalidInput) as e:
        resect(K, bad, X, T_init=T)
    assert (e.value.code, e.value.field) == ("not_finite", "uv_px")
    Xn = X.copy()
    Xn[0, 0] = np.inf
    with pytest.raises(InvalidInput) as e:
        resect(K, uv, Xn, T_init=T)
    assert (e.value.code, e.value.field) == ("not_finite", "X_world")
    with pytest.raises(InvalidInput) as e:
        resect(K, uv[:8], X, T_init=T)
    assert (e.value.code, e.value.field) == ("bad_shape", "uv_px")
    with pytest.raises(InvalidInput) as e:
        resect(K, uv, X[:, :2], T_init=T)
    assert (e.value.code, e.value.field) == ("bad_shape", "X_world")
    with pytest.raises(InvalidInput) as e:
        resect(K, uv, X, sigma_px=0.0, T_init=T)
    assert e.value.field == "sigma_px"

    backwards = T.copy()
    backwards[:3, :3] = T[:3, :3] @ Rotation.from_rotvec([0, np.pi, 0]).as_matrix()
    with pytest.raises(DegenerateGeometry) as e:
        resect(K, uv, X, T_init=backwards)
    assert e.value.code == "behind_camera"

    with pytest.raises(DegenerateGeometry) as e:
        resect(K, uv, X, T_init=perturbed(T), max_iter=1)
    assert e.value.code == "not_converged"

    rng = np.random.default_rng(5)
    with pytest.raises(DegenerateGeometry) as e:
        robust_start(K, rng.uniform([0, 0], [1920, 1080], (10, 2)), control(10, seed=5))
    assert e.value.code == "too_few_inliers"
