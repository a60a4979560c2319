"""SO(3) exp / log / skew against scipy (the peer library), near 0 and near pi."""

import cv2
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from mri3d.adjustment import so3


def random_rotvecs(seed, n=3000):
    """Axis-angle vectors: tiny (1e-15 .. 1e-6), ordinary (0 .. pi), near pi (pi - 1e-12 .. pi - 1e-3)."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([10 ** rng.uniform(-15, -6, n // 3), rng.uniform(0, np.pi, n // 3),
                             np.pi - 10 ** rng.uniform(-12, -3, n - 2 * (n // 3))])
    return axes * angles[:, None]


def test_exp_matches_scipy_from_rotvec():
    thetas = random_rotvecs(0)
    for theta in thetas:
        R = so3.exp(theta)
        assert np.abs(R - Rotation.from_rotvec(theta).as_matrix()).max() < 4e-15
        assert np.abs(R.T @ R - np.eye(3)).max() < 4e-15 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    # beyond pi and several turns: still scipy's matrix
    rng = np.random.default_rng(1)
    for theta in rng.normal(size=(200, 3)) * 4:
        assert np.abs(so3.exp(theta) - Rotation.from_rotvec(theta).as_matrix()).max() < 1e-14


def test_exp_is_exact_near_zero():
    assert np.array_equal(so3.exp(np.zeros(3)), np.eye(3))
    for theta in ([1e-12, -2e-12, 3e-13], [1e-17, 0.0, -1e-17], [1e-300, 0.0, 0.0], [0.0, 0.0, 1e-9]):
        theta = np.array(theta)
        W = so3.skew(theta)
        exact = np.eye(3) + W + 0.5 * W @ W  # the series beyond is below 1e-27
        R = so3.exp(theta)
        assert np.abs(R - exact).max() < 1e-16
        # the off-diagonal entries carry theta to full relative precision
        off = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
        assert np.allclose(off, theta, rtol=1e-9, atol=0)


def test_exp_reproduces_cv2_rodrigues_bit_for_bit():
    # relative orientation used cv2.Rodrigues; its finite-difference Jacobian needs the same bits
    for theta in random_rotvecs(2, 600):
        assert np.array_equal(so3.exp(theta), cv2.Rodrigues(theta.reshape(3, 1))[0])


def test_exp_equals_the_matrix_exponential_of_skew():
    rng = np.random.default_rng(3)
    for theta in rng.normal(size=(100, 3)) * rng.uniform(0, 3, (100, 1)):
        R = so3.exp(theta)
        assert np.abs(R - expm(so3.skew(theta))).max() < 1e-13  # expm's scaling and squaring: ~1e-14 at 4 rad
        assert np.allclose(R @ theta, theta, atol=1e-14)            # the axis is fixed
        assert np.abs(so3.exp(-theta) - R.T).max() < 1e-15           # the inverse is the transpose
        a = rng.normal(size=3)
        assert np.abs(so3.skew(R @ a) - R @ so3.skew(a) @ R.T).max() < 1e-14


def test_skew_is_the_cross_product_and_broadcasts():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(5, 7, 3)), rng.normal(size=(5, 7, 3))
    S = so3.skew(a)
    assert S.shape == (5, 7, 3, 3)
    assert np.allclose(np.einsum("...ij,...j->...i", S, b), np.cross(a, b), atol=1e-15)
    assert np.array_equal(S, -np.swapaxes(S, -1, -2))


def test_log_inverts_exp_below_pi():
    for theta in random_rotvecs(5):
        if np.linalg.norm(theta) > np.pi - 1e-7:
            continue  # near pi the axis sign is fixed by a sin(angle) ~ 1e-7 term; see the next test
        t = so3.log(so3.exp(theta))
        assert np.abs(t - theta).max() < 2e-15 * max(1.0, np.linalg.norm(theta))
        if np.linalg.norm(theta) < 1e-3:  # tiny rotations keep full relative precision
            assert np.allclose(t, theta, rtol=1e-12, atol=0)


def test_log_near_and_at_pi():
    rng = np.random.default_rng(6)
    for _ in range(500):
        k = rng.normal(size=3)
        k /= np.linalg.norm(k)
        theta = k * (np.pi - 10 ** rng.uniform(-12, -1))
        R = Rotation.from_rotvec(theta).as_matrix()
        t = so3.log(R)
        assert np.abs(t - theta).max() < 1e-14
        assert np.abs(t - Rotation.from_matrix(R).as_rotvec()).max() < 1e-12
    for k in np.eye(3).tolist() + [[1.0, 1.0, 0.0], [1.0, -2.0, 3.0]]:
        k = np.array(k) / np.linalg.norm(k)
        R = Rotation.from_rotvec(np.pi * k).as_matrix()
        t = so3.log(R)
        assert np.linalg.norm(t) == pytest.approx(np.pi, abs=1e-14)
        assert min(np.abs(t - np.pi * k).max(), np.abs(t + np.pi * k).max()) < 1e-14  # either sign
        assert np.abs(so3.exp(t) - R).max() < 1e-14


def test_log_wraps_to_at_most_pi():
    rng = np.random.default_rng(7)
    for theta in rng.normal(size=(200, 3)) * 5:
        t = so3.log(so3.exp(theta))
        assert np.linalg.norm(t) <= np.pi + 1e-15
        assert np.abs(so3.exp(t) - so3.exp(theta)).max() < 1e-14
    assert np.array_equal(so3.log(np.eye(3)), np.zeros(3))
