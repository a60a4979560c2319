"""Forward intersection: exact data, gtsam as a peer, Monte Carlo against the predicted covariance.

Every scene is synthetic with a known truth, in an ENU frame far from its origin
(so digits are at stake). Noise is named and seeded; statistical checks are
two-sided, with bounds (10 %) several Monte Carlo standard errors wide.
"""

import itertools

import cv2
import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.intersection import intersect, project

ORIGIN = np.array([1234.5, -5678.9, 251.3])  # ENU metres
TRIALS = 3000


# ---------- scenes and independent helpers ----------------------------------------------------

def K_of(f, cx=640.0, cy=360.0, fy=None, skew=0.0):
    return np.array([[f, skew, cx], [0.0, f if fy is None else fy, cy], [0.0, 0.0, 1.0]])


def look_at(c, target, roll_deg=0.0):
    """T_world_from_cam at c with the optical axis (z) towards target, x right, y down (ENU up = z)."""
    z = np.asarray(target, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z]) @ Rotation.from_rotvec([0, 0, np.radians(roll_deg)]).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    return T


def pinhole(K, T, X):
    """uv = K R'(X - c) dehomogenised, written out here without any checks (n, 2)."""
    p = np.array([K[i] @ T[i, :3, :3].T @ (X - T[i, :3, 3]) for i in range(len(T))])
    return p[:, :2] / p[:, 2:]


def perturb(T, dp):
    """Apply the mri3d pose perturbation: c' = c + dc, R' = Exp(dtheta) @ R, camera by camera."""
    out = T.copy()
    for i, d in enumerate(np.reshape(dp, (-1, 6))):
        out[i, :3, 3] += d[:3]
        out[i, :3, :3] = Rotation.from_rotvec(d[3:]).as_matrix() @ T[i, :3, :3]
    return out


def skew(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def stereo(b=0.5, Z=10.0):
    """A normal-case stereo pair looking north, baseline b along east, point on the centre line."""
    c = [ORIGIN + [-b / 2, 0, 0], ORIGIN + [b / 2, 0, 0]]
    T = np.stack([look_at(ci, ci + [0, Z, 0]) for ci in c])
    return np.stack([K_of(1000.0)] * 2), T, ORIGIN + [0, Z, 0]


def converging(n):
    """n cameras on a 60 deg arc 8 m from the point, each with its own K (some skewed), aim and roll."""
    X = ORIGIN + [2.0, 8.0, 1.5]
    rng = np.random.default_rng(n)
    Ks, Ts = [], []
    for k, a in enumerate(np.radians(np.linspace(-30, 30, n))):
        c = X + 8.0 * np.array([np.sin(a), -np.cos(a), 0.0]) + [0, 0, rng.uniform(-1, 1)]
        Ts.append(look_at(c, X + rng.uniform(-0.5, 0.5, 3), roll_deg=rng.uniform(-5, 5)))
        Ks.append(K_of(rng.uniform(700, 1300), rng.uniform(600, 680), rng.uniform(330, 390),
                       fy=None if k % 2 else rng.uniform(700, 1300), skew=0.0 if k % 2 else rng.uniform(-2, 2)))
    return np.stack(Ks), np.stack(Ts), X


def multi_epoch():
    """Six exposures of a roadside point from a 40 m drive east: wide (about 100 deg) geometry."""
    X = ORIGIN + [3.0, 15.0, 1.0]
    rng = np.random.default_rng(7)
    c = [ORIGIN + [e, 0.0, 2.0] for e in np.linspace(-20, 20, 6)]
    Ts = np.stack([look_at(ci, X + rng.uniform(-2, 2, 3), roll_deg=rng.uniform(-3, 3)) for ci in c])
    Ks = np.stack([K_of(f, 640 + rng.uniform(-20, 20), 360 + rng.uniform(-20, 20), skew=rng.uniform(-1, 1))
                   for f in rng.uniform(800, 1200, 6)])
    return Ks, Ts, X


SCENES = {"two": lambda: converging(2), "three": lambda: converging(3), "five": lambda: converging(5),
          "stereo": stereo, "multi_epoch": multi_epoch}
SIGMA_MULTI = np.array([0.3, 0.5, 0.8, 0.4, 1.0, 0.6])  # per-ray image noise of multi_epoch, pixels


def numeric_A(K, T, X, h=1e-3):
    """d uv / d X (2n, 3) by central differences of project: independent of the analytic Jacobian."""
    cols = [(project(K, T, X + h * e) - project(K, T, X - h * e)).ravel() / (2 * h) for e in np.eye(3)]
    return np.column_stack(cols)


def monte_carlo(K, T, X, sigma, rng, trials=TRIALS, pose_cov=None, true_poses=None, stated_sigma=None):
    """Solve noisy copies (noise sigma px, stated as stated_sigma, default sigma); (errors (trials, 3), results)."""
    sigma = np.broadcast_to(sigma, (len(T),))
    stated = sigma if stated_sigma is None else stated_sigma
    errors, results = [], []
    for _ in range(trials):
        T_true = T if true_poses is None else true_poses(rng)
        uv = pinhole(K, T_true, X) + rng.normal(size=(len(T), 2)) * sigma[:, None]
        r = intersect(K, T, uv, sigma_px=stated, pose_covariance=pose_cov)
        errors.append(r.X - X)
        results.append(r)
    return np.array(errors), results


def nees(errors, covs):
    return np.array([e @ np.linalg.solve(C, e) for e, C in zip(errors, covs)])


def within(value, expected, rel=0.10):
    return (1 - rel) * expected < value < (1 + rel) * expected


# ---------- 1. exact data ---------------------------------------------------------------------

@pytest.mark.parametrize("name", SCENES)
def test_exact_projections_give_the_truth(name):
    K, T, X = SCENES[name]()
    uv = pinhole(K, T, X)
    assert np.all((uv > 0) & (uv < [1280, 720])), "the scene must put the point inside every image"
    r = intersect(K, T, uv)
    np.testing.assert_allclose(r.X, X, rtol=0, atol=1e-9)
    assert np.abs(r.residuals_px).max() < 1e-9
    np.testing.assert_allclose(r.ranges_m, np.linalg.norm(X - T[:, :3, 3], axis=1), rtol=1e-12)
    assert r.iterations >= 1 and r.sigma0 < 1e-8


def test_ecef_sized_coordinates_lose_no_digits():
    """The same scene 6400 km from the origin gives the same point (the solver works about the mean centre)."""
    K, T, X = multi_epoch()
    uv = pinhole(K, T, X) + np.random.default_rng(15).normal(0, 0.5, (6, 2))
    far = T.copy()
    far[:, :3, 3] += [6.4e6, 1e5, -2e5]
    moved = intersect(K, far, uv).X - [6.4e6, 1e5, -2e5]
    np.testing.assert_allclose(moved, intersect(K, T, uv).X, rtol=0, atol=1e-8)


def test_project_matches_opencv_and_gtsam():
    K, T, X = converging(5)
    uv = project(K, T, X)
    for i in range(5):
        camera = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T[i]), gtsam_cal(K[i]))
        np.testing.assert_allclose(uv[i], camera.project(X), atol=1e-9)
        if K[i, 0, 1] == 0:  # OpenCV's camera matrix has no skew
            R_cam_from_world = T[i, :3, :3].T
            rvec = cv2.Rodrigues(R_cam_from_world)[0]
            tvec = -R_cam_from_world @ T[i, :3, 3]
            cv_uv = cv2.projectPoints(X[None], rvec, tvec, K[i], None)[0].ravel()
            np.testing.assert_allclose(uv[i], cv_uv, atol=1e-6)


def test_stereo_normal_case_closed_form():
    """Two rays, normal case, point centred: XDOP = ZDOP = Z / (f sqrt 2), depth DOP = sqrt 2 Z^2 / (f b)."""
    K, T, X = stereo(b=0.5, Z=10.0)
    r = intersect(K, T, pinhole(K, T, X))
    assert r.dop["XDOP"] == pytest.approx(10.0 / (1000 * np.sqrt(2)), rel=1e-9)
    assert r.dop["ZDOP"] == pytest.approx(10.0 / (1000 * np.sqrt(2)), rel=1e-9)
    assert r.dop["YDOP"] == pytest.approx(np.sqrt(2) * 100.0 / (1000 * 0.5), rel=1e-9)  # north = depth
    assert r.intersection_angle_deg == pytest.approx(2 * np.degrees(np.arctan(0.25 / 10.0)), rel=1e-9)
    np.testing.assert_allclose(r.cov_image, 0.5**2 * np.diag([r.dop["XDOP"], r.dop["YDOP"], r.dop["ZDOP"]]) ** 2,
                               rtol=1e-9, atol=1e-18)


# ---------- 2. gtsam as a peer ----------------------------------------------------------------

def gtsam_cal(K):
    return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])


def test_matches_gtsam_triangulation_with_one_calibration():
    _, T, X = converging(5)
    K = np.stack([K_of(950.0, 630.0, 350.0, skew=0.7)] * 5)
    uv = pinhole(K, T, X) + np.random.default_rng(11).normal(0, 0.8, (5, 2))
    ours = intersect(K, T, uv, sigma_px=0.8)
    theirs = gtsam.triangulatePoint3([gtsam.Pose3(t) for t in T], gtsam_cal(K[0]), list(uv),
                                     rank_tol=1e-9, optimize=True)
    np.testing.assert_allclose(ours.X, theirs, rtol=0, atol=1e-6)


def gtsam_cameras(K, T):
    return gtsam.CameraSetCal3_S2([gtsam.PinholeCameraCal3_S2(gtsam.Pose3(t), gtsam_cal(k)) for k, t in zip(K, T)])


@pytest.mark.parametrize("name, atol_m", [("two", 1e-6), ("five", 1e-6), ("multi_epoch", 3e-6)])
def test_matches_gtsam_triangulation_with_a_camera_set(name, atol_m):
    """triangulatePoint3 stops on LM's default tolerances: on multi_epoch it halts 1.9e-6 m short,
    with a non-zero gradient there (one Gauss-Newton step from its answer lands on ours)."""
    K, T, X = SCENES[name]()
    uv = pinhole(K, T, X) + np.random.default_rng(12).normal(0, 0.5, (len(T), 2))
    theirs = gtsam.triangulatePoint3(gtsam_cameras(K, T), list(uv), 1e-9, True)
    np.testing.assert_allclose(intersect(K, T, uv).X, theirs, rtol=0, atol=atol_m)


def gtsam_lm_point(K, T, uv, sigma_px: float) -> np.ndarray:
    """gtsam LM on TriangulationFactors (cameras constant) from gtsam's own linear start, tight tolerances."""
    cameras, point = gtsam_cameras(K, T), gtsam.symbol("p", 0)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for camera, z in zip(cameras, uv):
        graph.add(gtsam.TriangulationFactorCal3_S2(camera, z, gtsam.noiseModel.Isotropic.Sigma(2, sigma_px), point))
    values.insert(point, gtsam.triangulatePoint3(cameras, list(uv), 1e-9, False))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize().atPoint3(point)


@pytest.mark.parametrize("name", SCENES)
def test_matches_gtsam_levenberg_marquardt_run_to_convergence(name):
    """gtsam LM on TriangulationFactors (cameras constant) from gtsam's own linear start, tight tolerances."""
    K, T, X = SCENES[name]()
    uv = pinhole(K, T, X) + np.random.default_rng(14).normal(0, 0.5, (len(T), 2))
    np.testing.assert_allclose(intersect(K, T, uv).X, gtsam_lm_point(K, T, uv, 0.5), rtol=0, atol=1e-8)


# One point of the Karlsruhe drive (pair 5 of fixtures/karlsruhe, left pixel (699.53, 65.79), its automatic match):
# 98 m away, rays 0.33 deg apart, 0.0056 px of y-parallax. Gauss-Newton on it cycled at 8.7e-12 m, above the old
# floor 256 eps * range = 5.6e-12 m, and was refused as not converged. Exact float64 values (hex).
KARLSRUHE_K = [
    "0x1.429ebb98c7e28p+9", "0x0.0p+0", "0x1.3dfab6ae7d567p+9",
    "0x0.0p+0", "0x1.429ebb98c7e28p+9", "0x1.844219652bd3cp+7",
    "0x0.0p+0", "0x0.0p+0", "0x1.0000000000000p+0",
    "0x1.429ebb98c7e28p+9", "0x0.0p+0", "0x1.3dfab6ae7d567p+9",
    "0x0.0p+0", "0x1.429ebb98c7e28p+9", "0x1.844219652bd3cp+7",
    "0x0.0p+0", "0x0.0p+0", "0x1.0000000000000p+0",
]
KARLSRUHE_T = [
    "-0x1.3719ad5fe4db6p-4", "-0x1.3f478dd135f79p-4", "0x1.fcf56d3aa363ap-1", "0x1.51ccec6106634p+2",
    "-0x1.fe85649e5f083p-1", "0x1.851fb5524272fp-8", "-0x1.3625f24c8dc30p-4", "-0x1.9f934b7d40f6ap-2",
    "-0x1.a9def9d5ff82fp-31", "-0x1.fe6edffddcfcfp-1", "-0x1.403455a55f787p-4", "0x1.2538402947052p-4",
    "0x0.0p+0", "0x0.0p+0", "0x0.0p+0", "0x1.0000000000000p+0",
    "-0x1.3719ad5fe4db6p-4", "-0x1.3f478dd135f79p-4", "0x1.fcf56d3aa363ap-1", "0x1.4f06b22cfcb0cp+2",
    "-0x1.fe85649e5f083p-1", "0x1.851fb5524272fp-8", "-0x1.3625f24c8dc30p-4", "-0x1.f3295d60aaf56p-1",
    "-0x1.a9def9d5ff82fp-31", "-0x1.fe6edffddcfcfp-1", "-0x1.403455a55f787p-4", "0x1.2538400ae5128p-4",
    "0x0.0p+0", "0x0.0p+0", "0x0.0p+0", "0x1.0000000000000p+0",
]
KARLSRUHE_UV = ["0x1.5dc38d868bab6p+9", "0x1.072a53e5f39bfp+6", "0x1.5bd8a7b0c0111p+9", "0x1.071edf0cd7628p+6"]


def test_a_long_narrow_real_intersection_converges_to_gtsams_answer():
    """The floor of the step test scales with 1 / sin(ray angle): the case above converges, to gtsam LM's point."""
    K = np.array([float.fromhex(v) for v in KARLSRUHE_K]).reshape(2, 3, 3)
    T = np.array([float.fromhex(v) for v in KARLSRUHE_T]).reshape(2, 4, 4)
    uv = np.array([float.fromhex(v) for v in KARLSRUHE_UV]).reshape(2, 2)
    result = intersect(K, T, uv, sigma_px=float.fromhex("0x1.ab6d07c8a0d89p-2"), min_angle_deg=0.25)
    assert result.intersection_angle_deg == pytest.approx(0.331, abs=1e-3)
    assert result.ranges_m.max() == pytest.approx(98.4, abs=0.1)
    np.testing.assert_allclose(result.X, gtsam_lm_point(K, T, uv, 0.42), rtol=0, atol=1e-6)


@pytest.mark.parametrize("name", ["stereo", "multi_epoch"])
def test_cov_image_matches_gtsam_marginals(name):
    K, T, X = SCENES[name]()
    sigma = SIGMA_MULTI if name == "multi_epoch" else np.full(2, 0.5)
    uv = pinhole(K, T, X) + np.random.default_rng(13).normal(size=(len(T), 2)) * sigma[:, None]
    r = intersect(K, T, uv, sigma_px=sigma)
    graph, values, point = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.symbol("p", 0)
    fixed = gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)  # poses held by strong priors
    for i in range(len(T)):
        pose = gtsam.symbol("x", i)
        graph.add(gtsam.PriorFactorPose3(pose, gtsam.Pose3(T[i]), fixed))
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv[i], gtsam.noiseModel.Isotropic.Sigma(2, sigma[i]),
                                                       pose, point, gtsam_cal(K[i])))
        values.insert(pose, gtsam.Pose3(T[i]))
    values.insert(point, r.X)
    theirs = gtsam.Marginals(graph, values).marginalCovariance(point)
    scale = np.sqrt(np.outer(np.diag(theirs), np.diag(theirs)))
    assert np.abs(r.cov_image - theirs).max() / scale.max() < 1e-6
    assert np.all(np.abs(r.cov_image - theirs) / scale < 1e-6)


# ---------- 3-5. Monte Carlo: image noise ----------------------------------------------------

@pytest.fixture(scope="module")
def image_mc():
    """Image noise only: stereo pair (0.5 px on every ray) and multi-epoch (per-ray sigmas)."""
    out = {}
    for name, sigma in [("stereo", np.full(2, 0.5)), ("multi_epoch", SIGMA_MULTI)]:
        K, T, X = SCENES[name]()
        errors, results = monte_carlo(K, T, X, sigma, np.random.default_rng(21))
        truth = intersect(K, T, pinhole(K, T, X), sigma_px=sigma)
        A = numeric_A(K, T, X)
        F = A.T @ (np.repeat(sigma**-2, 2)[:, None] * A)  # Fisher information at the truth
        out[name] = {"errors": errors, "results": results, "cov": truth.cov_image, "crb": np.trace(np.linalg.inv(F))}
    return out


@pytest.mark.parametrize("name", ["stereo", "multi_epoch"])
def test_image_noise_rms_and_nees_match_cov_image(image_mc, name):
    mc = image_mc[name]
    ratio = np.sqrt((mc["errors"] ** 2).mean(axis=0)) / np.sqrt(np.diag(mc["cov"]))
    mean_nees = nees(mc["errors"], [r.cov_image for r in mc["results"]]).mean()
    print(f"{name}: RMS/predicted (E, N, U) = {np.round(ratio, 3)}, mean NEES = {mean_nees:.3f}")
    assert np.all((0.9 < ratio) & (ratio < 1.1))
    assert within(mean_nees, 3.0)


@pytest.mark.parametrize("name", ["stereo", "multi_epoch"])
def test_estimator_reaches_the_cramer_rao_bound(image_mc, name):
    mc = image_mc[name]
    efficiency = (mc["errors"] ** 2).sum(axis=1).mean() / mc["crb"]
    print(f"{name}: MSE / trace(F^-1) = {efficiency:.3f}")
    assert within(efficiency, 1.0)


def test_sigma0_estimates_the_injected_noise(image_mc):
    """With the right sigma_px, E[sigma0^2] = 1; with unit weights, E[sigma0^2] = sigma^2 in px^2."""
    mean_right = np.mean([r.sigma0**2 for r in image_mc["multi_epoch"]["results"]])
    K, T, X = converging(5)
    _, unit = monte_carlo(K, T, X, 0.7, np.random.default_rng(31), trials=2000, stated_sigma=1.0)
    mean_unit = np.mean([r.sigma0**2 for r in unit])
    print(f"mean sigma0^2: {mean_right:.3f} (expect 1), unit weights {mean_unit:.4f} (expect 0.49)")
    assert within(mean_right, 1.0)
    assert within(mean_unit, 0.7**2)


def test_sigma_px_scales_sigma0_and_cov_but_not_X_or_dop():
    K, T, X = converging(3)
    uv = pinhole(K, T, X) + np.random.default_rng(32).normal(0, 0.5, (3, 2))
    a, b = intersect(K, T, uv, sigma_px=0.5), intersect(K, T, uv, sigma_px=1.0)
    np.testing.assert_allclose(a.X, b.X, atol=1e-12)
    assert a.sigma0 == pytest.approx(2 * b.sigma0, rel=1e-12)
    np.testing.assert_allclose(b.cov_image, 4 * a.cov_image, rtol=1e-10)
    assert a.dop == pytest.approx(b.dop, rel=1e-12)


def test_dop_equals_numerical_design_matrix():
    K, T, X = multi_epoch()
    uv = pinhole(K, T, X) + np.random.default_rng(33).normal(0, 0.5, (6, 2))
    r = intersect(K, T, uv, sigma_px=SIGMA_MULTI)
    A = numeric_A(K, T, r.X)
    Q = np.linalg.inv(A.T @ A)
    expected = dict(zip(["XDOP", "YDOP", "ZDOP"], np.sqrt(np.diag(Q))), PDOP=np.sqrt(np.trace(Q)))
    assert r.dop == pytest.approx(expected, rel=1e-6)


def test_dop_grows_as_the_baseline_shrinks():
    """Depth (north) DOP of the normal case is sqrt 2 Z^2 / (f b): halving b doubles it."""
    dops = []
    for b in [2.0, 1.0, 0.5, 0.25]:
        K, T, X = stereo(b=b)
        dops.append(intersect(K, T, pinhole(K, T, X)).dop)
        assert dops[-1]["YDOP"] * b == pytest.approx(np.sqrt(2) * 100.0 / 1000.0, rel=1e-9)
    pdop = [d["PDOP"] for d in dops]
    assert all(later > 1.9 * earlier for earlier, later in itertools.pairwise(pdop))


# ---------- 3. Monte Carlo: pose noise -------------------------------------------------------

def correlated_cov(sigmas, rho, rng):
    """A 6x6 covariance with the given sigmas and random correlations of size up to rho."""
    M = rng.uniform(-1, 1, (6, 6))
    C = np.eye(6) + rho * (M + M.T) / 2 * (1 - np.eye(6))
    assert np.linalg.eigvalsh(C).min() > 0
    return np.diag(sigmas) @ C @ np.diag(sigmas)


def test_independent_pose_noise_nees_and_depth_dominated_by_pose():
    """Each camera with its own (6, 6) pose covariance; relative attitude errors dominate depth."""
    K, T, X = stereo()
    rng = np.random.default_rng(41)
    S = np.zeros((12, 12))
    S[:6, :6] = correlated_cov([0.02, 0.03, 0.04] + list(np.radians([0.05, 0.08, 0.10])), 0.4, rng)
    S[6:, 6:] = correlated_cov([0.03, 0.02, 0.03] + list(np.radians([0.08, 0.05, 0.10])), 0.4, rng)
    L = np.linalg.cholesky(S)
    errors, results = monte_carlo(K, T, X, 0.5, rng, pose_cov=S, true_poses=lambda g: perturb(T, L @ g.normal(size=12)))
    total = nees(errors, [r.cov_total for r in results]).mean()
    image_only = nees(errors, [r.cov_image for r in results]).mean()
    truth = intersect(K, T, pinhole(K, T, X), sigma_px=0.5, pose_covariance=S)
    ratio = np.sqrt((errors**2).mean(axis=0) / np.diag(truth.cov_total))
    print(f"independent poses: mean NEES vs cov_total = {total:.3f}, vs cov_image = {image_only:.1f}, "
          f"RMS/predicted (E, N, U) = {np.round(ratio, 3)}")
    assert within(total, 3.0)
    assert image_only > 30  # the image part alone is far too optimistic here
    assert np.all((0.9 < ratio) & (ratio < 1.1))
    C_pose, C_image = truth.cov_pose, truth.cov_image
    assert C_pose[1, 1] > 3 * C_image[1, 1]  # depth: relative rotation of the two cameras
    assert C_pose[0, 0] > 10 * C_image[0, 0] and C_pose[2, 2] > 10 * C_image[2, 2]


def rig(T):
    """Rig origin (the cameras' mean centre) and G (6n, 6): camera perturbations from one rig perturbation."""
    c_rig = T[:, :3, 3].mean(axis=0)
    G = np.vstack([np.block([[np.eye(3), -skew(t[:3, 3] - c_rig)], [np.zeros((3, 3)), np.eye(3)]]) for t in T])
    return c_rig, G


def move_rig(T, c_rig, d):
    """The exact rigid motion x -> c_rig + dc + Exp(dtheta) (x - c_rig) applied to every camera."""
    R = Rotation.from_rotvec(d[3:]).as_matrix()
    out = T.copy()
    out[:, :3, :3] = R @ T[:, :3, :3]
    out[:, :3, 3] = c_rig + d[:3] + (T[:, :3, 3] - c_rig) @ R.T
    return out


def test_rig_pose_noise_fully_correlated():
    """One rig error moves both cameras: the point moves rigidly, depth keeps its image precision."""
    K, T, X = stereo()
    c_rig, G = rig(T)
    S_rig = np.diag([0.05, 0.05, 0.08, *np.radians([0.05, 0.05, 0.2])]) ** 2
    S = G @ S_rig @ G.T  # (12, 12), rank 6
    L = np.diag(np.sqrt(np.diag(S_rig)))
    rng = np.random.default_rng(42)
    errors, results = monte_carlo(K, T, X, 0.5, rng, pose_cov=S,
                                  true_poses=lambda g: move_rig(T, c_rig, L @ g.normal(size=6)))
    total = nees(errors, [r.cov_total for r in results]).mean()
    truth = intersect(K, T, pinhole(K, T, X), sigma_px=0.5, pose_covariance=S)
    ratio = np.sqrt((errors**2).mean(axis=0) / np.diag(truth.cov_total))
    print(f"rig: mean NEES vs cov_total = {total:.3f}, RMS/predicted (E, N, U) = {np.round(ratio, 3)}")
    assert within(total, 3.0)
    assert np.all((0.9 < ratio) & (ratio < 1.1))
    for r in results[:3]:  # a rigid move of the rig moves X rigidly, whatever the residuals
        np.testing.assert_allclose(r.J_pose @ G, np.hstack([np.eye(3), -skew(r.X - c_rig)]), atol=1e-9)
    C_pose, C_image = truth.cov_pose, truth.cov_image
    assert C_pose[1, 1] < 0.2 * C_image[1, 1]  # depth: only the rig's north shift, 0.05 m vs 0.14 m
    assert C_pose[0, 0] > 100 * C_image[0, 0] and C_pose[2, 2] > 100 * C_image[2, 2]


# ---------- 6. J_pose against the whole solver -----------------------------------------------

@pytest.mark.parametrize("noise_px, tol", [(0.0, 1e-6), (0.5, 2e-3)])
def test_J_pose_matches_finite_differences_of_the_solver(noise_px, tol):
    """Exact data: the Gauss-Newton J_pose is the derivative. Noisy data: it drops terms in the residuals."""
    K, T, X = converging(3)
    uv = pinhole(K, T, X) + np.random.default_rng(51).normal(0, noise_px, (3, 2))
    J = intersect(K, T, uv).J_pose
    h = 1e-6
    J_fd = np.column_stack([(intersect(K, perturb(T, h * e), uv).X - intersect(K, perturb(T, -h * e), uv).X) / (2 * h)
                            for e in np.eye(18)])
    worst = np.abs(J_fd - J).max() / np.abs(J).max()
    print(f"noise {noise_px} px: max |J_fd - J_pose| / max |J_pose| = {worst:.2e}")
    assert worst < tol


# ---------- 7. refusals ----------------------------------------------------------------------

def test_parallel_rays_are_refused():
    c = [ORIGIN, ORIGIN + [0.1, 0, 0]]
    X = ORIGIN + [0.05, 1e6, 0]
    T = np.stack([look_at(ci, ci + [0, 1, 0]) for ci in c])
    K = np.stack([K_of(1000.0)] * 2)
    with pytest.raises(DegenerateGeometry) as info:
        intersect(K, T, pinhole(K, T, X))
    assert info.value.code == "parallel_rays" and "deg" in info.value.reason


def test_point_behind_a_camera_is_refused():
    """Camera 1 stands beyond the point and looks away from it; its image of the point is the mirror one."""
    X = ORIGIN + [0, 10, 0]
    T = np.stack([look_at(ORIGIN, X), look_at(ORIGIN + [3, 14, 0], ORIGIN + [6, 18, 0])])
    K = np.stack([K_of(1000.0)] * 2)
    with pytest.raises(DegenerateGeometry) as info:
        intersect(K, T, pinhole(K, T, X))
    assert info.value.code == "behind_camera" and "camera 1" in info.value.reason
    with pytest.raises(DegenerateGeometry, match="behind_camera"):
        project(K, T, X)


def test_one_ray_is_refused():
    K, T, X = stereo()
    with pytest.raises(DegenerateGeometry) as info:
        intersect(K[:1], T[:1], pinhole(K, T, X)[:1])
    assert info.value.code == "too_few_rays"


@pytest.mark.parametrize("field", ["uv_px", "T_world_from_cam", "K", "sigma_px", "pose_covariance"])
def test_nan_input_is_refused(field):
    K, T, X = stereo()
    args = {"K": K, "T_world_from_cam": T, "uv_px": pinhole(K, T, X), "sigma_px": np.full(2, 0.5),
            "pose_covariance": np.eye(12) * 1e-4}
    args[field] = args[field].copy()
    args[field].flat[1] = np.nan
    with pytest.raises(InvalidInput) as info:
        intersect(**args)
    assert info.value.code == "not_finite" and info.value.field == field and isinstance(info.value, ValueError)


def test_bad_shapes_and_values_are_refused():
    K, T, X = converging(3)
    uv = pinhole(K, T, X)
    for kwargs in [{"uv_px": uv[:2]}, {"sigma_px": [0.5, 0.5]}, {"pose_covariance": np.eye(12)}]:
        with pytest.raises(InvalidInput, match="bad_shape"):
            intersect(**{"K": K, "T_world_from_cam": T, "uv_px": uv, **kwargs})
    with pytest.raises(InvalidInput, match="bad_value"):
        intersect(K, T, uv, sigma_px=0.0)
    not_rigid = T.copy()
    not_rigid[:, :3, :3] *= 1.01
    with pytest.raises(InvalidInput, match="bad_value"):
        intersect(K, not_rigid, uv)


def test_not_converged_is_refused():
    K, T, X = converging(5)
    uv = pinhole(K, T, X) + np.random.default_rng(71).normal(0, 0.5, (5, 2))
    with pytest.raises(DegenerateGeometry) as info:
        intersect(K, T, uv, max_iter=1)
    assert info.value.code == "not_converged"


def test_inputs_are_not_mutated_and_outputs_are_read_only():
    K, T, X = multi_epoch()
    uv = pinhole(K, T, X)
    copies = [K.copy(), T.copy(), uv.copy()]
    r = intersect(K, T, uv, sigma_px=SIGMA_MULTI, pose_covariance=np.eye(36) * 1e-6)
    for before, after in zip(copies, [K, T, uv]):
        np.testing.assert_array_equal(before, after)
    with pytest.raises(ValueError):
        r.X[0] = 0.0
