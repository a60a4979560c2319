"""The embedded store: one SQLite file (WAL) and a content-addressed image folder beside it.

``Store`` is the narrow interface the domain layer talks to; a PostgreSQL
backend would implement the same methods. It deals in plain dicts, numbers
and bytes, never in domain objects.

Crash safety: image files are written first (temporary name, fsync, atomic
rename to ``<sha256><suffix>``), then the rows that name them, all rows of a
pair in one ``BEGIN IMMEDIATE`` transaction. A crash can leave an unnamed
file behind, never a row without its file or half a pair.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sqlite3
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from mri3d.db.schema import migrations
from sqlite_utils import Database

SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif"}  # stored file suffix by media type


class DatabaseError(Exception):
    """A storage failure; ``mri3d`` translates it into its own StorageError."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def dumps(value) -> str:
    """JSON for a matrix or list: numpy arrays become nested lists of floats."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    return json.dumps(value, separators=(",", ":"))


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


class Store:
    """A mri3d database at ``path`` with its image folder ``<path>.images/``."""

    def __init__(self, path: str | os.PathLike, busy_timeout_s: float = 60.0, create: bool = True):
        self.path = Path(path).resolve()  # absolute: file paths handed out must not depend on a later cwd
        self.images_dir = self.path.with_name(self.path.name + ".images")
        if not create and not self.path.is_file():
            raise DatabaseError(f"no database at {self.path} (ingest a drive first, or check --db)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(self.path, timeout=busy_timeout_s, isolation_level=None,
                                   check_same_thread=False)
            _set_wal(conn, busy_timeout_s)
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA synchronous=NORMAL")
            self.db = Database(conn)
            self._migrate()
        except sqlite3.DatabaseError as exc:
            raise DatabaseError(f"cannot open database {self.path}: {exc}") from exc

    def _migrate(self) -> None:
        """Apply pending migrations under the write lock, so two first openers do not race."""
        if migrations.pending(self.db):
            with self.write():
                migrations.apply(self.db)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @contextlib.contextmanager
    def write(self) -> Iterator[Database]:
        """One write transaction that takes the lock up front (``BEGIN IMMEDIATE``)."""
        try:
            self.db.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise DatabaseError(f"cannot start a write on {self.path}: {exc}") from exc
        try:
            yield self.db
            self.db.execute("COMMIT")
        except BaseException:
            self.db.rollback()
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

    # ---- generic helpers ---------------------------------------------------------

    def one(self, sql: str, params=()) -> dict | None:
        rows = list(self.db.query(sql, params))
        return rows[0] if rows else None

    def all(self, sql: str, params=()) -> list[dict]:
        return list(self.db.query(sql, params))
