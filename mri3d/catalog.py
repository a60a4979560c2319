"""Read services: stored pairs and images as JSON-ready dicts, and spatial look-ups.

The same dicts are printed by the CLI and served by the HTTP API. A camera's
JSON gives its pose in every frame a user may want (ENU, ECEF, geodetic) and
its attitude both as roll/pitch/yaw and omega/phi/kappa (README "Conventions").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyproj import Geod

from mri3d.adjustment import so3
from mri3d.db.store import SUFFIXES, Store
from mri3d.errors import InputError, NotFoundError, StorageError
from mri3d.frames.geodesy import LocalFrame, check_geodetic, crs_from_geodetic, near_box, transformation_description
from mri3d.frames.rotations import opk_from_R_enu_from_cam, rpy_from_R_nav_from_imu

# Camera axes (x right, y down, z forward) to a body-like frame (x forward, y left, z up).
R_cam_from_fwd = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
COVARIANCE_ORDER = ["e_m", "n_m", "u_m", "theta_e_rad", "theta_n_rad", "theta_u_rad"]
MAX_RADIUS_M = 100_000.0
MAX_ID = 2**63 - 1
_GEOD = Geod(ellps="WGS84")


def check_id(value: int, field: str) -> int:
    if not 0 < value <= MAX_ID:
        raise NotFoundError(f"no record with id {value}", field)
    return value


def time_json(t_s: float, scale: str, origin_s: int, source: str | None) -> dict:
    """An exposure time: seconds since the drive's whole-second origin on its scale, and the source's text."""
    return {"scale": scale, "origin_s": origin_s, "since_origin_s": t_s, "absolute_s": origin_s + t_s,
            "source": source}


def project_frame(store: Store, project_id: int) -> LocalFrame:
    """The project's ENU frame."""
    return pair_frame(store.get_project(project_id))


def pair_frame(row: dict) -> LocalFrame:
    """The ENU frame of a row with a project's origin columns: a project row, or a pair row from
    ``store.get_pair`` (which carries them: no second query). Made once per origin and process (immutable)."""
    return _local_frame(float(row["origin_lat_deg"]), float(row["origin_lon_deg"]), float(row["origin_h_m"]))


@functools.lru_cache(maxsize=256)
def _local_frame(lat_deg: float, lon_deg: float, h_m: float) -> LocalFrame:
    return LocalFrame(lat_deg, lon_deg, h_m)


def counts(store: Store) -> dict[str, int]:
    """How many projects, drives, samples, images, pairs and files the database holds."""
    return store.counts()


def project_json(store: Store, project_id: int) -> dict:
    p = store.get_project(project_id)
    return {"id": p["id"], "name": p["name"],
            "origin": {"lat_deg": p["origin_lat_deg"], "lon_deg": p["origin_lon_deg"], "h_m": p["origin_h_m"]},
            "enu": "east, north, up tangent plane at the origin (ellipsoidal height, WGS 84)"}


def attitude_deg(R_enu_from_cam: np.ndarray) -> dict:
    """Roll/pitch/yaw of the camera's forward axis and omega/phi/kappa, degrees (README conventions)."""
    roll, pitch, yaw = rpy_from_R_nav_from_imu(R_enu_from_cam @ R_cam_from_fwd)
    omega, phi, kappa = opk_from_R_enu_from_cam(R_enu_from_cam)
    return {k: float(np.degrees(v)) for k, v in
            dict(roll=roll, pitch=pitch, yaw=yaw, omega=omega, phi=phi, kappa=kappa).items()}


def mount_calibration_json(store: Store, rig_id: int, T_imu_from_cam_written) -> dict | None:
    """The rig's latest applied mount calibration (``mri3d adjust --calibrate``) as it applies to one of its
    cameras, or None. The run estimates the left camera's mount; the rig is rigid, so camera c's calibrated
    mount is ``T_imu_from_left_cal @ inv(T_imu_from_left_written) @ T_imu_from_c_written``."""
    run = store.latest_mount_calibration(int(rig_id))
    if run is None:
        return None
    T_imu_from_left_cal = np.array(run["T_imu_from_left"], float)
    d_l, d_b = np.array(run["delta_lever_arm_m"], float), np.array(run["delta_boresight_rad"], float)
    T_imu_from_left_written = np.eye(4)
    T_imu_from_left_written[:3, :3] = so3.exp(-d_b) @ T_imu_from_left_cal[:3, :3]
    T_imu_from_left_written[:3, 3] = T_imu_from_left_cal[:3, 3] - d_l
    T_imu_from_cam_cal = (T_imu_from_left_cal @ np.linalg.inv(T_imu_from_left_written)
                          @ np.array(T_imu_from_cam_written, float))
    sigma = np.sqrt(np.clip(np.diag(np.array(run["mount_covariance"], float)), 0.0, None))
    names = ("lever_arm_x", "lever_arm_y", "lever_arm_z", "boresight_x", "boresight_y", "boresight_z")
    return {"run_id": run["id"], "drive_id": run["drive_id"], "created_at": run["created_at"], "frame": "imu",
            "T_imu_from_cam": T_imu_from_cam_cal.tolist(),
            "delta_lever_arm_m": d_l.tolist(), "sigma_lever_arm_m": sigma[:3].tolist(),
            "delta_boresight_deg": np.degrees(d_b).tolist(), "sigma_boresight_deg": np.degrees(sigma[3:]).tolist(),
            "determined": dict(zip(names, map(bool, run["mount_determined"]))),
            "calibrate": list((run.get("options") or {}).get("calibrate") or [])}


def image_json(store: Store, image_id: int, frame: LocalFrame | None = None, crs: str | None = None) -> dict:
    """One image with its camera and its current pose in ENU, ECEF and geodetic, with covariance."""
    row = store.get_image(check_id(image_id, "image_id"))
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    frame = frame or project_frame(store, row["project_id"])
    T_enu_from_cam = np.array(row["T_enu_from_cam"])
    cov = np.array(row["pose_covariance"])
    T_ecef_from_cam = frame.T_ecef_from_enu @ T_enu_from_cam
    sigma = np.sqrt(np.diag(cov))
    position = {"lat_deg": row["lat_deg"], "lon_deg": row["lon_deg"], "h_m": row["h_m"],
                "ecef_m": T_ecef_from_cam[:3, 3].tolist(), "enu_m": T_enu_from_cam[:3, 3].tolist()}
    if crs:
        position["crs"] = crs
        position["crs_xyz"] = crs_from_geodetic(crs, row["lat_deg"], row["lon_deg"], row["h_m"])[0].tolist()
        position["crs_transformation"] = transformation_description("EPSG:4979", crs)
    return {
        "id": row["id"], "drive": row["drive_name"],
        "time": time_json(row["t_s"], row["time_scale"], row["time_origin_s"], row["source_time"]),
        "camera": {"name": row["camera_name"], "K": row["K"], "dist": row["dist"],
                   "size_px": [row["width_px"], row["height_px"]], "rectified": bool(row["rectified"]),
                   "T_imu_from_cam": row["T_imu_from_cam"],
                   "mount_calibration": mount_calibration_json(store, row["rig_id"], row["T_imu_from_cam"])},
        "position": position,
        "R_enu_from_cam": T_enu_from_cam[:3, :3].tolist(),
        "T_enu_from_cam": T_enu_from_cam.tolist(),
        "T_ecef_from_cam": T_ecef_from_cam.tolist(),
        "attitude_deg": attitude_deg(T_enu_from_cam[:3, :3]),
        "pose_source": row["pose_source"],
        "pose_history": [dict(p, current=bool(p["current"])) for p in store.pose_history(row["id"])],
        "covariance": {"frame": "enu", "order": COVARIANCE_ORDER, "matrix": cov.tolist()},
        "sigma": {"enu_m": sigma[:3].tolist(), "attitude_deg": np.degrees(sigma[3:]).tolist()},
        "file": {"sha256": row["blob_sha256"], "media_type": row["media_type"], "size_bytes": row["size_bytes"]},
    }


def pair_json(store: Store, pair_id: int, crs: str | None = None) -> dict:
    """A stereo pair: both images as :func:`image_json` gives them, and the stereo extrinsics."""
    row = store.get_pair(check_id(pair_id, "pair_id"))
    if row is None:
        raise NotFoundError(f"no pair with id {pair_id}", "pair_id")
    frame = pair_frame(row)
    left = image_json(store, row["left_image_id"], frame, crs)
    right = image_json(store, row["right_image_id"], frame, crs)
    T_left_from_right = np.linalg.inv(np.array(left["T_enu_from_cam"])) @ np.array(right["T_enu_from_cam"])
    return {"id": row["id"], "drive": row["drive_name"], "frame": row["frame"],
            "time": time_json(row["t_s"], row["time_scale"], row["time_origin_s"], left["time"]["source"]),
            "baseline_m": float(np.linalg.norm(T_left_from_right[:3, 3])),
            "T_left_from_right": T_left_from_right.tolist(), "left": left, "right": right}


def image_file(store: Store, image_id: int) -> tuple[Path, str, str]:
    """(path, media type, sha256) of a stored image's file; StorageError if the file has gone."""
    row = store.get_image(check_id(image_id, "image_id"))
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    path = store.blob_path(row["blob_sha256"], SUFFIXES[row["media_type"]])
    if not path.is_file():
        raise StorageError(f"the file of image {image_id} is missing from the image store")
    return path, row["media_type"], row["blob_sha256"]


@dataclass(frozen=True)
class PairQuery:
    """Filters of a pair listing. ``near`` is (lat_deg, lon_deg) with ``radius_m``;
    ``bbox`` is (min_lon, min_lat, max_lon, max_lat), GeoJSON order."""

    near: tuple[float, float] | None = None
    radius_m: float | None = None
    bbox: tuple[float, float, float, float] | None = None
    drive: str | None = None
    limit: int = 100
    offset: int = 0

    def __post_init__(self):
        if (self.near is None) != (self.radius_m is None):
            raise InputError("near and radius_m go together", "radius_m" if self.near else "near")
        if self.near is not None:
            check_geodetic(self.near[0], self.near[1], field="near")
            if not (np.isfinite(self.radius_m) and 0 < self.radius_m <= MAX_RADIUS_M):
                raise InputError(f"must be a distance in (0, {MAX_RADIUS_M:.0f}] metres", "radius_m")
        if self.bbox is not None:
            w, s, e, n = self.bbox
            check_geodetic([s, n], [w, e], field="bbox")
            if not (w <= e and s <= n):
                raise InputError("must be min_lon,min_lat,max_lon,max_lat with min <= max", "bbox")
        if not 1 <= self.limit <= 1000:
            raise InputError("must be between 1 and 1000", "limit")
        if self.offset < 0:
            raise InputError("must not be negative", "offset")


def _spatial_rows(store: Store, q: PairQuery, lookup) -> list[dict]:
    """Rows of ``lookup(drive_id, box)`` filtered exactly by the query's box and circle."""
    drive_id = None
    if q.drive is not None:
        drive = store.find_drive(q.drive)
        if drive is None:
            raise NotFoundError(f"no drive {q.drive!r}", "drive")
        drive_id = drive["id"]
    box = None
    if q.bbox is not None:
        box = (q.bbox[1], q.bbox[0], q.bbox[3], q.bbox[2])
    if q.near is not None:
        box = near_box(q.near[0], q.near[1], q.radius_m)
    rows = lookup(drive_id, box)  # the R*Tree holds 32-bit floats: filter exactly below
    if q.bbox is not None:
        rows = [r for r in rows if q.bbox[1] <= r["lat_deg"] <= q.bbox[3] and q.bbox[0] <= r["lon_deg"] <= q.bbox[2]]
    if q.near is not None and rows:
        lat = np.array([r["lat_deg"] for r in rows])
        lon = np.array([r["lon_deg"] for r in rows])
        _, _, d = _GEOD.inv(np.full(len(rows), q.near[1]), np.full(len(rows), q.near[0]), lon, lat)
        rows = [dict(r, distance_m=float(dist)) for r, dist in zip(rows, d) if dist <= q.radius_m]
        rows.sort(key=lambda r: (r["distance_m"], r["id"]))
    return rows


def _page(rows: list[dict], q: PairQuery, keys: tuple[str, ...]) -> dict:
    items = [{k: r[k] for k in keys if k in r} for r in rows[q.offset:q.offset + q.limit]]
    for item in items:
        item["time_since_origin_s"] = item.pop("t_s")
    return {"items": items, "total": len(rows), "limit": q.limit, "offset": q.offset}


def list_pairs(store: Store, q: PairQuery) -> dict:
    """Pairs matching the query, paginated; each item with id, time and the left camera's position.

    In id order, or nearest first when ``near`` is given.
    """
    rows = _spatial_rows(store, q, store.pair_ids)
    return _page(rows, q, ("id", "drive_id", "frame", "t_s", "lat_deg", "lon_deg", "h_m", "distance_m"))


def drive_track(store: Store, drive: str) -> dict:
    """A drive's track: the projection centre of each exposure's first camera (a pair's left image; an image of
    no pair, itself) in time order, with ids and times, and the track's horizontal geodesic length (m)."""
    found = store.find_drive(drive)
    if found is None:
        raise NotFoundError(f"no drive {drive!r}", "drive")
    lefts = {r["left_image_id"]: r["id"] for r in store.pair_ids(found["id"])}
    rows = [r for r in store.image_ids(found["id"]) if r["id"] in lefts or r["pair_id"] is None]
    rows.sort(key=lambda r: (r["t_s"], r["id"]))
    points = [{"image_id": r["id"], "pair_id": lefts.get(r["id"]), "time_since_origin_s": r["t_s"],
               "lat_deg": r["lat_deg"], "lon_deg": r["lon_deg"], "h_m": r["h_m"]} for r in rows]
    length = 0.0
    if len(points) >= 2:
        lon = np.array([p["lon_deg"] for p in points])
        lat = np.array([p["lat_deg"] for p in points])
        length = float(np.sum(_GEOD.inv(lon[:-1], lat[:-1], lon[1:], lat[1:])[2]))
    return {"drive": found["name"], "drive_id": found["id"], "points": points, "length_horizontal_m": length}


def list_images(store: Store, q: PairQuery) -> dict:
    """Images (of pairs or not) matching the query, paginated, like :func:`list_pairs`.

    Each item also carries what a map needs to draw the camera without asking for it alone: the drive's name,
    the pose's source, the yaw of the optical axis (``attitude_deg``'s yaw: 0 = looking east, counter-clockwise,
    degrees), the position's ENU sigmas (m) and its horizontal covariance (east, north; m^2), all from the
    current pose as :func:`image_json` gives it.
    """
    rows = _spatial_rows(store, q, store.image_ids)
    page = _page(rows, q, ("id", "drive_id", "camera", "pair_id", "t_s", "lat_deg", "lon_deg", "h_m", "distance_m"))
    for item, row in zip(page["items"], store.get_images([item["id"] for item in page["items"]]), strict=True):
        R_enu_from_cam = np.array(row["T_enu_from_cam"], float)[:3, :3]
        cov = np.array(row["pose_covariance"], float)
        item["drive"] = row["drive_name"]
        item["pose_source"] = row["pose_source"]
        item["yaw_deg"] = attitude_deg(R_enu_from_cam)["yaw"]
        item["sigma_enu_m"] = np.sqrt(np.diag(cov)[:3]).tolist()
        item["covariance_en_m2"] = cov[:2, :2].tolist()
    return page
