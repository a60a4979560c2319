"""Trajectory interpolation, gates and the local-level correction; direct georeferencing by hand."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri3d.errors import PoseRejected
from mri3d.frames.geodesy import LocalFrame, R_ecef_from_enu_at
from mri3d.frames.rotations import R_nav_from_imu_from_rpy, make_T
from mri3d.pose.georeference import Mounting, camera_pose, mounting_from_rovira_mas
from mri3d.pose.trajectory import Gates, ImuPose, Samples, Trajectory, with_track_attitude

LAT0, LON0, H0 = 49.0, 8.4, 160.0


def make_samples(n=5, dt=0.1, yaw=None, lat=None, lon=None, t0=1000.0, fix=4, sats=10):
    t = t0 + dt * np.arange(n)
    lat = np.full(n, LAT0) + 1e-5 * np.arange(n) if lat is None else np.asarray(lat, float)
    lon = np.full(n, LON0) + 2e-5 * np.arange(n) if lon is None else np.asarray(lon, float)
    yaw = np.linspace(0.1, 0.2, n) if yaw is None else np.asarray(yaw, float)
    return Samples(t_s=t, lat_deg=lat, lon_deg=lon, h_m=np.full(n, H0), roll_rad=np.full(n, 0.01),
                   pitch_rad=np.full(n, -0.02), yaw_rad=yaw, sigma_enu_m=np.full((n, 3), 0.05),
                   sigma_rpy_rad=np.full((n, 3), 1e-3), fix_quality=np.full(n, fix), num_sats=np.full(n, sats),
                   hdop=np.full(n, 0.9), h_source_m=np.full(n, H0))


def test_pose_at_a_sample_is_the_sample_with_local_level_correction():
    s = make_samples(lat=[49.0, 49.0, 49.0, 49.0, 49.0], lon=[8.4, 8.45, 8.5, 8.55, 8.6], yaw=np.zeros(5))
    frame = LocalFrame(LAT0, LON0, H0)
    traj = Trajectory(s, frame, Gates(max_speed_mps=1e6))
    pose = traj.pose_at(s.t_s[3])
    R_expected = frame.R_ecef_from_enu.T @ R_ecef_from_enu_at(49.0, 8.55) @ R_nav_from_imu_from_rpy(0.01, -0.02, 0.0)
    np.testing.assert_allclose(pose.R_enu_from_imu, R_expected, atol=1e-15)
    # ~11 km east of the origin the local north is turned by the meridian convergence
    # gamma = dlon * sin(lat) = 0.15 deg * sin(49 deg) ~ 1.98 mrad, about the up axis.
    turn = Rotation.from_matrix(pose.R_enu_from_imu @ R_nav_from_imu_from_rpy(0.01, -0.02, 0.0).T).as_rotvec()
    assert turn[2] == pytest.approx(np.radians(0.15) * np.sin(np.radians(49.0)), rel=2e-3)
    np.testing.assert_allclose(pose.t_enu_from_imu, frame.enu_from_geodetic(49.0, 8.55, H0)[0], atol=1e-9)


def test_interpolation_linear_position_and_slerp_across_yaw_wrap():
    yaw = [np.radians(178.0), np.radians(-178.0), np.radians(-174.0)]  # crosses +-180 deg
    s = make_samples(n=3, yaw=yaw)
    traj = Trajectory(s, LocalFrame(LAT0, LON0, H0))
    t = s.t_s[0] + 0.025  # a quarter of the way
    pose = traj.pose_at(t)
    R_local = LocalFrame(LAT0, LON0, H0).R_ecef_from_enu.T @ R_ecef_from_enu_at(s.lat_deg[0], s.lon_deg[0])
    # The nav-frame yaw a quarter of the way from 178 to 182 (= -178) deg is 179 deg, not -1 deg.
    R_nav = (R_local.T @ pose.R_enu_from_imu)
    _, _, y = Rotation.from_matrix(R_nav).as_euler("ZYX")[::-1]
    # local-level frames of samples 0 and 1 differ by micro-radians; compare at 1e-5 rad
    assert np.degrees(y) == pytest.approx(179.0, abs=1e-3)
    expected_t = 0.75 * traj.t_enu[0] + 0.25 * traj.t_enu[1]
    np.testing.assert_allclose(pose.t_enu_from_imu, expected_t, atol=1e-12)


def test_gates_refuse_with_reasons():
    s = make_samples(n=4)
    traj = Trajectory(s, LocalFrame(LAT0, LON0, H0))
    with pytest.raises(PoseRejected) as e:
        traj.pose_at(s.t_s[0] - 0.01)
    assert e.value.code == "outside_trajectory"
    with pytest.raises(PoseRejected) as e:
        traj.pose_at(s.t_s[-1] + 0.01)
    assert e.value.code == "outside_trajectory"
    gap = make_samples(n=4)
    gap = Samples(**{**gap.__dict__, "t_s": np.array([0.0, 0.1, 2.0, 2.1])})
    traj = Trajectory(gap, LocalFrame(LAT0, LON0, H0), Gates(max_gap_s=0.5))
    assert traj.pose_at(0.05).t_s == 0.05
    with pytest.raises(PoseRejected) as e:
        traj.pose_at(1.0)
    assert e.value.code == "trajectory_gap"
    bad_fix = Samples(**{**s.__dict__, "fix_quality": np.array([4, 0, 4, 4])})
    with pytest.raises(PoseRejected) as e:
        Trajectory(bad_fix, LocalFrame(LAT0, LON0, H0)).pose_at(s.t_s[0] + 0.05)
    assert e.value.code == "poor_fix"
    assert Trajectory(bad_fix, LocalFrame(LAT0, LON0, H0)).pose_at(s.t_s[2] + 0.05)
    jump_yaw = Samples(**{**s.__dict__, "yaw_rad": np.array([0.1, 0.1, 2.1, 2.1])})  # Karlsruhe's 2 rad jump
    with pytest.raises(PoseRejected) as e:
        Trajectory(jump_yaw, LocalFrame(LAT0, LON0, H0)).pose_at(s.t_s[1] + 0.05)
    assert e.value.code == "attitude_jump"
    jump_pos = Samples(**{**s.__dict__, "lat_deg": np.array([49.0, 49.0, 49.01, 49.01])})  # 1.1 km in 0.1 s
    with pytest.raises(PoseRejected) as e:
        Trajectory(jump_pos, LocalFrame(LAT0, LON0, H0)).pose_at(s.t_s[1] + 0.05)
    assert e.value.code == "position_jump"


def _Rx(a):
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_liu_equation_by_hand():
    """r_p^m = r_imu^m + R_imu^m (r_imu/s + mu R_s^imu r_p^s), element by element."""
    r, p, y = 0.02, -0.03, 1.1
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R_imu_m = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    r_imu_m = np.array([10.0, -5.0, 2.0])
    lever = np.array([1.5, -0.3, 0.8])           # r_imu/s: camera centre in the IMU frame
    R_s_imu = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]) @ _Rx(0.01)  # forward camera, 0.01 rad boresight
    mu, r_p_s = 2.0, np.array([0.3, -0.2, 1.0])
    by_hand = np.array([r_imu_m[i] + sum(R_imu_m[i, j] * (lever[j] + mu * sum(R_s_imu[j, k] * r_p_s[k]
                                                                          for k in range(3))) for j in range(3))
                        for i in range(3)])
    imu = ImuPose(0.0, R_nav_from_imu_from_rpy(r, p, y), r_imu_m, np.zeros((6, 6)), 4, 0)
    pose = camera_pose(imu, Mounting(make_T(R_s_imu, lever)))
    np.testing.assert_allclose(pose.T_enu_from_cam @ [*(mu * r_p_s), 1.0], [*by_hand, 1.0], atol=1e-12)


def test_rovira_mas_equation_3_by_hand():
    """Camera position from the GPS antenna: E = E_gps + R (d_gps, 0, -h_gps) and a ground point likewise."""
    pitch, roll, yaw = 0.05, -0.02, 0.7
    h_gps, d_gps = 2.1, 0.6
    e_gps = np.array([100.0, 200.0, 50.0])
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                  [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                  [-sp, cp * sr, cp * cr]])
    cam_by_hand = [e_gps[i] + R[i, 0] * d_gps + R[i, 2] * (-h_gps) for i in range(3)]
    R_body_from_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    m = mounting_from_rovira_mas(h_gps, d_gps, R_body_from_cam)
    imu = ImuPose(0.0, R_nav_from_imu_from_rpy(roll, pitch, yaw), e_gps, np.zeros((6, 6)), 4, 0)
    pose = camera_pose(imu, m)
    np.testing.assert_allclose(pose.T_enu_from_cam[:3, 3], cam_by_hand, atol=1e-12)
    # A point 8 m ahead of the camera, 1.5 m below its axis (camera coordinates x right, y down, z forward).
    p_cam = np.array([0.0, 1.5, 8.0])
    ground_by_hand = np.array(cam_by_hand) + R @ np.array([p_cam[2], -p_cam[0], -p_cam[1]])
    np.testing.assert_allclose((pose.T_enu_from_cam @ [*p_cam, 1])[:3], ground_by_hand, atol=1e-12)


def test_camera_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    R = R_nav_from_imu_from_rpy(0.1, -0.05, 0.8)
    t = np.array([5.0, 6.0, 7.0])
    cov_imu = np.diag([0.02, 0.03, 0.05, 1e-3, 2e-3, 3e-3]) ** 2
    lever = np.array([2.0, 0.5, -1.0])
    m = Mounting(make_T(np.eye(3), lever), np.array([0.01, 0.02, 0.03]), np.array([1e-3, 2e-3, 5e-4]))
    pose = camera_pose(ImuPose(0.0, R, t, cov_imu, 4, 0), m)
    n = 40_000
    errs = np.empty((n, 6))
    for k in range(n):
        d = rng.multivariate_normal(np.zeros(6), cov_imu)
        dl = rng.normal(0, m.sigma_lever_arm_m)
        db = rng.normal(0, m.sigma_boresight_rad)
        R_true = Rotation.from_rotvec(d[3:]).as_matrix() @ R
        B_true = Rotation.from_rotvec(db).as_matrix()
        c = t + d[:3] + R_true @ (lever + dl)
        Rc = R_true @ B_true
        errs[k, :3] = c - pose.T_enu_from_cam[:3, 3]
        errs[k, 3:] = Rotation.from_matrix(Rc @ pose.T_enu_from_cam[:3, :3].T).as_rotvec()
    mc = np.cov(errs.T)
    sig_pred, sig_mc = np.sqrt(np.diag(pose.covariance)), np.sqrt(np.diag(mc))
    np.testing.assert_allclose(sig_mc, sig_pred, rtol=0.03)  # 40k draws: sampling error of a sigma ~0.4 %
    # the lever-arm coupling: each cross term within 4 standard errors sqrt(var_a var_b / n) of the prediction
    var = np.diag(pose.covariance)
    standard_error = np.sqrt(np.outer(var[:3], var[3:]) / n)
    assert np.all(np.abs(mc[:3, 3:] - pose.covariance[:3, 3:]) < 4 * standard_error)
    assert np.max(np.abs(pose.covariance[:3, 3:])) > 10 * np.max(standard_error)  # the coupling is really there


def test_track_attitude_recovers_heading_and_slope():
    n = 30
    frame = LocalFrame(LAT0, LON0, H0)
    heading = np.radians(30.0)
    enu = np.column_stack([np.arange(n) * np.cos(heading), np.arange(n) * np.sin(heading), 0.02 * np.arange(n)])
    geo = frame.geodetic_from_enu(enu)
    s = make_samples(n=n, lat=geo[:, 0], lon=geo[:, 1])
    s = Samples(**{**s.__dict__, "h_m": geo[:, 2]})
    out = with_track_attitude(s, frame)
    np.testing.assert_allclose(out.yaw_rad, heading, atol=2e-5)  # local-level vs ENU axes differ by < 1e-5 rad
    np.testing.assert_allclose(out.pitch_rad, -np.arctan(0.02), atol=2e-5)
    assert np.all(out.roll_rad == 0)
    # sigma = sqrt(2) * 0.05 m / ~5 m
    assert 0.010 < out.sigma_rpy_rad[n // 2, 2] < 0.0145


def test_an_exposure_a_hair_outside_the_ends_is_taken_at_the_end():
    """A float Unix time in a manifest can round ~0.1 us outside the first sample; 1 us is tolerated, no more."""
    s = make_samples(n=3)
    traj = Trajectory(s, LocalFrame(LAT0, LON0, H0))
    np.testing.assert_array_equal(traj.pose_at(s.t_s[0] - 5e-7).t_enu_from_imu, traj.t_enu[0])
    np.testing.assert_array_equal(traj.pose_at(s.t_s[-1] + 5e-7).t_enu_from_imu, traj.t_enu[-1])
    with pytest.raises(PoseRejected):
        traj.pose_at(s.t_s[0] - 2e-6)
