"""GNSS/INS trajectories: samples, quality gates and the IMU pose at any exposure time.

An INS reports roll, pitch and yaw against the local level frame *at the
vehicle*; the project's ENU frame is the tangent plane at the project origin.
The two differ by the rotation between the two tangent planes (meridian
convergence, about 1 mrad per 6 km), which is applied here:

    R_enu_from_imu = R_enu_from_ecef(origin) @ R_ecef_from_nav(vehicle) @ R_nav_from_imu(rpy)

Between samples the IMU position is interpolated linearly (ENU, equivalently
ECEF) and the attitude by quaternion SLERP. The 6x6 covariance of a pose is
ordered (e, n, u, theta_e, theta_n, theta_u): metres, and radians of a small
rotation in ENU applied on the left (``R_true = Exp(theta) @ R``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mri3d.errors import InputError, PoseRejected
from mri3d.frames.geodesy import LocalFrame, R_ecef_from_enu_at
from mri3d.frames.rotations import J_rotvec_from_rpy, R_nav_from_imu_from_rpy


@dataclass(frozen=True)
class Samples:
    """N GNSS/INS samples, arrays (N,) unless stated; heights ellipsoidal.

    ``sigma_enu_m`` (N, 3) and ``sigma_rpy_rad`` (N, 3) are 1-sigma
    accuracies; ``fix_quality`` follows NMEA GGA (0 invalid, 1 GPS, 2 DGPS,
    4 RTK fixed, 5 RTK float) or -1 where the source gives none.
    """

    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    sigma_enu_m: np.ndarray
    sigma_rpy_rad: np.ndarray
    fix_quality: np.ndarray
    num_sats: np.ndarray
    hdop: np.ndarray
    h_source_m: np.ndarray
    source_time: tuple[str, ...] = ()

    def __post_init__(self):
        n = len(self.t_s)
        if n < 2:
            raise InputError("a trajectory needs at least two samples", "trajectory")
        for name in ("lat_deg", "lon_deg", "h_m", "roll_rad", "pitch_rad", "yaw_rad", "t_s"):
            a = getattr(self, name)
            if a.shape != (n,):
                raise InputError(f"expected {n} values, got shape {a.shape}", f"trajectory.{name}")
            if not np.all(np.isfinite(a)):
                raise InputError("contains NaN or infinite values", f"trajectory.{name}")
        if np.any(np.diff(self.t_s) <= 0):
            raise InputError("sample times must increase strictly", "trajectory.t_s")
        for name in ("sigma_enu_m", "sigma_rpy_rad"):
            a = getattr(self, name)
            if a.shape != (n, 3) or not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise InputError("sigmas must be finite and positive, shape (N, 3)", f"trajectory.{name}")


@dataclass(frozen=True)
class Gates:
    """Thresholds a pose must pass; units in the names."""

    max_gap_s: float = 1.0
    max_sigma_h_m: float = 10.0
    min_fix_quality: int = 1
    min_num_sats: int = 4
    max_speed_mps: float = 70.0
    max_rotation_rate_deg_s: float = 90.0
    end_tolerance_s: float = 1e-6  # an exposure this close outside the first/last sample is taken at that sample


@dataclass(frozen=True)
class ImuPose:
    """The IMU pose at one time: ``x_enu = R_enu_from_imu @ x_imu + t_enu_from_imu``."""

    t_s: float
    R_enu_from_imu: np.ndarray
    t_enu_from_imu: np.ndarray
    covariance: np.ndarray  # (6, 6) in (e, n, u, theta_e, theta_n, theta_u)
    fix_quality: int
    sample_index: int  # the sample at or before t


@dataclass
class Trajectory:
    """Samples in a project's local frame, ready to be queried for poses."""

    samples: Samples
    frame: LocalFrame
    gates: Gates = field(default_factory=Gates)

    def __post_init__(self):
        s = self.samples
        self.t_enu = self.frame.enu_from_geodetic(s.lat_deg, s.lon_deg, s.h_m)
        R_enu_from_ecef = self.frame.R_ecef_from_enu.T
        self.R_enu_from_imu = np.empty((len(s.t_s), 3, 3))
        self.covariance = np.zeros((len(s.t_s), 6, 6))
        for i in range(len(s.t_s)):
            R_enu_from_nav = R_enu_from_ecef @ R_ecef_from_enu_at(s.lat_deg[i], s.lon_deg[i])
            R_nav_from_imu = R_nav_from_imu_from_rpy(s.roll_rad[i], s.pitch_rad[i], s.yaw_rad[i])
            self.R_enu_from_imu[i] = R_enu_from_nav @ R_nav_from_imu
            J_att = R_enu_from_nav @ J_rotvec_from_rpy(s.roll_rad[i], s.pitch_rad[i], s.yaw_rad[i])
            self.covariance[i, :3, :3] = R_enu_from_nav @ np.diag(s.sigma_enu_m[i] ** 2) @ R_enu_from_nav.T
            self.covariance[i, 3:, 3:] = J_att @ np.diag(s.sigma_rpy_rad[i] ** 2) @ J_att.T
        self._slerp = Slerp(s.t_s, Rotation.from_matrix(self.R_enu_from_imu))
        self._sample_reason = [self._sample_problem(i) for i in range(len(s.t_s))]

    def _sample_problem(self, i: int) -> tuple[str, str] | None:
        s, g = self.samples, self.gates
        if 0 <= s.fix_quality[i] < g.min_fix_quality:
            return "poor_fix", f"sample {i}: fix quality {s.fix_quality[i]} below {g.min_fix_quality}"
        if 0 <= s.num_sats[i] < g.min_num_sats:
            return "poor_fix", f"sample {i}: {s.num_sats[i]} satellites, fewer than {g.min_num_sats}"
        sigma_h = float(np.hypot(s.sigma_enu_m[i, 0], s.sigma_enu_m[i, 1]))
        if sigma_h > g.max_sigma_h_m:
            return "poor_fix", f"sample {i}: horizontal sigma {sigma_h:.2f} m above {g.max_sigma_h_m} m"
        return None

    def _segment_problem(self, i: int) -> tuple[str, str] | None:
        """Why the interval between samples i and i+1 cannot be interpolated, or None."""
        s, g = self.samples, self.gates
        dt = s.t_s[i + 1] - s.t_s[i]
        if dt > g.max_gap_s:
            return "trajectory_gap", f"samples {i} and {i + 1} are {dt:.3f} s apart (limit {g.max_gap_s} s)"
        for j in (i, i + 1):
            if self._sample_reason[j]:
                return self._sample_reason[j]
        speed = np.linalg.norm(self.t_enu[i + 1] - self.t_enu[i]) / dt
        if speed > g.max_speed_mps:
            return "position_jump", f"samples {i}-{i + 1} imply {speed:.1f} m/s (limit {g.max_speed_mps} m/s)"
        R_rel = self.R_enu_from_imu[i].T @ self.R_enu_from_imu[i + 1]
        rate = np.degrees(Rotation.from_matrix(R_rel).magnitude()) / dt
        if rate > g.max_rotation_rate_deg_s:
            return (
                "attitude_jump",
                f"samples {i}-{i + 1} turn at {rate:.0f} deg/s (limit {g.max_rotation_rate_deg_s} deg/s)",
            )
        return None

    def pose_at(self, t_s: float) -> ImuPose:
        """The interpolated IMU pose at ``t_s``; PoseRejected with a reason code if untrustworthy."""
        s, tol = self.samples, self.gates.end_tolerance_s
        if np.isfinite(t_s) and s.t_s[0] - tol <= t_s < s.t_s[0]:
            t_s = float(s.t_s[0])
        elif np.isfinite(t_s) and s.t_s[-1] < t_s <= s.t_s[-1] + tol:
            t_s = float(s.t_s[-1])
        if not np.isfinite(t_s) or t_s < s.t_s[0] or t_s > s.t_s[-1]:
            raise PoseRejected(
                "outside_trajectory", f"time {t_s!r} s is outside the trajectory [{s.t_s[0]}, {s.t_s[-1]}] s"
            )
        i = min(int(np.searchsorted(s.t_s, t_s, side="right")) - 1, len(s.t_s) - 2)
        problem = self._segment_problem(i)
        if problem:
            raise PoseRejected(*problem)
        w = (t_s - s.t_s[i]) / (s.t_s[i + 1] - s.t_s[i])
        if w == 0.0:
            R, t = self.R_enu_from_imu[i], self.t_enu[i]
        elif w == 1.0:
            R, t = self.R_enu_from_imu[i + 1], self.t_enu[i + 1]
        else:
            R = self._slerp([t_s]).as_matrix()[0]
            t = (1.0 - w) * self.t_enu[i] + w * self.t_enu[i + 1]
        cov = (1.0 - w) * self.covariance[i] + w * self.covariance[i + 1]
        quality = int(min(s.fix_quality[i], s.fix_quality[i + 1]))
        return ImuPose(float(t_s), R, t, cov, quality, i)


def _window(p: np.ndarray, i: int, baseline_m: float) -> tuple[int, int]:
    """Indices a <= i <= b, widened symmetrically until p[a] and p[b] lie baseline_m apart horizontally."""
    a = b = i
    while np.hypot(*(p[b, :2] - p[a, :2])) < baseline_m and (a > 0 or b < len(p) - 1):
        a, b = max(a - 1, 0), min(b + 1, len(p) - 1)
    return a, b


def with_track_attitude(samples: Samples, frame: LocalFrame, sigma_roll_rad: float = np.radians(3.0),
                        baseline_m: float = 5.0, sigma_relative_m: float = 0.05,
                        min_step_m: float = 0.5) -> Samples:
    """Samples whose yaw and pitch come from the GNSS track, roll set to 0 (Rovira-Mas).

    For a rig without a usable IMU: yaw is the heading of motion (0 = east,
    counter-clockwise) and pitch the slope (positive = front down), from the
    displacement between the samples around each one that lie ``baseline_m``
    apart, expressed in the local level frame at the sample. GNSS errors are
    strongly correlated over such short spans, so the sigmas follow from the
    *relative* position sigma ``sigma_relative_m`` over the distance:
    ``sqrt(2) sigma_relative / d``. Where the vehicle moved less than
    ``min_step_m`` the heading is unknown: the previous one is kept with a
    sigma of pi, so the covariance says plainly that the yaw is not known.
    """
    p = frame.enu_from_geodetic(samples.lat_deg, samples.lon_deg, samples.h_m)
    n = len(p)
    yaw, pitch = np.zeros(n), np.zeros(n)
    sigma = np.empty((n, 3))
    R_enu_from_ecef = frame.R_ecef_from_enu.T
    for i in range(n):
        a, b = _window(p, i, baseline_m)
        R_nav_from_enu = (R_enu_from_ecef @ R_ecef_from_enu_at(samples.lat_deg[i], samples.lon_deg[i])).T
        d = R_nav_from_enu @ (p[b] - p[a])
        horizontal = float(np.hypot(d[0], d[1]))
        if horizontal < min_step_m:
            yaw[i] = yaw[i - 1] if i else 0.0
            sigma[i] = [sigma_roll_rad, np.pi, np.pi]
            continue
        yaw[i] = np.arctan2(d[1], d[0])
        pitch[i] = -np.arctan2(d[2], horizontal)
        sigma_angle = min(np.sqrt(2.0) * sigma_relative_m / horizontal, np.pi)
        sigma[i] = [sigma_roll_rad, sigma_angle, sigma_angle]
    return Samples(
        t_s=samples.t_s, lat_deg=samples.lat_deg, lon_deg=samples.lon_deg, h_m=samples.h_m,
        roll_rad=np.zeros(n), pitch_rad=pitch, yaw_rad=yaw, sigma_enu_m=samples.sigma_enu_m,
        sigma_rpy_rad=sigma, fix_quality=samples.fix_quality, num_sats=samples.num_sats,
        hdop=samples.hdop, h_source_m=samples.h_source_m, source_time=samples.source_time,
    )
