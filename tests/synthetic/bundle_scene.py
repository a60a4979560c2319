"""A synthetic stereo drive for the bundle adjustment: truth, GNSS/INS poses with a bias, tie points.

A vehicle drives ``n_exposures`` stereo exposures ``spacing_m`` apart along a path whose heading
turns by ``turn_deg`` in total (0: a straight drive; the curvature rises and falls smoothly), on flat ground (z = 0 in a local frame placed
at ``origin_enu``), with a gentle roll/pitch sway. Landmarks lie on the ground and on two facades
~12-14 m either side of the path; each is tracked over up to ``max_track`` consecutive exposures
in which it is 4-40 m in front of a camera and inside the image.

Navigation: the true IMU pose P_i is biased as the model in ``mri3d.adjustment.bundle_navigation``
says (attitude ``Exp(bias_theta) R``, position ``t + bias_t``), composed with the *nominal*
mount, and then carries white noise drawn from its stated covariance (e, n, u, theta_e, theta_n,
theta_u; position added, rotation on the left in ENU). The true mount is the nominal one with a
boresight error (a left rotation in IMU axes) and a lever-arm error (IMU axes), as
``mri3d.pose.georeference`` models them. Pixels are exact projections plus N(0, sigma_px) noise
(``noise=False``: exact, but with the same stated sigmas).

Frames: ``enu`` world, ``imu`` x forward, y left, z up; ``cam`` OpenCV (x right, y down, z
forward). Pixels (u, v) = (column, row), top-left pixel centre at (0, 0). No mri3d import.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

WIDTH_PX, HEIGHT_PX = 1280, 720
K_LEFT = np.array([[800.0, 0.0, 640.0], [0.0, 800.0, 360.0], [0.0, 0.0, 1.0]])
K_RIGHT = np.array([[805.0, 0.0, 636.0], [0.0, 804.0, 362.0], [0.0, 0.0, 1.0]])
R_IMU_FROM_CAM_AXES = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # cam z = imu x


def rot(theta) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(theta, float)).as_matrix()


def make_T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@dataclass(frozen=True)
class BundleScene:
    """Truth and measurements of one synthetic drive (all ENU arrays in metres, angles radians)."""

    T_enu_from_left: np.ndarray        # (N, 4, 4) truth
    G_enu_from_left: np.ndarray        # (N, 4, 4) direct georeferencing with the nominal mount
    G_covariance: np.ndarray           # (N, 6, 6) stated white-noise covariance of G
    K_left: np.ndarray
    K_right: np.ndarray
    T_left_from_right: np.ndarray
    T_imu_from_left_nominal: np.ndarray
    T_imu_from_left_true: np.ndarray
    sigma_lever_arm_m: np.ndarray      # (3,) prior, IMU axes
    sigma_boresight_rad: np.ndarray    # (3,) prior, IMU axes
    lever_arm_error_m: np.ndarray      # (3,) truth, IMU axes
    boresight_error_rad: np.ndarray    # (3,) truth, IMU axes, left rotation
    bias_t_enu_m: np.ndarray           # (3,) truth
    bias_theta_enu_rad: np.ndarray     # (3,) truth
    landmarks_enu: np.ndarray          # (L, 3) truth
    exposure: np.ndarray               # (M,)
    camera: np.ndarray                 # (M,) 0 left, 1 right
    landmark: np.ndarray               # (M,)
    uv_px: np.ndarray                  # (M, 2) observed
    sigma_px: np.ndarray               # (M,) stated

    @property
    def T_enu_from_right(self) -> np.ndarray:
        return self.T_enu_from_left @ self.T_left_from_right


def _heading(s, length_m, turn_rad):
    """Heading (n,) at arc lengths s: straight, a turn whose curvature rises and falls as
    sin^2 over [0, length], straight again (a constant curvature would hide the forward lever arm)."""
    u = np.clip(np.asarray(s, float) / length_m, 0.0, 1.0)
    return turn_rad * (u - np.sin(2 * np.pi * u) / (2 * np.pi))


def _path(s, length_m, turn_rad):
    """Centre line (n, 3) at height 0 and heading (n,) at arc lengths s (n,), integrated on a 5 cm grid."""
    grid = np.arange(-20.0, length_m + 60.0, 0.05)
    h = _heading(grid, length_m, turn_rad)
    step = np.diff(grid)[:, None] * 0.5 * (np.c_[np.cos(h), np.sin(h)][1:] + np.c_[np.cos(h), np.sin(h)][:-1])
    xy = np.vstack([[0.0, 0.0], np.cumsum(step, axis=0)])
    xy -= np.array([np.interp(0.0, grid, xy[:, 0]), np.interp(0.0, grid, xy[:, 1])])
    s = np.asarray(s, float)
    centre = np.stack([np.interp(s, grid, xy[:, 0]), np.interp(s, grid, xy[:, 1]), np.zeros_like(s)], axis=1)
    return centre, _heading(s, length_m, turn_rad)


def project(K, T_enu_from_cam, X):
    """Pixels (n, 2) and depths (n,) of points X (n, 3) in one camera."""
    x = (X - T_enu_from_cam[:3, 3]) @ T_enu_from_cam[:3, :3]
    p = x @ K.T
    return p[:, :2] / p[:, 2:3], x[:, 2]


def make_bundle_scene(n_exposures=20, spacing_m=1.5, turn_deg=90.0, seed=0, noise=True, sigma_px=0.5,
                      sigma_position_m=(0.03, 0.03, 0.05), sigma_attitude_rad=np.radians((0.02, 0.02, 0.05)),
                      bias_t_enu_m=(0.2, -0.2, 0.1), bias_theta_enu_rad=np.radians((0.1, -0.1, 0.15)),
                      boresight_error_rad=np.radians(0.5) * np.array([0.48, 0.6, 0.64]),
                      lever_arm_error_m=(0.03, -0.02, 0.04), sigma_lever_arm_m=(0.05, 0.05, 0.05),
                      sigma_boresight_rad=np.radians((0.5, 0.5, 0.5)), landmarks_per_exposure=15, max_track=6,
                      origin_enu=(1200.0, -800.0, 35.0), heading0_rad=0.4) -> BundleScene:
    """A drive as the module docstring describes; bias and mount errors default to ~0.3 m, 0.2 deg
    and 0.5 deg, 5 cm; pass zeros for an unbiased drive."""
    rng = np.random.default_rng(seed)
    n = int(n_exposures)
    length = max((n - 1) * spacing_m, spacing_m)
    turn = np.radians(turn_deg)
    origin = np.asarray(origin_enu, float)
    R_heading0 = rot([0.0, 0.0, heading0_rad])

    # vehicle (IMU) truth: path, heading, sway; IMU 0.8 m above the ground
    s = np.arange(n) * spacing_m
    centre, heading = _path(s, length, turn)
    P = np.empty((n, 4, 4))
    for i in range(n):
        roll = np.radians(0.8) * np.sin(0.7 * i + 0.3)
        pitch = np.radians(0.6) * np.sin(0.45 * i + 1.1)
        R = R_heading0 @ Rotation.from_euler("ZYX", [heading[i], pitch, roll]).as_matrix()
        P[i] = make_T(R, origin + R_heading0 @ centre[i] + [0.0, 0.0, 0.8])

    # mount: nominal camera 1.2 m ahead, 0.25 m left, 0.7 m above the IMU, pitched 3 deg down
    R_imu_from_cam = R_IMU_FROM_CAM_AXES @ rot([np.radians(-3.0), 0.0, 0.0])
    M_nom = make_T(R_imu_from_cam, [1.2, 0.25, 0.7])
    dl, db = np.asarray(lever_arm_error_m, float), np.asarray(boresight_error_rad, float)
    M_true = make_T(rot(db) @ M_nom[:3, :3], M_nom[:3, 3] + dl)
    T_left_from_right = make_T(rot([0.0, np.radians(0.2), np.radians(0.1)]), [0.5, 0.003, -0.002])

    X = P @ M_true
    X_right = X @ T_left_from_right

    # navigation: bias on the IMU pose, nominal mount, then white noise at the stated covariance
    bt, bth = np.asarray(bias_t_enu_m, float), np.asarray(bias_theta_enu_rad, float)
    cov = np.diag(np.concatenate([np.asarray(sigma_position_m, float), np.asarray(sigma_attitude_rad, float)]) ** 2)
    G = np.empty_like(X)
    for i in range(n):
        P_nav = make_T(rot(bth) @ P[i, :3, :3], P[i, :3, 3] + bt)
        Gi = P_nav @ M_nom
        if noise:
            e = rng.multivariate_normal(np.zeros(6), cov)
            Gi = make_T(rot(e[3:]) @ Gi[:3, :3], Gi[:3, 3] + e[:3])
        G[i] = Gi

    # landmarks on the ground and on two facades along the path
    n_cand = int(landmarks_per_exposure * n * 3)
    sc = rng.uniform(-5.0, length + 45.0, n_cand)
    c_s, h_s = _path(sc, length, turn)
    left_normal = np.stack([-np.sin(h_s), np.cos(h_s), np.zeros_like(h_s)], axis=1)
    facade = rng.random(n_cand) < 0.4
    side = np.where(rng.random(n_cand) < 0.5, -1.0, 1.0)
    lateral = np.where(facade, side * rng.uniform(12.0, 14.0, n_cand), rng.uniform(-12.0, 12.0, n_cand))
    height = np.where(facade, rng.uniform(0.5, 10.0, n_cand), 0.0)
    Lc = origin + (c_s + lateral[:, None] * left_normal + height[:, None] * [0.0, 0.0, 1.0]) @ R_heading0.T

    visible = np.zeros((n_cand, n, 2), bool)
    uv_true = np.zeros((n_cand, n, 2, 2))
    for i in range(n):
        for c, (K, T) in enumerate(((K_LEFT, X[i]), (K_RIGHT, X_right[i]))):
            uv, z = project(K, T, Lc)
            uv_true[:, i, c] = uv
            visible[:, i, c] = ((z > 4.0) & (z < 40.0) & (uv[:, 0] > 0) & (uv[:, 0] < WIDTH_PX - 1)
                                & (uv[:, 1] > 0) & (uv[:, 1] < HEIGHT_PX - 1))

    exposure, camera, landmark, uv_obs = [], [], [], []
    kept = []
    for j in range(n_cand):
        seen = np.flatnonzero(visible[j].any(axis=1))
        if seen.size < 2:
            continue
        start = seen[rng.integers(0, max(1, seen.size - 1))]
        window = [i for i in seen if start <= i < start + max_track]
        if len(window) < 2 or len(kept) >= landmarks_per_exposure * n:
            continue
        lj = len(kept)
        kept.append(j)
        for i in window:
            for c in (0, 1):
                if visible[j, i, c]:
                    exposure.append(i)
                    camera.append(c)
                    landmark.append(lj)
                    uv_obs.append(uv_true[j, i, c])
    uv_obs = np.array(uv_obs)
    if noise:
        uv_obs = uv_obs + rng.normal(0.0, sigma_px, uv_obs.shape)
    m = len(exposure)
    return BundleScene(
        T_enu_from_left=X, G_enu_from_left=G, G_covariance=np.repeat(cov[None], n, axis=0),
        K_left=K_LEFT.copy(), K_right=K_RIGHT.copy(), T_left_from_right=T_left_from_right,
        T_imu_from_left_nominal=M_nom, T_imu_from_left_true=M_true,
        sigma_lever_arm_m=np.asarray(sigma_lever_arm_m, float), sigma_boresight_rad=np.asarray(sigma_boresight_rad, float),
        lever_arm_error_m=dl, boresight_error_rad=db, bias_t_enu_m=bt, bias_theta_enu_rad=bth,
        landmarks_enu=Lc[kept], exposure=np.array(exposure, int), camera=np.array(camera, int),
        landmark=np.array(landmark, int), uv_px=uv_obs, sigma_px=np.full(m, float(sigma_px)))
