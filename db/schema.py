"""Numbered schema migrations (sqlite-utils ``Migrations``), each in its own transaction.

Matrices are stored as JSON arrays in columns named after the transform
(``T_enu_from_cam``: 4x4 row-major, ``covariance``: 6x6); image files are
never stored in rows, only their sha256.
"""

from __future__ import annotations

from sqlite_utils import Database
from sqlite_utils.migrations import Migrations

migrations = Migrations("mri3d")


@migrations(name="0001_core")
def m0001_core(db: Database) -> None:
    db["project"].create(
        {"id": int, "name": str, "origin_lat_deg": float, "origin_lon_deg": float, "origin_h_m": float,
         "default_crs": str, "created_at": str},
        pk="id", not_null={"name", "origin_lat_deg", "origin_lon_deg", "origin_h_m", "created_at"}, strict=True,
    )
    db["project"].create_index(["name"], unique=True)
    db["rig"].create(
        {"id": int, "project_id": int, "name": str, "left_camera": str, "right_camera": str},
        pk="id", not_null={"project_id", "name"}, foreign_keys=[("project_id", "project", "id")], strict=True,
    )
    db["rig"].create_index(["project_id", "name"], unique=True)
    db["camera"].create(
        {"id": int, "rig_id": int, "name": str, "width_px": int, "height_px": int, "K": str, "dist": str,
         "rectified": int, "T_imu_from_cam": str, "sigma_lever_arm_m": str, "sigma_boresight_rad": str},
        pk="id", not_null={"rig_id", "name", "width_px", "height_px", "K", "dist", "rectified", "T_imu_from_cam",
                           "sigma_lever_arm_m", "sigma_boresight_rad"},
        foreign_keys=[("rig_id", "rig", "id")], strict=True,
    )
    db["camera"].create_index(["rig_id", "name"], unique=True)
    db["drive"].create(
        {"id": int, "project_id": int, "rig_id": int, "name": str, "source_kind": str, "source_path": str,
         "time_scale": str, "time_origin_s": int, "height_datum": str, "attitude_source": str, "created_at": str},
        pk="id", not_null={"project_id", "rig_id", "name", "source_kind", "time_scale", "time_origin_s", "height_datum",
                           "attitude_source", "created_at"},
        foreign_keys=[("project_id", "project", "id"), ("rig_id", "rig", "id")], strict=True,
    )
    db["drive"].create_index(["project_id", "name"], unique=True)
    db["trajectory_sample"].create(
        {"id": int, "drive_id": int, "t_s": float, "lat_deg": float, "lon_deg": float, "h_m": float,
         "h_source_m": float, "roll_rad": float, "pitch_rad": float, "yaw_rad": float,
         "sigma_e_m": float, "sigma_n_m": float, "sigma_u_m": float, "sigma_roll_rad": float,
         "sigma_pitch_rad": float, "sigma_yaw_rad": float, "fix_quality": int, "num_sats": int, "hdop": float,
         "source_time": str},
        pk="id", not_null={"drive_id", "t_s", "lat_deg", "lon_deg", "h_m", "roll_rad", "pitch_rad", "yaw_rad"},
        foreign_keys=[("drive_id", "drive", "id")], strict=True,
    )
    db["trajectory_sample"].create_index(["drive_id", "t_s"], unique=True)
    db["blob"].create(
        {"sha256": str, "size_bytes": int, "media_type": str, "width_px": int, "height_px": int, "channels": int},
        pk="sha256", not_null={"size_bytes", "media_type"}, strict=True,
    )
    db["image"].create(
        {"id": int, "drive_id": int, "camera_id": int, "blob_sha256": str, "t_s": float, "source_time": str,
         "source_path": str, "pose_id": int, "lat_deg": float, "lon_deg": float, "h_m": float},
        pk="id", not_null={"drive_id", "camera_id", "blob_sha256", "t_s"},
        foreign_keys=[("drive_id", "drive", "id"), ("camera_id", "camera", "id"), ("blob_sha256", "blob", "sha256")],
        strict=True,
    )
    db["image"].create_index(["drive_id", "camera_id", "t_s"], unique=True)
    db["pose"].create(
        {"id": int, "image_id": int, "source": str, "T_enu_from_cam": str, "covariance": str, "created_at": str,
         "note": str},
        pk="id", not_null={"image_id", "source", "T_enu_from_cam", "covariance", "created_at"},
        foreign_keys=[("image_id", "image", "id")], strict=True,
    )
    db["pose"].create_index(["image_id"])
    db["pair"].create(
        {"id": int, "drive_id": int, "left_image_id": int, "right_image_id": int, "t_s": float, "frame": str},
        pk="id", not_null={"drive_id", "left_image_id", "right_image_id", "t_s"},
        foreign_keys=[("drive_id", "drive", "id"), ("left_image_id", "image", "id"),
                      ("right_image_id", "image", "id")],
        strict=True,
    )
    db["pair"].create_index(["drive_id", "t_s"], unique=True)
    db["pair"].create_index(["left_image_id"], unique=True)
    db["pair"].create_index(["right_image_id"], unique=True)
    db["ingest_run"].create(
        {"id": int, "drive_id": int, "started_at": str, "finished_at": str, "stored": int, "skipped": int,
         "report": str},
        pk="id", not_null={"drive_id", "started_at"}, foreign_keys=[("drive_id", "drive", "id")], strict=True,
    )
    db.execute("CREATE VIRTUAL TABLE image_rtree USING rtree(id, min_lat, max_lat, min_lon, max_lon)")
    db.execute(
        "CREATE TRIGGER pose_checks_source BEFORE INSERT ON pose WHEN NEW.source NOT IN "
        "('direct', 'resection', 'imported') BEGIN SELECT RAISE(ABORT, 'pose.source must be direct, "
        "resection or imported'); END"
    )


@migrations(name="0002_terrain_map")
def m0002_terrain_map(db: Database) -> None:
    db["terrain_map"].create(
        {"id": int, "drive_id": int, "path": str, "format": str, "crs": str, "points": int, "pairs_used": int,
         "status": str, "created_at": str, "report": str},
        pk="id", not_null={"drive_id", "path", "format", "status", "created_at"},
        foreign_keys=[("drive_id", "drive", "id")], strict=True,
    )


@migrations(name="0003_features")
def m0003_features(db: Database) -> None:
    db["feature"].create(
        {"image_id": int, "count": int, "keypoints": bytes, "descriptors": bytes, "max_side_px": int},
        pk="image_id", not_null={"count", "keypoints", "descriptors", "max_side_px"},
        foreign_keys=[("image_id", "image", "id")], strict=True,
    )


@migrations(name="0004_landmarks_retrieval")
def m0004_landmarks_retrieval(db: Database) -> None:
    db["landmark"].create(
        {"image_id": int, "count": int, "keypoint_index": bytes, "xyz_enu": bytes, "covariance": bytes},
        pk="image_id", not_null={"count", "keypoint_index", "xyz_enu", "covariance"},
        foreign_keys=[("image_id", "image", "id")], strict=True,
    )
    db["retrieval"].create(
        {"image_id": int, "vocabulary": str, "dim": int, "vector": bytes},
        pk="image_id", not_null={"vocabulary", "dim", "vector"},
        foreign_keys=[("image_id", "image", "id")], strict=True,
    )


@migrations(name="0005_adjustment")
def m0005_adjustment(db: Database) -> None:
    """Integrated sensor orientation: poses may come from a drive's bundle adjustment ('adjusted'), and
    each adjustment run is recorded with its options, report and the mount correction it estimated
    (IMU axes: lever arm m, boresight rad, 6x6 covariance of both, determined flags), linked to the rig."""
    db.execute("DROP TRIGGER IF EXISTS pose_checks_source")
    db.execute(
        "CREATE TRIGGER pose_checks_source BEFORE INSERT ON pose WHEN NEW.source NOT IN "
        "('direct', 'resection', 'imported', 'adjusted') BEGIN SELECT RAISE(ABORT, 'pose.source must be direct, "
        "resection, imported or adjusted'); END"
    )
    db["adjustment_run"].create(
        {"id": int, "drive_id": int, "rig_id": int, "created_at": str, "options": str, "report": str,
         "applied": int, "delta_lever_arm_m": str, "delta_boresight_rad": str, "T_imu_from_left": str,
         "mount_covariance": str, "mount_determined": str},
        pk="id", not_null={"drive_id", "rig_id", "created_at", "options", "report", "applied"},
        foreign_keys=[("drive_id", "drive", "id"), ("rig_id", "rig", "id")], strict=True,
    )
    db["adjustment_run"].create_index(["drive_id"])
    db.execute("CREATE TRIGGER adjustment_run_checks_applied BEFORE INSERT ON adjustment_run WHEN NEW.applied "
               "NOT IN (0, 1) BEGIN SELECT RAISE(ABORT, 'adjustment_run.applied must be 0 or 1'); END")


@migrations(name="0006_token")
def m0006_token(db: Database) -> None:
    """API tokens: a name, a role (reader < editor < admin) and the SHA-256 (hex) of the secret, never the
    secret itself; a revoked token keeps its row (``revoked_at`` set), so names are never reused."""
    db.execute(
        "CREATE TABLE token (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, "
        "role TEXT NOT NULL CHECK (role IN ('reader', 'editor', 'admin')), sha256 TEXT NOT NULL UNIQUE, "
        "created_at TEXT NOT NULL, revoked_at TEXT) STRICT"
    )


@migrations(name="0007_change_notify")
def m0007_change_notify(db: Database) -> None:
    """Nothing on SQLite. On PostgreSQL, 0007 makes a change to the rows a pair row is made of notify the
    servers that keep pair rows per process (:mod:`mri3d.db.pg_schema`); SQLite stores are in-process and read
    a pair row in tens of microseconds, so nothing is kept. The number keeps both backends' lists the same."""
