"""Relative orientation of a stereo pair by the coplanarity condition, with its covariance.

Liu et al., "Measurable realistic image-based 3D mapping": the vertical (y-) parallax of
tie points is the quality figure of a stereo pair; Rovira-Mas warns that a rig knocked
out of its calibration loses it. Here the rig's relative orientation is re-estimated
from the tie points alone, so a stored calibration can be checked against the images.

Model (OpenCV pinhole, undistorted pixels, ``x_left = R x_right + t``)::

    T_left_from_right = [R | t],   t = b d,   |d| = 1,   b fixed (the initial |t|)
    f_l = K_l^-1 (u_l, v_l, 1),  f_r = K_r^-1 (u_r, v_r, 1)        rays, camera frames
    coplanarity:  f_l' [d]_x R f_r = 0,  i.e.  x_l' F x_r = 0,  F = K_l^-T [d]_x R K_r^-1

Five unknowns, the perturbation ``p = (theta_x, theta_y, theta_z, alpha_1, alpha_2)``
(radians): ``R' = Exp(theta) R`` (a small rotation vector in the LEFT camera frame,
applied on the left) and ``d' = normalise(d + B alpha)``, where the tangent basis of the
baseline direction is ``B = [b1, b2]``, ``b1 = normalise(e_z x d)``, ``b2 = d x b1``
(``e_z`` the left optical axis; ``e_y`` is used instead of ``e_z`` if d is within
~6 deg of it). For a side-by-side rig (d ~ +x) b1 ~ +y and b2 ~ +z: alpha_1 is the
baseline turning down (toward +y), alpha_2 turning forward (toward +z), so
alpha ~ (t_y, t_z) / b. ``B`` at the solution is returned as ``baseline_basis``.

Residual (chosen): the signed *Sampson distance* in pixels,

    e_i = -x_l' F x_r / sqrt((F x_r)_1^2 + (F x_r)_2^2 + (F' x_l)_1^2 + (F' x_l)_2^2)

the first-order distance of the observation (u_l, v_l, u_r, v_r) to the epipolar
variety; with isotropic noise sigma per image coordinate it has standard deviation
sigma, so ``sigma0_px`` estimates the per-coordinate image noise. For a (near-)
rectified pair with equal K the rows are epipolar lines and ``e_i = (v_l - v_r) / sqrt(2)``:
the y-parallax is ``sqrt(2) e_i``.

Gauss-Newton minimises e'We, W = I / sigma_px^2; the Jacobian de/dp is taken by
central differences (step 1e-6 rad; truncation error ~1e-12 relative). Then
``covariance = sigma0^2 (J'WJ)^-1`` with ``sigma0 = sqrt(e'We / (n - 5))``.

Robust pass: fit all tie points, then repeatedly reject those with
``|e| > reject_k * s`` (s = 1.4826 MAD of the current inliers' residuals, floored at
sigma_px / 10) and refit, until the inlier set no longer changes (at most 10 passes).
``reject_k=None`` keeps every point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import so3
from .errors import DegenerateGeometry, InvalidInput
from .gauss_newton import gauss_newton
from .intersection import _array, _sym
from .so3 import skew

MIN_POINTS = 8
_STEP_TOL_RAD = 1e-9  # ~1e-6 px at f = 1000 px; the central-difference floor is ~1e-11
_DIFF_STEP_RAD = 1e-6
_MAX_PASSES = 10


@dataclass(frozen=True)
class RelativeOrientation:
    """The relative orientation of a stereo pair from n tie points.

    Attributes
    ----------
    T_left_from_right : (4, 4) right-camera coordinates into left-camera coordinates; the
        baseline length |t| is the initial one (relative orientation has no scale).
    covariance : (5, 5) of (theta_x, theta_y, theta_z, alpha_1, alpha_2), radians^2: a small
        rotation vector in the left camera frame applied on the left of R_left_from_right,
        then the baseline direction in the tangent basis ``baseline_basis`` (see the module
        docstring). sigma0^2 (J'WJ)^-1 over the inliers.
    sigma0_px : a-posteriori sqrt(e'e / (n_inliers - 5)), pixels (Sampson distance; the
        per-coordinate image noise).
    sigma0 : sqrt(e'We / (n_inliers - 5)), dimensionless; about 1 when ``sigma_px`` is right.
    residuals : (n,) signed Sampson distance of every tie point (inliers and rejected),
        pixels; ~ y-parallax / sqrt(2) for a near-rectified pair.
    inliers : (n,) bool, the tie points kept by the robust pass.
    iterations : Gauss-Newton steps taken, summed over the robust passes.
    baseline_basis : (3, 2) the tangent basis [b1, b2] of alpha at the solution.
    """

    T_left_from_right: np.ndarray
    covariance: np.ndarray
    sigma0_px: float
    sigma0: float
    residuals: np.ndarray
    inliers: np.ndarray
    iterations: int
    baseline_basis: np.ndarray

    def __post_init__(self):
        n = self.residuals.shape[0]
        shapes = {"T_left_from_right": (4, 4), "covariance": (5, 5), "residuals": (n,), "inliers": (n,),
                  "baseline_basis": (3, 2)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"RelativeOrientation.{name} has shape {value.shape}, expected {shape}")
            value.setflags(write=False)

    @property
    def sigmas(self) -> np.ndarray:
        """(5,) standard deviations of (theta_x, theta_y, theta_z, alpha_1, alpha_2), radians."""
        return np.sqrt(np.diag(self.covariance))


def sampson_residuals(K_left, K_right, uv_left, uv_right, T_left_from_right) -> np.ndarray:
    """(n,) signed Sampson distances (pixels) of undistorted tie points under a relative orientation."""
    K_l, K_r = _intrinsics(K_left, "K_left"), _intrinsics(K_right, "K_right")
    uv_l = _points(uv_left, "uv_left")
    uv_r = _array(uv_right, "uv_right", uv_l.shape)
    T = _rigid(T_left_from_right)
    b = np.linalg.norm(T[:3, 3])
    return _sampson(_homogeneous(uv_l), _homogeneous(uv_r), np.linalg.inv(K_l), np.linalg.inv(K_r),
                    T[:3, :3], T[:3, 3] / b)


def relative_orientation(K_left, K_right, uv_left, uv_right, T_left_from_right_init, sigma_px=1.0,
                         max_iter=30, reject_k=3.0) -> RelativeOrientation:
    """Least-squares relative orientation (5 parameters) from n >= 8 tie points.

    Parameters
    ----------
    K_left, K_right : (3, 3) pinhole intrinsics, pixels (upper triangular, fx, fy > 0).
    uv_left, uv_right : (n, 2) UNDISTORTED pixels (u, v) = (column, row) of the same tie
        points in each image, centre of the top-left pixel at (0, 0).
    T_left_from_right_init : (4, 4) starting relative orientation (the stored calibration);
        its baseline length is kept.
    sigma_px : isotropic image noise per coordinate, pixels (weights and sigma0 only).
    max_iter : most Gauss-Newton steps per robust pass.
    reject_k : rejection threshold in robust sigmas (see the module docstring); None: no rejection.

    Returns
    -------
    RelativeOrientation

    Raises
    ------
    InvalidInput for wrong shapes, NaN/inf or impossible values (``field`` names which).
    DegenerateGeometry 'too_few_points' (fewer than 8 tie points, or fewer than 8 inliers),
    'not_converged', 'singular_normal' (e.g. all points on one epipolar plane).
    """
    K_l, K_r = _intrinsics(K_left, "K_left"), _intrinsics(K_right, "K_right")
    uv_l = _points(uv_left, "uv_left")
    n = uv_l.shape[0]
    uv_r = _array(uv_right, "uv_right", (n, 2))
    T0 = _rigid(T_left_from_right_init)
    sigma = float(sigma_px)
    if not (np.isfinite(sigma) and sigma > 0):
        raise InvalidInput("sigma_px", "bad_value", f"must be a finite number > 0, got {sigma_px}")
    if int(max_iter) < 1:
        raise InvalidInput("max_iter", "bad_value", f"must be >= 1, got {max_iter}")
    if reject_k is not None and not (np.isfinite(reject_k) and reject_k > 0):
        raise InvalidInput("reject_k", "bad_value", f"must be None or a finite number > 0, got {reject_k}")
    if n < MIN_POINTS:
        raise DegenerateGeometry("too_few_points", f"a relative orientation needs at least {MIN_POINTS} "
                                                   f"tie points, got {n}")

    xl, xr = _homogeneous(uv_l), _homogeneous(uv_r)
    Kl_inv, Kr_inv = np.linalg.inv(K_l), np.linalg.inv(K_r)
    baseline = float(np.linalg.norm(T0[:3, 3]))
    R, d = T0[:3, :3].copy(), T0[:3, 3] / baseline
    inliers = np.ones(n, bool)
    iterations = 0
    for _ in range(_MAX_PASSES):
        if inliers.sum() < MIN_POINTS:
            raise DegenerateGeometry("too_few_points", f"only {int(inliers.sum())} of {n} tie points survive "
                                                       f"the {reject_k}-sigma rejection; at least {MIN_POINTS} needed")
        R, d, steps = _gauss_newton(xl[inliers], xr[inliers], Kl_inv, Kr_inv, R, d, int(max_iter))
        iterations += steps
        e = _sampson(xl, xr, Kl_inv, Kr_inv, R, d)
        if reject_k is None:
            break
        scale = max(1.4826 * float(np.median(np.abs(e[inliers]))), sigma / 10)
        new = np.abs(e) <= reject_k * scale
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < MIN_POINTS:
        raise DegenerateGeometry("too_few_points", f"only {int(inliers.sum())} of {n} tie points are inliers; "
                                                   f"at least {MIN_POINTS} needed")

    J = _jacobian(xl[inliers], xr[inliers], Kl_inv, Kr_inv, R, d)
    N = J.T @ J / sigma**2
    cond = np.linalg.cond(N)
    if not cond < 1e14:
        raise DegenerateGeometry("singular_normal", f"the normal matrix J'WJ is singular at the solution "
                                                    f"(condition number {cond:.3g})")
    e_in = e[inliers]
    dof = int(inliers.sum()) - 5
    sigma0_px = float(np.sqrt(np.sum(e_in**2) / dof))
    sigma0 = sigma0_px / sigma
    covariance = _sym(sigma0**2 * np.linalg.inv(N))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, baseline * d
    return RelativeOrientation(T_left_from_right=T, covariance=covariance, sigma0_px=sigma0_px, sigma0=sigma0,
                               residuals=e, inliers=inliers, iterations=iterations, baseline_basis=_basis(d))


# ---- the model --------------------------------------------------------------------------------


def _basis(d):
    """(3, 2) orthonormal tangent basis [b1, b2] at the unit vector d (module docstring)."""
    axis = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.995 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(axis, d)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(d, b1)])


def _perturb(R, d, p):
    d_new = d + _basis(d) @ p[3:5]
    return so3.exp(p[:3]) @ R, d_new / np.linalg.norm(d_new)


def _sampson(xl, xr, Kl_inv, Kr_inv, R, d):
    F = Kl_inv.T @ skew(d) @ R @ Kr_inv
    Fxr = xr @ F.T
    Ftxl = xl @ F
    num = np.sum(xl * Fxr, axis=1)
    den = np.sqrt(Fxr[:, 0]**2 + Fxr[:, 1]**2 + Ftxl[:, 0]**2 + Ftxl[:, 1]**2)
    return -num / den


def _jacobian(xl, xr, Kl_inv, Kr_inv, R, d):
    J = np.empty((len(xl), 5))
    for k in range(5):
        p = np.zeros(5)
        p[k] = _DIFF_STEP_RAD
        J[:, k] = (_sampson(xl, xr, Kl_inv, Kr_inv, *_perturb(R, d, p))
                   - _sampson(xl, xr, Kl_inv, Kr_inv, *_perturb(R, d, -p))) / (2 * _DIFF_STEP_RAD)
    return J


def _gauss_newton(xl, xr, Kl_inv, Kr_inv, R, d, max_iter):
    """Gauss-Newton on the Sampson distances (unit weights) until max |p| < 1e-9 rad; (R, d, steps)."""
    def linearize(state, iteration):
        return _jacobian(xl, xr, Kl_inv, Kr_inv, *state), -_sampson(xl, xr, Kl_inv, Kr_inv, *state)

    def update(state, p, iteration):
        R, d = _perturb(*state, p)
        U, _, Vt = np.linalg.svd(R)
        return (U @ Vt, d), float(np.max(np.abs(p))), _STEP_TOL_RAD

    result = gauss_newton(linearize, update, (R, d), max_iter, singular_code="singular_normal",
                          singular_reason="the normal matrix J'J is singular", require_finite=True, step_unit="rad")
    return (*result.state, result.iterations)


# ---- input checks -----------------------------------------------------------------------------


def _homogeneous(uv):
    return np.column_stack([uv, np.ones(len(uv))])


def _points(value, field):
    a = np.asarray(value, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InvalidInput(field, "bad_shape", f"expected shape (n, 2), got {a.shape}")
    return _array(a, field, a.shape)


def _intrinsics(K, field):
    K = _array(K, field, (3, 3))
    if not (np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0, atol=1e-12) and K[1, 0] == 0
            and K[0, 0] > 0 and K[1, 1] > 0):
        raise InvalidInput(field, "bad_value", "must be upper triangular [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                                               "with fx, fy > 0")
    return K


def _rigid(T):
    T = _array(T, "T_left_from_right_init", (4, 4))
    R = T[:3, :3]
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1) < 1e-6
            and np.allclose(T[3], [0, 0, 0, 1])):
        raise InvalidInput("T_left_from_right_init", "bad_value", "must be a rigid 4x4 transform")
    if not np.linalg.norm(T[:3, 3]) > 0:
        raise InvalidInput("T_left_from_right_init", "bad_value", "the baseline is zero")
    return T
