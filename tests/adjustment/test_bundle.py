"""The drive bundle (integrated sensor orientation, issue 12) against known truth.

Scenes come from ``synthetic.bundle_scene``: a stereo drive with GNSS/INS poses carrying a
drive-wide bias and white noise at their stated covariance, a mount off its written
calibration, tie points with pixel noise. Checks: exact data -> truth; an independent
scipy formulation -> the same solution and covariance; self-calibration of a 0.5 deg
boresight error with NEES; control points; what a straight drive cannot determine; bad input.
"""

import gtsam
import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from synthetic.bundle_scene import make_bundle_scene

from mri3d.adjustment import so3
from mri3d.adjustment.bundle import (
    BiasPrior,
    BundleOptions,
    CheckPoints,
    ControlPoints,
    MountPrior,
    Navigation,
    Observations,
    StereoRig,
    adjust_drive,
)
from mri3d.adjustment.bundle_navigation import (
    covariance_enu_from_tangent,
    covariance_tangent_from_enu,
    navigation_factor,
    navigation_factors,
    navigation_jacobians,
    navigation_residual,
)
from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput

RNG = np.random.default_rng(2026)


def _rotvec(R):
    return Rotation.from_matrix(R).as_rotvec()


def _inputs(s):
    return (Navigation(s.G_enu_from_left, s.G_covariance, s.T_imu_from_left_nominal),
            StereoRig(s.K_left, s.K_right, s.T_left_from_right),
            Observations(s.exposure, s.camera, s.landmark, s.uv_px, s.sigma_px))


def _rotation_errors(T, T_true):
    return np.linalg.norm(Rotation.from_matrix(np.einsum("nij,nkj->nik", T[:, :3, :3], T_true[:, :3, :3]))
                          .as_rotvec(), axis=1)


def _pose_errors(T, T_true):
    """(N, 6) estimated minus true in mri3d's convention (dc, dtheta left in ENU)."""
    dth = Rotation.from_matrix(np.einsum("nij,nkj->nik", T[:, :3, :3], T_true[:, :3, :3])).as_rotvec()
    return np.concatenate([T[:, :3, 3] - T_true[:, :3, 3], dth], axis=1)


def _random_pose(scale_t=10.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=RNG.integers(1 << 30)).as_matrix()
    T[:3, 3] = RNG.normal(0, scale_t, 3)
    return T


# ---------- building blocks ---------------------------------------------------------------------

def test_covariance_conversion_monte_carlo_and_round_trip():
    T = _random_pose()
    pose = gtsam.Pose3(T)
    A = RNG.normal(size=(6, 6))
    P = A @ A.T * 1e-4                       # gtsam tangent (w, v) covariance
    C = covariance_enu_from_tangent(T[:3, :3], P)
    np.testing.assert_allclose(covariance_tangent_from_enu(T[:3, :3], C), P, atol=1e-15)
    xi = RNG.multivariate_normal(np.zeros(6), P, 10000)
    d = np.empty_like(xi)
    for k, x in enumerate(xi):
        Tk = pose.retract(x).matrix()
        d[k] = np.concatenate([Tk[:3, 3] - T[:3, 3], _rotvec(Tk[:3, :3] @ T[:3, :3].T)])
    sample = np.cov(d.T)
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    assert np.abs(sample - C).max() / scale.max() < 0.05
    # first-order map, by finite differences of (dc, dtheta) w.r.t. xi
    h = 1e-7
    J = np.empty((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        Tp, Tm = pose.retract(e).matrix(), pose.retract(-e).matrix()
        J[:, k] = np.concatenate([Tp[:3, 3] - Tm[:3, 3], _rotvec(Tp[:3, :3] @ Tm[:3, :3].T)]) / (2 * h)
    np.testing.assert_allclose(J @ P @ J.T, C, rtol=1e-6, atol=1e-12)


def test_navigation_jacobians_match_central_differences():
    G, M = _random_pose(), _random_pose(1.0)
    X = G @ _random_pose(0.1)
    X[:3, :3] = G[:3, :3] @ so3.exp(RNG.normal(0, 0.05, 3))
    b, d = RNG.normal(0, 0.02, 6), RNG.normal(0, 0.02, 6)
    R, t = X[:3, :3], X[:3, 3]
    J = navigation_jacobians(G, R, t, b, d, M, True, True)

    def f(R, t, b, d):
        return navigation_residual(G, R, t, b, d, M)

    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        num_x = (f(R @ so3.exp(e[:3]), t + R @ e[3:], b, d) - f(R @ so3.exp(-e[:3]), t - R @ e[3:], b, d)) / (2 * h)
        np.testing.assert_allclose(J[0][:, k], num_x, atol=1e-8)
        np.testing.assert_allclose(J[1][:, k], (f(R, t, b + e, d) - f(R, t, b - e, d)) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(J[2][:, k], (f(R, t, b, d + e) - f(R, t, b, d - e)) / (2 * h), atol=1e-8)


def test_navigation_factor_matches_the_reference_functions():
    """The factor's fast callback gives navigation_residual and navigation_jacobians (all four
    combinations of bias and mount), and whitens by the stated covariance."""
    G, M = _random_pose(), _random_pose(1.0)
    X = G.copy()
    X[:3, :3] = so3.exp(RNG.normal(0, 0.01, 3)) @ G[:3, :3]
    X[:3, 3] += RNG.normal(0, 0.05, 3)
    b, d = RNG.normal(0, 0.01, 6), RNG.normal(0, 0.01, 6)
    A = RNG.normal(size=(6, 6))
    cov = A @ A.T * 1e-4 + np.diag([1e-4] * 3 + [1e-6] * 3)
    W = np.linalg.inv(np.linalg.cholesky(cov))
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3(X))
    values.insert(2, b)
    values.insert(3, d)
    for kb, kd in ((None, None), (2, None), (None, 3), (2, 3)):
        f = navigation_factor(G, cov, M, 1, kb, kd)
        bb, dd = (b if kb else np.zeros(6)), (d if kd else np.zeros(6))
        r = navigation_residual(G, X[:3, :3], X[:3, 3], bb, dd, M)
        Js = navigation_jacobians(G, X[:3, :3], X[:3, 3], bb, dd, M, kb is not None, kd is not None)
        np.testing.assert_allclose(f.unwhitenedError(values), r, rtol=1e-12, atol=1e-15)
        assert np.isclose(f.error(values), 0.5 * np.sum((W @ r) ** 2), rtol=1e-10)
        A_lin, b_lin = f.linearize(values).jacobian()       # whitened by some square root of cov^-1
        J, info = np.hstack(Js), np.linalg.inv(cov)
        np.testing.assert_allclose(A_lin.T @ A_lin, J.T @ info @ J, rtol=1e-9, atol=1e-9 * np.abs(J.T @ info @ J).max())
        np.testing.assert_allclose(A_lin.T @ b_lin, -J.T @ info @ r, rtol=1e-9, atol=1e-9 * np.abs(J.T @ info @ r).max())



def test_navigation_factors_share_one_evaluation_without_going_stale():
    """navigation_factors evaluates a drive's factors together; each factor still gives the reference
    residual and Jacobians, after its own pose, another pose or the bias changes, and in a Values
    holding only its own keys."""
    n = 5
    G = np.stack([_random_pose() for _ in range(n)])
    M = _random_pose(1.0)
    cov = np.repeat(np.diag([0.03, 0.03, 0.05, 3e-4, 3e-4, 8e-4])[None] ** 2, n, axis=0)
    fs = navigation_factors(G, cov, M, list(range(n)), 10, 11)
    values = gtsam.Values()
    X = G.copy()
    for i in range(n):
        X[i, :3, :3] = so3.exp(RNG.normal(0, 0.01, 3)) @ G[i, :3, :3]
        values.insert(i, gtsam.Pose3(X[i]))
    values.insert(10, RNG.normal(0, 0.01, 6))
    values.insert(11, RNG.normal(0, 0.01, 6))

    def check(values, X):
        b, d = values.atVector(10), values.atVector(11)
        for i, f in enumerate(fs):
            r = navigation_residual(G[i], X[i, :3, :3], X[i, :3, 3], b, d, M)
            np.testing.assert_allclose(f.unwhitenedError(values), r, rtol=1e-12, atol=1e-15)
            A, _ = f.linearize(values).jacobian()
            J = np.hstack(navigation_jacobians(G[i], X[i, :3, :3], X[i, :3, 3], b, d, M, True, True))
            info = np.linalg.inv(cov[i])
            np.testing.assert_allclose(A.T @ A, J.T @ info @ J, rtol=1e-9, atol=1e-9 * np.abs(J.T @ info @ J).max())

    check(values, X)
    X[2, :3, 3] += 0.1                                   # one pose moves
    values.update(2, gtsam.Pose3(X[2]))
    check(values, X)
    values.update(10, values.atVector(10) + 0.001)       # the bias moves
    check(values, X)
    own = gtsam.Values()                                 # a Values with factor 3's keys only
    own.insert(3, gtsam.Pose3(X[3]))
    own.insert(10, values.atVector(10))
    own.insert(11, values.atVector(11))
    np.testing.assert_allclose(fs[3].unwhitenedError(own), fs[3].unwhitenedError(values), rtol=1e-12, atol=1e-15)
    check(values, X)

# ---------- 1. exact data -----------------------------------------------------------------------

def test_exact_data_returns_truth():
    s = make_bundle_scene(8, seed=1, noise=False, bias_t_enu_m=np.zeros(3), bias_theta_enu_rad=np.zeros(3),
                          boresight_error_rad=np.zeros(3), lever_arm_error_m=np.zeros(3))
    nav, rig, obs = _inputs(s)
    start = s.landmarks_enu + RNG.normal(0, 0.3, s.landmarks_enu.shape)
    r = adjust_drive(nav, rig, obs, landmarks_enu=start, bias=BiasPrior([0.3] * 3, np.radians([0.2] * 3)),
                     mount=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad))
    e = _pose_errors(r.T_enu_from_left, s.T_enu_from_left)
    assert np.abs(e[:, :3]).max() < 1e-6 and np.abs(e[:, 3:]).max() < 1e-8
    assert np.abs(r.landmarks_enu - s.landmarks_enu).max() < 1e-6
    assert np.abs(r.bias.t_enu_m).max() < 1e-6 and np.abs(r.bias.theta_enu_rad).max() < 1e-8
    assert np.abs(r.mount.delta_lever_arm_m).max() < 1e-6 and np.abs(r.mount.delta_boresight_rad).max() < 1e-8
    assert np.abs(r.residuals_after_px).max() < 1e-6 and np.all(r.robust_weights == 1.0)
    assert np.allclose(r.T_enu_from_right, r.T_enu_from_left @ s.T_left_from_right)


# ---------- 2. an independent formulation -------------------------------------------------------

def _scipy_bundle(s, bias_sigma, mount_sigma):
    """The same objective written from the model's equations alone (numpy + scipy): poses as
    (dc, dtheta) about a reference, R = Exp(dtheta) R0 (ENU), landmarks, bias b, mount d."""
    n, L = len(s.G_enu_from_left), len(s.landmarks_enu)
    origin = s.G_enu_from_left[:, :3, 3].mean(axis=0)
    G = s.G_enu_from_left.copy()
    G[:, :3, 3] -= origin
    W = [np.linalg.inv(np.linalg.cholesky(c)) for c in s.G_covariance]   # whitening: W r ~ N(0, I)
    R_m, l_m = s.T_imu_from_left_nominal[:3, :3], s.T_imu_from_left_nominal[:3, 3]
    R_lr, t_lr = s.T_left_from_right[:3, :3], s.T_left_from_right[:3, 3]
    Ks = np.stack([s.K_left, s.K_right])
    exp = lambda v: Rotation.from_rotvec(v).as_matrix()

    def unpack(p, R0, c0):
        poses = p[:6 * n].reshape(n, 6)
        R = np.stack([exp(poses[i, 3:]) @ R0[i] for i in range(n)])
        c = c0 + poses[:, :3]
        X = p[6 * n:6 * n + 3 * L].reshape(L, 3)
        return R, c, X, p[-12:-6], p[-6:]

    def residuals(p, R0, c0):
        R, c, X, b, d = unpack(p, R0, c0)
        out = []
        for i in range(n):
            R_true_mount = exp(d[3:]) @ R_m
            R_p = R[i] @ R_true_mount.T
            t_p = c[i] - R_p @ (l_m + d[:3])
            R_nav = exp(b[3:]) @ R_p
            R_hat, t_hat = R_nav @ R_m, t_p + b[:3] + R_nav @ l_m
            r = np.concatenate([t_hat - G[i, :3, 3], Rotation.from_matrix(R_hat @ G[i, :3, :3].T).as_rotvec()])
            out.append(W[i] @ r)
        Rc = R[s.exposure].copy()
        cc = c[s.exposure].copy()
        right = s.camera == 1
        cc[right] = cc[right] + np.einsum("mij,j->mi", Rc[right], t_lr)
        Rc[right] = Rc[right] @ R_lr
        x = np.einsum("mji,mj->mi", Rc, X[s.landmark] - cc)
        q = np.einsum("mij,mj->mi", Ks[s.camera], x)
        out.append(((q[:, :2] / q[:, 2:]) - s.uv_px).ravel() / np.repeat(s.sigma_px, 2))
        out.append(b / bias_sigma)
        out.append(d / mount_sigma)
        return np.concatenate(out)

    R0, c0 = G[:, :3, :3].copy(), G[:, :3, 3].copy()
    p0 = np.concatenate([np.zeros(6 * n), (s.landmarks_enu - origin).ravel() + 0.1, np.zeros(12)])
    sol = least_squares(residuals, p0, args=(R0, c0), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        jac="3-point")
    R, c, X, b, d = unpack(sol.x, R0, c0)
    p1 = np.concatenate([np.zeros(6 * n), X.ravel(), b, d])            # re-centred: covariance at the solution
    J = least_squares(residuals, p1, args=(R, c), method="lm", jac="3-point", max_nfev=1).jac
    cov = np.linalg.inv(J.T @ J)
    return R, c + origin, X + origin, b, d, cov


def test_matches_an_independent_scipy_formulation():
    s = make_bundle_scene(4, seed=3, landmarks_per_exposure=8)
    assert 20 <= len(s.landmarks_enu) <= 32
    bias_sigma = np.r_[[0.3] * 3, np.radians([0.2] * 3)]
    mount_sigma = np.r_[s.sigma_lever_arm_m, s.sigma_boresight_rad]
    R, c, X, b, d, cov = _scipy_bundle(s, bias_sigma, mount_sigma)
    nav, rig, obs = _inputs(s)
    r = adjust_drive(nav, rig, obs, bias=BiasPrior(bias_sigma[:3], bias_sigma[3:]),
                     mount=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad),
                     options=BundleOptions(huber_k=None, relative_error_tol=1e-14))
    np.testing.assert_allclose(r.T_enu_from_left[:, :3, 3], c, atol=1e-6)
    for i in range(4):
        assert np.linalg.norm(_rotvec(r.T_enu_from_left[i, :3, :3] @ R[i].T)) < 1e-6
    np.testing.assert_allclose(r.landmarks_enu, X, atol=1e-6)
    np.testing.assert_allclose(np.r_[r.bias.t_enu_m, r.bias.theta_enu_rad], b, atol=1e-6)
    np.testing.assert_allclose(np.r_[r.mount.delta_lever_arm_m, r.mount.delta_boresight_rad], d, atol=1e-6)
    n = 4
    for i in range(n):
        block = cov[6 * i:6 * i + 6, 6 * i:6 * i + 6]
        np.testing.assert_allclose(r.covariance[i], block, rtol=1e-6, atol=1e-6 * np.abs(block).max())
    np.testing.assert_allclose(r.mount.covariance, cov[-6:, -6:], rtol=1e-6, atol=1e-6 * np.abs(cov[-6:, -6:]).max())
    np.testing.assert_allclose(r.bias.covariance, cov[-12:-6, -12:-6], rtol=1e-6,
                               atol=1e-6 * np.abs(cov[-12:-6, -12:-6]).max())
    L = len(X)
    cov_L = cov[6 * n:6 * n + 3 * L, 6 * n:6 * n + 3 * L]
    for j in range(0, L, 5):
        block = cov_L[3 * j:3 * j + 3, 3 * j:3 * j + 3]
        np.testing.assert_allclose(r.landmark_covariance[j], block, rtol=1e-6, atol=1e-6 * np.abs(block).max())


# ---------- 3. self-calibration of the mount, NEES ----------------------------------------------

SEEDS = range(4)
N_SELF = 40
SIGMA_LEVER_M = 0.01
SIGMA_BIAS_T_M = 0.2
SIGMA_BIAS_THETA_RAD = np.radians(0.01)


@pytest.fixture(scope="module")
def self_calibration_runs():
    """A 40-exposure curving drive per seed: mount 0.5 deg off its written boresight and a lever arm
    error drawn from its 1 cm prior, GNSS offset drawn from N(0, 0.2 m), INS attitude bias from
    N(0, 0.01 deg); bias and mount estimated."""
    runs = []
    for seed in SEEDS:
        rng = np.random.default_rng(100 + seed)
        s = make_bundle_scene(N_SELF, seed=seed, sigma_position_m=(0.02, 0.02, 0.03),
                              bias_t_enu_m=rng.normal(0, SIGMA_BIAS_T_M, 3),
                              bias_theta_enu_rad=rng.normal(0, SIGMA_BIAS_THETA_RAD, 3),
                              lever_arm_error_m=rng.normal(0, SIGMA_LEVER_M, 3), sigma_lever_arm_m=[SIGMA_LEVER_M] * 3)
        nav, rig, obs = _inputs(s)
        r = adjust_drive(nav, rig, obs, bias=BiasPrior([SIGMA_BIAS_T_M] * 3, [SIGMA_BIAS_THETA_RAD] * 3),
                         mount=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad),
                         options=BundleOptions(landmark_covariances=False))
        runs.append((s, r))
    return runs


def test_mount_error_is_calibrated_away(self_calibration_runs):
    before, after, step_before, step_after = [], [], [], []
    for s, r in self_calibration_runs:
        assert np.isclose(np.degrees(np.linalg.norm(s.boresight_error_rad)), 0.5, atol=1e-3)
        before.append(_rotation_errors(s.G_enu_from_left, s.T_enu_from_left))
        after.append(_rotation_errors(r.T_enu_from_left, s.T_enu_from_left))
        steps = lambda T: np.diff(T[:, :3, 3], axis=0)
        step_before.append(np.linalg.norm(steps(s.G_enu_from_left) - steps(s.T_enu_from_left), axis=1))
        step_after.append(np.linalg.norm(steps(r.T_enu_from_left) - steps(s.T_enu_from_left), axis=1))
        sigma = np.sqrt(np.diag(r.mount.covariance)[3:])
        z = (r.mount.delta_boresight_rad - s.boresight_error_rad) / sigma
        assert np.all(np.abs(z) < 3.0), z
        assert np.all(sigma < 0.2 * np.radians(0.5)), np.degrees(sigma)
        assert "mount.boresight_x" in r.determined and "mount.boresight_y" in r.determined
        assert "mount.lever_arm_z" in r.undetermined   # vertical lever arm = GNSS height offset on flat ground
        assert "bias.t_e" in r.undetermined            # a datum shift no image sees without control
        assert 0.8 < r.sigma0 < 1.2
        # Huber on the norm of a 2-D whitened residual: a Rayleigh tail exp(-k^2 / 2) = 40 % of inliers
        # exceed k = 1.345 before the fit's redundancy shrinks them
        assert 0.2 < np.mean(r.robust_weights < 1.0) < np.exp(-1.345**2 / 2) + 0.02
    rms = lambda a: float(np.sqrt(np.mean(np.concatenate(a) ** 2)))
    assert rms(after) < 0.1 * rms(before), (np.degrees(rms(after)), np.degrees(rms(before)))
    assert rms(step_after) < 0.2 * rms(step_before), (rms(step_after), rms(step_before))


def test_pose_covariance_is_consistent_nees(self_calibration_runs):
    nees = []
    for s, r in self_calibration_runs:
        e = _pose_errors(r.T_enu_from_left, s.T_enu_from_left)
        nees.extend(float(ei @ np.linalg.solve(ci, ei)) for ei, ci in zip(e, r.covariance))
    nees = np.array(nees)
    coverage = float(np.mean(nees < 12.592))        # chi2(6) 95 % quantile
    print(f"\nNEES of {nees.size} adjusted poses: mean {nees.mean():.2f} (6 expected), 95 % coverage {coverage:.3f}")
    assert 3.0 < nees.mean() < 12.0
    assert coverage > 0.8


def test_huber_downweights_gross_outliers_without_bias_or_mount():
    s = make_bundle_scene(10, seed=8, bias_t_enu_m=np.zeros(3), bias_theta_enu_rad=np.zeros(3),
                          boresight_error_rad=np.zeros(3), lever_arm_error_m=np.zeros(3))
    rng = np.random.default_rng(8)
    bad = rng.choice(len(s.uv_px), len(s.uv_px) // 50, replace=False)
    uv = s.uv_px.copy()
    uv[bad] += rng.choice([-1.0, 1.0], (bad.size, 2)) * rng.uniform(15.0, 30.0, (bad.size, 2))
    nav = Navigation(s.G_enu_from_left, s.G_covariance)          # no nominal mount needed
    rig = StereoRig(s.K_left, s.K_right, s.T_left_from_right)
    obs = Observations(s.exposure, s.camera, s.landmark, uv, s.sigma_px)
    robust = adjust_drive(nav, rig, obs)
    plain = adjust_drive(nav, rig, obs, options=BundleOptions(huber_k=None))
    assert robust.bias is None and robust.mount is None and robust.determined == () == robust.undetermined
    assert np.all(robust.robust_weights[bad] < 0.15)
    assert np.median(robust.robust_weights) == 1.0
    err = lambda r: float(np.sqrt(np.mean(_rotation_errors(r.T_enu_from_left, s.T_enu_from_left) ** 2)))
    assert err(robust) < err(plain)
    assert robust.residuals_before_px.shape == robust.residuals_after_px.shape == (len(uv), 2)


# ---------- 4. control points -------------------------------------------------------------------

def _control_points(s, k=4, max_distance_m=12.0, sigma_m=0.01, seed=0):
    """k well-observed landmarks within max_distance_m of the drive, spread along it, with noise."""
    n_obs = np.bincount(s.landmark)
    dist = np.linalg.norm(s.landmarks_enu[:, None] - s.T_enu_from_left[None, :, :3, 3], axis=2)
    nearest = dist.argmin(axis=1)
    idx = []
    for target in np.linspace(0, len(s.T_enu_from_left) - 1, k):
        score = n_obs - 100.0 * (dist.min(axis=1) > max_distance_m) - 2.0 * np.abs(nearest - target)
        score[idx] = -np.inf
        idx.append(int(np.argmax(score)))
    idx = np.array(idx)
    rng = np.random.default_rng(seed)
    return ControlPoints(idx, s.landmarks_enu[idx] + rng.normal(0, sigma_m, (k, 3)),
                         np.repeat(np.eye(3)[None] * sigma_m**2, k, axis=0))


def test_control_points_bring_the_absolute_error_to_their_level():
    s = make_bundle_scene(20, seed=5)              # GNSS offset 0.3 m, attitude bias 0.2 deg
    nav, rig, obs = _inputs(s)
    priors = dict(bias=BiasPrior([0.3] * 3, np.radians([0.2] * 3)),
                  mount=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad))
    control = _control_points(s)
    others = np.setdiff1d(np.arange(len(s.landmarks_enu)), control.index)[::5]
    check = CheckPoints(others, s.landmarks_enu[others])
    free = adjust_drive(nav, rig, obs, check=check, **priors)
    tied = adjust_drive(nav, rig, obs, control=control, check=check, **priors)
    rms_pos = lambda r: float(np.sqrt(np.mean(np.sum((r.T_enu_from_left[:, :3, 3]
                                                      - s.T_enu_from_left[:, :3, 3]) ** 2, axis=1))))
    assert rms_pos(free) > 0.15                     # the GNSS offset stays: nothing sees it
    assert rms_pos(tied) < 0.03 and rms_pos(tied) < rms_pos(free) / 5
    assert {"bias.t_e", "bias.t_n", "bias.t_u"} <= set(free.undetermined)
    assert {"bias.t_e", "bias.t_n"} <= set(tied.determined)
    assert tied.check_residuals_m.shape == (others.size, 3)
    med = lambda r: float(np.median(np.linalg.norm(r.check_residuals_m, axis=1)))
    assert med(tied) < med(free)
    np.testing.assert_allclose(tied.check_residuals_m, tied.landmarks_enu[others] - s.landmarks_enu[others])


# ---------- 5. a straight drive -----------------------------------------------------------------

def test_straight_drive_flags_what_it_cannot_see():
    s = make_bundle_scene(20, seed=6, turn_deg=0.0)
    nav, rig, obs = _inputs(s)
    r = adjust_drive(nav, rig, obs, mount=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad))
    # every lever-arm error shifts all cameras alike; a roll about the line of travel is unseen
    assert {"mount.lever_arm_x", "mount.lever_arm_y", "mount.lever_arm_z", "mount.boresight_x"} <= set(r.undetermined)
    assert {"mount.boresight_y", "mount.boresight_z"} <= set(r.determined)
    assert not r.mount.determined[:3].any() and r.mount.determined[4:].all()
    prior = s.sigma_lever_arm_m
    assert np.all(np.sqrt(np.diag(r.mount.covariance)[:3]) > 0.9 * prior)   # the prior, not the data


# ---------- 6. bad input ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    return make_bundle_scene(4, seed=7, landmarks_per_exposure=8)


def _with(s, **changes):
    d = dict(G=s.G_enu_from_left, C=s.G_covariance, K1=s.K_left, K2=s.K_right, T=s.T_left_from_right,
             e=s.exposure, c=s.camera, l=s.landmark, uv=s.uv_px, sig=s.sigma_px)
    d.update(changes)
    return d


def _run(d, **kw):
    return adjust_drive(Navigation(d["G"], d["C"], kw.pop("T_imu", None)), StereoRig(d["K1"], d["K2"], d["T"]),
                        Observations(d["e"], d["c"], d["l"], d["uv"], d["sig"]), **kw)


def _bad(s, field_name, code, **changes):
    with pytest.raises(InvalidInput) as info:
        _run(_with(s, **changes))
    assert info.value.field == field_name and info.value.code == code, str(info.value)
    return str(info.value)


def test_refuses_malformed_arrays(small):
    s = small
    nan_uv = s.uv_px.copy()
    nan_uv[3, 1] = np.nan
    assert "(3, 1)" in _bad(s, "uv_px", "not_finite", uv=nan_uv)
    _bad(s, "G_enu_from_left", "bad_shape", G=s.G_enu_from_left[:, :3])
    skewed = s.G_enu_from_left.copy()
    skewed[2, :3, :3] *= 1.01
    assert "[2]" in _bad(s, "G_enu_from_left", "bad_value", G=skewed)
    mirrored = s.T_left_from_right.copy()
    mirrored[:3, 0] *= -1
    _bad(s, "T_left_from_right", "bad_value", T=mirrored)
    indefinite = s.G_covariance.copy()
    indefinite[1, 0, 0] = -1e-4
    assert "[1]" in _bad(s, "G_covariance", "bad_value", C=indefinite)
    _bad(s, "G_covariance", "bad_shape", C=s.G_covariance[:-1])
    _bad(s, "K_left", "bad_value", K1=np.diag([800.0, 800.0, 2.0]))
    _bad(s, "sigma_px", "bad_value", sig=np.zeros_like(s.sigma_px))
    cams = s.camera.copy()
    cams[0] = 2
    _bad(s, "camera", "bad_value", c=cams)
    exps = s.exposure.copy()
    exps[0] = 4
    assert "out of range" in _bad(s, "exposure", "bad_value", e=exps)
    _bad(s, "landmark", "bad_shape", l=s.landmark[:-1])


def test_refuses_inconsistent_observations(small):
    s = small
    lone = s.landmark.copy()
    first = np.flatnonzero(lone == lone.max())
    lone[first[1:]] = 0                              # the last landmark keeps one observation
    e, c, l = s.exposure, s.camera, lone
    keep = np.unique(np.stack([e, c, l], 1), axis=0, return_index=True)[1]
    msg = _bad(s, "landmark", "bad_value", e=e[keep], c=c[keep], l=l[keep], uv=s.uv_px[keep], sig=s.sigma_px[keep])
    assert "1 observation" in msg
    dup = np.r_[np.arange(len(s.landmark)), 0]
    _bad(s, "landmark", "bad_value", e=s.exposure[dup], c=s.camera[dup], l=s.landmark[dup], uv=s.uv_px[dup],
         sig=s.sigma_px[dup])
    with pytest.raises(InvalidInput) as info:
        _run(_with(s), mount=MountPrior([0.01] * 3, [0.01] * 3))
    assert info.value.field == "T_imu_from_left"
    with pytest.raises(InvalidInput):
        MountPrior([0.01, 0.0, 0.01], [0.01] * 3)
    with pytest.raises(InvalidInput) as info:
        _run(_with(s), control=ControlPoints([999], [[0.0, 0.0, 0.0]], [np.eye(3)]))
    assert info.value.field == "control.index"
    with pytest.raises(InvalidInput):
        ControlPoints([0], [[0.0, 0.0, 0.0]], [-np.eye(3)])


def test_refuses_degenerate_geometry(small):
    s = small
    # landmark 0 seen only by the left and right camera of exposure 0 along parallel rays
    d_left = np.linalg.solve(s.K_left, [600.0, 400.0, 1.0])
    d_right = s.T_left_from_right[:3, :3].T @ d_left
    p = s.K_right @ d_right
    keep = s.landmark != 0
    e, c, l = np.r_[0, 0, s.exposure[keep]], np.r_[0, 1, s.camera[keep]], np.r_[0, 0, s.landmark[keep]]
    uv = np.r_[[[600.0, 400.0], p[:2] / p[2]], s.uv_px[keep]]
    with pytest.raises(DegenerateGeometry) as info:
        _run(_with(s, e=e, c=c, l=l, uv=uv, sig=np.full(len(e), 0.5)))
    assert info.value.code == "parallel_rays" and "landmark 0" in str(info.value)
    behind = s.landmarks_enu.copy()
    i = s.exposure[s.landmark == 0][0]
    behind[0] = s.G_enu_from_left[i, :3, 3] - 10.0 * s.G_enu_from_left[i, :3, 2]
    with pytest.raises(DegenerateGeometry) as info:
        _run(_with(s), landmarks_enu=behind)
    assert info.value.code == "behind_camera"


# ---------- 7. the stopping rule ----------------------------------------------------------------

def test_default_stopping_rule_stays_within_a_small_fraction_of_sigma():
    """The default relative cost tolerance leaves every pose, landmark, bias and mount component within
    a small fraction of its own sigma of a solve run to 1e-12 (the Huber tail converges linearly)."""
    s = make_bundle_scene(40, seed=40)
    nav, rig, obs = _inputs(s)
    priors = {"bias": BiasPrior([0.3] * 3, np.radians([0.2] * 3)),
              "mount": MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad)}
    r = adjust_drive(nav, rig, obs, **priors)
    tight = adjust_drive(nav, rig, obs, **priors, options=BundleOptions(relative_error_tol=1e-12))
    assert r.iterations < tight.iterations
    sig = lambda c: np.sqrt(np.einsum("...ii->...i", c))
    e = _pose_errors(r.T_enu_from_left, tight.T_enu_from_left)
    assert np.abs(e / sig(tight.covariance)).max() < 5e-3
    assert np.abs((r.landmarks_enu - tight.landmarks_enu) / sig(tight.landmark_covariance)).max() < 5e-2
    vec = lambda x: np.r_[x.t_enu_m, x.theta_enu_rad] if hasattr(x, "t_enu_m") else np.r_[x.delta_lever_arm_m,
                                                                                         x.delta_boresight_rad]
    for a, b in ((r.bias, tight.bias), (r.mount, tight.mount)):
        va, vb = vec(a), vec(b)
        assert np.abs((va - vb) / sig(b.covariance)).max() < 5e-3
        np.testing.assert_allclose(sig(a.covariance), sig(b.covariance), rtol=1e-3)
    np.testing.assert_allclose(sig(r.covariance), sig(tight.covariance), rtol=1e-3)
    np.testing.assert_allclose(sig(r.landmark_covariance), sig(tight.landmark_covariance), rtol=1e-2)
    assert r.determined == tight.determined
