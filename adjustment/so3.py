"""Rotations: the SO(3) exponential and logarithm, and the skew (hat) operator.

Conventions, used throughout ``adjustment``:

* ``theta`` is an axis-angle (rotation) vector, radians: its direction is the axis,
  its norm the angle, positive counter-clockwise (right hand) about the axis.
* ``R = exp(theta)`` is the 3 x 3 matrix that rotates column vectors, ``x' = R x``;
  ``exp(theta) @ R`` is a small rotation of R "on the left", in the frame R maps into.
* ``skew(a) @ b == cross(a, b)``, and ``exp(theta) = expm(skew(theta))``.

``exp`` computes Rodrigues' formula with the same coefficients, in the same order, as
``cv2.Rodrigues`` (which it replaced in relative orientation), so it reproduces it bit
for bit for every angle >= 2.2e-16 rad. That closed form is accurate to ~1 ulp of 1 in
every entry at all angles (absolute error; ``1 - cos`` cancels only where its term is
already below eps). Below 2.2e-16 rad (where cv2 returns I) it takes the Taylor series
I + W + W W / 2, exact in double precision there and well defined at zero. Bit-for-bit
matters here: relative orientation differentiates through ``exp`` with a 1e-6 rad
central difference, which turns any ulp change into ~1e-10 relative changes of its
Jacobian, hence of its solution and covariance.
"""

from __future__ import annotations

import numpy as np

_TAYLOR_RAD = np.finfo(float).eps  # below: I + W + W^2 / 2, truncation error ~angle^3 / 6 < 1e-47
_SMALL_LOG_RAD = 1e-4              # below: theta = vee(R - R') / 2 * (1 + angle^2 / 6), error ~angle^4 < 1e-16


def skew(a) -> np.ndarray:
    """The cross-product matrix [a]_x of a (..., 3) vector: ``skew(a) @ b == np.cross(a, b)``.

    Returns (..., 3, 3), antisymmetric; units those of a.
    """
    a = np.asarray(a, dtype=float)
    S = np.zeros(a.shape + (3,))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = a[..., 2], -a[..., 1], a[..., 0]
    return S


def exp(theta) -> np.ndarray:
    """The rotation matrix (3, 3) of the axis-angle vector ``theta`` (3,), radians (Rodrigues).

    ``R = cos(a) I + (1 - cos(a)) k k' + sin(a) [k]_x`` with a = |theta|, k = theta / a
    (as ``cv2.Rodrigues``, bit for bit); for a < 2.2e-16 the Taylor series ``I + W + W W / 2``,
    W = [theta]_x. Any angle is accepted (a and a + 2 pi give the same matrix).
    """
    t = np.asarray(theta, dtype=float).reshape(3)
    angle = float(np.sqrt(t[0] * t[0] + t[1] * t[1] + t[2] * t[2]))
    if angle < _TAYLOR_RAD:
        W = skew(t)
        return np.eye(3) + W + 0.5 * W @ W
    c, s = np.cos(angle), np.sin(angle)
    k = t * (1.0 / angle)
    return (np.eye(3) * c + np.outer(k, k) * (1.0 - c)) + skew(k) * s


def log(R) -> np.ndarray:
    """The axis-angle vector (3,), radians, of a rotation matrix R (3, 3): ``exp(log(R)) == R``.

    The angle is in [0, pi], from atan2(|vee(R - R')| / 2, (trace R - 1) / 2), accurate over
    the whole range. Near 0 the vector is vee(R - R') / 2 scaled by a / sin(a) (a Taylor
    series below 1e-4 rad); past pi / 2 the axis comes from the symmetric part
    (R + R') / 2 - cos(a) I = (1 - cos(a)) k k', whose sign is fixed by vee(R - R'), so
    rotations at or near pi keep full precision (at exactly pi either sign is returned).
    R is assumed orthonormal to rounding; no check is made.
    """
    R = np.asarray(R, dtype=float).reshape(3, 3)
    v = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin(a) k
    s = float(np.linalg.norm(v))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    angle = float(np.arctan2(s, c))
    if angle < _SMALL_LOG_RAD:
        return v * (1.0 + angle * angle / 6.0)
    if c > 0.0:
        return v * (angle / s)
    B = 0.5 * (R + R.T) - c * np.eye(3)  # (1 - cos a) k k'
    i = int(np.argmax(np.diag(B)))
    k = B[:, i] / np.linalg.norm(B[:, i])
    if float(k @ v) < 0.0:
        k = -k
    return k * angle
