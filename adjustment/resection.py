"""Space resection: the pose of one camera from n >= 4 control points, by least squares.

Liu et al., "Measurable realistic image-based 3D mapping", Eq. 3-11: the exterior
orientation of an image follows from the collinearity equations of known ground
points; its precision from (A'A)^-1 (DOP), the a-posteriori sigma0 and the
redundancy numbers (data snooping for blunders in the control).

Model (collinearity equations, OpenCV pinhole, undistorted pixels)::

    x_cam = R_world_from_cam' (X_j - c)        c = t_world_from_cam, metres
    (p1, p2, p3) = K x_cam,   uv_j = (p1 / p3, p2 / p3)   pixels, (u, v) = (column, row)

The unknowns are the pose perturbation (dc_e, dc_n, dc_u, dtheta_e, dtheta_n,
dtheta_u): ``c' = c + dc`` and ``R_world_from_cam' = Exp(dtheta) @ R_world_from_cam``,
both in the world frame (the convention of ``mri3d.adjustment.intersection``). With
``A_j = d uv_j / d X_j`` (2, 3)::

    d uv_j / d c     = -A_j
    d uv_j / d theta =  A_j [X_j - c]_x
    d uv_j / d f     = (uv_j - (cx, cy)) / f     (optional common focal scale: fx, fy
                                                  and skew scaled together)

Gauss-Newton minimises v'Wv, v = uv_obs - uv, W = diag(1 / sigma_px^2). Then
``covariance = sigma0^2 (A'WA)^-1``, ``R = I - A (A'WA)^-1 A'W`` gives the
redundancy numbers r_i (sum r_i = 2n - u) and the standardized residuals
``w_i = v_i / (sigma_px sqrt(r_i))`` are N(0, 1) under the model (Baarda).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import so3
from .errors import DegenerateGeometry, InvalidInput
from .gauss_newton import gauss_newton
from .intersection import _array, _sigma, _sym
from .intersection import _require_in_front as _require_point_in_front
from .so3 import skew

_EPS = np.finfo(float).eps
BAARDA_THRESHOLD = 3.29  # two-sided normal quantile for alpha = 0.001
_COLLINEAR_RATIO = 1e-6  # second / first singular value of the centred control points


@dataclass(frozen=True)
class Resection:
    """The pose of one camera resected from n control points, with its quality.

    Attributes
    ----------
    T_world_from_cam : (4, 4) rigid transform, OpenCV camera axes (x right, y down, z forward).
    covariance : (6, 6) sigma0^2 (A'WA)^-1 of (c_e, c_n, c_u in metres, theta_e, theta_n,
        theta_u in radians): the camera centre in the world frame, then a small world-frame
        rotation on the left (R' = Exp(theta) R). With ``estimate_focal`` it is the pose
        block of the 7 x 7 (the focal length marginalised).
    sigma0 : a-posteriori sqrt(v'Wv / (2n - u)), u = 6 (7 with the focal length);
        dimensionless, about 1 when ``sigma_px`` is right.
    sigma0_px : sqrt(v'v / (2n - u)), pixels (unit weights).
    dop : XDOP, YDOP, ZDOP, PDOP (world axes, metres per pixel) and omegaDOP, phiDOP,
        kappaDOP, ADOP (rotations about the world e, n, u axes, degrees per pixel): square
        roots of the diagonal of (A'A)^-1 with unit weights.
    residuals_px : (n, 2) observed minus projected (u, v), pixels.
    standardized_residuals : (n, 2) v / (sigma_px sqrt(r)).
    redundancy : (n, 2) diagonal of R = I - A (A'WA)^-1 A'W, each in [0, 1].
    blunders : indices of control points whose largest |standardized residual| exceeds
        the data-snooping threshold, largest first.
    iterations : Gauss-Newton steps taken.
    focal_px : the estimated fx (pixels) when asked, else None.
    focal_sigma_px : its standard deviation sigma0 sqrt(Q_ff), pixels, else None.
    """

    T_world_from_cam: np.ndarray
    covariance: np.ndarray
    sigma0: float
    sigma0_px: float
    dop: dict
    residuals_px: np.ndarray
    standardized_residuals: np.ndarray
    redundancy: np.ndarray
    blunders: list
    iterations: int
    focal_px: float | None
    focal_sigma_px: float | None = None

    def __post_init__(self):
        n = self.residuals_px.shape[0]
        shapes = {"T_world_from_cam": (4, 4), "covariance": (6, 6), "residuals_px": (n, 2),
                  "standardized_residuals": (n, 2), "redundancy": (n, 2)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"Resection.{name} has shape {value.shape}, expected {shape}")
            value.setflags(write=False)


def resect(K, uv_px, X_world, sigma_px=1.0, T_init=None, estimate_focal=False, max_iter=30,
           snooping_threshold=BAARDA_THRESHOLD) -> Resection:
    """Least-squares space resection of one camera from n >= 4 control points.

    Parameters
    ----------
    K : (3, 3) pinhole intrinsics, pixels (skew allowed, last row (0, 0, 1)). With
        ``estimate_focal`` its fx is the starting focal length; fy / fx and skew / fx
        are kept.
    uv_px : (n, 2) undistorted observations (u, v) = (column, row), pixels, centre of the
        top-left pixel at (0, 0).
    X_world : (n, 3) control points in the world frame (ENU in practice), metres.
    sigma_px : float or (n,) isotropic image noise per point, pixels.
    T_init : None or (4, 4) starting T_world_from_cam; None starts from ``robust_start``.
    estimate_focal : also estimate a common focal scale (needs n >= 5).
    max_iter : most Gauss-Newton steps.
    snooping_threshold : |standardized residual| above which a point is a blunder.

    Returns
    -------
    Resection

    Raises
    ------
    InvalidInput for wrong shapes, NaN/inf or impossible values (``field`` names which).
    DegenerateGeometry with code 'too_few_points', 'collinear_points', 'behind_camera',
    'singular_normal', 'not_converged' (or 'too_few_inliers' from ``robust_start``).

    Notes
    -----
    Gauss-Newton with analytic Jacobians until the update is below
    max(1e-12 m, 256 eps * largest range), rotations and the relative focal step
    counted as metres at the largest range. Solved about the centroid of the control
    points so large world coordinates lose no digits.
    """
    K = _intrinsics(K)
    X = _points(X_world)
    n = X.shape[0]
    uv = _array(uv_px, "uv_px", (n, 2))
    sigma = _sigma(sigma_px, n)
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise InvalidInput("max_iter", "bad_value", f"must be an integer >= 1, got {max_iter!r}")
    if not (np.isfinite(snooping_threshold) and snooping_threshold > 0):
        raise InvalidInput("snooping_threshold", "bad_value", f"must be > 0, got {snooping_threshold}")
    u = 7 if estimate_focal else 6
    need = 5 if estimate_focal else 4
    if n < need:
        raise DegenerateGeometry("too_few_points", f"a resection{' with focal length' if estimate_focal else ''} "
                                                   f"needs at least {need} control points, got {n}")
    _require_not_collinear(X)
    T0 = robust_start(K, uv, X) if T_init is None else _pose(T_init, "T_init")

    origin = X.mean(axis=0)
    X_local = X - origin
    R = T0[:3, :3].copy()
    c = T0[:3, 3] - origin
    K = K.copy()
    w = np.repeat(1.0 / sigma**2, 2)

    _require_in_front(_project(K, R, c, X_local)[1], " at the start")

    def linearize(state, iteration):
        K, R, c = state
        uv_hat, z = _project(K, R, c, X_local)
        _require_in_front(z, f" during Gauss-Newton step {iteration}")
        return _design(K, R, c, X_local, uv_hat, z, estimate_focal), (uv - uv_hat).ravel()

    def update(state, dp, iteration):
        K, R, c = state
        c = c + dp[:3]
        R = _orthonormalise(so3.exp(dp[3:6]) @ R)
        range_m = float(np.linalg.norm(X_local - c, axis=1).max())
        step = max(float(np.linalg.norm(dp[:3])), float(np.linalg.norm(dp[3:6])) * range_m)
        if estimate_focal:
            f_new = K[0, 0] + dp[6]
            if not f_new > 0:
                raise DegenerateGeometry("not_converged", f"the focal length went to {f_new:.6g} px "
                                                          f"at Gauss-Newton step {iteration}")
            step = max(step, abs(dp[6]) / K[0, 0] * range_m)
            K = K.copy()
            K[:2, :2] *= f_new / K[0, 0]
        return (K, R, c), step, max(1e-12, 256 * _EPS * range_m)

    result = gauss_newton(linearize, update, (K, R, c), max_iter, weights=w, singular_code="singular_normal",
                          singular_reason="the normal matrix A'WA is singular", step_unit="m")
    (K, R, c), iteration = result.state, result.iterations

    uv_hat, z = _project(K, R, c, X_local)
    _require_in_front(z, " at the solution")
    A = _design(K, R, c, X_local, uv_hat, z, estimate_focal)
    AtW = A.T * w
    N = AtW @ A
    cond = np.linalg.cond(N)
    if not cond < 1e14:
        raise DegenerateGeometry("singular_normal", f"the normal matrix A'WA is singular at the solution "
                                                    f"(condition number {cond:.3g})")
    Qw = np.linalg.inv(N)
    v = uv - uv_hat
    dof = 2 * n - u  # >= 2: n >= 4 (5 with the focal length)
    sigma0 = float(np.sqrt(np.sum(w * v.ravel()**2) / dof))
    sigma0_px = float(np.sqrt(np.sum(v**2) / dof))
    Q = _sym(np.linalg.inv(A.T @ A))
    r = 1.0 - np.einsum("ij,jk,ik->i", A, Qw, A) * w
    r = np.clip(r, 0.0, 1.0)
    sigma_rep = np.repeat(sigma, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        wstd = np.where(r > 1e-12, v.ravel() / (sigma_rep * np.sqrt(r)), 0.0)
    wstd = wstd.reshape(n, 2)
    worst = np.abs(wstd).max(axis=1)
    flagged = np.flatnonzero(worst > snooping_threshold)
    blunders = [int(i) for i in flagged[np.argsort(-worst[flagged], kind="stable")]]

    dq = np.sqrt(np.diag(Q))
    dop = {"XDOP": float(dq[0]), "YDOP": float(dq[1]), "ZDOP": float(dq[2]),
           "PDOP": float(np.sqrt(np.trace(Q[:3, :3]))),
           "omegaDOP": float(np.degrees(dq[3])), "phiDOP": float(np.degrees(dq[4])),
           "kappaDOP": float(np.degrees(dq[5])),
           "ADOP": float(np.degrees(np.sqrt(np.trace(Q[3:6, 3:6]))))}
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c + origin
    return Resection(
        T_world_from_cam=T, covariance=_sym(sigma0**2 * Qw[:6, :6]), sigma0=sigma0, sigma0_px=sigma0_px,
        dop=dop, residuals_px=v, standardized_residuals=wstd, redundancy=r.reshape(n, 2),
        blunders=blunders, iterations=iteration,
        focal_px=float(K[0, 0]) if estimate_focal else None,
        focal_sigma_px=float(sigma0 * np.sqrt(Qw[6, 6])) if estimate_focal else None)


def robust_start(K, uv_px, X_world, reprojection_px=8.0, min_inlier_fraction=0.5) -> np.ndarray:
    """A starting T_world_from_cam (4, 4) from cv2.solvePnPRansac (EPnP), refined by cv2.solvePnP.

    Parameters
    ----------
    K : (3, 3) intrinsics, pixels. uv_px : (n, 2) undistorted pixels. X_world : (n, 3) metres.
    reprojection_px : RANSAC inlier threshold, pixels.
    min_inlier_fraction : refuse when fewer than this share of the points (and fewer than 4)
        are inliers.

    Raises
    ------
    InvalidInput for malformed arrays; DegenerateGeometry 'too_few_points', 'collinear_points',
    'too_few_inliers'.
    """
    K = _intrinsics(K)
    X = _points(X_world)
    n = X.shape[0]
    uv = _array(uv_px, "uv_px", (n, 2))
    if n < 4:
        raise DegenerateGeometry("too_few_points", f"a resection needs at least 4 control points, got {n}")
    _require_not_collinear(X)
    origin = X.mean(axis=0)
    Xl = np.ascontiguousarray(X - origin)
    uvc = np.ascontiguousarray(uv)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(Xl, uvc, K, None, reprojectionError=float(reprojection_px),
                                                 iterationsCount=200, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
    count = 0 if inliers is None else len(inliers)
    need = max(4, int(np.ceil(min_inlier_fraction * n)))
    if not ok or count < need:
        raise DegenerateGeometry("too_few_inliers", f"RANSAC PnP found {count} inliers of {n} within "
                                                    f"{reprojection_px:g} px; at least {need} are needed")
    idx = inliers.ravel()
    ok, rvec, tvec = cv2.solvePnP(Xl[idx], uvc[idx], K, None, rvec, tvec, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise DegenerateGeometry("too_few_inliers", "cv2.solvePnP failed to refine the RANSAC pose")
    R_cam_from_world = so3.exp(rvec.ravel())
    T = np.eye(4)
    T[:3, :3] = R_cam_from_world.T
    T[:3, 3] = origin - R_cam_from_world.T @ tvec.ravel()
    return T


# ---------- internals ---------------------------------------------------------------------------

def _project(K, R, c, X):
    """Pixels (n, 2) and depths z_cam (n,) of the points X (n, 3) in one camera."""
    p = (X - c) @ R @ K.T
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / z[:, None], z


def _design(K, R, c, X, uv, z, estimate_focal):
    """A (2n, u): d uv / d (c, theta[, f]), rows point by point as (u_j, v_j)."""
    n = X.shape[0]
    D = np.zeros((n, 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0 / z
    D[:, :, 2] = -uv / z[:, None]
    Aj = np.einsum("nij,jk,lk->nil", D, K, R)          # d uv_j / d X_j = D K R'
    d = X - c
    cols = [-Aj, np.einsum("nij,njk->nik", Aj, skew(d))]  # A_j [X_j - c]_x
    if estimate_focal:
        cols.append(((uv - K[:2, 2]) / K[0, 0])[:, :, None])
    return np.concatenate(cols, axis=2).reshape(2 * n, -1)


def _orthonormalise(R):
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _require_in_front(z, where):
    _require_point_in_front(z, where, "control point {i} is behind the camera")


def _require_not_collinear(X):
    centred = X - X.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if not (s[0] > 0 and s[1] > _COLLINEAR_RATIO * s[0]):
        ratio = s[1] / s[0] if s[0] > 0 else 0.0
        raise DegenerateGeometry("collinear_points", "the control points are (nearly) collinear: the second "
                                                     f"singular value of their spread is {ratio:.3g} of the first")


def _points(X_world):
    shape = np.shape(X_world)
    if len(shape) != 2 or shape[1] != 3:
        raise InvalidInput("X_world", "bad_shape", f"expected shape (n, 3), got {shape}")
    return _array(X_world, "X_world", shape)


def _intrinsics(K):
    K = _array(K, "K", (3, 3))
    if not (np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-12) and K[1, 0] == 0
            and K[0, 0] > 0 and K[1, 1] > 0):
        raise InvalidInput("K", "bad_value", "K must be upper triangular with fx, fy > 0 and last row (0, 0, 1)")
    return K


def _pose(T, field):
    T = _array(T, field, (4, 4))
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-9 or np.linalg.det(R) <= 0 or not np.allclose(T[3], [0, 0, 0, 1], rtol=0, atol=1e-12):
        raise InvalidInput(field, "bad_value", "must be a rigid transform: a rotation "
                                               f"(R'R - I max error {err:.3g}) and last row (0, 0, 0, 1)")
    return T


def _design_at(K, T_world_from_cam, X_world, estimate_focal) -> np.ndarray:
    """The design matrix A (2n, 6 or 7) of the resection at a given pose (inputs checked)."""
    K = _intrinsics(K)
    T = _pose(T_world_from_cam, "T_world_from_cam")
    X = _points(X_world)
    R, c = T[:3, :3], T[:3, 3]
    uv, z = _project(K, R, c, X)
    _require_in_front(z, "X_world")
    return _design(K, R, c, X, uv, z, estimate_focal)


def pose_covariance_from_points(K, T_world_from_cam, X_world, Sigma_X=None, sigma_px=1.0, estimate_focal=False,
                                factor=None):
    """(6, 6) covariance (c_e, c_n, c_u, theta_e, theta_n, theta_u) that a resected pose inherits
    from errors of its control points, to first order.

    At the least-squares solution A'W v = 0; perturbing the points by dX changes the projections
    by B dX (B = d uv / d X, block diagonal 2 x 3) and the estimate by
    dp = -(A'WA)^-1 A'W B dX, so the added covariance is G Sigma_X G' with G = (A'WA)^-1 A'W B.

    Sigma_X : (n, 3, 3) independent point covariances or (3n, 3n) jointly, m^2.
    factor : instead of Sigma_X, F (3n, m) with Sigma_X = F F' (a correlated error shared by
        many points, e.g. one stored pose's: F = L S with dX_j = L_j dpose, S S' = Sigma_pose).
    sigma_px : the weights' image noise, pixels (scalar or (n,)); only ratios matter for G.
    With ``estimate_focal`` the focal length is a seventh parameter and the pose block is returned.
    """
    A = _design_at(K, T_world_from_cam, X_world, estimate_focal)
    n = A.shape[0] // 2
    w = np.repeat(1.0 / _sigma(sigma_px, n) ** 2, 2)
    N = A.T @ (A * w[:, None])
    Aj = -A[:, :3].reshape(n, 2, 3)                     # d uv_j / d X_j (the centre column is its negative)
    AtW = (A * w[:, None]).T.reshape(A.shape[1], n, 2)
    H = np.einsum("unj,njk->unk", AtW, Aj).reshape(A.shape[1], 3 * n)   # A'W B
    G = np.linalg.solve(N, H)
    if factor is not None:
        F = np.asarray(factor, float)
        if F.ndim != 2 or F.shape[0] != 3 * n:
            raise InvalidInput("factor", "bad_shape", f"must be ({3 * n}, m), got {F.shape}")
        GF = G @ F
        out = GF @ GF.T
        return (0.5 * (out + out.T))[:6, :6]
    S = np.asarray(Sigma_X, float)
    if S.shape == (n, 3, 3):
        Gb = G.reshape(-1, n, 3)
        out = np.einsum("unj,njk,vnk->uv", Gb, S, Gb)
    elif S.shape == (3 * n, 3 * n):
        out = G @ S @ G.T
    else:
        raise InvalidInput("Sigma_X", "bad_shape", f"must be ({n}, 3, 3) or ({3 * n}, {3 * n}), got {S.shape}")
    out = 0.5 * (out + out.T)
    return out[:6, :6]


def projected_point_variance(K, T_world_from_cam, X_world, Sigma_X) -> np.ndarray:
    """(n,) variance per image coordinate, px^2, that the points' own covariances (n, 3, 3) give
    their projections: trace(B_j Sigma_j B_j') / 2 with B_j = d uv_j / d X_j."""
    A = _design_at(K, T_world_from_cam, X_world, False)
    Aj = -A[:, :3].reshape(A.shape[0] // 2, 2, 3)
    return np.einsum("nij,njk,nik->n", Aj, np.asarray(Sigma_X, float), Aj) / 2.0



def pose_covariance_from_principal_point(K, T_world_from_cam, X_world, sigma_pp_px, estimate_focal=False):
    """(6, 6) covariance a resected pose inherits from an uncertain principal point (an uncalibrated
    photo's is assumed at the image centre): a shift (dcx, dcy) moves every projection by the same
    (dcx, dcy), so dp = -(A'A)^-1 A' B dpp with B the (2n, 2) stack of identities, and the added
    covariance is sigma_pp^2 G G' (sigma_pp in pixels, the same for both axes)."""
    A = _design_at(K, T_world_from_cam, X_world, estimate_focal)
    n = A.shape[0] // 2
    B = np.tile(np.eye(2), (n, 1))
    G = np.linalg.solve(A.T @ A, A.T @ B)
    out = float(sigma_pp_px) ** 2 * (G @ G.T)
    return (0.5 * (out + out.T))[:6, :6]
