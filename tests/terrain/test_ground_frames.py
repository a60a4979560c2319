"""Rovira-Mas Eq. 1-3: camera -> vehicle-fixed ground frame -> ENU, written out by hand."""

import math

import numpy as np
import pytest

from mri3d.errors import InputError
from mri3d.frames.rotations import R_nav_from_imu_from_rpy, is_rotation
from mri3d.pose.georeference import camera_pose, mounting_from_rovira_mas
from mri3d.pose.trajectory import ImuPose
from mri3d.terrain.ground_frames import (
    T_enu_from_ground,
    T_ground_from_cam_aerial,
    T_ground_from_cam_inclined,
    transform_points,
)

POINTS_CAM = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0], [0.3, -0.7, 9.0], [-2.0, 1.5, 0.5]])


@pytest.mark.parametrize("h_c, phi", [(1.8, math.radians(20)), (2.5, math.radians(45)), (1.2, 0.05)])
def test_eq2_inclined_camera_element_by_element(h_c, phi):
    c, s = math.cos(phi), math.sin(phi)
    T = T_ground_from_cam_inclined(h_c, phi)
    assert is_rotation(T[:3, :3], 1e-14)
    for xc, yc, zc in POINTS_CAM:
        by_hand = [-s * yc + c * zc, -xc, h_c - c * yc - s * zc]
        np.testing.assert_allclose((T @ [xc, yc, zc, 1.0])[:3], by_hand, atol=1e-14)
    # The optical axis meets the ground h_c / tan(phi) ahead, at range h_c / sin(phi), on the centre line.
    r = h_c / s
    np.testing.assert_allclose((T @ [0, 0, r, 1])[:3], [h_c / math.tan(phi), 0.0, 0.0], atol=1e-12)
    # Image right is the vehicle's right (-y), image up (-y_cam) tilts forward and up.
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ [0, -1, 0], [s, 0, c], atol=1e-15)
    # The camera centre is h_c above the ground origin.
    np.testing.assert_allclose(T[:3, 3], [0, 0, h_c])
    # Batch helper agrees.
    np.testing.assert_allclose(transform_points(T, POINTS_CAM), (POINTS_CAM @ T[:3, :3].T) + T[:3, 3], atol=1e-15)


def test_eq2_ground_points_near_and_far_of_the_axis_footprint():
    """Camera 1.5 m high tilted 30 degrees: the axis meets the ground 2.598 m ahead. A ground point
    nearer than that is seen below the image centre (y_c > 0), a farther one above (y_c < 0)."""
    h_c, phi = 1.5, math.radians(30)
    T = T_ground_from_cam_inclined(h_c, phi)
    T_cam_from_ground = np.linalg.inv(T)
    c, s = math.cos(phi), math.sin(phi)
    for x_ahead, below in ((2.0, True), (3.0, False)):
        p_cam = T_cam_from_ground @ [x_ahead, 0.4, 0.0, 1]
        v = np.array([x_ahead, 0.4, -h_c])  # camera-to-point vector in ground axes
        by_hand = [-v[1], -s * v[0] - c * v[2], c * v[0] - s * v[2]]
        np.testing.assert_allclose(p_cam[:3], by_hand, atol=1e-14)
        assert bool(by_hand[1] > 0) == below and by_hand[2] > 0


@pytest.mark.parametrize("D, heading", [(30.0, 0.0), (12.0, math.radians(90)), (50.0, 0.4)])
def test_eq1_aerial_camera_element_by_element(D, heading):
    ch, sh = math.cos(heading), math.sin(heading)
    T = T_ground_from_cam_aerial(D, heading)
    assert is_rotation(T[:3, :3], 1e-14)
    for xc, yc, zc in POINTS_CAM:
        # heading 0: x_g = -y_c, y_g = -x_c, z_g = D - z_c; then turned by the heading about z.
        x0, y0 = -yc, -xc
        by_hand = [ch * x0 - sh * y0, sh * x0 + ch * y0, D - zc]
        np.testing.assert_allclose((T @ [xc, yc, zc, 1.0])[:3], by_hand, atol=1e-13)
    # The optical axis at range D is the ground origin, straight below the camera.
    np.testing.assert_allclose((T @ [0, 0, D, 1])[:3], [0, 0, 0], atol=1e-13)


def test_eq1_is_eq2_looking_straight_down():
    np.testing.assert_allclose(T_ground_from_cam_aerial(4.0), T_ground_from_cam_inclined(4.0, math.pi / 2), atol=1e-15)


def test_eq2_differs_from_eq1_when_tilted():
    """A check that can fail: a 20-degree camera is not the nadir one."""
    assert not np.allclose(T_ground_from_cam_inclined(2.0, math.radians(20)), T_ground_from_cam_aerial(2.0))


@pytest.mark.parametrize("seed", range(5))
def test_eq3_ground_route_equals_the_mounting_route(seed):
    rng = np.random.default_rng(seed)
    roll, pitch = rng.uniform(-0.4, 0.4, 2)
    yaw = rng.uniform(-math.pi, math.pi)
    e_gps = rng.uniform(-500, 500, 3)
    h_gps, d_gps, h_c = rng.uniform(0.2, 2.0), rng.uniform(-1.5, 1.5), rng.uniform(0.8, 3.0)
    R_enu_from_imu = R_nav_from_imu_from_rpy(roll, pitch, yaw)
    imu = ImuPose(0.0, R_enu_from_imu, e_gps, np.zeros((6, 6)), 4, 0)
    for T_ground_from_cam in (T_ground_from_cam_inclined(h_c, rng.uniform(0.05, math.pi / 2)),
                              T_ground_from_cam_aerial(h_c, rng.uniform(-math.pi, math.pi))):
        mounting = mounting_from_rovira_mas(h_gps, d_gps, T_ground_from_cam[:3, :3])
        via_mounting = camera_pose(imu, mounting).T_enu_from_cam
        via_ground = T_enu_from_ground(e_gps, h_gps, d_gps, pitch, roll, yaw, h_c) @ T_ground_from_cam
        np.testing.assert_allclose(via_ground, via_mounting, atol=1e-12, rtol=0)
    # The ground origin is the body point (d_gps, 0, -(h_gps + h_c)) from the antenna, by hand.
    T = T_enu_from_ground(e_gps, h_gps, d_gps, pitch, roll, yaw, h_c)
    np.testing.assert_allclose(T[:3, 3], e_gps + R_enu_from_imu @ [d_gps, 0, -(h_gps + h_c)], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], R_enu_from_imu, atol=0)


def test_eq3_level_vehicle_puts_the_ground_origin_straight_below_the_camera():
    e_gps, h_gps, d_gps, h_c, yaw = np.array([10.0, 20.0, 3.5]), 0.9, 0.6, 1.6, math.radians(30)
    T = T_enu_from_ground(e_gps, h_gps, d_gps, 0.0, 0.0, yaw, h_c)
    cam_enu = (T @ T_ground_from_cam_inclined(h_c, 0.3))[:3, 3]
    origin = T[:3, 3]
    np.testing.assert_allclose(origin[:2], cam_enu[:2], atol=1e-12)
    assert origin[2] == pytest.approx(e_gps[2] - h_gps - h_c) and cam_enu[2] == pytest.approx(e_gps[2] - h_gps)
    np.testing.assert_allclose(origin[:2], e_gps[:2] + d_gps * np.array([math.cos(yaw), math.sin(yaw)]), atol=1e-12)


@pytest.mark.parametrize("phi", [0.0, -0.1, math.pi / 2 + 0.01, float("nan")])
def test_a_camera_that_cannot_see_the_ground_ahead_is_refused(phi):
    with pytest.raises(InputError) as exc:
        T_ground_from_cam_inclined(1.5, phi)
    assert exc.value.field == "phi_rad"


@pytest.mark.parametrize("call, field", [
    (lambda: T_ground_from_cam_inclined(0.0, 0.3), "h_c_m"),
    (lambda: T_ground_from_cam_inclined(-1.0, 0.3), "h_c_m"),
    (lambda: T_ground_from_cam_aerial(0.0), "D_m"),
    (lambda: T_ground_from_cam_aerial(-5.0), "D_m"),
    (lambda: T_ground_from_cam_aerial(float("inf")), "D_m"),
    (lambda: T_enu_from_ground([0, 0], 1, 0.5, 0, 0, 0, 1.5), "e_gps_enu"),
    (lambda: T_enu_from_ground([0, 0, 0], 1, 0.5, 0, 0, 0, 0.0), "h_c_m"),
    (lambda: T_enu_from_ground([0, 0, 0], 1, 0.5, float("nan"), 0, 0, 1.5), "pitch_rad"),
    (lambda: transform_points(np.eye(4), [1, 2, 3]), "points"),
])
def test_degenerate_input_is_refused(call, field):
    with pytest.raises(InputError) as exc:
        call()
    assert exc.value.field == field
