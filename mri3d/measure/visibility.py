"""Which stored images see a point, where, and how well a measurement there would do.

The inverse of measuring: before a user measures a known object, they need the images that show it. For a
point given in WGS 84 (latitude, longitude, ellipsoidal height) an image *sees* it when, with its current
pose, the point is in front of the camera (z_cam > 0), within ``max_range_m`` of the projection centre and
projects inside the image (the raw pixel, lens distortion applied, inside [-0.5, w - 0.5] x [-0.5, h - 0.5]).
Occlusion is not tested: a wall between camera and point is not known to the database.

For each image its raw pixel is given, and for an image whose pair's other camera sees the point too, the
precision the pair's measurement would have there: the same least-squares intersection a measurement runs
(:func:`mri3d.adjustment.intersection.intersect`), fed with the exact projections, ``sigma_px`` of image
noise (default :data:`~mri3d.measure.rays.DEFAULT_SIGMA_PX`, the measurement's own default for given pixels)
and the pair's rigid pose covariance: its ``sigma_enu_m`` (image and pose), ``sigma_image_only_enu_m``,
``dop`` and ``intersection_angle_deg`` are what ``POST /measure/point`` with those two pixels reports.
Best first: images whose pair can measure the point, by predicted 3D sigma, then the others by range.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from mri3d.adjustment.errors import DegenerateGeometry
from mri3d.adjustment.intersection import intersect, project
from mri3d.catalog import PairQuery, project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.frames.geodesy import check_geodetic, near_box
from mri3d.measure.rays import (DEFAULT_SIGMA_PX, MIN_INTERSECTION_ANGLE_DEG, StoredCamera, joint_pose_covariance,
                                load_camera)
from mri3d.vision.rectification import undistorted_pixels

MAX_RANGE_M = 10_000.0
"""Largest ``max_range_m`` a query may ask for, metres."""

DEFAULT_RANGE_M = 100.0
"""Default largest camera-to-point distance, metres (a stereo pair's depth sigma grows with the square of it)."""


def images_seeing(store: Store, lat_deg: float, lon_deg: float, h_m: float, max_range_m: float = DEFAULT_RANGE_M,
                  drive: str | None = None, limit: int = 100, offset: int = 0,
                  sigma_px: float = DEFAULT_SIGMA_PX) -> dict:
    """The stored images that see the point (WGS 84 degrees, ellipsoidal metres), best first, paginated like
    ``mri3d.catalog.list_images``: ``{items, total, limit, offset}``. See the module docstring."""
    check_geodetic(lat_deg, lon_deg, h_m, field="sees")
    if not (isinstance(max_range_m, (int, float)) and math.isfinite(max_range_m) and 0 < max_range_m <= MAX_RANGE_M):
        raise InputError(f"must be a distance in (0, {MAX_RANGE_M:.0f}] metres", "max_range_m")
    PairQuery(drive=drive, limit=limit, offset=offset)          # the listing's own checks of limit and offset
    drive_id = None
    if drive is not None:
        found = store.find_drive(drive)
        if found is None:
            raise NotFoundError(f"no drive {drive!r}", "drive")
        drive_id = found["id"]
    rows = store.image_ids(drive_id, near_box(lat_deg, lon_deg, max_range_m))
    seen = {}
    point_in_project: dict[int, np.ndarray] = {}        # the point in each project's ENU frame, metres
    for row in rows:
        camera = load_camera(store, row["id"], row["pair_id"])
        if camera.project_id not in point_in_project:
            point_in_project[camera.project_id] = project_frame(store, camera.project_id).enu_from_geodetic(
                lat_deg, lon_deg, h_m)[0]
        X_enu = point_in_project[camera.project_id]
        view = _view(camera, X_enu, max_range_m)
        if view is not None:
            seen[row["id"]] = (row, camera, X_enu, view)
    items = []
    by_pair: dict[int, list[int]] = {}
    for image_id, (row, *_rest) in seen.items():
        if row["pair_id"] is not None:
            by_pair.setdefault(row["pair_id"], []).append(image_id)
    for image_id, (row, camera, X_enu, view) in seen.items():
        mates = by_pair.get(row["pair_id"], []) if row["pair_id"] is not None else []
        predicted = None
        if len(mates) == 2:
            cams = sorted((seen[i][1] for i in mates), key=lambda c: c.image_id)
            predicted = _predicted(cams, X_enu, sigma_px)
        items.append({"id": image_id, "drive_id": row["drive_id"], "camera": row["camera"], "pair_id": row["pair_id"],
                      "time_since_origin_s": row["t_s"], "lat_deg": row["lat_deg"], "lon_deg": row["lon_deg"],
                      "h_m": row["h_m"], "px": view["px"], "range_m": view["range_m"], "depth_m": view["depth_m"],
                      "pair_sees": len(mates) == 2, "predicted": predicted})
    items.sort(key=_rank)
    return {"items": items[offset:offset + limit], "total": len(items), "limit": limit, "offset": offset}


def _view(camera: StoredCamera, X_enu: np.ndarray, max_range_m: float) -> dict | None:
    """The raw pixel, range and depth of the point in the camera, or None when the camera does not see it."""
    T = camera.T_enu_from_cam
    R, c = T[:3, :3], T[:3, 3]
    X_cam = R.T @ (X_enu - c)
    rng = float(np.linalg.norm(X_enu - c))
    if X_cam[2] <= 0 or rng > max_range_m:
        return None
    rvec, _ = cv2.Rodrigues(R.T)
    dist = camera.dist if np.any(camera.dist) and not camera.rectified else np.zeros(5)
    px = cv2.projectPoints(X_enu[None].astype(np.float64), rvec, -R.T @ c, camera.K, dist)[0].reshape(2)
    w, h = camera.size_px
    if not (np.all(np.isfinite(px)) and -0.5 <= px[0] <= w - 0.5 and -0.5 <= px[1] <= h - 0.5):
        return None
    if np.any(dist) and not _distortion_is_monotonic(camera, X_cam):
        return None                       # beyond the fold of the distortion model: the pixel would be a ghost
    return {"px": px.tolist(), "range_m": rng, "depth_m": float(X_cam[2])}


def _distortion_is_monotonic(camera: StoredCamera, X_cam: np.ndarray) -> bool:
    """True when undistorting the projected pixel gives the point's own normalised ray back (1e-6): beyond the
    fold, the pixel undistorts to the other (real) ray through it."""
    x = X_cam[:2] / X_cam[2]
    px = cv2.projectPoints(X_cam[None], np.zeros(3), np.zeros(3), camera.K, camera.dist)[0].reshape(1, 2)
    try:
        ideal = undistorted_pixels(px, camera.K, camera.dist)[0]
    except GeometryError:
        return False
    back = np.linalg.solve(camera.K, np.array([ideal[0], ideal[1], 1.0]))[:2]
    return bool(np.linalg.norm(back - x) < 1e-6)


def _predicted(cameras: list[StoredCamera], X_enu: np.ndarray, sigma_px: float) -> dict:
    """What a measurement of the point in this pair would report: the intersection of its exact projections."""
    K = np.array([c.K for c in cameras])
    T_enu_from_cam = np.array([c.T_enu_from_cam for c in cameras])
    try:
        uv = project(K, T_enu_from_cam, X_enu)         # undistorted pixels, as the intersection takes them
        r = intersect(K, T_enu_from_cam, uv, sigma_px, joint_pose_covariance(cameras),
                      min_angle_deg=MIN_INTERSECTION_ANGLE_DEG)
    except DegenerateGeometry as exc:
        return {"refused": exc.reason}
    return {"sigma_px": sigma_px, "sigma_enu_m": np.sqrt(np.diag(r.cov_total)).tolist(),
            "sigma_image_only_enu_m": np.sqrt(np.diag(r.cov_image)).tolist(),
            "sigma_3d_m": float(np.sqrt(np.trace(r.cov_total))), "dop": r.dop,
            "intersection_angle_deg": r.intersection_angle_deg, "image_ids": [c.image_id for c in cameras]}


def _rank(item: dict) -> tuple:
    p = item["predicted"]
    if p is not None and "sigma_3d_m" in p:
        return (0, p["sigma_3d_m"], item["range_m"], item["id"])
    return (1, item["range_m"], item["id"])
