"""Cameras and rigs: intrinsics, distortion, image size and how each camera is mounted."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.rotations import invert_T
from mri3d.pose.georeference import Mounting


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in OpenCV's model.

    ``K`` (3, 3) in pixels, ``dist`` OpenCV coefficients (k1, k2, p1, p2[, k3...]),
    ``size_px`` (width, height). Pixels are (u, v) = (column, row) with the
    centre of the top-left pixel at (0, 0). ``rectified`` says the images are
    already undistorted and rectified (``dist`` is then all zeros).
    """

    name: str
    K: np.ndarray
    size_px: tuple[int, int]
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rectified: bool = False

    def __post_init__(self):
        K = np.asarray(self.K, float)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError("must be a finite 3x3 matrix", f"camera {self.name}: K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
            raise InputError("must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0", f"camera {self.name}: K")
        w, h = self.size_px
        if int(w) <= 0 or int(h) <= 0:
            raise InputError("width and height must be positive", f"camera {self.name}: size_px")
        d = np.asarray(self.dist, float)
        if d.ndim != 1 or len(d) not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise InputError("must be 4, 5, 8, 12 or 14 finite OpenCV coefficients", f"camera {self.name}: dist")


@dataclass(frozen=True)
class RigCamera:
    camera: Camera
    mounting: Mounting


@dataclass(frozen=True)
class Rig:
    """Cameras on one body; ``left``/``right`` name the stereo pair when there is one."""

    name: str
    cameras: dict[str, RigCamera]
    left: str | None = None
    right: str | None = None

    def __post_init__(self):
        for role in (self.left, self.right):
            if role is not None and role not in self.cameras:
                raise InputError(f"names no camera of the rig ({sorted(self.cameras)})", f"rig {self.name}: {role}")

    @property
    def T_left_from_right(self) -> np.ndarray:
        """(4, 4) stereo extrinsics: right-camera coordinates into left-camera coordinates."""
        left = self.cameras[self.left].mounting.T_imu_from_cam
        right = self.cameras[self.right].mounting.T_imu_from_cam
        return invert_T(left) @ right

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_left_from_right[:3, 3]))
