"""The navigation factor of the drive bundle, and pose covariances between gtsam and mri3d.

Model. The GNSS/INS solution of exposure i is the true IMU pose P_i with a drive-wide bias
b = (b_t, b_theta) (ENU; metres, radians) plus white noise; mri3d formed
``G_i = P_nav_i @ M`` with the nominal mount ``M = T_imu_from_left``. The true mount is
``M_true = (Exp(d_beta) R_M, l_M + d_l)`` with the mount correction d = (d_l, d_beta) along
IMU axes (lever arm added, boresight a small rotation on the left: the error model of
``mri3d.pose.georeference``). With the left-camera pose X_i = T_enu_from_left (the unknown)::

    P_i      = X_i M_true^-1                                   true IMU pose
    P_nav_i  = (Exp(b_theta) R_P, t_P + b_t)                   attitude bias about the IMU,
                                                               position bias added (GNSS)
    G_hat_i  = P_nav_i M                                       predicted georeferenced pose
    r_i      = (t_hat - t_G,  Log(R_hat R_G'))                 (e, n, u, theta_e, theta_n, theta_u)

so r_i is already in mri3d's covariance convention and is whitened with G's stored 6 x 6
covariance as it is. The Jacobians are analytic (checked against central differences in the
tests), with X perturbed on gtsam's tangent (R Exp(w), t + R v).

Covariances. gtsam's Pose3 tangent is xi = (w, v), rotation first, in the BODY frame:
X' = X Exp(xi), so to first order dtheta_enu = R w and dc_enu = R v. mri3d orders
(dc, dtheta) in ENU. :func:`covariance_enu_from_tangent` and its inverse apply that map.
"""

from __future__ import annotations

import gtsam
import numpy as np

from mri3d.adjustment import so3


def _swap_rotate(R):
    """A (6, 6) with (dc, dtheta) = A (w, v): [[0, R], [R, 0]]."""
    A = np.zeros((6, 6))
    A[:3, 3:] = R
    A[3:, :3] = R
    return A


def covariance_enu_from_tangent(R_enu_from_body, cov_tangent) -> np.ndarray:
    """(6, 6) mri3d covariance (e, n, u, theta_e, theta_n, theta_u) of a pose whose gtsam Pose3
    tangent (w, v) (body frame, rotation first) has covariance ``cov_tangent`` (6, 6).

    ``R_enu_from_body`` (3, 3) is the pose's rotation. Exact to first order:
    dc = R v, dtheta = R w (left rotation in ENU).
    """
    A = _swap_rotate(np.asarray(R_enu_from_body, float))
    C = A @ np.asarray(cov_tangent, float) @ A.T
    return 0.5 * (C + C.T)


def covariance_tangent_from_enu(R_enu_from_body, cov_enu) -> np.ndarray:
    """The inverse of :func:`covariance_enu_from_tangent`: (w, v) = (R' dtheta, R' dc)."""
    A = _swap_rotate(np.asarray(R_enu_from_body, float).T)
    C = A @ np.asarray(cov_enu, float) @ A.T
    return 0.5 * (C + C.T)


def predicted_georeference(R_x, t_x, bias, mount_delta, T_imu_from_left):
    """(R, t) of G_hat = P_nav M for the left-camera pose (R_x, t_x), bias (6,) = (b_t, b_theta)
    in ENU and mount correction (6,) = (d_l, d_beta) along IMU axes (see the module docstring)."""
    R_m, l_m = T_imu_from_left[:3, :3], T_imu_from_left[:3, 3]
    R_p = R_x @ (so3.exp(mount_delta[3:]) @ R_m).T
    t_p = t_x - R_p @ (l_m + mount_delta[:3])
    R_nav = so3.exp(bias[3:]) @ R_p
    return R_nav @ R_m, t_p + bias[:3] + R_nav @ l_m


def navigation_residual(G, R_x, t_x, bias, mount_delta, T_imu_from_left) -> np.ndarray:
    """(6,) r = (t_hat - t_G, Log(R_hat R_G')) of one exposure, metres and radians."""
    R_hat, t_hat = predicted_georeference(R_x, t_x, bias, mount_delta, T_imu_from_left)
    return np.concatenate([t_hat - G[:3, 3], so3.log(R_hat @ G[:3, :3].T)])


def _left_jacobian(phi, inverse=False):
    """SO(3) left Jacobian J_l(phi) (Exp(phi + e) = Exp(J_l e) Exp(phi)), or its inverse."""
    W = so3.skew(phi)
    a = float(np.linalg.norm(phi))
    if a < 1e-5:
        return np.eye(3) - 0.5 * W + W @ W / 12.0 if inverse else np.eye(3) + 0.5 * W + W @ W / 6.0
    if inverse:
        return np.eye(3) - 0.5 * W + (1.0 / a**2 - (1.0 + np.cos(a)) / (2.0 * a * np.sin(a))) * W @ W
    return np.eye(3) + (1.0 - np.cos(a)) / a**2 * W + (a - np.sin(a)) / a**3 * W @ W


def navigation_jacobians(G, R_x, t_x, bias, mount_delta, T_imu_from_left, with_bias, with_mount):
    """Analytic Jacobians of :func:`navigation_residual`: (6, 6) w.r.t. X's gtsam tangent (w, v)
    (X' = (R Exp(w), t + R v)), then, when asked, w.r.t. the bias and the mount vectors.

    With E = Exp(b_theta), R_p = R_x (Exp(d_beta) R_M)', r_theta = Log(Q), a left perturbation
    Q' = Exp(delta) Q moves r_theta by J_l^-1(r_theta) delta; the columns follow from
    d(R a) = -[R a]x delta for R' = Exp(delta) R.
    """
    R_m, l_m = T_imu_from_left[:3, :3], T_imu_from_left[:3, 3]
    E = so3.exp(bias[3:])
    R_p = R_x @ (so3.exp(mount_delta[3:]) @ R_m).T
    a_true = R_p @ (l_m + mount_delta[:3])                   # true lever arm, ENU
    a_nom = E @ (R_p @ l_m)                                  # nominal lever arm on the biased attitude
    R_hat = E @ R_p @ R_m
    Jr = _left_jacobian(so3.log(R_hat @ G[:3, :3].T), inverse=True)
    C = so3.skew(a_true) - so3.skew(a_nom) @ E               # d r_t / d (left rotation of R_p)
    J_x = np.zeros((6, 6))
    J_x[:3, :3] = C @ R_x
    J_x[:3, 3:] = R_x
    J_x[3:, :3] = Jr @ E @ R_x
    out = [J_x]
    if with_bias:
        Jb = _left_jacobian(bias[3:])
        J_b = np.zeros((6, 6))
        J_b[:3, :3] = np.eye(3)
        J_b[:3, 3:] = -so3.skew(a_nom) @ Jb
        J_b[3:, 3:] = Jr @ Jb
        out.append(J_b)
    if with_mount:
        Jd = -R_p @ _left_jacobian(mount_delta[3:])             # left rotation of R_p per d_beta
        J_d = np.zeros((6, 6))
        J_d[:3, :3] = -R_p
        J_d[:3, 3:] = C @ Jd
        J_d[3:, 3:] = Jr @ E @ Jd
        out.append(J_d)
    return out


def navigation_factor(G, covariance, T_imu_from_left, pose_key, bias_key=None, mount_key=None):
    """A gtsam.CustomFactor on (X[, bias][, mount]) with residual :func:`navigation_residual` and the
    Jacobians of :func:`navigation_jacobians`, whitened by ``covariance`` (6, 6, mri3d convention).
    G and the mount are 4 x 4 (local ENU). One exposure's :func:`navigation_factors`."""
    return navigation_factors(np.asarray(G, float)[None], np.asarray(covariance, float)[None], T_imu_from_left,
                              [pose_key], bias_key, mount_key)[0]


def navigation_factors(G, covariance, T_imu_from_left, pose_keys, bias_key=None, mount_key=None):
    """The navigation factors of a drive: a list of gtsam.CustomFactor, factor i on
    (pose_keys[i][, bias][, mount]) as :func:`navigation_factor` with G[i] (N, 4, 4) and
    covariance[i] (N, 6, 6).

    gtsam calls each factor's Python callback once or twice per exposure and iteration; one
    exposure's algebra in numpy costs ~50-250 us of call overhead. So the factors share one
    evaluation (:class:`_NavigationBatch`): the first callback that finds its inputs changed reads
    every pose of the Values it was given and computes all N residuals and Jacobians at once; the
    others find theirs computed from bit-identical inputs (their pose, bias and mount) and return
    them. A callback whose inputs do not match always recomputes, so the cache cannot go stale.
    """
    batch = _NavigationBatch(np.asarray(G, float), T_imu_from_left, list(pose_keys), bias_key, mount_key)
    keys_extra = [k for k in (bias_key, mount_key) if k is not None]
    covariance = np.asarray(covariance, float)
    return [gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(np.array(covariance[i])), [k] + keys_extra,
                               batch.callback(i))
            for i, k in enumerate(batch.pose_keys)]


class _NavigationBatch:
    """Residuals and Jacobians of N navigation factors, evaluated together (see navigation_factors)."""

    def __init__(self, G, T_imu_from_left, pose_keys, bias_key, mount_key):
        M = np.array(T_imu_from_left, float)
        self.R_m, self.l_m = M[:3, :3].copy(), M[:3, 3].copy()
        self.R_m_R_GT = self.R_m @ np.transpose(G[:, :3, :3], (0, 2, 1))      # (N, 3, 3)
        self.t_G = G[:, :3, 3].copy()
        self.pose_keys, self.bias_key, self.mount_key = pose_keys, bias_key, mount_key
        n = len(pose_keys)
        self.inputs = [None] * n               # per factor: the bytes of (X, b, d) its entry was computed from
        self.r = np.zeros((n, 6))
        self.J = [np.zeros((n, 6, 6)) for _ in range(1 + (bias_key is not None) + (mount_key is not None))]

    def callback(self, i):
        pose_key, bias_key, mount_key = self.pose_keys[i], self.bias_key, self.mount_key

        def error(this, values, H):
            X = values.atPose3(pose_key).matrix()
            b = values.atVector(bias_key) if bias_key is not None else _ZERO6
            d = values.atVector(mount_key) if mount_key is not None else _ZERO6
            key = X.tobytes() + b.tobytes() + d.tobytes()
            if self.inputs[i] != key:
                self._evaluate(values, i, X, b, d)
            if H is not None:
                for k, J in enumerate(self.J):
                    H[k] = J[i]
            return self.r[i]

        return error

    def _evaluate(self, values, i, X, b, d):
        """Every factor's entry from ``values`` (only factor i's when some pose is missing from it)."""
        idx = np.arange(len(self.pose_keys))
        try:
            Xs = np.stack([values.atPose3(k).matrix() for k in self.pose_keys])
        except RuntimeError:                   # a Values without every pose: this factor alone
            idx, Xs = np.array([i]), X[None]
        r, J = _navigation_batch(Xs, b, d, self.R_m, self.l_m, self.R_m_R_GT[idx], self.t_G[idx],
                                 self.bias_key is not None, self.mount_key is not None)
        self.r[idx] = r
        for dst, src in zip(self.J, J):
            dst[idx] = src
        tail = b.tobytes() + d.tobytes()
        for k, Xk in zip(idx.tolist(), Xs):
            self.inputs[k] = Xk.tobytes() + tail


_ZERO6 = np.zeros(6)


def _navigation_batch(X, b, d, R_m, l_m, R_m_R_GT, t_G, with_b, with_d):
    """(N, 6) residuals and the list of (N, 6, 6) Jacobians (X[, b][, d]) of navigation_residual /
    navigation_jacobians, vectorised over N poses X (N, 4, 4) sharing b and d."""
    R_x, t_x = X[:, :3, :3], X[:, :3, 3]
    E, J_lb = so3.exp(b[3:]), _left_jacobian(b[3:])
    D, J_ld = so3.exp(d[3:]), _left_jacobian(d[3:])
    R_p = R_x @ (D @ R_m).T                                   # IMU attitude (true mount)
    a_true = R_p @ (l_m + d[:3])                              # true lever arm, ENU
    R_nav = E @ R_p                                           # biased attitude
    a_nom = R_nav @ l_m                                       # nominal lever arm on it
    r = np.empty((len(X), 6))
    r[:, :3] = t_x - a_true + a_nom + b[:3] - t_G
    r[:, 3:] = _log_batch(R_nav @ R_m_R_GT)
    Jr = _left_jacobian_inverse_batch(r[:, 3:])
    S_nom = so3.skew(a_nom)
    C = so3.skew(a_true) - S_nom @ E                       # d r_t / d (left rotation of R_p)
    JrE = Jr @ E
    J_x = np.zeros((len(X), 6, 6))
    J_x[:, :3, :3] = C @ R_x
    J_x[:, :3, 3:] = R_x
    J_x[:, 3:, :3] = JrE @ R_x
    out = [J_x]
    if with_b:
        J_b = np.zeros_like(J_x)
        J_b[:, :3, :3] = _I3
        J_b[:, :3, 3:] = -S_nom @ J_lb
        J_b[:, 3:, 3:] = Jr @ J_lb
        out.append(J_b)
    if with_d:
        Jd = -R_p @ J_ld                                      # left rotation of R_p per d_beta
        J_d = np.zeros_like(J_x)
        J_d[:, :3, :3] = -R_p
        J_d[:, :3, 3:] = C @ Jd
        J_d[:, 3:, 3:] = JrE @ Jd
        out.append(J_d)
    return r, out


# ---------- the factors' rotation algebra ------------------------------------------------------
# Batched over the exposures: so3.log and _left_jacobian(inverse=True) with the same formulas and branches,
# equal to rounding (not bit for bit); so3.skew is batched already.

_I3 = np.eye(3)


def _log_batch(R):
    """(N, 3) so3.log of (N, 3, 3) rotations (its branches; those past pi / 2 handed to it one by one)."""
    v = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    angle = np.arctan2(s, c)
    small = angle < 1e-4
    f = np.where(small, 1.0 + angle * angle / 6.0, angle / np.where(small, 1.0, s))
    out = v * f[:, None]
    for k in np.flatnonzero(~small & (c <= 0.0)):
        out[k] = so3.log(R[k])
    return out


def _left_jacobian_inverse_batch(phi):
    """(N, 3, 3) J_l^-1 of (N, 3) rotation vectors, as ``_left_jacobian(phi, inverse=True)``."""
    W = so3.skew(phi)
    a2 = np.einsum("ni,ni->n", phi, phi)
    small = a2 < 1e-10
    a = np.sqrt(np.where(small, 1.0, a2))
    coef = np.where(small, 1.0 / 12.0, 1.0 / np.where(small, 1.0, a2) - (1.0 + np.cos(a)) / (2.0 * a * np.sin(a)))
    return _I3 - 0.5 * W + coef[:, None, None] * (W @ W)
