"""What every view shares: this request's store, and ids that can name a stored row."""

from __future__ import annotations

from flask import current_app, g

from mri3d.errors import NotFoundError
from mri3d.storage import Store, open_store

MAX_ID = 2**63 - 1  # SQLite's INTEGER


def get_store() -> Store:
    """This request's store, opened on first use and closed at teardown (``close_store``)."""
    if "store" not in g:
        g.store = open_store(current_app.config["DB_PATH"])
    return g.store


def close_store(exc: BaseException | None = None) -> None:
    store = g.pop("store", None)
    if store is not None:
        store.close()


def stored_id(value: int, field: str) -> int:
    """``value``, or NotFoundError if it exceeds SQLite's INTEGER (it names nothing; sqlite3 would overflow)."""
    if value > MAX_ID:
        raise NotFoundError(f"no {field.removesuffix('_id')} with id {value}", field)
    return value
