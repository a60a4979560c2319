"""What every view shares: this request's store, and ids that can name a stored row.

A SQLite store is opened once per thread of the server and reused by every
request that thread answers (opening one costs more than most queries: ~1 ms of
PRAGMAs and the migration check). It is reopened when the database file at
``DB_PATH`` is a different file than the one opened (replaced or recreated) and
after a storage error. A PostgreSQL store (``DB_PATH`` a ``postgresql://`` URL)
is opened per request and closed at teardown: its connections come from the
process's pool (``mri3d.storage.open_store``).
"""

from __future__ import annotations

import os
import threading

from flask import current_app, g

from mri3d.errors import NotFoundError
from mri3d.storage import Store, is_url, open_store

MAX_ID = 2**63 - 1  # SQLite's INTEGER


def _open(config) -> Store:
    images_dir = config.get("IMAGES_DIR")
    if images_dir is None:
        return open_store(config["DB_PATH"])
    return open_store(config["DB_PATH"], images_dir=images_dir)


def _file_identity(path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


class ThreadStores:
    """One open SQLite store per (thread, database file) for an app: :meth:`get` opens or reuses it."""

    def __init__(self):
        self._local = threading.local()

    def get(self, config) -> Store:
        location = str(config["DB_PATH"])
        key = (location, config.get("IMAGES_DIR"))
        held = getattr(self._local, "held", None)
        if held is not None and held[0] == key and held[1] == _file_identity(location) and held[1] is not None:
            return held[2]
        self.discard()
        store = _open(config)
        self._local.held = (key, _file_identity(location), store)
        return store

    def discard(self) -> None:
        """Close this thread's store (after a storage error, or when the database file changed)."""
        held = getattr(self._local, "held", None)
        self._local.held = None
        if held is not None:
            try:
                held[2].close()
            except Exception:  # noqa: BLE001 - a broken connection is dropped either way
                pass


def _thread_stores() -> ThreadStores:
    return current_app.extensions.setdefault("mri3d_thread_stores", ThreadStores())


def get_store() -> Store:
    """This request's store: the thread's SQLite store, or one opened on first use and closed at teardown."""
    if "store" not in g:
        config = current_app.config
        if is_url(str(config["DB_PATH"])) or not config.get("STORE_PER_THREAD", True):
            g.store, g.store_owned = _open(config), True
        else:
            g.store, g.store_owned = _thread_stores().get(config), False
    return g.store


def close_store(exc: BaseException | None = None) -> None:
    """Teardown: close a per-request store (a thread's store stays open for the thread's next request)."""
    store = g.pop("store", None)
    if store is not None and g.pop("store_owned", True):
        store.close()


def discard_thread_store() -> None:
    """Close this thread's store (after a storage failure: the next request opens a fresh one)."""
    _thread_stores().discard()


def stored_id(value: int, field: str) -> int:
    """``value``, or NotFoundError if it exceeds SQLite's INTEGER (it names nothing; sqlite3 would overflow)."""
    if value > MAX_ID:
        raise NotFoundError(f"no {field.removesuffix('_id')} with id {value}", field)
    return value
