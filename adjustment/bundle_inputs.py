"""The inputs of a drive's bundle adjustment (``mri3d.adjustment.bundle``), validated on creation.

Each is a frozen dataclass of numpy arrays that checks its own shapes, finiteness and values in
``__post_init__`` and raises :class:`~mri3d.adjustment.errors.InvalidInput` naming the field.
Arrays are stored as read-only float (or int) copies, so no caller's array is mutated or aliased.
Frames and units: ENU metres and radians; pose covariances in mri3d's convention
(e, n, u, theta_e, theta_n, theta_u): position added, rotation applied on the left in ENU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mri3d.adjustment.errors import InvalidInput

_RIGID_TOL = 1e-9


def finite(value, field, shape=None, ndim=None):
    """A read-only float copy of value, refused if its shape is wrong or a value is not finite."""
    a = np.array(value, dtype=float)
    if shape is not None and a.shape != shape:
        raise InvalidInput(field, "bad_shape", f"expected shape {shape}, got {a.shape}")
    if ndim is not None and a.ndim != ndim:
        raise InvalidInput(field, "bad_shape", f"expected {ndim} dimensions, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise InvalidInput(field, "not_finite", f"element {bad} is {a[bad]}; every value must be finite")
    a.setflags(write=False)
    return a


def _int(value, field, n):
    a = np.array(value)
    if a.shape != (n,):
        raise InvalidInput(field, "bad_shape", f"expected shape ({n},), got {a.shape}")
    if a.size and not (np.issubdtype(a.dtype, np.integer) or np.all(np.mod(a, 1) == 0)):
        raise InvalidInput(field, "bad_value", "must hold integer indices")
    a = a.astype(np.int64)
    a.setflags(write=False)
    return a


def _length(value, field):
    shape = np.shape(value)
    if len(shape) != 1:
        raise InvalidInput(field, "bad_shape", f"expected shape (C,), got {shape}")
    return shape[0]


def _positive(value, field, shape):
    a = finite(value, field, shape)
    if np.any(a <= 0):
        raise InvalidInput(field, "bad_value", f"every sigma must be > 0, got {a.min():g}")
    return a


def rigid(value, field, count=None):
    """A (4, 4) (or (count, 4, 4)) rigid transform, checked: proper rotation, last row (0, 0, 0, 1)."""
    shape = (4, 4) if count is None else (count, 4, 4)
    T = finite(value, field, shape)
    Ts = T.reshape(-1, 4, 4)
    R = Ts[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(Ts) else np.zeros(0)
    bad = np.flatnonzero((err > _RIGID_TOL) | (np.linalg.det(R) <= 0)
                         | (np.abs(Ts[:, 3] - [0, 0, 0, 1]).max(axis=1) > 1e-12))
    if bad.size:
        where = "" if count is None else f"[{bad[0]}]"
        raise InvalidInput(field, "bad_value", f"{field}{where} is not a rigid transform: its rotation has "
                                               f"R'R - I max error {err[bad[0]]:.3g} and det {np.linalg.det(R[bad[0]]):.3g}, "
                                               "last row must be (0, 0, 0, 1)")
    return T


def covariances(value, field, n, dim):
    """(n, dim, dim) symmetric positive definite matrices."""
    S = finite(value, field, (n, dim, dim))
    scale = np.maximum(np.abs(S).max(axis=(1, 2)), np.finfo(float).tiny)
    asym = np.abs(S - np.swapaxes(S, 1, 2)).max(axis=(1, 2)) if n else np.zeros(0)
    bad = np.flatnonzero(asym > 1e-9 * scale)
    if bad.size:
        raise InvalidInput(field, "bad_value", f"{field}[{bad[0]}] is not symmetric")
    smallest = np.linalg.eigvalsh(S).min(axis=1) if n else np.zeros(0)
    bad = np.flatnonzero(smallest <= 1e-12 * scale)
    if bad.size:
        raise InvalidInput(field, "bad_value", f"{field}[{bad[0]}] is not positive definite "
                                               f"(smallest eigenvalue {smallest[bad[0]]:.3g})")
    return S


def intrinsics(value, field):
    K = finite(value, field, (3, 3))
    if not (np.allclose(K[2], [0, 0, 1], rtol=0, atol=1e-12) and K[1, 0] == 0 and K[0, 0] > 0 and K[1, 1] > 0):
        raise InvalidInput(field, "bad_value", "must be upper triangular with fx, fy > 0 and last row (0, 0, 1)")
    return K


@dataclass(frozen=True)
class Navigation:
    """Direct-georeferencing poses of the left camera, one per exposure.

    G_enu_from_left : (N, 4, 4) ``T_enu_from_imu @ T_imu_from_left`` from the GNSS/INS solution
        and the nominal (written) mount.
    covariance : (N, 6, 6) of each G in mri3d's convention (e, n, u, theta_e, theta_n, theta_u);
        the epoch's white noise. A drive-wide bias is modelled apart (:class:`BiasPrior`), so
        this should not also contain it.
    T_imu_from_left : (4, 4) the nominal mount used to form G; needed when a bias or a mount
        correction is estimated (it places the IMU, about which the attitude bias turns).
    """

    G_enu_from_left: np.ndarray
    covariance: np.ndarray
    T_imu_from_left: np.ndarray | None = None

    def __post_init__(self):
        shape = np.shape(self.G_enu_from_left)
        if len(shape) != 3 or shape[1:] != (4, 4) or shape[0] < 1:
            raise InvalidInput("G_enu_from_left", "bad_shape", f"expected shape (N, 4, 4) with N >= 1, got {shape}")
        n = shape[0]
        object.__setattr__(self, "G_enu_from_left", rigid(self.G_enu_from_left, "G_enu_from_left", n))
        object.__setattr__(self, "covariance", covariances(self.covariance, "G_covariance", n, 6))
        if self.T_imu_from_left is not None:
            object.__setattr__(self, "T_imu_from_left", rigid(self.T_imu_from_left, "T_imu_from_left"))

    @property
    def n_exposures(self) -> int:
        return self.G_enu_from_left.shape[0]


@dataclass(frozen=True)
class StereoRig:
    """Intrinsics (3, 3) of both cameras (undistorted pixels) and the calibrated extrinsic
    ``T_left_from_right`` (4, 4), metres; the rig is one rigid body in the adjustment."""

    K_left: np.ndarray
    K_right: np.ndarray
    T_left_from_right: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "K_left", intrinsics(self.K_left, "K_left"))
        object.__setattr__(self, "K_right", intrinsics(self.K_right, "K_right"))
        object.__setattr__(self, "T_left_from_right", rigid(self.T_left_from_right, "T_left_from_right"))


@dataclass(frozen=True)
class Observations:
    """M image observations of landmarks (tie points).

    exposure (M,) int in [0, N); camera (M,) 0 = left, 1 = right; landmark (M,) int >= 0;
    uv_px (M, 2) undistorted (u, v) = (column, row), pixels, top-left pixel centre (0, 0);
    sigma_px (M,) or a scalar, isotropic 1-sigma, pixels.
    """

    exposure: np.ndarray
    camera: np.ndarray
    landmark: np.ndarray
    uv_px: np.ndarray
    sigma_px: np.ndarray | float = 1.0

    def __post_init__(self):
        uv_shape = np.shape(self.uv_px)
        if len(uv_shape) != 2 or uv_shape[1] != 2:
            raise InvalidInput("uv_px", "bad_shape", f"expected shape (M, 2), got {uv_shape}")
        m = uv_shape[0]
        object.__setattr__(self, "uv_px", finite(self.uv_px, "uv_px", (m, 2)))
        for name in ("exposure", "camera", "landmark"):
            object.__setattr__(self, name, _int(getattr(self, name), name, m))
        sigma = np.asarray(self.sigma_px, dtype=float)
        object.__setattr__(self, "sigma_px", _positive(np.full(m, float(sigma)) if sigma.ndim == 0 else sigma,
                                                       "sigma_px", (m,)))
        if np.any((self.camera != 0) & (self.camera != 1)):
            raise InvalidInput("camera", "bad_value", "must be 0 (left) or 1 (right)")
        if np.any(self.exposure < 0) or np.any(self.landmark < 0):
            raise InvalidInput("exposure" if np.any(self.exposure < 0) else "landmark", "bad_value",
                               "indices must be >= 0")
        triple = np.stack([self.exposure, self.camera, self.landmark], axis=1)
        if m and len(np.unique(triple, axis=0)) != m:
            raise InvalidInput("landmark", "bad_value", "an (exposure, camera, landmark) observation is repeated")

    @property
    def count(self) -> int:
        return self.uv_px.shape[0]


@dataclass(frozen=True)
class ControlPoints:
    """Landmarks with known ENU coordinates used as priors: ``index`` (C,) landmark indices,
    ``xyz_enu`` (C, 3) metres, ``covariance`` (C, 3, 3) m^2."""

    index: np.ndarray
    xyz_enu: np.ndarray
    covariance: np.ndarray

    def __post_init__(self):
        c = _length(self.index, "control.index")
        object.__setattr__(self, "index", _int(self.index, "control.index", c))
        object.__setattr__(self, "xyz_enu", finite(self.xyz_enu, "control.xyz_enu", (c, 3)))
        object.__setattr__(self, "covariance", covariances(self.covariance, "control.covariance", c, 3))
        if len(np.unique(self.index)) != c:
            raise InvalidInput("control.index", "bad_value", "a landmark is given twice")


@dataclass(frozen=True)
class CheckPoints:
    """Landmarks with known ENU coordinates *not* used in the adjustment: ``index`` (C,),
    ``xyz_enu`` (C, 3) metres; the result gives estimated minus known."""

    index: np.ndarray
    xyz_enu: np.ndarray

    def __post_init__(self):
        c = _length(self.index, "check.index")
        object.__setattr__(self, "index", _int(self.index, "check.index", c))
        object.__setattr__(self, "xyz_enu", finite(self.xyz_enu, "check.xyz_enu", (c, 3)))


@dataclass(frozen=True)
class BiasPrior:
    """Prior 1-sigmas of the drive-wide navigation bias: position ``sigma_t_enu_m`` (3,) and
    attitude ``sigma_theta_enu_rad`` (3,), both along ENU axes, all > 0."""

    sigma_t_enu_m: np.ndarray
    sigma_theta_enu_rad: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "sigma_t_enu_m", _positive(self.sigma_t_enu_m, "bias.sigma_t_enu_m", (3,)))
        object.__setattr__(self, "sigma_theta_enu_rad",
                           _positive(self.sigma_theta_enu_rad, "bias.sigma_theta_enu_rad", (3,)))

    @property
    def sigma(self) -> np.ndarray:
        return np.concatenate([self.sigma_t_enu_m, self.sigma_theta_enu_rad])


@dataclass(frozen=True)
class MountPrior:
    """Prior 1-sigmas of the mount correction, along IMU axes as ``mri3d.pose.georeference.Mounting``
    has them: ``sigma_lever_arm_m`` (3,) and ``sigma_boresight_rad`` (3,), all > 0."""

    sigma_lever_arm_m: np.ndarray
    sigma_boresight_rad: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "sigma_lever_arm_m", _positive(self.sigma_lever_arm_m, "mount.sigma_lever_arm_m", (3,)))
        object.__setattr__(self, "sigma_boresight_rad",
                           _positive(self.sigma_boresight_rad, "mount.sigma_boresight_rad", (3,)))

    @property
    def sigma(self) -> np.ndarray:
        return np.concatenate([self.sigma_lever_arm_m, self.sigma_boresight_rad])


@dataclass(frozen=True)
class BundleOptions:
    """Tuning of the adjustment.

    huber_k : Huber threshold in sigmas of the whitened image residual norm (None: plain least
        squares). max_iterations : Levenberg-Marquardt iterations before 'not_converged'.
    relative_error_tol : LM stops when the cost decreases by less than this fraction. The
        Huber weights make the tail converge linearly (each step 0.6-0.9 of the last). Measured on
        the synthetic drives of bench/adjust.py (40-300 exposures), 1e-6 leaves every pose within
        2e-3..2e-2 of its sigma of a solve run to convergence and 99 % of the landmarks within
        4e-3 sigma (the worst, a landmark seen 4 times, 0.1 sigma), in 9-10 iterations; 1e-8 (the
        earlier default) takes 13-17 for poses within 2e-4..3e-3 and that landmark at 0.04 sigma.
        At 1000 exposures 1e-6 stops after 9 iterations, 1e-8 after 20; between the two, poses
        differ by <= 0.025 sigma and the worst of 15,000 landmarks by 0.26 sigma.
    determined_ratio : a bias or mount component is 'determined' when the geometry alone (its
        prior removed) gives it a sigma below this fraction of its prior sigma.
    min_ray_angle_deg : landmarks triangulated for the start whose rays span less are refused.
    landmark_covariances : compute the (L, 3, 3) marginals (costs time on large drives).
    """

    huber_k: float | None = 1.345
    max_iterations: int = 100
    relative_error_tol: float = 1e-6
    determined_ratio: float = 0.5
    min_ray_angle_deg: float = 0.1
    landmark_covariances: bool = True

    def __post_init__(self):
        if self.huber_k is not None and not (np.isfinite(self.huber_k) and self.huber_k > 0):
            raise InvalidInput("huber_k", "bad_value", f"must be > 0 or None, got {self.huber_k!r}")
        if not (isinstance(self.max_iterations, (int, np.integer)) and self.max_iterations >= 1):
            raise InvalidInput("max_iterations", "bad_value", f"must be an integer >= 1, got {self.max_iterations!r}")
        for name in ("relative_error_tol", "determined_ratio", "min_ray_angle_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InvalidInput(name, "bad_value", f"must be > 0, got {v!r}")
