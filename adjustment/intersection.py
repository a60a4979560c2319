"""Forward intersection of n rays by least squares, with honest uncertainty.

Liu et al., "Measurable realistic image-based 3D mapping": a point is measured
by intersecting the rays of two or more georeferenced images; its precision
comes from the diagonal of (A'A)^-1 (DOP) and, here, also from the camera
pose covariance.

Model (collinearity equations, OpenCV pinhole, undistorted pixels)::

    x_cam = R_world_from_cam' (X - c)          c = t_world_from_cam, metres
    (p1, p2, p3) = K x_cam,   uv = (p1 / p3, p2 / p3)   pixels, (u, v) = (column, row)

``A`` (2n, 3) is d uv / d X; ``B`` (2n, 6n) is d uv / d pose, where the pose
perturbation of camera i is (dc_e, dc_n, dc_u, dtheta_e, dtheta_n, dtheta_u):
``c' = c + dc`` and ``R_world_from_cam' = Exp(dtheta) @ R_world_from_cam``,
both in the world frame (the mri3d pose covariance convention). Then::

    d uv_i / d c_i     = -A_i
    d uv_i / d theta_i =  A_i [X - c_i]_x

Gauss-Newton minimises v'Wv, v = uv_obs - uv(X), W = diag(1 / sigma_px^2).
At the solution ``A'W v = 0``; differentiating it (dropping the terms in v)
gives ``dX = -(A'WA)^-1 A'W B dp`` = ``J_pose dp``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .errors import DegenerateGeometry, InvalidInput
from .gauss_newton import gauss_newton
from .so3 import skew

_EPS = np.finfo(float).eps


@dataclass(frozen=True)
class Intersection:
    """A point intersected from n >= 2 rays, with its uncertainty.

    Attributes
    ----------
    X : (3,) point in the world frame of ``T_world_from_cam`` (ENU in practice), metres.
    cov_image : (3, 3) covariance from image noise only, (A'WA)^-1, m^2.
    cov_pose : (3, 3) covariance from the pose covariance only, J_pose S J_pose', m^2
        (zeros when no pose covariance was given).
    cov_total : (3, 3) cov_image + cov_pose, m^2.
    J_pose : (3, 6n) dX / d(pose perturbations), columns ordered camera by camera as
        (dc_e, dc_n, dc_u, dtheta_e, dtheta_n, dtheta_u); metres per metre / per radian.
    residuals_px : (n, 2) observed minus projected (u, v), pixels.
    sigma0 : a-posteriori standard deviation of unit weight, sqrt(v'Wv / (2n - 3));
        dimensionless, about 1 when ``sigma_px`` is right. With ``sigma_px=1`` it is
        the image noise in pixels and ``sigma_X = sigma0 * XDOP``.
    dop : {'XDOP', 'YDOP', 'ZDOP', 'PDOP'}: sqrt of the diagonal of (A'A)^-1 with unit
        weights, world axes, metres per pixel.
    ranges_m : (n,) distance from each projection centre to X, metres.
    intersection_angle_deg : the largest angle at X between any two rays, degrees.
    iterations : Gauss-Newton steps taken.
    """

    X: np.ndarray
    cov_image: np.ndarray
    cov_pose: np.ndarray
    cov_total: np.ndarray
    J_pose: np.ndarray
    residuals_px: np.ndarray
    sigma0: float
    dop: dict
    ranges_m: np.ndarray
    intersection_angle_deg: float
    iterations: int

    def __post_init__(self):
        n = self.residuals_px.shape[0]
        shapes = {"X": (3,), "cov_image": (3, 3), "cov_pose": (3, 3), "cov_total": (3, 3),
                  "J_pose": (3, 6 * n), "residuals_px": (n, 2), "ranges_m": (n,)}
        for name, shape in shapes.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise ValueError(f"Intersection.{name} has shape {value.shape}, expected {shape}")
            value.setflags(write=False)


def project(K, T_world_from_cam, X) -> np.ndarray:
    """Project one world point into n pinhole cameras.

    Parameters
    ----------
    K : (n, 3, 3) or (3, 3) intrinsics, pixels (skew allowed, last row (0, 0, 1)).
    T_world_from_cam : (n, 4, 4) camera poses, OpenCV camera axes (x right, y down, z forward).
    X : (3,) point in the world frame, metres.

    Returns
    -------
    (n, 2) undistorted pixel coordinates (u, v) = (column, row), centre of the
    top-left pixel at (0, 0).

    Raises
    ------
    DegenerateGeometry ('behind_camera') when X is not in front of every camera.
    """
    K, R, c = _cameras(K, T_world_from_cam)
    X = _array(X, "X", (3,))
    uv, z = _project(K, R, c, X)
    _require_in_front(z, "")
    return uv


def intersect(K, T_world_from_cam, uv_px, sigma_px=0.5, pose_covariance=None,
              min_angle_deg=1.0, max_iter=20) -> Intersection:
    """Least-squares forward intersection of n >= 2 rays.

    Parameters
    ----------
    K : (n, 3, 3) or (3, 3) pinhole intrinsics, pixels (skew allowed, last row (0, 0, 1)).
    T_world_from_cam : (n, 4, 4) camera poses in the world frame (ENU in practice), metres;
        OpenCV camera axes.
    uv_px : (n, 2) undistorted observations (u, v) = (column, row), pixels, centre of
        the top-left pixel at (0, 0).
    sigma_px : float or (n,) isotropic image noise per ray, pixels.
    pose_covariance : None or (6n, 6n) joint covariance of the pose perturbations
        (dc_e, dc_n, dc_u in metres, dtheta_e, dtheta_n, dtheta_u in radians, camera by
        camera; see the module docstring), so correlated cameras (a stereo rig) are allowed.
    min_angle_deg : refuse when the largest angle between two rays is smaller, degrees.
    max_iter : most Gauss-Newton steps.

    Returns
    -------
    Intersection

    Raises
    ------
    InvalidInput for wrong shapes, NaN/inf or impossible values (``field`` names which).
    DegenerateGeometry with code 'too_few_rays', 'behind_camera', 'parallel_rays' or
    'not_converged'.

    Notes
    -----
    Start: the point nearest to all rays (midpoint). Then Gauss-Newton with analytic
    Jacobians until the update is below max(1e-12 m, 256 eps * largest range / sin(ray
    angle)), the second term being the floating-point floor of the solution: rounding of
    the residuals moves X across the rays by ~eps * range, and along them 1 / sin(angle)
    times more (a long, narrow intersection otherwise cycles at ~1e-11 m and never meets a
    floor without that factor: 98 m, 0.33 deg, seen on the Karlsruhe drive). The problem is solved
    about the mean projection centre so large world coordinates lose no digits.
    """
    K, R, c = _cameras(K, T_world_from_cam)
    n = R.shape[0]
    uv = _array(uv_px, "uv_px", (n, 2))
    sigma = _sigma(sigma_px, n)
    S_pose = _pose_covariance(pose_covariance, n)
    if not np.isfinite(min_angle_deg) or min_angle_deg < 0:
        raise InvalidInput("min_angle_deg", "bad_value", f"must be >= 0, got {min_angle_deg}")
    w = np.repeat(1.0 / sigma**2, 2)

    origin = c.mean(axis=0)
    c_local = c - origin
    rays_cam = np.linalg.solve(K, np.column_stack([uv, np.ones(n)])[:, :, None])[:, :, 0]
    directions = np.einsum("nij,nj->ni", R, rays_cam)
    start_angle_deg = _max_angle_deg(directions)
    _require_wide(start_angle_deg, min_angle_deg, "between the observed rays")

    X = _midpoint(directions, c_local)
    _require_in_front(_project(K, R, c_local, X)[1], " at the linear start (the rays meet behind it)")
    X, iterations = _gauss_newton(K, R, c_local, uv, w, X, max_iter, start_angle_deg)

    uv_hat, z = _project(K, R, c_local, X)
    _require_in_front(z, " at the solution")
    angle_deg = _max_angle_deg(X - c_local)
    _require_wide(angle_deg, min_angle_deg, "at the solution")
    A = _jacobian_point(K, R, c_local, X, uv_hat, z)
    A2 = A.reshape(2 * n, 3)
    N = A2.T @ (w[:, None] * A2)
    cov_image = _sym(np.linalg.inv(N))
    B = _jacobian_pose(A, X - c_local)
    J_pose = -cov_image @ (A2.T * w) @ B
    cov_pose = np.zeros((3, 3)) if S_pose is None else _sym(J_pose @ S_pose @ J_pose.T)
    Q = np.linalg.inv(A2.T @ A2)
    dop = {"XDOP": float(np.sqrt(Q[0, 0])), "YDOP": float(np.sqrt(Q[1, 1])),
           "ZDOP": float(np.sqrt(Q[2, 2])), "PDOP": float(np.sqrt(np.trace(Q)))}
    v = uv - uv_hat
    return Intersection(
        X=X + origin, cov_image=cov_image, cov_pose=cov_pose, cov_total=cov_image + cov_pose,
        J_pose=J_pose, residuals_px=v, sigma0=float(np.sqrt(np.sum(w * v.ravel()**2) / (2 * n - 3))),
        dop=dop, ranges_m=np.linalg.norm(X - c_local, axis=1), intersection_angle_deg=angle_deg,
        iterations=iterations)


def _gauss_newton(K, R, c, uv, w, X, max_iter, angle_deg):
    """Iterate X <- X + (A'WA)^-1 A'W v until the step is negligible; (X, steps).

    Negligible: below max(1e-12 m, 256 eps range / sin(angle)), the floating-point floor of a point seen
    from ``c`` at the largest ray angle ``angle_deg`` (see :func:`intersect`).
    """
    stretch = 1.0 / max(np.sin(np.radians(min(angle_deg, 90.0))), 1e-6)
    def linearize(X, iteration):
        uv_hat, z = _project(K, R, c, X)
        _require_in_front(z, f" during Gauss-Newton step {iteration}")
        return _jacobian_point(K, R, c, X, uv_hat, z).reshape(-1, 3), (uv - uv_hat).ravel()

    def update(X, dX, iteration):
        X = X + dX
        return X, float(np.linalg.norm(dX)), max(1e-12, 256 * _EPS * stretch
                                                 * float(np.linalg.norm(X - c, axis=1).max()))

    result = gauss_newton(linearize, update, X, max_iter, weights=w, singular_code="parallel_rays",
                          singular_reason="the normal matrix A'WA is singular", step_unit="m")
    return result.state, result.iterations


def _project(K, R, c, X):
    """Pixels (n, 2) and depths z_cam (n,) of X in each camera."""
    p = np.einsum("nij,nj->ni", K, np.einsum("nkj,nk->nj", R, X - c))      # K R' (X - c), two plain products
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / z[:, None], z


def _jacobian_point(K, R, c, X, uv, z):
    """A_i = d uv_i / d X, (n, 2, 3): d(uv)/dp @ K @ R'."""
    n = z.shape[0]
    D = np.zeros((n, 2, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0 / z
    D[:, :, 2] = -uv / z[:, None]
    return (D @ K) @ R.transpose(0, 2, 1)


def _jacobian_pose(A, X_minus_c):
    """B (2n, 6n), block diagonal: camera i's block is [-A_i, A_i [X - c_i]_x]."""
    n = A.shape[0]
    B = np.zeros((2 * n, 6 * n))
    for i in range(n):
        B[2 * i:2 * i + 2, 6 * i:6 * i + 3] = -A[i]
        B[2 * i:2 * i + 2, 6 * i + 3:6 * i + 6] = A[i] @ skew(X_minus_c[i])
    return B


def _midpoint(directions, c):
    """The point nearest (least squares) to the lines c_i + s d_i."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    try:
        return np.linalg.solve(P.sum(axis=0), np.einsum("nij,nj->i", P, c))
    except np.linalg.LinAlgError:
        raise DegenerateGeometry("parallel_rays", "the rays are parallel: no nearest point") from None


def _max_angle_deg(vectors):
    """Largest angle between any two of the (n, 3) vectors, degrees."""
    u = vectors / np.sqrt((vectors * vectors).sum(axis=1))[:, None]
    i, j = _pairs(len(u))
    a, b = u[i], u[j]
    cross = a[:, _NEXT] * b[:, _PREV] - a[:, _PREV] * b[:, _NEXT]       # a x b, the products np.cross forms
    return float(np.degrees(np.arctan2(np.sqrt((cross * cross).sum(axis=1)), (a * b).sum(axis=1))).max())


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


@functools.lru_cache(maxsize=64)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j), i < j, of every pair of n rays (``np.triu_indices(n, 1)``, made once per n)."""
    i, j = np.triu_indices(n, 1)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def _require_in_front(z, where, subject="the point is behind camera {i}"):
    """DegenerateGeometry('behind_camera') unless every depth z (m) is positive; ``subject`` names the culprit."""
    if np.all(z > 0):
        return
    i = int(np.argmin(z))
    raise DegenerateGeometry("behind_camera", f"{subject.format(i=i)}{where}: z_cam = {z[i]:.6g} m")


def _require_wide(angle_deg, min_angle_deg, where):
    if not angle_deg >= min_angle_deg:
        raise DegenerateGeometry("parallel_rays", f"the largest angle {where} is {angle_deg:.3g} deg, "
                                                  f"below min_angle_deg = {min_angle_deg:g}")


def _sym(M):
    return 0.5 * (M + M.T)


def _array(value, field, shape):
    """A float copy of value with the given shape, refused if malformed or not finite."""
    a = np.array(value, dtype=float)
    if a.shape != shape:
        raise InvalidInput(field, "bad_shape", f"expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise InvalidInput(field, "not_finite", f"element {tuple(int(i) for i in bad)} is "
                                                f"{a[tuple(bad)]}; every value must be finite")
    return a


def _cameras(K, T_world_from_cam):
    """Validated (K (n,3,3), R_world_from_cam (n,3,3), c (n,3)) for n >= 2 cameras."""
    T = np.asarray(T_world_from_cam, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InvalidInput("T_world_from_cam", "bad_shape", f"expected shape (n, 4, 4), got {T.shape}")
    n = T.shape[0]
    if n < 2:
        raise DegenerateGeometry("too_few_rays", f"an intersection needs at least 2 rays, got {n}")
    T = _array(T, "T_world_from_cam", (n, 4, 4))
    K = np.asarray(K, dtype=float)
    K = _array(np.broadcast_to(K, (n, 3, 3)) if K.shape == (3, 3) else K, "K", (n, 3, 3))
    if not (np.abs(K[:, 2] - (0.0, 0.0, 1.0)).max() <= 1e-12 and np.all(K[:, 1, 0] == 0)
            and np.all(K[:, 0, 0] > 0) and np.all(K[:, 1, 1] > 0)):
        raise InvalidInput("K", "bad_value", "each K must be upper triangular with fx, fy > 0 "
                                             "and last row (0, 0, 1)")
    R = T[:, :3, :3]
    orthonormal_error = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()
    if (orthonormal_error > 1e-9 or np.any(np.linalg.det(R) <= 0)
            or not np.abs(T[:, 3] - (0.0, 0.0, 0.0, 1.0)).max() <= 1e-12):
        raise InvalidInput("T_world_from_cam", "bad_value", "each pose must be a rigid transform: "
                           f"a rotation (R'R - I max error {orthonormal_error:.3g}) and last row (0, 0, 0, 1)")
    return K, R, T[:, :3, 3]


def _sigma(sigma_px, n):
    s = np.asarray(sigma_px, dtype=float)
    s = _array(np.full(n, float(s)) if s.ndim == 0 else s, "sigma_px", (n,))
    if np.any(s <= 0):
        raise InvalidInput("sigma_px", "bad_value", f"must be > 0 pixels, got {s.min():g}")
    return s


def _pose_covariance(S, n):
    if S is None:
        return None
    S = _array(S, "pose_covariance", (6 * n, 6 * n))
    scale = max(float(np.abs(S).max()), np.finfo(float).tiny)
    if np.abs(S - S.T).max() > 1e-9 * scale:
        raise InvalidInput("pose_covariance", "bad_value", "must be symmetric")
    smallest = float(np.linalg.eigvalsh(S).min())
    if smallest < -1e-9 * scale:
        raise InvalidInput("pose_covariance", "bad_value",
                           f"must be positive semi-definite; smallest eigenvalue {smallest:.3g}")
    return S


def intersect_two_views(K1, T1_world_from_cam, uv1, K2, T2_world_from_cam, uv2, sigma_px=1.0, iterations=3):
    """Vectorised least-squares intersection of n points each seen once by two fixed cameras.

    The landmark builder's workhorse (thousands of stereo matches per pair): the same
    collinearity model as :func:`intersect`, solved for all points at once from the
    midpoint start with ``iterations`` Gauss-Newton steps, image noise only.

    Parameters: K1, K2 (3, 3) pixels; T*_world_from_cam (4, 4); uv1, uv2 (n, 2) undistorted
    pixels; sigma_px isotropic image noise, pixels.

    Returns (X (n, 3) metres in the world frame, covariance (n, 3, 3) sigma^2 (A'A)^-1 in m^2,
    residuals_px (n, 2, 2) observed minus projected per camera, angle_deg (n,) intersection
    angle, depth_m (n, 2) z in each camera). Points behind a camera keep their numbers; the
    caller drops them by ``depth_m``.
    """
    K = np.stack([_intrinsics_of(K1), _intrinsics_of(K2)])
    T = np.stack([np.asarray(T1_world_from_cam, float), np.asarray(T2_world_from_cam, float)])
    uv = np.stack([np.asarray(uv1, float).reshape(-1, 2), np.asarray(uv2, float).reshape(-1, 2)], axis=1)
    n = uv.shape[0]
    R, c = T[:, :3, :3], T[:, :3, 3]
    rays = np.einsum("kij,kjl,nkl->nki", R, np.linalg.inv(K), np.concatenate([uv, np.ones((n, 2, 1))], axis=2))
    d1, d2, w = rays[:, 0], rays[:, 1], c[0] - c[1]
    a, b, e = (d1 * d1).sum(1), (d1 * d2).sum(1), (d2 * d2).sum(1)
    p, q = (d1 * w).sum(1), (d2 * w).sum(1)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s, t = (b * q - e * p) / den, (a * q - b * p) / den
    X = 0.5 * (c[0] + s[:, None] * d1 + c[1] + t[:, None] * d2)
    X = np.where(np.isfinite(X), X, c[0] + d1)
    for _ in range(int(iterations) + 1):
        A, r, z = _two_view_design(K, R, c, X, uv)
        N = np.einsum("nji,njk->nik", A, A)
        with np.errstate(invalid="ignore"):
            step = np.linalg.solve(N + 1e-300 * np.eye(3), np.einsum("nji,nj->ni", A, r)[..., None])[..., 0]
        if _ == int(iterations):
            break
        X = X + np.where(np.isfinite(step), step, 0.0)
    sigma = float(sigma_px)
    cov = sigma ** 2 * np.linalg.pinv(N)
    va, vb = X - c[0], X - c[1]
    cos = np.clip((va * vb).sum(1) / (np.linalg.norm(va, axis=1) * np.linalg.norm(vb, axis=1)), -1.0, 1.0)
    return X, cov, r.reshape(n, 2, 2), np.degrees(np.arccos(cos)), z


def _intrinsics_of(K):
    return np.asarray(K, float).reshape(3, 3)


def _two_view_design(K, R, c, X, uv):
    """A (n, 4, 3) d uv / d X for both cameras, residuals (n, 4), depths (n, 2)."""
    p = np.einsum("kij,klj,nkl->nki", K, R, X[:, None, :] - c[None])
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = p[..., :2] / z[..., None]
    D = np.zeros(z.shape + (2, 3))
    D[..., 0, 0] = D[..., 1, 1] = 1.0 / z
    D[..., :, 2] = -proj / z[..., None]
    A = np.einsum("nkij,kjl,kml->nkim", D, K, R)
    return A.reshape(-1, 4, 3), (uv - proj).reshape(-1, 4), z
