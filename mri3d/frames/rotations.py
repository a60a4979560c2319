"""Rotations: roll/pitch/yaw, omega/phi/kappa, quaternions and rigid transforms.

Conventions (README "Conventions"):

- ``R_nav_from_imu_from_rpy(roll, pitch, yaw) = Rz(yaw) @ Ry(pitch) @ Rx(roll)``
  maps vectors of the IMU body frame (x forward, y left, z up) into the local
  level frame (east, north, up) at the vehicle: KITTI devkit convertOxtsToPose.
  Roll positive = left side up, pitch positive = front down, yaw 0 = east,
  positive counter-clockwise.
- Omega, phi, kappa (photogrammetry, Kraus): ``R_enu_from_photo = Rx(omega)
  @ Ry(phi) @ Rz(kappa)``, where the photo frame is the camera with x right,
  y up and z backwards (``photo = diag(1, -1, -1) cam``). An aerial camera
  looking straight down with its image top towards north has
  omega = phi = kappa = 0.

All angles are radians.
"""

from __future__ import annotations

import math

import numpy as np

R_cam_from_photo = np.diag([1.0, -1.0, -1.0])


def Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def Ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_nav_from_imu_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) body-to-local-level rotation, ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return Rz(yaw) @ Ry(pitch) @ Rx(roll)


GIMBAL_LOCK_COS = 1e-9
"""Below this cosine of the middle angle the first and third angles are not separable: the third is set to 0
(what ``scipy.spatial.transform.Rotation.as_euler`` does, without its warning)."""


def rpy_from_R_nav_from_imu(R_nav_from_imu: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`R_nav_from_imu_from_rpy`: (roll, pitch, yaw) in radians, pitch in [-pi/2, pi/2].

    Closed form (not scipy's Rotation: importing scipy.spatial costs a command line ~0.3 s); at pitch
    +-90 deg roll is 0 and yaw takes the whole turn about the vertical.
    """
    R = np.asarray(R_nav_from_imu, dtype=float)
    cos_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cos_pitch)
    if cos_pitch < GIMBAL_LOCK_COS:
        return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def opk_from_R_enu_from_cam(R_enu_from_cam: np.ndarray) -> tuple[float, float, float]:
    """(omega, phi, kappa) in radians of ``R_enu_from_photo = Rx(w) Ry(p) Rz(k)``, phi in [-pi/2, pi/2]; at
    phi +-90 deg kappa is 0."""
    R = np.asarray(R_enu_from_cam, dtype=float) @ R_cam_from_photo
    cos_phi = math.hypot(R[0, 0], R[0, 1])
    phi = math.atan2(R[0, 2], cos_phi)
    if cos_phi < GIMBAL_LOCK_COS:
        return math.atan2(R[2, 1], R[1, 1]), phi, 0.0
    return math.atan2(-R[1, 2], R[2, 2]), phi, math.atan2(-R[0, 1], R[0, 0])


def R_enu_from_cam_from_opk(omega: float, phi: float, kappa: float) -> np.ndarray:
    """Inverse of :func:`opk_from_R_enu_from_cam`."""
    return Rx(omega) @ Ry(phi) @ Rz(kappa) @ R_cam_from_photo


def J_rotvec_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) Jacobian of the nav-frame small rotation w.r.t. (roll, pitch, yaw).

    For ``R = Rz(y) Ry(p) Rx(r)`` a change (dr, dp, dy) rotates the body by
    ``delta_theta = Rz Ry e_x dr + Rz e_y dp + e_z dy`` (left perturbation,
    ``R + dR = Exp(delta_theta) R``, delta_theta in the nav frame).
    """
    e = np.eye(3)
    return np.column_stack([Rz(yaw) @ Ry(pitch) @ e[0], Rz(yaw) @ e[1], e[2]])


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T_a_from_b: np.ndarray) -> np.ndarray:
    """Rigid inverse: returns ``T_b_from_a``."""
    R = T_a_from_b[:3, :3]
    return make_T(R.T, -R.T @ T_a_from_b[:3, 3])


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The proper rotation closest to ``R`` in the Frobenius norm (SVD); for calibration files printed
    to 7 digits, whose matrices are orthonormal only to ~1e-7."""
    U, _, Vt = np.linalg.svd(np.asarray(R, float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def with_nearest_rotation(T: np.ndarray) -> np.ndarray:
    """A (4, 4) rigid transform whose rotation block is made exactly orthonormal."""
    out = np.array(T, dtype=float, copy=True)
    out[:3, :3] = nearest_rotation(out[:3, :3])
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """True for a finite proper orthonormal (3, 3) matrix."""
    R = np.asarray(R, dtype=float)
    return (
        R.shape == (3, 3)
        and bool(np.all(np.isfinite(R)))
        and bool(np.allclose(R.T @ R, np.eye(3), atol=tol))
        and abs(np.linalg.det(R) - 1.0) < tol
    )
