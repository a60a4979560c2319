"""Direct georeferencing: camera poses from IMU poses, lever arm and boresight.

Liu et al., Eq. 1-2: a point p seen by camera s maps into the mapping frame m as

    r_p^m = r_imu^m(t) + R_imu^m(t) (r_imu/s + mu R_s^imu r_p^s)

with the lever arm ``r_imu/s`` (the camera centre in the IMU frame) and the
boresight ``R_s^imu``. In this code's names ``R_imu^m = R_enu_from_imu``,
``R_s^imu = R_imu_from_cam``, ``r_imu/s = t_imu_from_cam``, so the camera pose
is ``T_enu_from_cam = T_enu_from_imu @ T_imu_from_cam``. Rovira-Mas Eq. 3 is the
same transform with the GPS antenna as the body origin (see
:func:`mounting_from_rovira_mas`).

The 6x6 covariance (e, n, u, theta_e, theta_n, theta_u) of the camera pose is
propagated to first order from the IMU pose covariance and the lever-arm and
boresight sigmas (both given in the IMU frame; the boresight error is a small
rotation applied on the left of ``R_imu_from_cam``):

    d t_cam     = d t_imu - [R_enu_from_imu l]x d theta_imu + R_enu_from_imu d l
    d theta_cam = d theta_imu + R_enu_from_imu d beta
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.rotations import is_rotation, make_T, skew, with_nearest_rotation
from mri3d.pose.trajectory import ImuPose


@dataclass(frozen=True)
class Mounting:
    """How a camera sits on the IMU: ``T_imu_from_cam`` and its 1-sigma uncertainties.

    ``sigma_lever_arm_m`` (3,) metres and ``sigma_boresight_rad`` (3,) radians,
    both along the IMU axes.
    """

    T_imu_from_cam: np.ndarray
    sigma_lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sigma_boresight_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        T = np.asarray(self.T_imu_from_cam, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not is_rotation(T[:3, :3]):
            raise InputError("must be a 4x4 rigid transform with a proper rotation", "T_imu_from_cam")
        object.__setattr__(self, "T_imu_from_cam", with_nearest_rotation(T))  # exact rigid from here on
        for name in ("sigma_lever_arm_m", "sigma_boresight_rad"):
            a = np.asarray(getattr(self, name), float)
            if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0):
                raise InputError("must be three finite, non-negative sigmas", name)


@dataclass(frozen=True)
class CameraPose:
    """A camera's pose in ENU with its (6, 6) covariance (e, n, u, theta_e, theta_n, theta_u)."""

    T_enu_from_cam: np.ndarray
    covariance: np.ndarray


def camera_pose(imu: ImuPose, mounting: Mounting) -> CameraPose:
    """Liu Eq. 1-2: ``T_enu_from_cam = T_enu_from_imu @ T_imu_from_cam`` with propagated covariance."""
    T_enu_from_imu = make_T(imu.R_enu_from_imu, imu.t_enu_from_imu)
    T_enu_from_cam = T_enu_from_imu @ mounting.T_imu_from_cam
    R = imu.R_enu_from_imu
    lever_enu = R @ mounting.T_imu_from_cam[:3, 3]
    J = np.zeros((6, 12))  # columns: d t_imu, d theta_imu, d lever arm, d boresight
    J[:3, :3] = np.eye(3)
    J[:3, 3:6] = -skew(lever_enu)
    J[:3, 6:9] = R
    J[3:, 3:6] = np.eye(3)
    J[3:, 9:12] = R
    cov_in = np.zeros((12, 12))
    cov_in[:6, :6] = imu.covariance
    cov_in[6:9, 6:9] = np.diag(np.asarray(mounting.sigma_lever_arm_m, float) ** 2)
    cov_in[9:, 9:] = np.diag(np.asarray(mounting.sigma_boresight_rad, float) ** 2)
    cov = J @ cov_in @ J.T
    return CameraPose(T_enu_from_cam, 0.5 * (cov + cov.T))


def mounting_from_rovira_mas(h_gps_m: float, d_gps_m: float, R_body_from_cam: np.ndarray, **sigmas) -> Mounting:
    """Rovira-Mas Eq. 3 as a mounting: the body origin is the GPS antenna.

    The camera sits ``d_gps_m`` ahead of the antenna (along body x, forward)
    and ``h_gps_m`` below it (along body z, up): lever arm
    ``(d_gps, 0, -h_gps)``. Pitch, roll and yaw of the vehicle then rotate it
    exactly as Liu's lever arm.
    """
    return Mounting(make_T(np.asarray(R_body_from_cam, float), np.array([d_gps_m, 0.0, -h_gps_m])), **sigmas)
