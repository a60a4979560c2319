"""The embedded store: one SQLite file (WAL) and a content-addressed image folder beside it.

``Store`` (reads) and the ``Transaction`` it hands out from ``write()`` (writes)
are the narrow interface the domain layer talks to; a PostgreSQL backend would
implement the same methods. They deal in plain dicts, numbers, numpy arrays and
bytes, never in domain objects, SQL text or driver objects; the SQL lives in
records.py, features.py, landmarks.py and tokens.py, called only from here.

Crash safety: image files are written first (temporary name, fsync, atomic
rename to ``<sha256><suffix>``), then the rows that name them, all rows of a
pair in one ``BEGIN IMMEDIATE`` transaction. A crash can leave an unnamed
file behind, never a row without its file or half a pair.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Iterator

import numpy as np
from sqlite_utils import Database

from mri3d.db import features, landmarks, records
from mri3d.db import tokens as token_records  # not plain `tokens`: Store.tokens() is a method
from mri3d.db.common import DatabaseError, check_path, dumps, now_iso
from mri3d.db.records import ConflictError
from mri3d.db.schema import migrations

__all__ = ["SUFFIXES", "ConflictError", "DatabaseError", "Store", "Transaction", "dumps", "now_iso"]

SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif"}  # stored file suffix by media type


def _set_wal(conn: sqlite3.Connection, timeout_s: float) -> None:
    """Switch to WAL, retrying: SQLite answers SQLITE_BUSY at once, without the busy handler,
    while another connection is switching a new file to WAL at the same moment."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(0.01)


def _translating(cls):
    """Wrap the public methods of ``cls`` so a driver error (any sqlite3.Error) leaves
    the interface as :class:`DatabaseError` with the same message: no driver object crosses the seam."""
    for name, fn in list(vars(cls).items()):
        if name.startswith("_") or not callable(fn):
            continue

        def wrapped(*args, __fn=fn, **kwargs):
            try:
                return __fn(*args, **kwargs)
            except sqlite3.Error as exc:
                raise DatabaseError(str(exc)) from exc

        functools.update_wrapper(wrapped, fn)
        setattr(cls, name, wrapped)
    return cls


Box = tuple[float, float, float, float]  # (min_lat_deg, min_lon_deg, max_lat_deg, max_lon_deg)


@_translating
class _Reads:
    """The read half of the interface, shared by :class:`Store` and :class:`Transaction` (whose reads see
    the transaction's own writes). Every method returns plain dicts, lists, numbers or numpy arrays.

    Units and frames follow the column names: ``*_deg`` degrees (WGS 84), ``*_m`` metres, ``*_rad``
    radians, ``t_s`` seconds on the drive's ``time_scale``; ``T_enu_from_cam`` a 4x4 list of lists (metres,
    project ENU frame), ``pose_covariance`` 6x6 (m^2, rad^2; position then attitude), ``K`` 3x3 pixels.
    """

    _db: Database

    # ---- catalogue -------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Number of rows by table: project, drive, trajectory_sample, image, pair, blob."""
        return records.counts(self._db)

    def get_project(self, project_id: int) -> dict | None:
        """Project row (id, name, origin_lat_deg, origin_lon_deg, origin_h_m (ellipsoidal, m), default_crs,
        created_at), or None."""
        return records.get_project(self._db, project_id)

    def find_drive(self, name_or_id: str) -> dict | None:
        """The drive row with this name, else (for a decimal string) with this id, or None."""
        return records.find_drive(self._db, name_or_id)

    def camera_rig_id(self, camera_id: int) -> int | None:
        """The id of the rig a stored camera belongs to, or None."""
        return records.camera_rig_id(self._db, camera_id)

    def get_camera(self, camera_id: int) -> dict | None:
        """Camera row: rig_id, name, width_px, height_px, K (3x3), dist, rectified, T_imu_from_cam (4x4, m),
        sigma_lever_arm_m (3,) m and sigma_boresight_rad (3,) rad along the IMU axes; or None."""
        return records.get_camera(self._db, camera_id)

    def drive_names(self) -> list[str]:
        """Names of all stored drives, in id order."""
        return records.drive_names(self._db)

    def drive_project_id(self, drive_id: int) -> int | None:
        """The project id of a drive, or None when there is no such drive."""
        return records.drive_project_id(self._db, drive_id)

    def pair_count(self, drive_id: int) -> int:
        """Number of stereo pairs stored for the drive."""
        return records.pair_count(self._db, drive_id)

    def sample_times(self, drive_id: int) -> np.ndarray:
        """Times (s, float64, shape (N,)) of the drive's trajectory samples, ascending."""
        return np.array(records.sample_times(self._db, drive_id), dtype=np.float64)

    def ingest_runs(self, drive_id: int) -> list[dict]:
        """The drive's ingest runs in id order (started_at, finished_at, stored, skipped; ``report`` decoded)."""
        return records.ingest_runs(self._db, drive_id)

    def adjustment_runs(self, drive_id: int) -> list[dict]:
        """The drive's adjustment runs in id order: id, drive_id, rig_id, created_at, options, report (decoded
        dicts), applied (bool) and the mount correction estimated (IMU axes; None when not estimated):
        delta_lever_arm_m (3,), delta_boresight_rad (3,), T_imu_from_left (4x4, corrected), mount_covariance
        (6x6, lever arm then boresight, m^2 and rad^2), mount_determined (6 bools)."""
        return records.adjustment_runs(self._db, drive_id)

    def latest_adjustment(self, drive_id: int) -> dict | None:
        """The drive's newest adjustment run (as :meth:`adjustment_runs`), or None."""
        return records.latest_adjustment(self._db, drive_id)

    def latest_mount_calibration(self, rig_id: int) -> dict | None:
        """The rig's newest applied adjustment run that estimated the mount (as :meth:`adjustment_runs`: its
        ``T_imu_from_left`` is the calibrated mount of the rig's left camera), or None."""
        return records.latest_mount_calibration(self._db, rig_id)

    def stored_at(self, kind: str, drive_id: int, t_s: float) -> int | None:
        """Id of the drive's pair (``kind`` "pair") or image ("image") at exactly ``t_s`` (s), or None."""
        return records.stored_at(self._db, kind, drive_id, t_s)

    # ---- images, pairs, poses ----------------------------------------------------

    def get_image(self, image_id: int) -> dict | None:
        """Image row with its current pose, camera, blob and drive columns (matrices decoded to lists), or None."""
        return records.get_image(self._db, image_id)

    def get_images(self, image_ids) -> list[dict]:
        """:meth:`get_image` of many images at once, in the order asked (unknown ids are left out)."""
        return records.get_images(self._db, image_ids)

    def get_pair(self, pair_id: int) -> dict | None:
        """Pair row (id, drive_id, left_image_id, right_image_id, t_s, frame) with drive_name, project_id,
        time_scale, time_origin_s and each side's current pose (``left_pose_id``, ``left_camera_id``,
        ``left_pose_created_at``, the same for ``right_``), or None."""
        return records.get_pair(self._db, pair_id)

    def pair_of_image(self, image_id: int) -> dict | None:
        """{id, left_image_id, right_image_id} of the pair the image belongs to, or None."""
        return records.pair_of_image(self._db, image_id)

    def pair_ids(self, drive_id: int | None = None, bbox: Box | None = None) -> list[dict]:
        """Pairs (id, t_s, drive_id, frame, lat_deg/lon_deg of the left image) in id order, filtered by drive
        and by a (min_lat, min_lon, max_lat, max_lon) box in degrees (inclusive, exact; through the R*Tree)."""
        return records.pair_ids(self._db, drive_id, bbox)

    def image_ids(self, drive_id: int | None = None, bbox: Box | None = None) -> list[dict]:
        """Images (id, drive_id, t_s, lat_deg, lon_deg, camera name, pair_id or None) in id order, filtered
        like :meth:`pair_ids`."""
        return records.image_ids(self._db, drive_id, bbox)

    def pose_history(self, image_id: int) -> list[dict]:
        """Every pose the image has had, oldest first: id, source, created_at, note, current (0/1)."""
        return records.pose_history(self._db, image_id)

    def direct_pose(self, image_id: int) -> dict | None:
        """The image's first 'direct' (GNSS/INS) pose, current or not: id, T_enu_from_cam (4x4 list, ENU m),
        covariance (6x6 list), created_at, note; None when it has none (what an adjustment starts from)."""
        return records.direct_pose(self._db, image_id)

    def resection_poses(self, drive_id: int) -> list[dict]:
        """Resection poses of the drive's images: image_id, pose_id, note, created_at, current (0/1)."""
        return records.resection_poses(self._db, drive_id)

    def terrain_maps(self, map_id: int | None = None) -> list[dict]:
        """Terrain maps built (newest first), or the one with ``map_id``; ``report`` decoded."""
        return records.terrain_maps(self._db, map_id)

    def get_pose(self, pose_id: int) -> dict | None:
        """One pose of any image, current or not: id, image_id, source, T_enu_from_cam (4x4 list, ENU m),
        covariance (6x6 list, m^2 and rad^2), created_at, note; None when unknown."""
        return token_records.get_pose(self._db, pose_id)

    # ---- API tokens ----------------------------------------------------------------

    def tokens(self) -> list[dict]:
        """Every API token without its hash: id, name, role, created_at, revoked_at (None while live); id order."""
        return token_records.tokens(self._db)

    def token_by_hash(self, sha256_hex: str) -> dict | None:
        """The unrevoked token (id, name, role, created_at) whose secret has this SHA-256 (hex), or None."""
        return token_records.token_by_hash(self._db, sha256_hex)

    # ---- features, landmarks, retrieval ------------------------------------------

    def get_features(self, image_id: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(keypoints (N, 2) float32 full-resolution raw pixels (u, v), descriptors (N, 128) uint8), or None."""
        return features.get_features(self._db, image_id)

    def images_with_features_among(self, image_ids) -> list[int]:
        """Those of ``image_ids`` that have stored features."""
        return features.images_with_features_among(self._db, image_ids)

    def images_missing(self, table: str) -> list[int]:
        """Ids of stored images without a "feature", "landmark" or "retrieval" row, ascending."""
        return landmarks.images_missing(self._db, table)

    def get_landmarks(self, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(keypoint indices (N,) int64, points (N, 3) float64 ENU m, covariances (N, 3, 3) float64 m^2), or
        None."""
        return landmarks.get_landmarks(self._db, image_id)

    def retrieval_vectors(self, vocabulary: str, image_ids=None) -> tuple[np.ndarray, np.ndarray]:
        """(image ids (M,) int64, vectors (M, D) float32) stored with ``vocabulary``, ascending ids, optionally
        only among ``image_ids``; (0,) and (0, 0) when there are none."""
        return landmarks.vectors(self._db, vocabulary, image_ids)

    def retrieval_ids(self, vocabulary: str) -> np.ndarray:
        """Ids (M,) int64 of the images with a retrieval vector of ``vocabulary``, ascending."""
        return landmarks.vector_ids(self._db, vocabulary)

    def retrieval_generation(self) -> tuple:
        """A value that changes whenever retrieval vectors are added or removed (for caches)."""
        return landmarks.generation(self._db)


@_translating
class Transaction(_Reads):
    """One open write transaction (from :meth:`Store.write`): the write half of the interface, plus every
    read (which sees the writes made so far). Usable only inside its ``with`` block."""

    def __init__(self, db: Database):
        self.__db = db
        self._open = True

    @property
    def _db(self) -> Database:  # type: ignore[override]
        if not self._open:
            raise DatabaseError("the transaction is over: write inside 'with store.write() as tx:'")
        return self.__db

    def ensure_project(self, name: str, origin_lat_deg: float, origin_lon_deg: float, origin_h_m: float,
                       default_crs: str | None = None) -> dict:
        """The project row called ``name``, created with this origin (degrees, ellipsoidal metres) if new."""
        return records.ensure_project(self._db, name, origin_lat_deg, origin_lon_deg, origin_h_m, default_crs)

    def ensure_rig(self, project_id: int, name: str, cameras: list[dict], left: str | None,
                   right: str | None) -> dict[str, int]:
        """Store a rig with its cameras (dicts: name, size_px, K, dist, rectified, T_imu_from_cam (4x4, m),
        sigma_lever_arm_m, sigma_boresight_rad), or check a stored one is identical (ConflictError if not);
        camera ids by name."""
        return records.ensure_rig(self._db, project_id, name, cameras, left, right)

    def ensure_drive(self, project_id: int, rig_id: int, name: str, **meta) -> tuple[int, bool]:
        """(drive id, created now); ConflictError if the name is stored on another rig. ``meta``: the drive's
        other columns (source_kind, source_path, time_scale, time_origin_s, height_datum, attitude_source)."""
        return records.ensure_drive(self._db, project_id, rig_id, name, **meta)

    def insert_samples(self, drive_id: int, rows: list[dict]) -> None:
        """Trajectory samples (t_s, lat_deg, lon_deg, h_m, roll/pitch/yaw_rad, sigmas, ...); duplicates of a
        stored t_s are ignored."""
        records.insert_samples(self._db, drive_id, rows)

    def insert_pair(self, drive_id: int, t_s: float, frame: str, left: dict, right: dict) -> tuple[int, bool]:
        """Store a pair with both images (dicts: camera_id, t_s, source_time, source_path, lat_deg, lon_deg,
        h_m, blob {sha256, size_bytes, media_type, ...}, pose {source, T_enu_from_cam, covariance, note});
        (pair id, created now) -- an existing pair at ``t_s`` is returned untouched."""
        return records.insert_pair(self._db, drive_id, t_s, frame, left, right)

    def insert_single_image(self, drive_id: int, image: dict) -> tuple[int, bool]:
        """Store one posed image outside a pair (same dict as :meth:`insert_pair`); (image id, created now)."""
        return records.insert_single_image(self._db, drive_id, image)

    def set_current_pose(self, image_id: int, source: str, T_enu_from_cam, covariance, note: str | None,
                         lat_deg: float, lon_deg: float, h_m: float) -> int:
        """Add a pose (4x4 ENU m, 6x6 covariance) to the image's history and make it current; the new pose id."""
        return records.set_current_pose(self._db, image_id, source, T_enu_from_cam, covariance, note,
                                        lat_deg, lon_deg, h_m)

    def insert_terrain_map(self, drive_id: int, path: str, fmt: str, crs: str | None, points: int,
                           pairs_used: int, report: dict) -> int:
        """Record a built terrain map file; its id."""
        return records.insert_terrain_map(self._db, drive_id, path, fmt, crs, points, pairs_used, report)

    def insert_ingest_run(self, drive_id: int, started_at: str, stored: int, skipped: int, report: dict) -> int:
        """Record one ingest run (started_at ISO 8601 UTC; finished now); its id."""
        return records.insert_ingest_run(self._db, drive_id, started_at, stored, skipped, report)

    def insert_adjustment_run(self, drive_id: int, rig_id: int, options: dict, report: dict, applied: bool,
                              mount: dict | None = None) -> int:
        """Record one adjustment run of a drive (options and report as JSON-able dicts, whether its poses were
        applied) with the mount correction it estimated, or None: a dict of delta_lever_arm_m (3,) m and
        delta_boresight_rad (3,) rad along IMU axes, T_imu_from_left (4x4, corrected), covariance (6x6) and
        determined (6 bools); its id."""
        return records.insert_adjustment_run(self._db, drive_id, rig_id, options, report, applied, mount)

    def insert_token(self, name: str, role: str, sha256_hex: str) -> int:
        """Record an API token (role reader, editor or admin) by the SHA-256 (hex) of its secret; its id.
        ConflictError when a token of this name exists, live or revoked."""
        return token_records.insert_token(self._db, name, role, sha256_hex)

    def revoke_token(self, name: str) -> bool:
        """Revoke the live token called ``name``; False when there is none (unknown or revoked already)."""
        return token_records.revoke_token(self._db, name)

    def put_features(self, image_id: int, kp: np.ndarray, desc: np.ndarray, max_side_px: int = 0) -> None:
        """Store (replace) an image's features: keypoints (N, 2) full-resolution pixels, descriptors (N, 128)."""
        features.put_features(self._db, image_id, kp, desc, max_side_px)

    def put_landmarks(self, image_id: int, keypoint_index, xyz_enu, covariance) -> None:
        """Store (replace) an image's landmarks: indices (N,), points (N, 3) ENU m, covariances (N, 3, 3) m^2."""
        landmarks.put_landmarks(self._db, image_id, keypoint_index, xyz_enu, covariance)

    def put_vector(self, image_id: int, vocabulary: str, vector) -> None:
        """Store (replace) an image's retrieval vector (D,) under ``vocabulary``."""
        landmarks.put_vector(self._db, image_id, vocabulary, vector)


class Store(_Reads):
    """A mri3d database at ``path`` with its image folder ``<path>.images/``: the repository the rest of
    mri3d talks to. Another backend (PostgreSQL/PostGIS) implements the same methods; no SQL text and no
    driver object crosses this interface, only plain dicts, lists, numbers, numpy arrays and bytes.

    Interface groups:

    - lifecycle: ``Store(path, busy_timeout_s, create)``, ``close()``, context manager, ``path``;
    - catalogue reads: ``counts``, ``get_project``, ``camera_rig_id``, ``find_drive``, ``drive_names``,
      ``drive_project_id``, ``pair_count``, ``sample_times``, ``ingest_runs``, ``stored_at``,
      ``adjustment_runs``, ``latest_adjustment``, ``latest_mount_calibration``;
    - image/pair/pose reads: ``get_image``, ``get_images``, ``get_pair``, ``pair_of_image``, ``pair_ids``, ``image_ids``
      (spatial box filter), ``pose_history``, ``get_pose``, ``direct_pose``, ``resection_poses``, ``terrain_maps``;
    - API token reads: ``tokens``, ``token_by_hash``;
    - feature/landmark/retrieval reads: ``get_features``, ``images_with_features_among``,
      ``images_missing``, ``get_landmarks``, ``retrieval_vectors``, ``retrieval_generation``;
    - writes: only through ``with store.write() as tx:`` -- a :class:`Transaction` with ``ensure_project``,
      ``ensure_rig``, ``ensure_drive``, ``insert_samples``, ``insert_pair``, ``insert_single_image``,
      ``set_current_pose``, ``insert_terrain_map``, ``insert_ingest_run``, ``insert_adjustment_run``, ``put_features``,
      ``put_landmarks``, ``put_vector``, ``insert_token``, ``revoke_token`` and all the reads; all of it commits
      or none of it;
    - image files: ``images_dir``, ``blob_path(sha256, suffix)``, ``put_file(data, suffix)``.
    """

    def __init__(self, path: str | os.PathLike, busy_timeout_s: float = 60.0, create: bool = True,
                 images_dir: str | os.PathLike | None = None):
        check_path(path)  # a URL is no file name: never create a folder called 'postgresql:'
        self.path = Path(path).resolve()  # absolute: file paths handed out must not depend on a later cwd
        self.location = str(self.path)  # what names the database in messages and cache keys (as PostgresStore)
        self.images_dir = (Path(images_dir).resolve() if images_dir is not None
                           else self.path.with_name(self.path.name + ".images"))
        if not create and not self.path.is_file():
            raise DatabaseError(f"no database at {self.path} (ingest a drive first, or check --db)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(self.path, timeout=busy_timeout_s, isolation_level=None,
                                   check_same_thread=False)
            _set_wal(conn, busy_timeout_s)
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA synchronous=NORMAL")
            self._db = Database(conn)
            self._migrate()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"cannot open database {self.path}: {exc}") from exc

    def _migrate(self) -> None:
        """Apply pending migrations under the write lock, so two first openers do not race."""
        if migrations.pending(self._db):
            with self.write():
                migrations.apply(self._db)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def write(self) -> Iterator[Transaction]:
        """One write transaction that takes the lock up front (``BEGIN IMMEDIATE``): yields a
        :class:`Transaction`; commits when the block ends, rolls everything back if it raises."""
        try:
            self._db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise DatabaseError(f"cannot start a write on {self.path}: {exc}") from exc
        tx = Transaction(self._db)
        try:
            yield tx
            tx._open = False
            self._db.execute("COMMIT")
        except BaseException as exc:
            tx._open = False
            with contextlib.suppress(sqlite3.Error):  # SQLite may have rolled back on its own (SQLITE_FULL)
                self._db.rollback()
            if isinstance(exc, sqlite3.Error):
                raise DatabaseError(str(exc)) from exc
            raise

    # ---- content-addressed files -------------------------------------------------

    def blob_path(self, sha256: str, suffix: str) -> Path:
        return self.images_dir / sha256[:2] / f"{sha256}{suffix}"

    def put_file(self, data: bytes, suffix: str) -> str:
        """Write bytes under their sha256 (atomically, fsynced); returns the hex digest."""
        digest = hashlib.sha256(data).hexdigest()
        target = self.blob_path(digest, suffix)
        if target.exists() and target.stat().st_size == len(data):
            return digest
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, target)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return digest
