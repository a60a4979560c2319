"""How far a new pose moves a camera, in metres, degrees and sigma of the current pose (pose_history.pose_move)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri3d.quality.pose_history import pose_move


def T(R=None, c=(0.0, 0.0, 0.0)) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = np.eye(3) if R is None else R
    out[:3, 3] = c
    return out


def test_a_known_move_in_metres_degrees_and_sigma():
    R0 = Rotation.from_euler("zyx", [30, -5, 2], degrees=True).as_matrix()
    turn = Rotation.from_rotvec([0.0, 0.0, np.radians(0.2)]).as_matrix()  # 0.2 deg about ENU up, on the left
    sigma = np.array([0.1, 0.1, 0.2, np.radians(0.1), np.radians(0.1), np.radians(0.4)])
    move = pose_move(T(R0, (10, 20, 1)), np.diag(sigma**2), T(turn @ R0, (10.3, 19.6, 1)))
    assert move["position_m"] == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(move["position_enu_m"], [0.3, -0.4, 0.0], atol=1e-12)
    assert move["rotation_deg"] == pytest.approx(0.2, abs=1e-9)
    np.testing.assert_allclose(move["rotation_enu_deg"], [0, 0, 0.2], atol=1e-9)
    # a diagonal covariance: the Mahalanobis distance is the root sum of squares of the per-axis ratios
    np.testing.assert_allclose(move["sigma"]["per_axis"], [3, 4, 0, 0, 0, 0.5], atol=1e-9)
    assert move["sigma"]["mahalanobis"] == pytest.approx(np.sqrt(9 + 16 + 0.25), rel=1e-9)
    assert move["beyond_sigma"] is True


def test_correlation_counts():
    """East and north errors correlated at 0.99: a move along the correlation is likely (small distance), across
    it unlikely, though both are 1 sigma on each axis."""
    C = np.diag([1.0, 1.0, 1.0, 1e-6, 1e-6, 1e-6])
    C[0, 1] = C[1, 0] = 0.99
    along = pose_move(T(), C, T(c=(0.5, 0.5, 0.0)))
    across = pose_move(T(), C, T(c=(0.5, -0.5, 0.0)))
    assert along["sigma"]["per_axis"][:2] == across["sigma"]["per_axis"][:2] == [0.5, 0.5]
    assert along["sigma"]["mahalanobis"] == pytest.approx(np.sqrt(0.5 / 1.99), rel=1e-9)
    assert across["sigma"]["mahalanobis"] == pytest.approx(np.sqrt(0.5 / 0.01), rel=1e-9)
    assert along["beyond_sigma"] is False and across["beyond_sigma"] is True


def test_no_usable_covariance():
    singular = np.diag([1.0, 1.0, 0.0, 1e-6, 1e-6, 1e-6])
    move = pose_move(T(), singular, T(c=(0.1, 0.0, 0.0)))
    assert move["sigma"]["mahalanobis"] is None and move["beyond_sigma"] is True
    assert move["sigma"]["per_axis"][2] is None
    assert pose_move(T(), singular, T())["beyond_sigma"] is False  # no move at all


def test_consistent_poses_are_refused_one_percent_of_the_time():
    """Two independent estimates of one pose (covariances C0 and C1, correlated) drawn from the truth: the move
    between them is refused at the chi-square 99 % bound in about 1 % of draws; a move of 10 sigma always."""
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    C0 = (A @ A.T / 6 + np.eye(6)) * np.array([1e-2] * 3 + [1e-6] * 3)[:, None] ** 0.5 * \
        np.array([1e-2] * 3 + [1e-6] * 3)[None, :] ** 0.5
    C1 = np.diag([4e-3, 4e-3, 9e-3, 2e-7, 2e-7, 5e-7])
    L = np.linalg.cholesky(C0 + C1)
    n, refused = 4000, 0
    for _ in range(n):
        d = L @ rng.normal(size=6)
        R = Rotation.from_rotvec(d[3:]).as_matrix()
        refused += pose_move(T(), C0, T(R, d[:3]), C1)["beyond_sigma"]
    # binomial(4000, 0.01): mean 40, sd 6.3; 4.5 sd either side
    assert 12 <= refused <= 68
    far = pose_move(T(), C0, T(c=(10 * np.sqrt(C0[0, 0] + C1[0, 0]), 0, 0)), C1)
    assert far["beyond_sigma"] is True and far["sigma"]["chi2"] > 16.81
