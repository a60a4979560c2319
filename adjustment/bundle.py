"""Integrated sensor orientation of one drive: a gtsam bundle of the stereo exposures with their
GNSS/INS poses, tie points, optional control points, a drive-wide navigation bias and a
self-calibrated mount correction (issue 12).

Unknowns (gtsam keys): X_i = T_enu_from_left of exposure i (Pose3, ``x``), landmarks L_j (Point3,
ENU, ``l``), optionally the navigation bias b = (b_t, b_theta) (Vector6, ENU, ``b``) and the mount
correction d = (d_l, d_beta) (Vector6, IMU axes, ``d``). Factors, summed as 0.5 sum ||r||^2
after whitening::

    navigation   r_i = (t_hat - t_G, Log(R_hat R_G'))          see ``bundle_navigation``; cov G_i
    image        r_k = pi(K_c, X_e S_c, L_j) - uv_k             S_0 = I, S_1 = T_left_from_right
                                                                (one rigid rig); Huber on ||r||/sigma
    bias prior   b ~ N(0, diag(BiasPrior.sigma^2))
    mount prior  d ~ N(0, diag(MountPrior.sigma^2))            IMU axes, as Mounting has them
    control      L_j ~ N(xyz_j, cov_j)

Levenberg-Marquardt solves it about the mean navigation position (so large ENU coordinates
lose no digits): gtsam's policy, run from Python (``_levenberg_marquardt`` says why), stopping at
``BundleOptions.relative_error_tol``; ``gtsam.Marginals`` gives the covariances at the solution
(the robust factors enter with their final Huber weights), converted into mri3d's convention.

What the data determine: a bias or mount component is 'determined' when its sigma without its own
group's prior — the posterior information of (b, d) with the prior of that group (bias or mount)
taken out, the other group's prior kept — is below ``determined_ratio`` of its prior sigma. So the
mount is judged on the images, the navigation and the stated bias prior (the INS's own accuracy),
and the bias on the images, the navigation and the mount prior. Examples: without control points
the position bias is a datum shift no image can see; on a straight drive the lever arm shifts
every camera by the same vector, which only the GNSS position-bias prior pins (undetermined when
that prior is wider than the lever arm's); on level ground a boresight yaw and a heading bias turn
the cameras alike, so the boresight yaw is known only to about the heading-bias prior (the report
gives the correlation of the two).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from mri3d.adjustment import so3
from mri3d.adjustment.bundle_inputs import (
    BiasPrior,
    BundleOptions,
    CheckPoints,
    ControlPoints,
    MountPrior,
    Navigation,
    Observations,
    StereoRig,
    finite,
)
from mri3d.adjustment.bundle_navigation import covariance_enu_from_tangent, navigation_factors
from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput

__all__ = ["adjust_drive", "BundleAdjustment", "NavigationBias", "MountCorrection", "BIAS_COMPONENTS",
           "MOUNT_COMPONENTS", "Navigation", "StereoRig", "Observations", "ControlPoints", "CheckPoints",
           "BiasPrior", "MountPrior", "BundleOptions"]

BIAS_COMPONENTS = ("bias.t_e", "bias.t_n", "bias.t_u", "bias.theta_e", "bias.theta_n", "bias.theta_u")
MOUNT_COMPONENTS = ("mount.lever_arm_x", "mount.lever_arm_y", "mount.lever_arm_z",
                    "mount.boresight_x", "mount.boresight_y", "mount.boresight_z")
_WEAK = 1e-4  # share of the prior information kept when asking what the data alone determine


def _x(i):
    return gtsam.symbol("x", int(i))


def _l(j):
    return gtsam.symbol("l", int(j))


_B, _D = gtsam.symbol("b", 0), gtsam.symbol("d", 0)


@dataclass(frozen=True)
class NavigationBias:
    """The drive-wide GNSS/INS bias: position ``t_enu_m`` (3,) and attitude ``theta_enu_rad`` (3,)
    (a left rotation of the IMU attitude, ENU). ``covariance`` (6, 6) of (t, theta);
    ``sigma_geometry`` (6,) the sigmas without the bias prior (inf: none); ``determined`` (6,) bool."""

    t_enu_m: np.ndarray
    theta_enu_rad: np.ndarray
    covariance: np.ndarray
    sigma_geometry: np.ndarray
    determined: np.ndarray


@dataclass(frozen=True)
class MountCorrection:
    """The mount correction along IMU axes: true ``T_imu_from_left`` = (Exp(delta_boresight_rad)
    R_nominal, t_nominal + delta_lever_arm_m), the error model of ``mri3d.pose.georeference``.

    ``T_imu_from_left`` (4, 4) is the corrected mount; ``covariance`` (6, 6) of
    (delta_lever_arm_m, delta_boresight_rad); ``sigma_geometry`` (6,) the sigmas without the mount
    prior, ``determined`` (6,) as for the bias, in :data:`MOUNT_COMPONENTS` order;
    ``correlation_with_bias`` (6, 6) correlation of these components (rows) with the bias's
    (columns, :data:`BIAS_COMPONENTS` order), None when the bias is not estimated.
    """

    delta_lever_arm_m: np.ndarray
    delta_boresight_rad: np.ndarray
    T_imu_from_left: np.ndarray
    covariance: np.ndarray
    sigma_geometry: np.ndarray
    determined: np.ndarray
    correlation_with_bias: np.ndarray | None = None


@dataclass(frozen=True)
class BundleAdjustment:
    """The adjusted drive.

    T_enu_from_left, T_enu_from_right : (N, 4, 4) adjusted camera poses (ENU, metres).
    covariance : (N, 6, 6) of each left pose, (e, n, u, theta_e, theta_n, theta_u), position
        added and rotation on the left in ENU (the right camera is rigidly tied to it).
    landmarks_enu : (L, 3) metres; landmark_covariance (L, 3, 3) m^2 (None when not asked).
    bias, mount : the drive-wide estimates, None when not estimated.
    residuals_before_px, residuals_after_px : (M, 2) observed minus projected (u, v), pixels,
        at the start (navigation poses, triangulated landmarks) and at the solution.
    robust_weights : (M,) Huber weights at the solution (1 for inliers; all 1 without Huber).
    check_residuals_m : (C, 3) estimated minus known check points (ENU), metres.
    iterations : LM iterations; initial_error, final_error : gtsam's cost 0.5 sum ||r||^2
        (robust); sigma0 : sqrt(2 final_error / redundancy).
    determined, undetermined : names of the bias / mount components the data do and do not
        determine (see the module docstring); empty when neither is estimated.
    factor_counts : {'navigation', 'image', 'control', 'prior'} numbers of factors.
    """

    T_enu_from_left: np.ndarray
    T_enu_from_right: np.ndarray
    covariance: np.ndarray
    landmarks_enu: np.ndarray
    landmark_covariance: np.ndarray | None
    bias: NavigationBias | None
    mount: MountCorrection | None
    residuals_before_px: np.ndarray
    residuals_after_px: np.ndarray
    robust_weights: np.ndarray
    check_residuals_m: np.ndarray
    iterations: int
    initial_error: float
    final_error: float
    sigma0: float
    determined: tuple
    undetermined: tuple
    factor_counts: dict

    def __post_init__(self):
        for value in vars(self).values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)


def adjust_drive(navigation: Navigation, rig: StereoRig, observations: Observations, *, landmarks_enu=None,
                 control: ControlPoints | None = None, check: CheckPoints | None = None,
                 bias: BiasPrior | None = None, mount: MountPrior | None = None,
                 options: BundleOptions = BundleOptions()) -> BundleAdjustment:
    """Adjust one drive; estimate the navigation bias when ``bias`` is given and the mount
    correction when ``mount`` is given (both need ``navigation.T_imu_from_left``).

    landmarks_enu : (L, 3) starting landmarks, metres; None triangulates them from the
        navigation poses (linear least squares of the rays, refused when they span less than
        ``options.min_ray_angle_deg``). L is the number of landmarks; every landmark index
        0..L-1 needs >= 2 observations.

    Raises
    ------
    InvalidInput for malformed or inconsistent arrays; DegenerateGeometry 'parallel_rays',
    'behind_camera', 'not_converged', 'singular_normal'.
    """
    n = navigation.n_exposures
    obs = observations
    if (bias is not None or mount is not None) and navigation.T_imu_from_left is None:
        raise InvalidInput("T_imu_from_left", "bad_value", "the nominal mount is needed to estimate a bias or a mount")
    if obs.count and obs.exposure.max() >= n:
        raise InvalidInput("exposure", "bad_value", f"index {obs.exposure.max()} is out of range for {n} exposures")
    n_landmarks = int(obs.landmark.max()) + 1 if obs.count else 0
    if landmarks_enu is not None:
        shape = np.shape(landmarks_enu)
        if len(shape) != 2 or shape[1] != 3 or shape[0] < n_landmarks:
            raise InvalidInput("landmarks_enu", "bad_shape", f"expected shape (L >= {n_landmarks}, 3), got {shape}")
        n_landmarks = shape[0]
    counts = np.bincount(obs.landmark, minlength=n_landmarks)
    if n_landmarks and counts.min() < 2:
        j = int(np.argmin(counts))
        raise InvalidInput("landmark", "bad_value", f"landmark {j} has {counts[j]} observation(s); each needs >= 2")
    for pts, name in ((control, "control.index"), (check, "check.index")):
        if pts is not None and pts.index.size and (pts.index.min() < 0 or pts.index.max() >= n_landmarks):
            raise InvalidInput(name, "bad_value", f"indices must lie in [0, {n_landmarks})")

    origin = navigation.G_enu_from_left[:, :3, 3].mean(axis=0)
    G = navigation.G_enu_from_left.copy()
    G[:, :3, 3] -= origin
    M = navigation.T_imu_from_left if navigation.T_imu_from_left is not None else np.eye(4)
    S = (np.eye(4), rig.T_left_from_right)
    Ks = (rig.K_left, rig.K_right)
    if landmarks_enu is None:
        L0 = _triangulate(G, S, Ks, obs, n_landmarks, options.min_ray_angle_deg)
    else:
        L0 = finite(landmarks_enu, "landmarks_enu", (n_landmarks, 3)) - origin

    graph, initial, counts_f = _graph(G, navigation.covariance, M, rig, obs, L0, control, origin, bias, mount,
                                      options.huber_k)
    uv_before, depth_before = _project(G, S, Ks, obs, L0)
    _require_in_front(depth_before, "at the start (navigation poses, starting landmarks)")

    initial_error = graph.error(initial)
    values, iterations, final_error = _levenberg_marquardt(graph, initial, int(options.max_iterations),
                                                           float(options.relative_error_tol))
    if iterations >= options.max_iterations and final_error > 0:
        raise DegenerateGeometry("not_converged", f"Levenberg-Marquardt did not converge in {iterations} iterations "
                                                  f"(cost {initial_error:.6g} -> {final_error:.6g})")

    X = np.stack([values.atPose3(_x(i)).matrix() for i in range(n)])
    L = np.stack([values.atPoint3(_l(j)) for j in range(n_landmarks)]) if n_landmarks else np.zeros((0, 3))
    uv_after, depth = _project(X, S, Ks, obs, L)
    _require_in_front(depth, "at the solution")
    try:
        marginals = gtsam.Marginals(graph, values)
        cov = np.stack([covariance_enu_from_tangent(X[i, :3, :3], marginals.marginalCovariance(_x(i)))
                        for i in range(n)])
        cov_L = (np.stack([_sym(marginals.marginalCovariance(_l(j))) for j in range(n_landmarks)])
                 if options.landmark_covariances and n_landmarks else None)
        drive = _drive_wide(marginals, values, bias, mount, M, options.determined_ratio)
    except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException
        raise DegenerateGeometry("singular_normal", f"the information matrix is singular at the solution ({exc})") from exc
    bias_out, mount_out, determined, undetermined = drive

    res_before, res_after = obs.uv_px - uv_before, obs.uv_px - uv_after
    if options.huber_k is None:
        weights = np.ones(obs.count)
    else:
        u = np.linalg.norm(res_after, axis=1) / obs.sigma_px
        weights = np.where(u <= options.huber_k, 1.0, options.huber_k / np.maximum(u, 1e-300))
    redundancy = 2 * obs.count + 6 * n + 3 * (0 if control is None else control.index.size) - 6 * n - 3 * n_landmarks
    sigma0 = float(np.sqrt(2.0 * final_error / redundancy)) if redundancy > 0 else float("nan")
    X[:, :3, 3] += origin
    L = L + origin
    check_res = (L[check.index] - check.xyz_enu) if check is not None else np.zeros((0, 3))
    return BundleAdjustment(
        T_enu_from_left=X, T_enu_from_right=X @ rig.T_left_from_right, covariance=cov, landmarks_enu=L,
        landmark_covariance=cov_L, bias=bias_out, mount=mount_out, residuals_before_px=res_before,
        residuals_after_px=res_after, robust_weights=weights, check_residuals_m=check_res, iterations=iterations,
        initial_error=float(initial_error), final_error=float(final_error), sigma0=sigma0,
        determined=determined, undetermined=undetermined, factor_counts=counts_f)


# ---------- internals ---------------------------------------------------------------------------

# gtsam.LevenbergMarquardtParams' defaults: lambdaInitial, lambdaFactor, lambdaUpperBound
_LAMBDA_INITIAL, _LAMBDA_FACTOR, _LAMBDA_MAX = 1e-5, 10.0, 1e5


def _levenberg_marquardt(graph, initial, max_iterations, relative_error_tol):
    """Minimise ``graph`` from ``initial``: (values, iterations, final error).

    The policy of gtsam's LevenbergMarquardtOptimizer (COLAMD ordering, multifrontal Cholesky,
    damping lambda I added to the normal equations, lambda x10 after a rejected step up to 1e5,
    /10 after an accepted one; stop when the cost falls by less than ``relative_error_tol`` of
    itself, or cannot fall), run from Python. The reason: inside gtsam's optimizer the current
    Values is a C++ object with no Python twin, so pybind11 hands every CustomFactor callback (the
    navigation factors) a full copy of it, O(exposures + landmarks) per call, making each iteration
    quadratic in the drive's length (1.2-2 s instead of 0.2 s at 300 exposures). Called from here
    with a Values that Python owns, the callbacks get it by reference.

    One departure: gtsam's lambda starts at 1e-5 and shrinks without bound, where here it starts
    at 0 (a Gauss-Newton step) and drops back to 0 once it shrinks below 1e-5. Here lambda is
    added to normal-equation diagonals of 1e3..1e7 (whitened costs), so either way it changes a
    step by < 1e-8 of itself; the damping only matters after a rejected step, and is built then.
    """
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    dims = None
    values, error = initial, graph.error(initial)
    lam, iterations = 0.0, 0
    while iterations < max_iterations and error > 0.0:
        linear = graph.linearize(values)
        iterations += 1
        while True:
            system = linear
            if lam > 0.0:
                dims = dims or values.dims()
                system = linear.clone()
                root = np.sqrt(lam)
                for key, dim in dims.items():
                    system.push_back(gtsam.JacobianFactor(key, root * np.eye(dim), np.zeros(dim),
                                                          gtsam.noiseModel.Unit.Create(dim)))
            try:
                candidate = values.retract(system.optimize(ordering))
                new_error = graph.error(candidate)
            except RuntimeError:               # gtsam's IndeterminantLinearSystemException
                new_error = np.inf
            if new_error <= error:
                break
            lam = max(lam * _LAMBDA_FACTOR, _LAMBDA_INITIAL)
            if lam > _LAMBDA_MAX:              # no step lowers the cost: as good as it gets
                return values, iterations, error
        decrease = (error - new_error) / error
        values, error = candidate, new_error
        lam = lam / _LAMBDA_FACTOR if lam / _LAMBDA_FACTOR >= _LAMBDA_INITIAL else 0.0
        if decrease <= relative_error_tol:
            break
    return values, iterations, error


def _sym(M):
    return 0.5 * (M + M.T)


def _graph(G, G_cov, M, rig, obs, L0, control, origin, bias, mount, huber_k):
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    kb = _B if bias is not None else None
    kd = _D if mount is not None else None
    x_keys = [_x(i) for i in range(G.shape[0])]
    for i, f in enumerate(navigation_factors(G, G_cov, M, x_keys, kb, kd)):
        graph.add(f)
        initial.insert(x_keys[i], gtsam.Pose3(G[i]))
    for j in range(L0.shape[0]):
        initial.insert(_l(j), gtsam.Point3(*L0[j]))
    cal = [gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]) for K in (rig.K_left, rig.K_right)]
    body_P_right = gtsam.Pose3(rig.T_left_from_right)
    noises = {}
    factor = gtsam.GenericProjectionFactorCal3_S2
    add = graph.add
    l_keys = [_l(j) for j in range(L0.shape[0])]
    for uv, s, c, e, j in zip(obs.uv_px, obs.sigma_px.tolist(), obs.camera.tolist(), obs.exposure.tolist(),
                              obs.landmark.tolist()):
        noise = noises.get(s)
        if noise is None:
            base = gtsam.noiseModel.Isotropic.Sigma(2, s)
            noise = noises[s] = base if huber_k is None else gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(float(huber_k)), base)
        if c == 0:
            add(factor(uv, noise, x_keys[e], l_keys[j], cal[0]))
        else:
            add(factor(uv, noise, x_keys[e], l_keys[j], cal[1], body_P_right))
    n_control = 0
    if control is not None:
        for j, xyz, c in zip(control.index, control.xyz_enu, control.covariance):
            graph.add(gtsam.PriorFactorPoint3(_l(j), xyz - origin, gtsam.noiseModel.Gaussian.Covariance(c)))
        n_control = control.index.size
    n_prior = 0
    for key, prior in ((kb, bias), (kd, mount)):
        if key is not None:
            graph.add(gtsam.PriorFactorVector(key, np.zeros(6), gtsam.noiseModel.Diagonal.Sigmas(prior.sigma)))
            initial.insert(key, np.zeros(6))
            n_prior += 1
    counts = {"navigation": G.shape[0], "image": obs.count, "control": n_control, "prior": n_prior}
    return graph, initial, counts


def _drive_wide(marginals, values, bias, mount, M, ratio):
    """Bias and mount results with their 'determined' flags (see the module docstring)."""
    keys = [(k, p) for k, p in ((_B, bias), (_D, mount)) if p is not None]
    if not keys:
        return None, None, (), ()
    kv = gtsam.KeyVector([k for k, _ in keys])
    info = marginals.jointMarginalInformation(kv)
    cov = marginals.jointMarginalCovariance(kv)
    m = len(keys)
    Lam = np.block([[info.at(keys[a][0], keys[c][0]) for c in range(m)] for a in range(m)])
    Cov = np.block([[cov.at(keys[a][0], keys[c][0]) for c in range(m)] for a in range(m)])
    prior_info = np.concatenate([1.0 / p.sigma ** 2 for _, p in keys])
    sigma_prior = np.concatenate([p.sigma for _, p in keys])
    Lam = _sym(Lam)
    sigma_geo = np.empty(6 * m)
    for a in range(m):
        sl = slice(6 * a, 6 * a + 6)
        own = np.zeros(6 * m)
        own[sl] = (1.0 - _WEAK) * prior_info[sl]       # this group's prior out (a trace kept: invertible)
        sigma_geo[sl] = np.sqrt(np.clip(np.diag(np.linalg.inv(Lam - np.diag(own)))[sl], 0.0, None))
    sigma_geo = np.where(sigma_geo > 0.5 / np.sqrt(_WEAK) * sigma_prior, np.inf, sigma_geo)
    det = sigma_geo < ratio * sigma_prior
    out = {}
    names_det, names_undet = [], []
    for a, (k, p) in enumerate(keys):
        sl = slice(6 * a, 6 * a + 6)
        v = values.atVector(k)
        names = BIAS_COMPONENTS if k == _B else MOUNT_COMPONENTS
        for name, flag in zip(names, det[sl]):
            (names_det if flag else names_undet).append(name)
        c, sg, dt = _sym(Cov[sl, sl]), sigma_geo[sl].copy(), det[sl].copy()
        if k == _B:
            out[k] = NavigationBias(v[:3].copy(), v[3:].copy(), c, sg, dt)
        else:
            T = np.eye(4)
            T[:3, :3] = so3.exp(v[3:]) @ M[:3, :3]
            T[:3, 3] = M[:3, 3] + v[:3]
            corr = None
            if bias is not None:
                sd = np.sqrt(np.clip(np.diag(Cov), 1e-300, None))
                corr = Cov[6:12, 0:6] / np.outer(sd[6:12], sd[0:6])
            out[k] = MountCorrection(v[:3].copy(), v[3:].copy(), T, c, sg, dt, corr)
    return out.get(_B), out.get(_D), tuple(names_det), tuple(names_undet)


def _camera_poses(X, S, obs):
    """(M, 4, 4) pose of the observing camera of each observation."""
    T = X[obs.exposure]
    right = obs.camera == 1
    T[right] = T[right] @ S[1]
    return T


def _project(X, S, Ks, obs, L):
    """Pixels (M, 2) and depths (M,) of each observation's landmark in its camera."""
    T = _camera_poses(X, S, obs)
    x = np.einsum("mji,mj->mi", T[:, :3, :3], L[obs.landmark] - T[:, :3, 3])
    K = np.stack(Ks)[obs.camera]
    p = np.einsum("mij,mj->mi", K, x)
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:3], x[:, 2]


def _require_in_front(depth, where):
    bad = np.flatnonzero(~(depth > 0))
    if bad.size:
        raise DegenerateGeometry("behind_camera", f"observation {bad[0]} is behind its camera {where} "
                                                  f"(depth {depth[bad[0]]:.3g} m)")


def _triangulate(X, S, Ks, obs, n_landmarks, min_angle_deg):
    """(L, 3) landmarks from the rays of their observations (least squares of the distances
    to the rays), in the frame of X."""
    T = _camera_poses(X, S, obs)
    Kinv = np.linalg.inv(np.stack(Ks))[obs.camera]
    d = np.einsum("mij,mjk,mk->mi", T[:, :3, :3], Kinv, np.c_[obs.uv_px, np.ones(obs.count)])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    A = np.zeros((n_landmarks, 3, 3))
    b = np.zeros((n_landmarks, 3))
    np.add.at(A, obs.landmark, P)
    np.add.at(b, obs.landmark, np.einsum("mij,mj->mi", P, T[:, :3, 3]))
    smallest = np.linalg.eigvalsh(A)[:, 0]
    bad = np.flatnonzero(smallest < 1.0 - np.cos(np.radians(min_angle_deg)))
    if bad.size:
        j = int(bad[0])
        angle = np.degrees(np.arccos(np.clip(1.0 - smallest[j], -1.0, 1.0)))
        raise DegenerateGeometry("parallel_rays", f"landmark {j}: its rays span about {angle:.3g} deg, less than "
                                                  f"{min_angle_deg:g} deg; give landmarks_enu or drop it")
    return np.linalg.solve(A, b[:, :, None])[:, :, 0]
