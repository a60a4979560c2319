"""Reads and writes of mri3d's records on PostgreSQL/PostGIS, as plain dicts: the PostgreSQL twin of
:mod:`mri3d.db.records`, :mod:`mri3d.db.features` and :mod:`mri3d.db.landmarks` (same arguments, same
returned keys, Python types and numpy dtypes). Private to ``mri3d.db``: called only by
:mod:`mri3d.db.postgres`.

Every function takes an open psycopg connection whose rows are dicts (``row_factory=dict_row``).
Positions: ``image.geom`` is ``POINT(lon lat)`` in EPSG:4326 degrees, written with the image row and
moved by :func:`set_current_pose`.
"""

from __future__ import annotations

import json

import numpy as np

from mri3d.db.common import dumps, now_iso
from mri3d.db.packing import (
    decode_image_row,
    feature_row,
    features_from_row,
    landmark_row,
    landmarks_from_row,
    vector_row,
    vectors_from_rows,
)
from mri3d.db.records import PAIR_SQL, ConflictError

_BIGINT = (-2**63, 2**63 - 1)


def _ids(values) -> list[int]:
    """Ids as ints, leaving out those no bigint column can hold (they name nothing)."""
    return [i for i in (int(v) for v in values) if _BIGINT[0] <= i <= _BIGINT[1]]


def _all(conn, sql: str, params=()) -> list[dict]:
    return conn.execute(sql, params).fetchall()


def _one(conn, sql: str, params=()) -> dict | None:
    return conn.execute(sql, params).fetchone()


def _insert(conn, table: str, row: dict, returning: str | None = "id"):
    """INSERT one row (column names quoted, so mixed case survives); the ``returning`` column's value."""
    cols = ", ".join(f'"{k}"' for k in row)
    marks = ", ".join(["%s"] * len(row))
    sql = f"INSERT INTO {table} ({cols}) VALUES ({marks})"
    if returning is None:
        conn.execute(sql, list(row.values()))
        return None
    return conn.execute(sql + f" RETURNING {returning}", list(row.values())).fetchone()[returning]


def _upsert(conn, table: str, row: dict, key: str) -> None:
    cols = ", ".join(f'"{k}"' for k in row)
    marks = ", ".join(["%s"] * len(row))
    sets = ", ".join(f'"{k}" = EXCLUDED."{k}"' for k in row if k != key)
    conn.execute(f"INSERT INTO {table} ({cols}) VALUES ({marks}) ON CONFLICT ({key}) DO UPDATE SET {sets}",
                 list(row.values()))


# ---- writes -----------------------------------------------------------------------


def ensure_project(conn, name: str, origin_lat_deg: float, origin_lon_deg: float, origin_h_m: float,
                   default_crs: str | None = None) -> dict:
    row = _one(conn, "SELECT * FROM project WHERE name = %s", [name])
    if row:
        return row
    pid = _insert(conn, "project", {"name": name, "origin_lat_deg": origin_lat_deg, "origin_lon_deg": origin_lon_deg,
                                    "origin_h_m": origin_h_m, "default_crs": default_crs, "created_at": now_iso()})
    return _one(conn, "SELECT * FROM project WHERE id = %s", [pid])


def _camera_row(rig_id: int, cam: dict) -> dict:
    return {
        "rig_id": rig_id, "name": cam["name"], "width_px": int(cam["size_px"][0]), "height_px": int(cam["size_px"][1]),
        "K": dumps(cam["K"]), "dist": dumps(cam["dist"]), "rectified": int(bool(cam["rectified"])),
        "T_imu_from_cam": dumps(cam["T_imu_from_cam"]), "sigma_lever_arm_m": dumps(cam["sigma_lever_arm_m"]),
        "sigma_boresight_rad": dumps(cam["sigma_boresight_rad"]),
    }


def ensure_rig(conn, project_id: int, name: str, cameras: list[dict], left: str | None,
               right: str | None) -> dict[str, int]:
    row = _one(conn, "SELECT id FROM rig WHERE project_id = %s AND name = %s", [project_id, name])
    if row:
        rig_id = row["id"]
        stored = {r["name"]: r for r in _all(conn, "SELECT * FROM camera WHERE rig_id = %s ORDER BY id", [rig_id])}
        for cam in cameras:
            want, have = _camera_row(rig_id, cam), stored.get(cam["name"])
            if have is None or any(have[k] != v for k, v in want.items()):
                raise ConflictError(f"rig {name!r} is stored with a different calibration of camera {cam['name']!r}")
        return {n: r["id"] for n, r in stored.items()}
    rig_id = _insert(conn, "rig", {"project_id": project_id, "name": name, "left_camera": left, "right_camera": right})
    return {c["name"]: _insert(conn, "camera", _camera_row(rig_id, c)) for c in cameras}


def ensure_drive(conn, project_id: int, rig_id: int, name: str, **meta) -> tuple[int, bool]:
    row = _one(conn, "SELECT id, rig_id FROM drive WHERE project_id = %s AND name = %s", [project_id, name])
    if row:
        if row["rig_id"] != rig_id:
            raise ConflictError(f"drive {name!r} is already stored with another rig")
        return row["id"], False
    return _insert(conn, "drive", {"project_id": project_id, "rig_id": rig_id, "name": name,
                                   "created_at": now_iso(), **meta}), True


def insert_samples(conn, drive_id: int, rows: list[dict]) -> None:
    """Trajectory samples; a stored (drive, t_s) is left alone (like sqlite-utils' ``ignore=True``)."""
    rows = [{"drive_id": drive_id, **r} for r in rows]
    if not rows:
        return
    by_columns: dict[tuple, list[list]] = {}
    for r in rows:
        by_columns.setdefault(tuple(r), []).append(list(r.values()))
    for cols, values in by_columns.items():
        names = ", ".join(f'"{c}"' for c in cols)
        marks = ", ".join(["%s"] * len(cols))
        with conn.cursor() as cur:
            cur.executemany(f"INSERT INTO trajectory_sample ({names}) VALUES ({marks}) ON CONFLICT DO NOTHING",
                            values)


def _set_geom_sql() -> str:
    return "geom = ST_SetSRID(ST_MakePoint(%s, %s), 4326)"


def _insert_image(conn, drive_id: int, image: dict) -> int:
    blob = image["blob"]
    cols = ", ".join(f'"{k}"' for k in blob)
    conn.execute(f"INSERT INTO blob ({cols}) VALUES ({', '.join(['%s'] * len(blob))}) ON CONFLICT DO NOTHING",
                 list(blob.values()))
    row = {k: image[k] for k in ("camera_id", "t_s", "source_time", "source_path", "lat_deg", "lon_deg", "h_m")}
    image_id = _insert(conn, "image", {"drive_id": drive_id, "blob_sha256": blob["sha256"], **row})
    pose = image["pose"]
    pose_id = _insert(conn, "pose", {
        "image_id": image_id, "source": pose["source"], "T_enu_from_cam": dumps(pose["T_enu_from_cam"]),
        "covariance": dumps(pose["covariance"]), "created_at": now_iso(), "note": pose.get("note"),
    })
    geom = [image["lon_deg"], image["lat_deg"]] if image["lat_deg"] is not None else [None, None]
    conn.execute(f"UPDATE image SET pose_id = %s, {_set_geom_sql()} WHERE id = %s", [pose_id, *geom, image_id])
    return image_id


def insert_pair(conn, drive_id: int, t_s: float, frame: str, left: dict, right: dict) -> tuple[int, bool]:
    row = _one(conn, "SELECT id FROM pair WHERE drive_id = %s AND t_s = %s", [drive_id, t_s])
    if row:
        return row["id"], False
    left_id = _insert_image(conn, drive_id, left)
    right_id = _insert_image(conn, drive_id, right)
    return _insert(conn, "pair", {"drive_id": drive_id, "left_image_id": left_id, "right_image_id": right_id,
                                  "t_s": t_s, "frame": frame}), True


def insert_single_image(conn, drive_id: int, image: dict) -> tuple[int, bool]:
    row = _one(conn, "SELECT id FROM image WHERE drive_id = %s AND camera_id = %s AND t_s = %s",
               [drive_id, image["camera_id"], image["t_s"]])
    if row:
        return row["id"], False
    return _insert_image(conn, drive_id, image), True


def set_current_pose(conn, image_id: int, source: str, T_enu_from_cam, covariance, note: str | None,
                     lat_deg: float, lon_deg: float, h_m: float) -> int:
    pose_id = _insert(conn, "pose", {"image_id": image_id, "source": source, "T_enu_from_cam": dumps(T_enu_from_cam),
                                     "covariance": dumps(covariance), "created_at": now_iso(), "note": note})
    conn.execute(f"UPDATE image SET pose_id = %s, lat_deg = %s, lon_deg = %s, h_m = %s, {_set_geom_sql()} "
                 "WHERE id = %s", [pose_id, lat_deg, lon_deg, h_m, lon_deg, lat_deg, image_id])
    return pose_id


def insert_terrain_map(conn, drive_id: int, path: str, fmt: str, crs: str | None, points: int, pairs_used: int,
                       report: dict) -> int:
    return _insert(conn, "terrain_map", {"drive_id": drive_id, "path": path, "format": fmt, "crs": crs,
                                         "points": points, "pairs_used": pairs_used, "status": "done",
                                         "created_at": now_iso(), "report": dumps(report)})


def insert_ingest_run(conn, drive_id: int, started_at: str, stored: int, skipped: int, report: dict) -> int:
    return _insert(conn, "ingest_run", {"drive_id": drive_id, "started_at": started_at, "finished_at": now_iso(),
                                        "stored": stored, "skipped": skipped, "report": dumps(report)})


def insert_adjustment_run(conn, drive_id: int, rig_id: int, options: dict, report: dict, applied: bool,
                          mount: dict | None) -> int:
    row = {"drive_id": drive_id, "rig_id": rig_id, "created_at": now_iso(), "options": dumps(options),
           "report": dumps(report), "applied": int(bool(applied))}
    if mount is not None:
        row.update({k: dumps(mount[k]) for k in ("delta_lever_arm_m", "delta_boresight_rad", "T_imu_from_left")})
        row["mount_covariance"] = dumps(mount["covariance"])
        row["mount_determined"] = dumps([bool(v) for v in mount["determined"]])
    return _insert(conn, "adjustment_run", row)


def insert_token(conn, name: str, role: str, sha256_hex: str) -> int:
    if _one(conn, "SELECT id FROM token WHERE name = %s", [name]):
        raise ConflictError(f"a token called {name!r} exists (names stay taken after revoking)")
    return _insert(conn, "token", {"name": name, "role": role, "sha256": sha256_hex, "created_at": now_iso()})


def revoke_token(conn, name: str) -> bool:
    cur = conn.execute("UPDATE token SET revoked_at = %s WHERE name = %s AND revoked_at IS NULL", [now_iso(), name])
    return cur.rowcount > 0


def put_features(conn, image_id: int, kp, desc, max_side_px: int = 0) -> None:
    _upsert(conn, "feature", feature_row(image_id, kp, desc, max_side_px), "image_id")


def put_landmarks(conn, image_id: int, keypoint_index, xyz_enu, covariance) -> None:
    _upsert(conn, "landmark", landmark_row(image_id, keypoint_index, xyz_enu, covariance), "image_id")


def put_vector(conn, image_id: int, vocabulary: str, vector) -> None:
    _upsert(conn, "retrieval", vector_row(image_id, vocabulary, vector), "image_id")


# ---- reads ------------------------------------------------------------------------

_IMAGE_COLUMNS = ("id", "drive_id", "camera_id", "blob_sha256", "t_s", "source_time", "source_path", "pose_id",
                  "lat_deg", "lon_deg", "h_m")
_IMAGE_SQL = f"""
SELECT {", ".join("image." + c for c in _IMAGE_COLUMNS)}, pose.source AS pose_source, pose."T_enu_from_cam",
       pose.covariance AS pose_covariance, pose.created_at AS pose_created_at, camera.name AS camera_name,
       camera.width_px, camera.height_px, camera."K", camera.dist, camera.rectified, camera."T_imu_from_cam",
       camera.rig_id, blob.media_type, blob.size_bytes, drive.name AS drive_name, drive.project_id,
       drive.time_scale, drive.time_origin_s
FROM image JOIN pose ON pose.id = image.pose_id JOIN camera ON camera.id = image.camera_id
JOIN blob ON blob.sha256 = image.blob_sha256 JOIN drive ON drive.id = image.drive_id
"""
_decode = decode_image_row


def get_image(conn, image_id: int) -> dict | None:
    row = _one(conn, _IMAGE_SQL + " WHERE image.id = %s", [image_id])
    return _decode(row) if row else None


def get_images(conn, image_ids) -> list[dict]:
    ids = [int(i) for i in image_ids]
    if not ids:
        return []
    by_id = {r["id"]: _decode(r) for r in _all(conn, _IMAGE_SQL + " WHERE image.id = ANY(%s::bigint[])", [_ids(ids)])}
    return [by_id[i] for i in ids if i in by_id]


def get_pair(conn, pair_id: int) -> dict | None:
    return _one(conn, PAIR_SQL + " WHERE pair.id = %s", [pair_id])


def get_project(conn, project_id: int) -> dict | None:
    return _one(conn, "SELECT * FROM project WHERE id = %s", [project_id])


def find_drive(conn, name_or_id: str) -> dict | None:
    row = _one(conn, "SELECT * FROM drive WHERE name = %s", [name_or_id])
    if row is None and name_or_id.isascii() and name_or_id.isdigit() and _ids([name_or_id]):
        row = _one(conn, "SELECT * FROM drive WHERE id = %s", [int(name_or_id)])
    return row


def _spatial_query(conn, select: str, geom_of: str, drive_column: str, drive_id, bbox, order_by: str) -> list[dict]:
    """``select`` filtered by drive and by a (min_lat, min_lon, max_lat, max_lon) box in degrees (inclusive,
    exact): the GiST index answers ``geom && envelope``, the image's double-precision lat/lon decide."""
    where, params = [], []
    if bbox is not None:
        where.append(f"{geom_of} && ST_MakeEnvelope(%s, %s, %s, %s, 4326)")
        params += [bbox[1], bbox[0], bbox[3], bbox[2]]
        # the index compares 32-bit float boxes (rounded outward): recheck in double precision, as on SQLite
        where.append("image.lat_deg BETWEEN %s AND %s AND image.lon_deg BETWEEN %s AND %s")
        params += [bbox[0], bbox[2], bbox[1], bbox[3]]
    if drive_id is not None:
        where.append(f"{drive_column} = %s")
        params.append(drive_id)
    if where:
        select += " WHERE " + " AND ".join(where)
    return _all(conn, f"{select} ORDER BY {order_by}", params)


def pair_ids(conn, drive_id=None, bbox=None) -> list[dict]:
    select = ("SELECT pair.id, pair.t_s, pair.drive_id, pair.frame, pair.left_image_id, pair.right_image_id, "
              "image.lat_deg, image.lon_deg, image.h_m FROM pair "
              "JOIN image ON image.id = pair.left_image_id")
    return _spatial_query(conn, select, "image.geom", "pair.drive_id", drive_id, bbox, "pair.id")


def image_ids(conn, drive_id=None, bbox=None) -> list[dict]:
    select = ("SELECT image.id, image.drive_id, image.t_s, image.lat_deg, image.lon_deg, image.h_m, "
              "camera.name AS camera, "
              "COALESCE(pl.id, pr.id) AS pair_id FROM image JOIN camera ON camera.id = image.camera_id "
              "LEFT JOIN pair pl ON pl.left_image_id = image.id LEFT JOIN pair pr ON pr.right_image_id = image.id")
    return _spatial_query(conn, select, "image.geom", "image.drive_id", drive_id, bbox, "image.id")


def pose_history(conn, image_id: int) -> list[dict]:
    return _all(conn, "SELECT pose.id, pose.source, pose.created_at, pose.note, "
                      "(image.pose_id = pose.id)::int AS current FROM pose JOIN image ON image.id = pose.image_id "
                      "WHERE pose.image_id = %s ORDER BY pose.id", [image_id])


def direct_pose(conn, image_id: int) -> dict | None:
    row = _one(conn, 'SELECT id, "T_enu_from_cam", covariance, created_at, note FROM pose WHERE image_id = %s '
                     "AND source = 'direct' ORDER BY id LIMIT 1", [image_id])
    if row is None:
        return None
    return dict(row, T_enu_from_cam=json.loads(row["T_enu_from_cam"]), covariance=json.loads(row["covariance"]))


def get_pose(conn, pose_id: int) -> dict | None:
    row = _one(conn, 'SELECT id, image_id, source, "T_enu_from_cam", covariance, created_at, note FROM pose '
                     "WHERE id = %s", [pose_id])
    if row is None:
        return None
    return dict(row, T_enu_from_cam=json.loads(row["T_enu_from_cam"]), covariance=json.loads(row["covariance"]))


def resection_poses(conn, drive_id: int) -> list[dict]:
    return _all(conn, "SELECT pose.image_id, pose.id AS pose_id, pose.note, pose.created_at, "
                      "(image.pose_id = pose.id)::int AS current FROM pose JOIN image ON image.id = pose.image_id "
                      "WHERE image.drive_id = %s AND pose.source = 'resection' ORDER BY pose.id", [drive_id])


def terrain_maps(conn, map_id=None) -> list[dict]:
    where, params = ("WHERE terrain_map.id = %s", [map_id]) if map_id is not None else ("", [])
    rows = _all(conn, "SELECT terrain_map.*, drive.name AS drive_name FROM terrain_map JOIN drive ON "
                      f"drive.id = terrain_map.drive_id {where} ORDER BY terrain_map.id DESC", params)
    return [dict(r, report=json.loads(r["report"]) if r["report"] else None) for r in rows]


_RUN_JSON = ("options", "report", "delta_lever_arm_m", "delta_boresight_rad", "T_imu_from_left", "mount_covariance",
             "mount_determined")


def _run(row: dict) -> dict:
    out = {k: (json.loads(v) if k in _RUN_JSON and v is not None else v) for k, v in row.items()}
    out["applied"] = bool(out["applied"])
    return out


def adjustment_runs(conn, drive_id: int) -> list[dict]:
    return [_run(r) for r in _all(conn, "SELECT * FROM adjustment_run WHERE drive_id = %s ORDER BY id", [drive_id])]


def latest_adjustment(conn, drive_id: int) -> dict | None:
    row = _one(conn, "SELECT * FROM adjustment_run WHERE drive_id = %s ORDER BY id DESC LIMIT 1", [drive_id])
    return _run(row) if row else None


def latest_mount_calibration(conn, rig_id: int) -> dict | None:
    row = _one(conn, 'SELECT * FROM adjustment_run WHERE rig_id = %s AND applied = 1 AND "T_imu_from_left" IS NOT '
                     "NULL ORDER BY id DESC LIMIT 1", [rig_id])
    return _run(row) if row else None


def ingest_runs(conn, drive_id: int) -> list[dict]:
    return [dict(r, report=json.loads(r["report"]) if r["report"] else None)
            for r in _all(conn, "SELECT * FROM ingest_run WHERE drive_id = %s ORDER BY id", [drive_id])]


def counts(conn) -> dict[str, int]:
    tables = ("project", "drive", "trajectory_sample", "image", "pair", "blob")
    row = _one(conn, "SELECT " + ", ".join(f"(SELECT count(*) FROM {t}) AS {t}" for t in tables))
    return {t: int(row[t]) for t in tables}


def camera_rig_id(conn, camera_id: int) -> int | None:
    row = _one(conn, "SELECT rig_id FROM camera WHERE id = %s", [camera_id])
    return row["rig_id"] if row else None


def get_camera(conn, camera_id: int) -> dict | None:
    row = _one(conn, "SELECT * FROM camera WHERE id = %s", [camera_id])
    if row is None:
        return None
    row = _decode(row)
    for k in ("sigma_lever_arm_m", "sigma_boresight_rad"):
        row[k] = json.loads(row[k]) if row[k] is not None else None
    return row


def drive_names(conn) -> list[str]:
    return [r["name"] for r in _all(conn, "SELECT name FROM drive ORDER BY id")]


def drive_project_id(conn, drive_id: int) -> int | None:
    row = _one(conn, "SELECT project_id FROM drive WHERE id = %s", [drive_id])
    return row["project_id"] if row else None


def pair_count(conn, drive_id: int) -> int:
    return int(_one(conn, "SELECT count(*) AS n FROM pair WHERE drive_id = %s", [drive_id])["n"])


def sample_times(conn, drive_id: int) -> list[float]:
    return [r["t_s"] for r in _all(conn, "SELECT t_s FROM trajectory_sample WHERE drive_id = %s ORDER BY t_s",
                                   [drive_id])]


def stored_at(conn, kind: str, drive_id: int, t_s: float) -> int | None:
    if kind not in ("pair", "image"):
        raise ValueError(kind)
    row = _one(conn, f"SELECT id FROM {kind} WHERE drive_id = %s AND t_s = %s LIMIT 1", [drive_id, t_s])
    return row["id"] if row else None


def pair_of_image(conn, image_id: int) -> dict | None:
    return _one(conn, "SELECT id, left_image_id, right_image_id FROM pair WHERE left_image_id = %s "
                      "OR right_image_id = %s", [image_id, image_id])


def tokens(conn) -> list[dict]:
    return _all(conn, "SELECT id, name, role, created_at, revoked_at FROM token ORDER BY id")


def token_by_hash(conn, sha256_hex: str) -> dict | None:
    return _one(conn, "SELECT id, name, role, created_at FROM token WHERE sha256 = %s AND revoked_at IS NULL",
                [sha256_hex])


def get_features(conn, image_id: int):
    row = _one(conn, "SELECT count, keypoints, descriptors FROM feature WHERE image_id = %s", [int(image_id)])
    return None if row is None else features_from_row(row)


def images_with_features_among(conn, image_ids) -> list[int]:
    ids = _ids(image_ids)
    if not ids:
        return []
    return [r["image_id"] for r in _all(conn, "SELECT image_id FROM feature WHERE image_id = ANY(%s::bigint[]) "
                                              "ORDER BY image_id", [ids])]


def images_missing(conn, table: str) -> list[int]:
    if table not in ("feature", "landmark", "retrieval"):
        raise ValueError(table)
    return [r["id"] for r in _all(conn, f"SELECT image.id FROM image LEFT JOIN {table} ON {table}.image_id = image.id "
                                        f"WHERE {table}.image_id IS NULL ORDER BY image.id")]


def get_landmarks(conn, image_id: int):
    row = _one(conn, "SELECT count, keypoint_index, xyz_enu, covariance FROM landmark WHERE image_id = %s",
               [int(image_id)])
    return None if row is None else landmarks_from_row(row)


def vectors(conn, vocabulary: str, image_ids=None):
    sql = "SELECT image_id, dim, vector FROM retrieval WHERE vocabulary = %s"
    args: list = [vocabulary]
    if image_ids is not None:
        ids = _ids(image_ids)
        if not ids:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        sql += " AND image_id = ANY(%s::bigint[])"
        args.append(ids)
    return vectors_from_rows(_all(conn, sql + " ORDER BY image_id", args))


def vector_ids(conn, vocabulary: str) -> np.ndarray:
    return np.array([r["image_id"] for r in _all(conn, "SELECT image_id FROM retrieval WHERE vocabulary = %s "
                                                        "ORDER BY image_id", [vocabulary])], np.int64)


def generation(conn) -> tuple:
    row = _one(conn, "SELECT count(*) AS n, max(image_id) AS m, COALESCE(sum(dim), 0)::float8 AS d FROM retrieval")
    return int(row["n"]), row["m"], row["d"]
