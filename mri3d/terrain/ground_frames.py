"""Camera -> vehicle-fixed ground frame -> ENU (Rovira-Mas Eq. 1-3).

Frames (DESIGN.md):

- ``cam``: OpenCV camera, x right, y down, z forward (optical axis), origin
  at the camera's projection centre.
- ``ground``: vehicle-fixed ground frame, x forward, y left, z up, its axes
  parallel to the vehicle body axes (``imu``: x forward, y left, z up). Its
  origin is the body point a camera height straight below the camera along
  the body z axis: on the ground directly below the camera when the vehicle
  stands level on flat ground. It tilts with the vehicle.

Eq. 1, aerial camera looking straight down from a height ``D`` (m), image
top pointing ``heading_rad`` counter-clockwise (towards the left, +y) from
the vehicle's forward axis (heading 0: image top forward, image right to the
vehicle's right)::

    p_ground = Rz(heading) @ [[0, -1, 0], [-1, 0, 0], [0, 0, -1]] @ p_cam + (0, 0, D)

Eq. 2, ground camera at height ``h_c`` (m) on the vehicle's centre line,
looking forward and tilted down by ``phi`` from the horizontal
(0 < phi <= pi/2; phi = pi/2 is Eq. 1 with heading 0)::

    x_g =          - sin(phi) y_c + cos(phi) z_c
    y_g = -x_c
    z_g = h_c      - cos(phi) y_c - sin(phi) z_c

A point on the optical axis at range r lands at (r cos phi, 0, h_c - r sin phi);
the axis meets the ground (z_g = 0) at r = h_c / sin(phi), h_c / tan(phi) ahead.

Eq. 3, ground -> ENU: :func:`T_enu_from_ground`. The body frame of
:func:`mri3d.pose.georeference.mounting_from_rovira_mas` has its origin at the GPS
antenna, the camera ``d_gps`` ahead of it and ``h_gps`` below it (lever arm
``(d_gps, 0, -h_gps)``). The ground origin, ``h_c`` below the camera, is
therefore the body point ``(d_gps, 0, -(h_gps + h_c))``, and::

    T_enu_from_ground = T_enu_from_imu @ make_T(I, (d_gps, 0, -(h_gps + h_c)))
    T_enu_from_imu    = make_T(Rz(yaw) Ry(pitch) Rx(roll), e_gps)

so that ``T_enu_from_ground @ T_ground_from_cam == T_enu_from_imu @
T_imu_from_cam`` with ``T_imu_from_cam = mounting_from_rovira_mas(h_gps,
d_gps, R_ground_from_cam).T_imu_from_cam``. Note ``h_gps`` here is the
antenna's height above the *camera* (the README's reading); if a log gives
the antenna's height above the ground H_gps, pass ``h_gps_m = H_gps - h_c``.
Angles in radians; attitude as :func:`mri3d.frames.rotations.R_nav_from_imu_from_rpy`.
"""

from __future__ import annotations

import math

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.rotations import R_nav_from_imu_from_rpy, Rz, make_T

# Camera looking straight down, image top forward: cam x -> -y_g, cam y -> -x_g, cam z -> -z_g.
R_ground_from_cam_nadir = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _finite(value, field: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError("must be a number", field) from exc
    if not math.isfinite(x):
        raise InputError("must be a finite number", field)
    return x


def _positive(value, field: str) -> float:
    x = _finite(value, field)
    if x <= 0:
        raise InputError("must be greater than 0 (the camera must be above the ground)", field)
    return x


def R_ground_from_cam_inclined(phi_rad: float) -> np.ndarray:
    """(3, 3) rotation of a forward-looking camera tilted down by ``phi_rad`` (Eq. 2)."""
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    return np.array([[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]])


def T_ground_from_cam_aerial(D_m: float, heading_rad: float = 0.0) -> np.ndarray:
    """(4, 4) Eq. 1: camera looking straight down from ``D_m`` above the ground origin.

    ``heading_rad``: the image top's direction, counter-clockwise from the
    vehicle's forward axis (0: image top forward).
    """
    D = _positive(D_m, "D_m")
    heading = _finite(heading_rad, "heading_rad")
    return make_T(Rz(heading) @ R_ground_from_cam_nadir, np.array([0.0, 0.0, D]))


def T_ground_from_cam_inclined(h_c_m: float, phi_rad: float) -> np.ndarray:
    """(4, 4) Eq. 2: forward camera ``h_c_m`` above the ground origin, tilted down by ``phi_rad``.

    ``phi_rad`` must be in (0, pi/2]: at 0 or above the horizon the optical
    axis never meets the ground; beyond pi/2 the camera looks backwards.
    """
    h_c = _positive(h_c_m, "h_c_m")
    phi = _finite(phi_rad, "phi_rad")
    if not 0.0 < phi <= math.pi / 2:
        raise InputError("must be in (0, pi/2]: a camera tilted down from the horizontal, "
                         "or its optical axis never meets the ground ahead", "phi_rad")
    return make_T(R_ground_from_cam_inclined(phi), np.array([0.0, 0.0, h_c]))


def T_enu_from_ground(e_gps_enu, h_gps_m: float, d_gps_m: float, pitch_rad: float, roll_rad: float,
                      yaw_rad: float, h_c_m: float) -> np.ndarray:
    """(4, 4) Eq. 3: the vehicle-fixed ground frame in ENU.

    ``e_gps_enu`` (3,) antenna position in ENU; ``h_gps_m`` antenna height
    above the camera and ``d_gps_m`` camera distance ahead of the antenna
    (both along the body axes, as :func:`mounting_from_rovira_mas`);
    ``h_c_m`` camera height above the ground origin (``D`` for Eq. 1).
    The ground origin is the body point ``(d_gps, 0, -(h_gps + h_c))``.
    """
    e = np.asarray(e_gps_enu, dtype=float)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise InputError("must be three finite ENU coordinates (m)", "e_gps_enu")
    h_gps = _finite(h_gps_m, "h_gps_m")
    d_gps = _finite(d_gps_m, "d_gps_m")
    h_c = _positive(h_c_m, "h_c_m")
    R = R_nav_from_imu_from_rpy(_finite(roll_rad, "roll_rad"), _finite(pitch_rad, "pitch_rad"),
                                _finite(yaw_rad, "yaw_rad"))
    return make_T(R, e + R @ np.array([d_gps, 0.0, -(h_gps + h_c)]))


def transform_points(T_dst_from_src: np.ndarray, points_src) -> np.ndarray:
    """(N, 3) points mapped by a (4, 4) rigid transform: ``R @ p + t`` for each row."""
    p = np.asarray(points_src, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError("must be an (N, 3) array of points", "points")
    return p @ T_dst_from_src[:3, :3].T + T_dst_from_src[:3, 3]
