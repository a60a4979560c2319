"""Writes and reads of mri3d's records, as plain dicts. Private to ``mri3d.db``: the rest of mri3d calls the
methods of ``Store`` and of its ``Transaction`` (``with store.write() as tx``), which call these."""

from __future__ import annotations

import json

from sqlite_utils import Database

from mri3d.db.common import DatabaseError, dumps, now_iso
from mri3d.db.packing import decode_image_row

SQLITE_MAX_INTEGER = 2**63 - 1  # a larger id cannot be bound as an SQLite INTEGER (OverflowError)


class ConflictError(DatabaseError):
    """A record exists under the same name with different content."""


# ---- writes -----------------------------------------------------------------------


def ensure_project(db: Database, name: str, origin_lat_deg: float, origin_lon_deg: float, origin_h_m: float,
                   default_crs: str | None = None) -> dict:
    """The project called ``name``, created with this origin if it does not exist yet."""
    rows = list(db["project"].rows_where("name = ?", [name]))
    if rows:
        return rows[0]
    pid = db["project"].insert(
        {"name": name, "origin_lat_deg": origin_lat_deg, "origin_lon_deg": origin_lon_deg,
         "origin_h_m": origin_h_m, "default_crs": default_crs, "created_at": now_iso()}
    ).last_pk
    return db["project"].get(pid)


def _camera_row(rig_id: int, cam: dict) -> dict:
    return {
        "rig_id": rig_id, "name": cam["name"], "width_px": int(cam["size_px"][0]), "height_px": int(cam["size_px"][1]),
        "K": dumps(cam["K"]), "dist": dumps(cam["dist"]), "rectified": int(bool(cam["rectified"])),
        "T_imu_from_cam": dumps(cam["T_imu_from_cam"]), "sigma_lever_arm_m": dumps(cam["sigma_lever_arm_m"]),
        "sigma_boresight_rad": dumps(cam["sigma_boresight_rad"]),
    }


def ensure_rig(db: Database, project_id: int, name: str, cameras: list[dict], left: str | None,
               right: str | None) -> dict[str, int]:
    """Store a rig with its cameras, or check an existing one is identical; returns camera ids by name."""
    rows = list(db["rig"].rows_where("project_id = ? AND name = ?", [project_id, name]))
    if rows:
        rig_id = rows[0]["id"]
        stored = {r["name"]: r for r in db["camera"].rows_where("rig_id = ?", [rig_id])}
        wanted = {c["name"]: _camera_row(rig_id, c) for c in cameras}
        for cam_name, row in wanted.items():
            have = stored.get(cam_name)
            if have is None or any(have[k] != v for k, v in row.items()):
                raise ConflictError(f"rig {name!r} is stored with a different calibration of camera {cam_name!r}")
        return {n: r["id"] for n, r in stored.items()}
    rig_id = db["rig"].insert({"project_id": project_id, "name": name, "left_camera": left,
                               "right_camera": right}).last_pk
    return {c["name"]: db["camera"].insert(_camera_row(rig_id, c)).last_pk for c in cameras}


def ensure_drive(db: Database, project_id: int, rig_id: int, name: str, **meta) -> tuple[int, bool]:
    """The drive's id and whether it was created now; ConflictError if it exists on another rig."""
    rows = list(db["drive"].rows_where("project_id = ? AND name = ?", [project_id, name]))
    if rows:
        if rows[0]["rig_id"] != rig_id:
            raise ConflictError(f"drive {name!r} is already stored with another rig")
        return rows[0]["id"], False
    row = {"project_id": project_id, "rig_id": rig_id, "name": name, "created_at": now_iso(), **meta}
    return db["drive"].insert(row).last_pk, True


def insert_samples(db: Database, drive_id: int, rows: list[dict]) -> None:
    db["trajectory_sample"].insert_all(({"drive_id": drive_id, **r} for r in rows), ignore=True, batch_size=500)


def _insert_image(db: Database, drive_id: int, image: dict) -> int:
    blob = image["blob"]
    db["blob"].insert(blob, ignore=True)
    row = {k: image[k] for k in ("camera_id", "t_s", "source_time", "source_path", "lat_deg", "lon_deg", "h_m")}
    image_id = db["image"].insert({"drive_id": drive_id, "blob_sha256": blob["sha256"], **row}).last_pk
    pose = image["pose"]
    pose_id = db["pose"].insert({
        "image_id": image_id, "source": pose["source"], "T_enu_from_cam": dumps(pose["T_enu_from_cam"]),
        "covariance": dumps(pose["covariance"]), "created_at": now_iso(), "note": pose.get("note"),
    }).last_pk
    db["image"].update(image_id, {"pose_id": pose_id})
    db.execute("INSERT INTO image_rtree VALUES (?, ?, ?, ?, ?)",
               [image_id, image["lat_deg"], image["lat_deg"], image["lon_deg"], image["lon_deg"]])
    return image_id


def insert_pair(db: Database, drive_id: int, t_s: float, frame: str, left: dict, right: dict) -> tuple[int, bool]:
    """Store a pair with both images and their poses; returns (pair id, created now)."""
    existing = list(db["pair"].rows_where("drive_id = ? AND t_s = ?", [drive_id, t_s]))
    if existing:
        return existing[0]["id"], False
    left_id = _insert_image(db, drive_id, left)
    right_id = _insert_image(db, drive_id, right)
    pair_id = db["pair"].insert({"drive_id": drive_id, "left_image_id": left_id, "right_image_id": right_id,
                                 "t_s": t_s, "frame": frame}).last_pk
    return pair_id, True


def insert_single_image(db: Database, drive_id: int, image: dict) -> tuple[int, bool]:
    """Store one posed image that is not part of a pair; returns (image id, created now)."""
    existing = list(db["image"].rows_where("drive_id = ? AND camera_id = ? AND t_s = ?",
                                           [drive_id, image["camera_id"], image["t_s"]]))
    if existing:
        return existing[0]["id"], False
    return _insert_image(db, drive_id, image), True


def set_current_pose(db: Database, image_id: int, source: str, T_enu_from_cam, covariance, note: str | None,
                     lat_deg: float, lon_deg: float, h_m: float) -> int:
    """Add a pose to an image's history and make it the current one (the older poses stay on record)."""
    pose_id = db["pose"].insert({"image_id": image_id, "source": source, "T_enu_from_cam": dumps(T_enu_from_cam),
                                 "covariance": dumps(covariance), "created_at": now_iso(), "note": note}).last_pk
    db["image"].update(image_id, {"pose_id": pose_id, "lat_deg": lat_deg, "lon_deg": lon_deg, "h_m": h_m})
    db.execute("UPDATE image_rtree SET min_lat = ?, max_lat = ?, min_lon = ?, max_lon = ? WHERE id = ?",
               [lat_deg, lat_deg, lon_deg, lon_deg, image_id])
    return pose_id


def pose_history(db: Database, image_id: int) -> list[dict]:
    """Every pose the image has had, oldest first (without the matrices)."""
    return list(db.query("SELECT pose.id, pose.source, pose.created_at, pose.note, (image.pose_id = pose.id) AS current "
                         "FROM pose JOIN image ON image.id = pose.image_id WHERE pose.image_id = ? ORDER BY pose.id",
                         [image_id]))


def direct_pose(db: Database, image_id: int) -> dict | None:
    """The image's first 'direct' pose (id, T_enu_from_cam, covariance decoded, created_at, note), or None."""
    rows = list(db.query("SELECT id, T_enu_from_cam, covariance, created_at, note FROM pose WHERE image_id = ? "
                         "AND source = 'direct' ORDER BY id LIMIT 1", [image_id]))
    if not rows:
        return None
    return dict(rows[0], T_enu_from_cam=json.loads(rows[0]["T_enu_from_cam"]),
                covariance=json.loads(rows[0]["covariance"]))


def resection_poses(db: Database, drive_id: int) -> list[dict]:
    """Resection poses recorded for the drive's images (image id, note, created_at, whether current)."""
    return list(db.query("SELECT pose.image_id, pose.id AS pose_id, pose.note, pose.created_at, "
                         "(image.pose_id = pose.id) AS current FROM pose JOIN image ON image.id = pose.image_id "
                         "WHERE image.drive_id = ? AND pose.source = 'resection' ORDER BY pose.id", [drive_id]))


def insert_terrain_map(db: Database, drive_id: int, path: str, fmt: str, crs: str | None, points: int,
                       pairs_used: int, report: dict) -> int:
    return db["terrain_map"].insert({"drive_id": drive_id, "path": path, "format": fmt, "crs": crs, "points": points,
                                     "pairs_used": pairs_used, "status": "done", "created_at": now_iso(),
                                     "report": dumps(report)}).last_pk


def terrain_maps(db: Database, map_id: int | None = None) -> list[dict]:
    """Terrain maps built (newest first), or the one with ``map_id``; ``report`` decoded."""
    where, params = ("WHERE terrain_map.id = ?", [map_id]) if map_id is not None else ("", [])
    rows = db.query(f"SELECT terrain_map.*, drive.name AS drive_name FROM terrain_map JOIN drive ON "
                    f"drive.id = terrain_map.drive_id {where} ORDER BY terrain_map.id DESC", params)
    return [dict(r, report=json.loads(r["report"]) if r["report"] else None) for r in rows]


def insert_ingest_run(db: Database, drive_id: int, started_at: str, stored: int, skipped: int, report: dict) -> int:
    return db["ingest_run"].insert({"drive_id": drive_id, "started_at": started_at, "finished_at": now_iso(),
                                    "stored": stored, "skipped": skipped, "report": dumps(report)}).last_pk


def insert_adjustment_run(db: Database, drive_id: int, rig_id: int, options: dict, report: dict, applied: bool,
                          mount: dict | None) -> int:
    row = {"drive_id": drive_id, "rig_id": rig_id, "created_at": now_iso(), "options": dumps(options),
           "report": dumps(report), "applied": int(bool(applied))}
    if mount is not None:
        row.update({k: dumps(mount[k]) for k in ("delta_lever_arm_m", "delta_boresight_rad", "T_imu_from_left")})
        row["mount_covariance"] = dumps(mount["covariance"])
        row["mount_determined"] = dumps([bool(v) for v in mount["determined"]])
    return db["adjustment_run"].insert(row).last_pk


_RUN_JSON = ("options", "report", "delta_lever_arm_m", "delta_boresight_rad", "T_imu_from_left", "mount_covariance",
             "mount_determined")


def _run(row: dict) -> dict:
    out = {k: (json.loads(v) if k in _RUN_JSON and v is not None else v) for k, v in row.items()}
    out["applied"] = bool(out["applied"])
    return out


def adjustment_runs(db: Database, drive_id: int) -> list[dict]:
    """The drive's adjustment runs in id order, JSON columns decoded."""
    return [_run(r) for r in db["adjustment_run"].rows_where("drive_id = ?", [drive_id], order_by="id")]


def latest_adjustment(db: Database, drive_id: int) -> dict | None:
    rows = list(db["adjustment_run"].rows_where("drive_id = ?", [drive_id], order_by="id DESC", limit=1))
    return _run(rows[0]) if rows else None


def latest_mount_calibration(db: Database, rig_id: int) -> dict | None:
    """The rig's newest applied adjustment run that estimated the mount, or None."""
    rows = list(db["adjustment_run"].rows_where("rig_id = ? AND applied = 1 AND T_imu_from_left IS NOT NULL",
                                                [rig_id], order_by="id DESC", limit=1))
    return _run(rows[0]) if rows else None


# ---- reads ------------------------------------------------------------------------

_IMAGE_SQL = """
SELECT image.*, pose.source AS pose_source, pose.T_enu_from_cam, pose.covariance AS pose_covariance,
       pose.created_at AS pose_created_at, camera.name AS camera_name, camera.width_px, camera.height_px,
       camera.K, camera.dist, camera.rectified, camera.T_imu_from_cam, camera.rig_id,
       blob.media_type, blob.size_bytes, drive.name AS drive_name, drive.project_id,
       drive.time_scale, drive.time_origin_s
FROM image JOIN pose ON pose.id = image.pose_id JOIN camera ON camera.id = image.camera_id
JOIN blob ON blob.sha256 = image.blob_sha256 JOIN drive ON drive.id = image.drive_id
"""

_decode = decode_image_row


def get_image(db: Database, image_id: int) -> dict | None:
    rows = list(db.query(_IMAGE_SQL + " WHERE image.id = ?", [image_id]))
    return _decode(rows[0]) if rows else None


def get_images(db: Database, image_ids: list[int]) -> list[dict]:
    """:func:`get_image` of many images in one query per 500 (SQLite's variable limit), in the order asked;
    unknown ids are left out."""
    ids = [int(i) for i in image_ids]
    by_id: dict[int, dict] = {}
    for k in range(0, len(ids), 500):
        chunk = ids[k:k + 500]
        marks = ", ".join("?" * len(chunk))
        by_id.update((r["id"], _decode(r)) for r in db.query(_IMAGE_SQL + f" WHERE image.id IN ({marks})", chunk))
    return [by_id[i] for i in ids if i in by_id]


PAIR_SQL = """
SELECT pair.*, drive.name AS drive_name, drive.project_id, drive.time_scale, drive.time_origin_s,
       project.origin_lat_deg, project.origin_lon_deg, project.origin_h_m,
       li.pose_id AS left_pose_id, li.camera_id AS left_camera_id, lp.created_at AS left_pose_created_at,
       ri.pose_id AS right_pose_id, ri.camera_id AS right_camera_id, rp.created_at AS right_pose_created_at
FROM pair JOIN drive ON drive.id = pair.drive_id JOIN project ON project.id = drive.project_id
JOIN image li ON li.id = pair.left_image_id JOIN pose lp ON lp.id = li.pose_id
JOIN image ri ON ri.id = pair.right_image_id JOIN pose rp ON rp.id = ri.pose_id
"""
"""A pair with its drive's name, project (and the project's origin: project rows never change) and time scale,
and each image's current pose and camera row ids (what names a camera's current state: pose and camera rows never
change, a new pose is a new row). Both backends."""


def get_pair(db: Database, pair_id: int) -> dict | None:
    """The pair row (``PAIR_SQL``; images by id only)."""
    rows = list(db.query(PAIR_SQL + " WHERE pair.id = ?", [pair_id]))
    return rows[0] if rows else None


def get_project(db: Database, project_id: int) -> dict | None:
    rows = list(db.query("SELECT * FROM project WHERE id = ?", [project_id]))
    return rows[0] if rows else None


def find_drive(db: Database, name_or_id: str) -> dict | None:
    """The drive with this name, else (for a number) with this id."""
    rows = list(db["drive"].rows_where("name = ?", [name_or_id]))
    if not rows and name_or_id.isascii() and name_or_id.isdigit() and int(name_or_id) <= SQLITE_MAX_INTEGER:
        rows = list(db["drive"].rows_where("id = ?", [int(name_or_id)]))
    return rows[0] if rows else None


def _spatial_query(db: Database, select: str, image_column: str, drive_column: str, drive_id: int | None,
                   bbox: tuple[float, float, float, float] | None, order_by: str) -> list[dict]:
    """``select`` filtered by drive and by a (min_lat, min_lon, max_lat, max_lon) box (inclusive, exact) through
    the R*Tree; ``select`` names the located image ``image``."""
    where, params = [], []
    if bbox is not None:
        select += f" JOIN image_rtree r ON r.id = {image_column}"
        where.append("r.max_lat >= ? AND r.min_lat <= ? AND r.max_lon >= ? AND r.min_lon <= ?")
        params += [bbox[0], bbox[2], bbox[1], bbox[3]]
        # the R*Tree's 32-bit bounds let points up to ~0.4 m outside through: recheck in double precision
        where.append("image.lat_deg BETWEEN ? AND ? AND image.lon_deg BETWEEN ? AND ?")
        params += [bbox[0], bbox[2], bbox[1], bbox[3]]
    if drive_id is not None:
        where.append(f"{drive_column} = ?")
        params.append(drive_id)
    if where:
        select += " WHERE " + " AND ".join(where)
    return list(db.query(f"{select} ORDER BY {order_by}", params))


def pair_ids(db: Database, drive_id: int | None = None,
             bbox: tuple[float, float, float, float] | None = None) -> list[dict]:
    """Pairs (id, t_s, frame, both image ids, left image lat/lon/h) in id order, filtered by drive and a
    (min_lat, min_lon, max_lat, max_lon) box searched through the R*Tree."""
    select = ("SELECT pair.id, pair.t_s, pair.drive_id, pair.frame, pair.left_image_id, pair.right_image_id, "
              "image.lat_deg, image.lon_deg, image.h_m FROM pair "
              "JOIN image ON image.id = pair.left_image_id")
    return _spatial_query(db, select, "pair.left_image_id", "pair.drive_id", drive_id, bbox, "pair.id")


def image_ids(db: Database, drive_id: int | None = None,
              bbox: tuple[float, float, float, float] | None = None) -> list[dict]:
    """Images (id, camera name, pair id if any, t_s, lat/lon/h) in id order, filtered like :func:`pair_ids`."""
    select = ("SELECT image.id, image.drive_id, image.t_s, image.lat_deg, image.lon_deg, image.h_m, "
              "camera.name AS camera, "
              "COALESCE(pl.id, pr.id) AS pair_id FROM image JOIN camera ON camera.id = image.camera_id "
              "LEFT JOIN pair pl ON pl.left_image_id = image.id LEFT JOIN pair pr ON pr.right_image_id = image.id")
    return _spatial_query(db, select, "image.id", "image.drive_id", drive_id, bbox, "image.id")


def ingest_runs(db: Database, drive_id: int) -> list[dict]:
    return [dict(r, report=json.loads(r["report"]) if r["report"] else None)
            for r in db["ingest_run"].rows_where("drive_id = ?", [drive_id], order_by="id")]


def counts(db: Database) -> dict[str, int]:
    return {t: db[t].count for t in ("project", "drive", "trajectory_sample", "image", "pair", "blob")}


def camera_rig_id(db: Database, camera_id: int) -> int | None:
    rows = list(db["camera"].rows_where("id = ?", [camera_id], select="rig_id"))
    return rows[0]["rig_id"] if rows else None


def get_camera(db: Database, camera_id: int) -> dict | None:
    """The camera row (rig_id, name, size, K, dist, rectified, T_imu_from_cam and the mount sigmas), decoded."""
    rows = list(db["camera"].rows_where("id = ?", [camera_id]))
    if not rows:
        return None
    row = _decode(rows[0])
    for k in ("sigma_lever_arm_m", "sigma_boresight_rad"):
        row[k] = json.loads(row[k]) if row[k] is not None else None
    return row


def drive_names(db: Database) -> list[str]:
    """Names of the stored drives, in id order."""
    return [r["name"] for r in db["drive"].rows_where(order_by="id")]


def drive_project_id(db: Database, drive_id: int) -> int | None:
    rows = list(db.query("SELECT project_id FROM drive WHERE id = ?", [drive_id]))
    return rows[0]["project_id"] if rows else None


def pair_count(db: Database, drive_id: int) -> int:
    return db["pair"].count_where("drive_id = ?", [drive_id])


def sample_times(db: Database, drive_id: int) -> list[float]:
    """Times of the drive's trajectory samples, ascending."""
    return [r["t_s"] for r in db.query("SELECT t_s FROM trajectory_sample WHERE drive_id = ? ORDER BY t_s",
                                       [drive_id])]


def stored_at(db: Database, kind: str, drive_id: int, t_s: float) -> int | None:
    """Id of a pair (``kind`` 'pair') or image ('image') of the drive stored at exactly ``t_s``, else None."""
    if kind not in ("pair", "image"):
        raise ValueError(kind)
    rows = list(db.query(f"SELECT id FROM {kind} WHERE drive_id = ? AND t_s = ? LIMIT 1", [drive_id, t_s]))
    return rows[0]["id"] if rows else None


def pair_of_image(db: Database, image_id: int) -> dict | None:
    """(id, left_image_id, right_image_id) of the pair the image belongs to, or None."""
    rows = list(db.query("SELECT id, left_image_id, right_image_id FROM pair WHERE left_image_id = ? "
                         "OR right_image_id = ?", [image_id, image_id]))
    return rows[0] if rows else None
