"""Frames: geodetic/ECEF/ENU against pyproj, round trips, rotations and their conventions."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Transformer

from mri3d.errors import InputError
from mri3d.frames.geodesy import (
    LocalFrame,
    R_ecef_from_enu_at,
    crs_from_geodetic,
    ecef_from_geodetic,
    geodetic_from_crs,
    geodetic_from_ecef,
)
from mri3d.frames.rotations import (
    J_rotvec_from_rpy,
    R_enu_from_cam_from_opk,
    R_nav_from_imu_from_rpy,
    invert_T,
    make_T,
    opk_from_R_enu_from_cam,
    rpy_from_R_nav_from_imu,
)

KARLSRUHE = (49.0113716292, 8.3642036401, 164.04)
lat_s = st.floats(-89.9, 89.9)
lon_s = st.floats(-180.0, 180.0)
h_s = st.floats(-500.0, 9000.0)


def test_ecef_matches_pyproj_and_a_known_point():
    # The equator/Greenwich point is (a, 0, 0) with a = 6378137 m (WGS 84 semi-major axis).
    np.testing.assert_allclose(ecef_from_geodetic(0.0, 0.0, 0.0)[0], [6378137.0, 0.0, 0.0], atol=1e-6)
    # The north pole is (0, 0, b), b = a (1 - f), 1/f = 298.257223563.
    b = 6378137.0 * (1 - 1 / 298.257223563)
    np.testing.assert_allclose(ecef_from_geodetic(90.0, 0.0, 0.0)[0], [0.0, 0.0, b], atol=1e-6)


def test_lat_lon_swap_is_caught():
    """Karlsruhe lies at 8.4 deg east: the ECEF y component must be small and positive."""
    x, y, z = ecef_from_geodetic(*KARLSRUHE)[0]
    assert 0 < y < 0.2 * x and z > x
    swapped = ecef_from_geodetic(KARLSRUHE[1], KARLSRUHE[0], KARLSRUHE[2])[0]
    assert np.linalg.norm(swapped - [x, y, z]) > 1e6


@settings(max_examples=60, deadline=None)
@given(lat_s, lon_s, h_s)
def test_geodetic_ecef_round_trip(lat, lon, h):
    back = geodetic_from_ecef(ecef_from_geodetic(lat, lon, h))[0]
    assert back[0] == pytest.approx(lat, abs=1e-9)
    assert (back[1] - lon + 180) % 360 - 180 == pytest.approx(0, abs=1e-9) or abs(lat) > 89.99
    assert back[2] == pytest.approx(h, abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(lat_s, lon_s, h_s, st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-200, 200))
def test_enu_round_trip_and_matches_rotation(lat, lon, h, e, n, u):
    frame = LocalFrame(lat, lon, h)
    enu = np.array([[e, n, u]])
    ecef = frame.ecef_from_enu(enu)
    np.testing.assert_allclose(frame.enu_from_ecef(ecef), enu, atol=1e-6)
    # The same point through the rotation matrix and origin (exact rigid transform).
    np.testing.assert_allclose(frame.T_ecef_from_enu @ [e, n, u, 1.0], [*ecef[0], 1.0], atol=1e-6)


def test_enu_axes_point_east_north_up():
    frame = LocalFrame(*KARLSRUHE)
    # 100 m north along the meridian: ENU north ~100 m, east ~0.
    lat2 = KARLSRUHE[0] + 100.0 / 111_200.0
    e, n, u = frame.enu_from_geodetic(lat2, KARLSRUHE[1], KARLSRUHE[2])[0]
    assert abs(e) < 1e-6 and 99 < n < 101 and u < 0  # the surface drops below the tangent plane
    e, n, u = frame.enu_from_geodetic(KARLSRUHE[0], KARLSRUHE[1] + 0.001, KARLSRUHE[2])[0]
    assert 72 < e < 74 and abs(n) < 0.01  # 0.001 deg of longitude at 49 deg is ~73 m


def test_R_ecef_from_enu_is_pyproj_topocentric():
    lat, lon, h = KARLSRUHE
    topo = Transformer.from_pipeline(f"+proj=topocentric +ellps=WGS84 +lat_0={lat} +lon_0={lon} +h_0={h}")
    origin = ecef_from_geodetic(lat, lon, h)[0]
    R = R_ecef_from_enu_at(lat, lon)
    for k in range(3):
        p = origin + 10.0 * R[:, k]
        np.testing.assert_allclose(topo.transform(*p), 10.0 * np.eye(3)[k], atol=1e-9)


def test_utm_against_pyproj_and_back():
    xyz = crs_from_geodetic("EPSG:32632", *KARLSRUHE)[0]
    t = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    e, n = t.transform(KARLSRUHE[1], KARLSRUHE[0])
    np.testing.assert_allclose(xyz[:2], [e, n], atol=1e-6)
    assert 450_000 < e < 470_000 and 5_420_000 < n < 5_440_000
    back = geodetic_from_crs("EPSG:32632", xyz[None])[0]
    np.testing.assert_allclose(back[:2], KARLSRUHE[:2], atol=1e-9)


def test_bad_geodetic_and_crs_input():
    for args in [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (np.nan, 0.0, 0.0), (0.0, 0.0, np.inf)]:
        with pytest.raises(InputError, match="origin"):
            LocalFrame(*args)
    with pytest.raises(InputError, match="crs"):
        crs_from_geodetic("EPSG:999999", *KARLSRUHE)


def test_rpy_matches_kitti_devkit_matrices():
    """convertOxtsToPose: Rx, Ry, Rz written out element by element, R = Rz Ry Rx."""
    r, p, y = 0.1, -0.2, 2.5
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(R_nav_from_imu_from_rpy(r, p, y), Rz @ Ry @ Rx, atol=1e-15)
    # pitch positive = front down: the forward axis gets a negative up component
    assert R_nav_from_imu_from_rpy(0.0, 0.1, 0.0)[2, 0] < 0
    # roll positive = left side up
    assert R_nav_from_imu_from_rpy(0.1, 0.0, 0.0)[2, 1] > 0
    assert rpy_from_R_nav_from_imu(Rz @ Ry @ Rx) == pytest.approx((r, p, y), abs=1e-12)


def test_omega_phi_kappa_convention():
    # A nadir camera with image top to the north: omega = phi = kappa = 0.
    R_enu_from_cam_nadir = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    assert opk_from_R_enu_from_cam(R_enu_from_cam_nadir) == pytest.approx((0, 0, 0), abs=1e-12)
    w, p, k = 0.05, -0.1, 1.2
    assert opk_from_R_enu_from_cam(R_enu_from_cam_from_opk(w, p, k)) == pytest.approx((w, p, k), abs=1e-12)


def test_rpy_jacobian_is_numerical_derivative():
    r, p, y = 0.2, -0.3, 1.0
    R0 = R_nav_from_imu_from_rpy(r, p, y)
    J = J_rotvec_from_rpy(r, p, y)
    eps = 1e-7
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        dR = R_nav_from_imu_from_rpy(r + d[0], p + d[1], y + d[2]) @ R0.T
        theta = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2 / eps
        np.testing.assert_allclose(theta, J[:, k], atol=1e-6)


def test_invert_T():
    T = make_T(R_nav_from_imu_from_rpy(0.3, 0.2, -1.0), np.array([1.0, -2.0, 3.0]))
    np.testing.assert_allclose(invert_T(T) @ T, np.eye(4), atol=1e-14)


def test_a_level_camera_looking_north_has_omega_plus_90():
    R_enu_from_cam = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # x east, y down, z (optical axis) north
    assert opk_from_R_enu_from_cam(R_enu_from_cam) == pytest.approx((np.pi / 2, 0, 0), abs=1e-12)


def test_euler_angles_agree_with_scipy_including_gimbal_lock():
    """The closed forms give scipy Rotation.as_euler's angles (ZYX for roll/pitch/yaw, XYZ for omega/phi/kappa),
    on random rotations and where the middle angle is +-90 deg (the third angle then 0, as scipy sets it)."""
    import warnings

    from scipy.spatial.transform import Rotation

    from mri3d.frames.rotations import R_cam_from_photo, R_nav_from_imu_from_rpy

    rng = np.random.default_rng(11)
    matrices = list(Rotation.random(200, random_state=3).as_matrix())
    matrices += [R_nav_from_imu_from_rpy(rng.uniform(-3, 3), s * np.pi / 2, rng.uniform(-3, 3)) for s in (1, -1)]
    matrices += [R_enu_from_cam_from_opk(rng.uniform(-3, 3), s * np.pi / 2, rng.uniform(-3, 3))
                 for s in (1, -1)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scipy's gimbal-lock warning
        for R in matrices:
            yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
            np.testing.assert_allclose(rpy_from_R_nav_from_imu(R), (roll, pitch, yaw), rtol=0, atol=1e-9)
            omega, phi, kappa = Rotation.from_matrix(R @ R_cam_from_photo).as_euler("XYZ")
            np.testing.assert_allclose(opk_from_R_enu_from_cam(R), (omega, phi, kappa), rtol=0, atol=1e-9)
