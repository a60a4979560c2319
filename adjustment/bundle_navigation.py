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
    """A gtsam.CustomFactor on (X[, bias][, mount]) with residual :func:`navigation_residual`,
    whitened by ``covariance`` (6, 6, mri3d convention). G and the mount are 4 x 4 (local ENU)."""
    G = np.array(G, float)
    M = np.array(T_imu_from_left, float)
    keys = [pose_key] + [k for k in (bias_key, mount_key) if k is not None]
    zero = np.zeros(6)

    def error(this, values, H):
        X = values.atPose3(pose_key).matrix()
        b = values.atVector(bias_key) if bias_key is not None else zero
        d = values.atVector(mount_key) if mount_key is not None else zero
        R_x, t_x = X[:3, :3], X[:3, 3]
        if H is not None:
            for k, J in enumerate(navigation_jacobians(G, R_x, t_x, b, d, M, bias_key is not None,
                                                       mount_key is not None)):
                H[k] = J
        return navigation_residual(G, R_x, t_x, b, d, M)

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(np.array(covariance, float)), keys, error)
