"""Landmarks at ingest: vectorised two-view intersection, the stereo landmark builder, and the covariance a
resected pose inherits from its control points (the relocalisation's stored-pose term)."""

from __future__ import annotations

import numpy as np
import pytest

from mri3d.adjustment.intersection import intersect, intersect_two_views
from mri3d.adjustment.resection import pose_covariance_from_points, pose_covariance_from_principal_point, resect
from mri3d.relocalize.landmarks import View, epipolar_distance_px, two_view_landmarks
from mri3d.vision.features import extract
from tests.synthetic.scene import build_scene

K = np.array([[700.0, 0, 399.5], [0, 700.0, 299.5], [0, 0, 1]])


def _rot(rx, ry, rz):
    from scipy.spatial.transform import Rotation
    return Rotation.from_euler("xyz", [rx, ry, rz]).as_matrix()


def _project(K, T, X):
    p = (X - T[:3, 3]) @ T[:3, :3] @ K.T
    return p[:, :2] / p[:, 2:]


def test_two_view_intersection_equals_the_n_ray_intersection():
    rng = np.random.default_rng(3)
    T1, T2 = np.eye(4), np.eye(4)
    T2[:3, :3], T2[:3, 3] = _rot(0.02, -0.08, 0.01), [0.6, 0.05, -0.02]
    X = rng.uniform([-3, -2, 4], [3, 2, 25], (40, 3))
    uv1 = _project(K, T1, X) + rng.normal(0, 0.4, (40, 2))
    uv2 = _project(K, T2, X) + rng.normal(0, 0.4, (40, 2))
    Xv, cov, res, angle, depth = intersect_two_views(K, T1, uv1, K, T2, uv2, sigma_px=0.4)
    for j in range(40):
        r = intersect(np.array([K, K]), np.array([T1, T2]), np.array([uv1[j], uv2[j]]), sigma_px=0.4)
        assert np.allclose(Xv[j], r.X, atol=1e-9)
        assert np.allclose(cov[j], r.cov_image, rtol=1e-6, atol=1e-15)
        assert np.allclose(res[j], r.residuals_px, atol=1e-7)
        assert angle[j] == pytest.approx(r.intersection_angle_deg, abs=1e-6)
    assert np.all(depth > 0)
    exact = intersect_two_views(K, T1, _project(K, T1, X), K, T2, _project(K, T2, X))[0]
    assert np.abs(exact - X).max() < 1e-9


def test_point_errors_reach_the_resected_pose_as_predicted():
    """Monte Carlo: control points perturbed by their covariance, exact pixels; the pose scatter has the
    predicted standard deviations (independent points, and one shared offset through ``factor``)."""
    rng = np.random.default_rng(0)
    K2 = np.array([[800.0, 0, 400], [0, 800.0, 300], [0, 0, 1]])
    T = np.eye(4)
    X = rng.uniform([-4, -3, 6], [4, 3, 15], (30, 3))
    uv = _project(K2, T, X)
    sig = np.array([0.01, 0.02, 0.05])
    G = pose_covariance_from_points(K2, T, X, np.array([np.diag(sig ** 2)] * 30))
    full = pose_covariance_from_points(K2, T, X, np.kron(np.eye(30), np.diag(sig ** 2)))
    assert np.allclose(G, full, rtol=1e-9, atol=1e-18)
    shared = pose_covariance_from_points(K2, T, X, factor=np.tile(np.diag(sig), (30, 1)))
    # a common shift of every control point moves the camera centre by the same shift, rotation unchanged
    assert np.allclose(np.sqrt(np.diag(shared)[:3]), sig, rtol=1e-6)
    assert np.all(np.sqrt(np.diag(shared)[3:]) < 1e-9)
    samples = []
    for _ in range(800):
        r = resect(K2, uv, X + rng.normal(0, 1, (30, 3)) * sig, T_init=T)
        from scipy.spatial.transform import Rotation
        samples.append(np.r_[r.T_world_from_cam[:3, 3], Rotation.from_matrix(r.T_world_from_cam[:3, :3]).as_rotvec()])
    ratio = np.std(np.array(samples), axis=0, ddof=1) / np.sqrt(np.diag(G))
    assert np.all(np.abs(ratio - 1) < 0.1), ratio


@pytest.fixture(scope="module")
def stereo_views():
    scene = build_scene(np.array([[-10.0, 0, 0], [40.0, 0, 0]]), ground_up=-1.6, seed=7)
    from tests.synthetic.scene import look
    T_left = look([2.0, 0.0, 0.0], 25.0, -10.0)
    T_right = T_left.copy()
    T_right[:3, 3] = T_left[:3, 3] + T_left[:3, 0] * 0.5     # 0.5 m baseline to the right
    size = (800, 600)
    imgs = [scene.render(K, T, size, gray=True) for T in (T_left, T_right)]
    return scene, [View(K, np.zeros(5), T, size) for T in (T_left, T_right)], imgs


def test_stereo_landmarks_lie_on_the_scene(stereo_views):
    scene, views, imgs = stereo_views
    fa, fb = extract(imgs[0]), extract(imgs[1])
    found = two_view_landmarks(views[0], views[1], fa, fb, max_side_px=1600)
    assert len(found.xyz_enu) > 300 and found.matches >= len(found.xyz_enu)
    assert 0.3 <= found.sigma_px < 1.5
    uv = fa[0][found.index_a].astype(float)
    truth, surface = scene.hit_points(K, views[0].T_enu_from_cam, uv)
    err = found.xyz_enu - truth
    ok = (surface >= 0) & np.all(np.isfinite(truth), axis=1)
    nees = np.einsum("ni,nij,nj->n", err[ok], np.linalg.inv(found.covariance[ok]), err[ok])
    # most landmarks are where the scene is, within what their covariance says (keypoint noise only)
    depth = np.linalg.norm(truth[ok] - views[0].T_enu_from_cam[:3, 3], axis=1)
    print(f"{ok.sum()} landmarks, sigma {found.sigma_px:.2f} px, median error {np.median(np.linalg.norm(err[ok], axis=1)):.3f} m "
          f"at median depth {np.median(depth):.1f} m, median NEES {np.median(nees):.2f}, within 99.9 % {np.mean(nees < 16.27):.3f}")
    assert np.median(np.linalg.norm(err[ok], axis=1) / depth) < 0.005
    # never overconfident (chi2(3): median 2.37, 99.9 % at 16.27); on clean renders the keypoints are better
    # than the 0.3 px floor (measured: median NEES 0.13, i.e. about 0.07 px), so the covariance is conservative
    assert 0.05 < np.median(nees) < 6.0
    assert np.mean(nees < 16.27) > 0.95


def test_epipolar_filter_rejects_a_wrong_pose(stereo_views):
    _, views, imgs = stereo_views
    fa, fb = extract(imgs[0]), extract(imgs[1])
    good = two_view_landmarks(views[0], views[1], fa, fb, max_side_px=1600)
    T_bad = views[1].T_enu_from_cam.copy()
    T_bad[:3, :3] = T_bad[:3, :3] @ _rot(np.radians(0.5), 0, 0)   # the right camera stored 0.5 deg pitched
    bad = View(K, np.zeros(5), T_bad, views[1].size_px)
    wrong = two_view_landmarks(views[0], bad, fa, fb, max_side_px=1600)
    # 0.5 deg is 6.1 px of vertical disparity everywhere: beyond the 2 px epipolar limit
    assert len(wrong.xyz_enu) < 0.05 * len(good.xyz_enu)
    # epipolar distance by hand: a rectified-like pair (pure baseline along x), a match 3 px apart vertically
    left, right = views
    uv_l = np.array([[300.0, 200.0]])
    d = epipolar_distance_px(left, right, uv_l, uv_l + [[-40.0, 3.0]])
    assert d[0] == pytest.approx(3.0, abs=1e-6)


def test_an_uncertain_principal_point_reaches_the_pose_as_predicted():
    """Monte Carlo: the photo's true principal point off the assumed one by N(0, 8 px) per axis, exact
    pixels otherwise; the resected pose (with the assumed K, focal estimated) scatters as predicted."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    K2 = np.array([[900.0, 0, 640], [0, 900.0, 480], [0, 0, 1]])
    T = np.eye(4)
    X = rng.uniform([-5, -4, 8], [5, 4, 30], (40, 3))
    P = pose_covariance_from_principal_point(K2, T, X, 8.0, estimate_focal=True)
    samples = []
    for _ in range(600):
        uv = _project(K2, T, X) + rng.normal(0, 8.0, 2)
        r = resect(K2, uv, X, T_init=T, estimate_focal=True)
        samples.append(np.r_[r.T_world_from_cam[:3, 3], Rotation.from_matrix(r.T_world_from_cam[:3, :3]).as_rotvec()])
    sd, predicted = np.std(np.array(samples), axis=0, ddof=1), np.sqrt(np.diag(P))
    big = predicted > 1e-3 * predicted.max()        # a principal point shift hardly turns the camera about its axis
    assert np.all(np.abs(sd[big] / predicted[big] - 1) < 0.1), sd / predicted
    assert np.all(sd[~big] < 1e-2 * predicted.max())
