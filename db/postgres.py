"""The PostgreSQL/PostGIS store: the same interface as :class:`mri3d.db.store.Store` (reads) and its
``Transaction`` (writes), on a server named by a ``postgresql://`` URL, with image files content-addressed
under an ``images_dir`` exactly as SQLite's ``<db>.images/`` (several servers may share the folder).

Connections come from one ``psycopg_pool.ConnectionPool`` per (URL, process id), created at first use, so
workers forked after start each get their own; a store borrows a connection at its first query (cheap),
``close()`` returns it; in ``mri3d serve``'s workers pair rows are kept per process (:class:`_PairRows`).
Reads run in autocommit (each statement sees the latest commits, readers never block);
``write()`` is one PostgreSQL transaction that first takes a transaction-level advisory lock, so writers are
serialised like SQLite's ``BEGIN IMMEDIATE`` and a pair is stored whole or not at all. Driver errors leave as
:class:`DatabaseError`; the SQL lives in :mod:`mri3d.db.pg_records` and :mod:`mri3d.db.pg_schema`.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Iterator

import numpy as np
import psycopg
from psycopg import pq
from psycopg.rows import dict_row
from psycopg_pool import ConnectionPool

from mri3d.db import pg_records as rec
from mri3d.db import pg_schema
from mri3d.db.common import DatabaseError, now_iso, redact
from mri3d.db.store import Store, Transaction, _Reads

__all__ = ["SCHEMES", "PostgresStore", "PostgresTransaction", "redact", "release"]

SCHEMES = ("postgresql", "postgres")
POOL_MAX_SIZE = 8  # connections per process and URL, unless $MRI3D_PG_POOL_SIZE (mri3d serve sets it)


def pool_size() -> int:
    """Connections a process's pool may open: $MRI3D_PG_POOL_SIZE (read when a pool is made), else 8."""
    try:
        return max(int(os.environ.get("MRI3D_PG_POOL_SIZE", POOL_MAX_SIZE)), 1)
    except ValueError:
        return POOL_MAX_SIZE
CONNECT_TIMEOUT_S = 10

# Messages of the CHECK constraints, as SQLite's triggers word them.
_CHECKS = {
    "pose_checks_source": "pose.source must be direct, resection, imported or adjusted",
    "adjustment_run_checks_applied": "adjustment_run.applied must be 0 or 1",
    "token_checks_role": "token.role must be reader, editor or admin",
}


def _message(exc: psycopg.Error) -> str:
    constraint = getattr(getattr(exc, "diag", None), "constraint_name", None)
    if constraint in _CHECKS:
        return f"{_CHECKS[constraint]} ({exc})".replace("\n", " ")
    return str(exc).strip().replace("\n", " ")


def _translating(cls):
    """Wrap the public methods of ``cls`` so a psycopg error leaves as :class:`DatabaseError`."""
    for name, fn in list(vars(cls).items()):
        if name.startswith("_") or not callable(fn):
            continue

        def wrapped(*args, __fn=fn, **kwargs):
            try:
                return __fn(*args, **kwargs)
            except psycopg.Error as exc:
                raise DatabaseError(_message(exc)) from exc

        functools.update_wrapper(wrapped, fn)
        setattr(cls, name, wrapped)
    return cls


def _same_doc(cls, model):
    """Give ``cls``'s public methods the docstrings of the SQLite ``model`` (one interface, one description)."""
    for name, fn in vars(cls).items():
        if not name.startswith("_") and callable(fn) and getattr(model, name, None) is not None:
            fn.__doc__ = getattr(model, name).__doc__ or fn.__doc__
    return cls


# ---- one pool per (URL, process) ------------------------------------------------------

class _Pool:
    """A connection pool of one process for one URL, whether its schema is known to be current, and the pair
    rows the process keeps (only when $MRI3D_PG_PAIR_ROWS is 1, as ``mri3d serve`` sets it for its workers)."""

    def __init__(self, url: str):
        self.pool = ConnectionPool(url, min_size=1, max_size=pool_size(), open=True, name=redact(url),
                                   kwargs={"autocommit": True, "row_factory": dict_row,
                                           "connect_timeout": CONNECT_TIMEOUT_S})
        self.migrated = False
        self.pairs = _PairRows(url) if os.environ.get("MRI3D_PG_PAIR_ROWS") == "1" else None

    def close(self, timeout_s: float = 5.0) -> None:
        if self.pairs is not None:
            self.pairs.close()
        self.pool.close(timeout=timeout_s)


class _PairRows:
    """Pair rows (``get_pair``) one process keeps while a LISTEN connection reports every change to the rows
    they are made of (migration 0007's triggers on project, drive, pair, image and pose: an update or delete of
    an image that has a pose, any update, delete or truncate of the others, and each migration applied, forget
    every kept row; inserts make new ids only, and an unknown id is never kept).

    A measurement then costs no round trip for its pair (0.16 ms of a 1.2 ms refusal, measured). Notifications
    are taken at each lookup (a non-blocking read of the listener's socket, about 1 us). A change committed by
    another process or server is seen once its notification has arrived (well under a millisecond on one quiet
    machine, more under load); this process's own writes forget at once (:meth:`forget` after each write
    transaction, committed or not). Rows read inside a write transaction are never kept. The listener counts
    as live only once a probe notification sent through the store's own connection has come back to it (a
    standby, or a pooler that drops notifications, never passes). Without a live listener nothing is kept: it
    is reconnected at most every :attr:`RETRY_S`, and a row read while a change arrives is not kept (the
    generation count). A listener cut off without the TCP connection closing is noticed by TCP keepalive
    (about 10 s); changes made with triggers disabled (``session_replication_role = replica``, a restore with
    ``--disable-triggers``) are not notified at all.
    """

    MAX_ROWS = 10_000
    RETRY_S = 5.0
    PROBE_TIMEOUT_S = 2.0

    def __init__(self, url: str):
        self._url = url
        self._pid = os.getpid()
        self._lock = threading.Lock()
        self._rows: OrderedDict[int, dict] = OrderedDict()
        self._generation = 0
        self._listener: psycopg.Connection | None = None
        self._connecting = False
        self._next_try = 0.0
        self._closed = False

    def get(self, pair_id: int, read, probe) -> dict | None:
        """The pair row of ``pair_id``: kept, or ``read()`` (and kept if nothing changed meanwhile). ``probe(channel,
        payload)`` sends a notification through the connection ``read`` uses (when a listener is being made)."""
        if os.getpid() != self._pid:  # carried across a fork: the listener's socket is the parent's
            return read()
        self._ensure_listener(probe)
        with self._lock:
            live = self._listener is not None and self._take_notifications()
            if live and pair_id in self._rows:
                self._rows.move_to_end(pair_id)
                return dict(self._rows[pair_id])
            generation = self._generation
        row = read()
        if row is not None and live:
            with self._lock:
                if self._generation == generation and self._listener is not None:
                    self._rows[pair_id] = dict(row)
                    if len(self._rows) > self.MAX_ROWS:
                        self._rows.popitem(last=False)
        return row

    def forget(self) -> None:
        """Drop every kept row (this process wrote, or a change was notified)."""
        with self._lock:
            self._forget()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._drop_listener()

    def _forget(self) -> None:  # with the lock held
        self._generation += 1
        self._rows.clear()

    def _drop_listener(self) -> None:  # with the lock held
        listener, self._listener = self._listener, None
        self._forget()
        if listener is not None:
            _close_quietly(listener)

    def _take_notifications(self) -> bool:
        """Read what the listener has received (twice: a closed connection shows on the read after the server's
        last message); forget on any notification. False (and the listener dropped) if it is broken."""
        pg = self._listener.pgconn
        try:
            pg.consume_input()
            pg.consume_input()
            changed = False
            while pg.notifies() is not None:
                changed = True
        except psycopg.Error:
            self._drop_listener()
            return False
        if changed:
            self._forget()
        return True

    def _ensure_listener(self, probe) -> None:
        """Connect, LISTEN and probe when there is no listener and a try is due (outside the lock: other threads
        read through meanwhile instead of waiting on a slow server)."""
        with self._lock:
            if self._listener is not None or self._connecting or self._closed or time.monotonic() < self._next_try:
                return
            self._connecting, self._next_try = True, time.monotonic() + self.RETRY_S
        listener = None
        try:
            listener = self._listening_connection(probe)
        finally:
            with self._lock:
                self._connecting = False
                if listener is not None and not self._closed:
                    self._listener, listener = listener, None
                    self._forget()
            if listener is not None:
                _close_quietly(listener)

    def _listening_connection(self, probe) -> psycopg.Connection | None:
        """A connection that LISTENs and has received a probe sent through the store's connection, or None."""
        listener = None
        try:
            listener = psycopg.connect(self._url, autocommit=True, connect_timeout=2, keepalives_idle=5,
                                       keepalives_interval=2, keepalives_count=2)
            listener.execute(f"LISTEN {pg_schema.CHANGE_CHANNEL}")
            payload = f"probe {os.getpid()} {threading.get_ident()} {time.monotonic_ns()}"
            probe(pg_schema.CHANGE_CHANNEL, payload)
            for note in listener.notifies(timeout=self.PROBE_TIMEOUT_S):
                if note.payload == payload:
                    return listener
        except (psycopg.Error, DatabaseError):
            pass
        if listener is not None:
            _close_quietly(listener)
        return None


def _close_quietly(conn) -> None:
    """Close a connection that may already be broken (a listener being given up)."""
    with contextlib.suppress(Exception):
        conn.close()


_pools: dict[tuple[str, int], _Pool] = {}
_pools_lock = threading.Lock()


def _pool_for(url: str) -> _Pool:
    key = (url, os.getpid())
    with _pools_lock:
        pool = _pools.get(key)
    if pool is not None:
        return pool
    # Fail fast with the server's own reason; outside the lock, so that an unreachable host does not make a
    # process's threads wait for each other's connect timeouts. (The pool itself connects in the background.)
    with psycopg.connect(url, connect_timeout=CONNECT_TIMEOUT_S):
        pass
    with _pools_lock:
        pool = _pools.get(key)
        if pool is None:
            pool = _pools[key] = _Pool(url)
        return pool


def release(url: str) -> None:
    """Close this process's pool for ``url`` (its connections end; the next open makes a new pool). For
    tests and tools that must drop or copy the database, which PostgreSQL refuses while it has sessions."""
    with _pools_lock:
        pool = _pools.pop((url, os.getpid()), None)
    if pool is not None:
        pool.close()


@atexit.register
def _close_pools() -> None:
    pid = os.getpid()
    for (_, owner), pool in list(_pools.items()):
        if owner == pid:
            with contextlib.suppress(Exception):
                pool.close(timeout_s=1)


# ---- the interface ---------------------------------------------------------------------

@_translating
class _PgReads:
    """The read half of the interface on PostgreSQL (see :class:`mri3d.db.store._Reads`)."""

    @property
    def _conn(self):
        raise NotImplementedError

    def counts(self) -> dict[str, int]:
        return rec.counts(self._conn)

    def get_project(self, project_id: int) -> dict | None:
        return rec.get_project(self._conn, project_id)

    def find_drive(self, name_or_id: str) -> dict | None:
        return rec.find_drive(self._conn, name_or_id)

    def camera_rig_id(self, camera_id: int) -> int | None:
        return rec.camera_rig_id(self._conn, camera_id)

    def get_camera(self, camera_id: int) -> dict | None:
        return rec.get_camera(self._conn, camera_id)

    def drive_names(self) -> list[str]:
        return rec.drive_names(self._conn)

    def drive_project_id(self, drive_id: int) -> int | None:
        return rec.drive_project_id(self._conn, drive_id)

    def pair_count(self, drive_id: int) -> int:
        return rec.pair_count(self._conn, drive_id)

    def sample_times(self, drive_id: int) -> np.ndarray:
        return np.array(rec.sample_times(self._conn, drive_id), dtype=np.float64)

    def ingest_runs(self, drive_id: int) -> list[dict]:
        return rec.ingest_runs(self._conn, drive_id)

    def adjustment_runs(self, drive_id: int) -> list[dict]:
        return rec.adjustment_runs(self._conn, drive_id)

    def latest_adjustment(self, drive_id: int) -> dict | None:
        return rec.latest_adjustment(self._conn, drive_id)

    def latest_mount_calibration(self, rig_id: int) -> dict | None:
        return rec.latest_mount_calibration(self._conn, rig_id)

    def stored_at(self, kind: str, drive_id: int, t_s: float) -> int | None:
        return rec.stored_at(self._conn, kind, drive_id, t_s)

    def get_image(self, image_id: int) -> dict | None:
        return rec.get_image(self._conn, image_id)

    def get_images(self, image_ids) -> list[dict]:
        return rec.get_images(self._conn, image_ids)

    def get_pair(self, pair_id: int) -> dict | None:
        return rec.get_pair(self._conn, pair_id)

    def pair_of_image(self, image_id: int) -> dict | None:
        return rec.pair_of_image(self._conn, image_id)

    def pair_ids(self, drive_id: int | None = None, bbox=None) -> list[dict]:
        return rec.pair_ids(self._conn, drive_id, bbox)

    def image_ids(self, drive_id: int | None = None, bbox=None) -> list[dict]:
        return rec.image_ids(self._conn, drive_id, bbox)

    def pose_history(self, image_id: int) -> list[dict]:
        return rec.pose_history(self._conn, image_id)

    def direct_pose(self, image_id: int) -> dict | None:
        return rec.direct_pose(self._conn, image_id)

    def get_pose(self, pose_id: int) -> dict | None:
        return rec.get_pose(self._conn, pose_id)

    def resection_poses(self, drive_id: int) -> list[dict]:
        return rec.resection_poses(self._conn, drive_id)

    def terrain_maps(self, map_id: int | None = None) -> list[dict]:
        return rec.terrain_maps(self._conn, map_id)

    def tokens(self) -> list[dict]:
        return rec.tokens(self._conn)

    def token_by_hash(self, sha256_hex: str) -> dict | None:
        return rec.token_by_hash(self._conn, sha256_hex)

    def get_features(self, image_id: int):
        return rec.get_features(self._conn, image_id)

    def images_with_features_among(self, image_ids) -> list[int]:
        return rec.images_with_features_among(self._conn, image_ids)

    def images_missing(self, table: str) -> list[int]:
        return rec.images_missing(self._conn, table)

    def get_landmarks(self, image_id: int):
        return rec.get_landmarks(self._conn, image_id)

    def retrieval_vectors(self, vocabulary: str, image_ids=None):
        return rec.vectors(self._conn, vocabulary, image_ids)

    def retrieval_ids(self, vocabulary: str) -> np.ndarray:
        return rec.vector_ids(self._conn, vocabulary)

    def retrieval_generation(self) -> tuple:
        return rec.generation(self._conn)


@_translating
class PostgresTransaction(_PgReads):
    """One open write transaction (from :meth:`PostgresStore.write`): the writes of
    :class:`mri3d.db.store.Transaction` plus every read (which sees the writes so far)."""

    def __init__(self, conn):
        self.__conn = conn
        self._open = True

    @property
    def _conn(self):
        if not self._open:
            raise DatabaseError("the transaction is over: write inside 'with store.write() as tx:'")
        return self.__conn

    def ensure_project(self, name: str, origin_lat_deg: float, origin_lon_deg: float, origin_h_m: float,
                       default_crs: str | None = None) -> dict:
        return rec.ensure_project(self._conn, name, origin_lat_deg, origin_lon_deg, origin_h_m, default_crs)

    def ensure_rig(self, project_id: int, name: str, cameras: list[dict], left: str | None,
                   right: str | None) -> dict[str, int]:
        return rec.ensure_rig(self._conn, project_id, name, cameras, left, right)

    def ensure_drive(self, project_id: int, rig_id: int, name: str, **meta) -> tuple[int, bool]:
        return rec.ensure_drive(self._conn, project_id, rig_id, name, **meta)

    def insert_samples(self, drive_id: int, rows: list[dict]) -> None:
        rec.insert_samples(self._conn, drive_id, rows)

    def insert_pair(self, drive_id: int, t_s: float, frame: str, left: dict, right: dict) -> tuple[int, bool]:
        return rec.insert_pair(self._conn, drive_id, t_s, frame, left, right)

    def insert_single_image(self, drive_id: int, image: dict) -> tuple[int, bool]:
        return rec.insert_single_image(self._conn, drive_id, image)

    def set_current_pose(self, image_id: int, source: str, T_enu_from_cam, covariance, note: str | None,
                         lat_deg: float, lon_deg: float, h_m: float) -> int:
        return rec.set_current_pose(self._conn, image_id, source, T_enu_from_cam, covariance, note,
                                    lat_deg, lon_deg, h_m)

    def insert_terrain_map(self, drive_id: int, path: str, fmt: str, crs: str | None, points: int,
                           pairs_used: int, report: dict) -> int:
        return rec.insert_terrain_map(self._conn, drive_id, path, fmt, crs, points, pairs_used, report)

    def insert_ingest_run(self, drive_id: int, started_at: str, stored: int, skipped: int, report: dict) -> int:
        return rec.insert_ingest_run(self._conn, drive_id, started_at, stored, skipped, report)

    def insert_adjustment_run(self, drive_id: int, rig_id: int, options: dict, report: dict, applied: bool,
                              mount: dict | None = None) -> int:
        return rec.insert_adjustment_run(self._conn, drive_id, rig_id, options, report, applied, mount)

    def insert_token(self, name: str, role: str, sha256_hex: str) -> int:
        return rec.insert_token(self._conn, name, role, sha256_hex)

    def revoke_token(self, name: str) -> bool:
        return rec.revoke_token(self._conn, name)

    def put_features(self, image_id: int, kp, desc, max_side_px: int = 0) -> None:
        rec.put_features(self._conn, image_id, kp, desc, max_side_px)

    def put_landmarks(self, image_id: int, keypoint_index, xyz_enu, covariance) -> None:
        rec.put_landmarks(self._conn, image_id, keypoint_index, xyz_enu, covariance)

    def put_vector(self, image_id: int, vocabulary: str, vector) -> None:
        rec.put_vector(self._conn, image_id, vocabulary, vector)


_same_doc(_PgReads, _Reads)
_same_doc(PostgresTransaction, Transaction)


class PostgresStore(_PgReads):
    """A mri3d database on a PostgreSQL/PostGIS server (``url``) with its image files under ``images_dir``.

    ``create=False`` refuses a database without mri3d's tables; otherwise pending migrations are applied
    (once per process and URL). Also ``location`` (the URL without password), ``images_dir``,
    ``blob_path(sha256, suffix)`` and ``put_file(data, suffix)`` as on the SQLite store."""

    blob_path = Store.blob_path  # the same content-addressed layout as SQLite's <db>.images/
    put_file = Store.put_file

    def __init__(self, url: str, images_dir: str | os.PathLike, create: bool = True, timeout_s: float = 30.0):
        self.location = redact(url)
        self.images_dir = Path(images_dir).resolve()
        self.__conn = None
        self.__closed = False
        self._timeout_s = timeout_s
        try:
            self._pool = _pool_for(url)
        except (psycopg.Error, OSError) as exc:
            raise DatabaseError(f"cannot open database {self.location}: {_message(exc)}") from exc
        try:
            if not self._pool.migrated:
                self._migrate(create)
        except BaseException:
            self.close()
            raise

    def _migrate(self, create: bool) -> None:
        conn = self._conn
        try:
            if not create and not pg_schema.applied(conn):
                raise DatabaseError(f"no mri3d database at {self.location} (ingest a drive first, or check --db)")
            if pg_schema.pending(conn):
                pg_schema.migrate(conn, now_iso())
        except psycopg.Error as exc:
            raise DatabaseError(f"cannot migrate database {self.location}: {_message(exc)}") from exc
        self._pool.migrated = True

    def _check_open(self) -> None:
        if self.__closed:
            raise DatabaseError(f"the store of {self.location} is closed")

    @property
    def _conn(self):
        """The store's pool connection, borrowed at its first use (a request that finds its pair row kept
        borrows none)."""
        self._check_open()
        if self.__conn is None:
            try:
                self.__conn = self._pool.pool.getconn(timeout=self._timeout_s)
            except (psycopg.Error, OSError) as exc:
                raise DatabaseError(f"cannot open database {self.location}: {_message(exc)}") from exc
        return self.__conn

    def close(self) -> None:
        """Give the connection back to the pool (idempotent)."""
        conn, self.__conn, self.__closed = self.__conn, None, True
        if conn is not None:
            self._pool.pool.putconn(conn)

    def get_pair(self, pair_id: int) -> dict | None:
        self._check_open()
        in_transaction = self.__conn is not None and self.__conn.info.transaction_status != pq.TransactionStatus.IDLE
        if self._pool.pairs is None or in_transaction:  # a row read inside a write may never be committed
            return _PgReads.get_pair(self, pair_id)
        return self._pool.pairs.get(pair_id, lambda: _PgReads.get_pair(self, pair_id), self._notify)

    get_pair.__doc__ = _Reads.get_pair.__doc__

    def _notify(self, channel: str, payload: str) -> None:
        try:
            self._conn.execute("SELECT pg_notify(%s, %s)", [channel, payload])
        except psycopg.Error as exc:
            raise DatabaseError(_message(exc)) from exc

    def __enter__(self) -> "PostgresStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def write(self) -> Iterator[PostgresTransaction]:
        """One write transaction that takes the write lock first (``pg_advisory_xact_lock``): yields a
        :class:`PostgresTransaction`; commits when the block ends, rolls everything back if it raises."""
        conn = self._conn
        try:
            with conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s)", [pg_schema.WRITE_LOCK])
                tx = PostgresTransaction(conn)
                try:
                    yield tx
                finally:
                    tx._open = False
        except psycopg.Error as exc:
            raise DatabaseError(_message(exc)) from exc
        finally:  # committed or not: this process's next read goes to the server (others' on notification)
            if self._pool.pairs is not None:
                self._pool.pairs.forget()
