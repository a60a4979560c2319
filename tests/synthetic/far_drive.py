"""A synthetic stereo drive down a street and photos taken inside it and beyond its end, with exact truth.

The street of :func:`tests.synthetic.scene.build_scene` runs east (ENU x); its facades' texture is
stretched four times along the track so it repeats only every 164 m (at 82 m a photo 40 m past the
end matched the drive's start: a look-alike place). A rectified stereo rig (``BASELINE_M`` to the
right of the left camera, like the Karlsruhe rig's 0.57 m) is driven along x from 0 to
``(pairs - 1) * step_m``, looking east and ``PITCH_DEG`` down; the query photos are left-camera views
at other places: ``inside`` between stored pairs, ``beyond`` 5-40 m past the last pair (the database
sees those places only from afar).

Frames: ``enu`` world, ``cam`` OpenCV (x right, y down, z forward); poses are ``T_enu_from_cam`` (4, 4).
This module does not import mri3d.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .scene import Scene, build_scene, look

BASELINE_M = 0.57
PITCH_DEG = -5.0
GROUND_UP_M = -1.6


def street(seed: int) -> Scene:
    """The street scene, 160 m long, facades' texture stretched x4 along the track (period 164 m)."""
    scene = build_scene(np.array([[-20.0, 0.0, 0.0], [140.0, 0.0, 0.0]]), ground_up=GROUND_UP_M, seed=seed)
    surfaces = tuple(dataclasses.replace(s, texture_scale=(0.25, 1.0)) if s.name.startswith("facade") else s
                     for s in scene.surfaces)
    return dataclasses.replace(scene, surfaces=surfaces)


def camera(width_px: int, height_px: int, focal_px: float) -> np.ndarray:
    """K (3, 3) with the principal point at the image centre."""
    return np.array([[focal_px, 0.0, (width_px - 1) / 2.0], [0.0, focal_px, (height_px - 1) / 2.0], [0, 0, 1.0]])


def stereo_drive(pairs: int, step_m: float, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """(T_enu_from_left, T_enu_from_right) of ``pairs`` stereo pairs along x, with a few centimetres and
    tenths of a degree of wander (a real drive is not a rail)."""
    out = []
    for k in range(pairs):
        T_left = look([k * step_m, rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.05)],
                      rng.uniform(-1.0, 1.0), PITCH_DEG + rng.uniform(-0.5, 0.5))
        T_right = T_left.copy()
        T_right[:3, 3] = T_left[:3, 3] + BASELINE_M * T_left[:3, 0]
        out.append((T_left, T_right))
    return out


def queries(end_x_m: float, rng: np.random.Generator, inside: int, beyond: int,
            beyond_m=(5.0, 40.0)) -> list[tuple[str, float, np.ndarray]]:
    """(kind, metres past the last pair, T_enu_from_cam) of photos ``inside`` the drive and ``beyond`` its end
    (spread evenly over ``beyond_m``), from other places across the street and other headings."""
    out = []
    for _ in range(inside):
        x = rng.uniform(0.5, end_x_m - 0.5)
        out.append(("inside", 0.0, look([x, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.4)],
                                        rng.uniform(-8.0, 8.0), PITCH_DEG + rng.uniform(-3.0, 3.0))))
    for d in np.linspace(beyond_m[0], beyond_m[1], beyond) if beyond else []:
        out.append(("beyond", float(d), look([end_x_m + d, rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.4)],
                                             rng.uniform(-8.0, 8.0), PITCH_DEG + rng.uniform(-3.0, 3.0))))
    return out


def manifest(name: str, K: np.ndarray, size_px, pairs: list[tuple[str, str, np.ndarray]],
             origin=(49.0, 8.4, 150.0), sigma_position_m: float = 1e-4, sigma_attitude_deg: float = 1e-4) -> dict:
    """An mri3d manifest (a dict) of surveyed stereo pairs: (left path, right path, T_enu_from_left) each; the
    stored poses declared exact (0.1 mm, 0.0001 deg) by default, so a check is of everything else."""
    cam = {"K": np.asarray(K).tolist(), "size_px": list(size_px), "dist": [0, 0, 0, 0, 0], "rectified": True}
    right = np.eye(4)
    right[0, 3] = BASELINE_M
    return {"format": "mri3d-manifest/1", "name": name,
            "origin": {"lat_deg": origin[0], "lon_deg": origin[1], "h_m": origin[2]},
            "rig": {"name": "synthetic-stereo", "stereo": ["left", "right"],
                    "cameras": {"left": {**cam, "T_imu_from_cam": np.eye(4).tolist()},
                                "right": {**cam, "T_left_from_cam": right.tolist()}}},
            "pairs": [{"frame": f"{k:06d}", "left": str(a), "right": str(b), "T_enu_from_left": np.asarray(T).tolist(),
                       "sigma_position_m": [sigma_position_m] * 3, "sigma_attitude_deg": [sigma_attitude_deg] * 3}
                      for k, (a, b, T) in enumerate(pairs)]}


IMAGE_NOISE_DN = 2.0    # Gaussian sensor noise added to the renders, grey levels (a real camera's is 1-3)


def photo(scene: Scene, K: np.ndarray, T_enu_from_cam: np.ndarray, size_px, rng: np.random.Generator) -> np.ndarray:
    """A gray uint8 render with sensor noise (clean renders give SIFT keypoints ~0.07 px accurate, far better
    than a real photo's, and would test only the noise floors)."""
    img = scene.render(K, T_enu_from_cam, size_px, gray=True).astype(np.float32)
    return np.clip(np.rint(img + rng.normal(0.0, IMAGE_NOISE_DN, img.shape)), 0, 255).astype(np.uint8)
