"""The door from the HTTP app to storage: open a store, and the storage errors it may raise.

The services take an open store (``mri3d.db.store.Store``); the HTTP app opens one per request here and
never imports ``mri3d.db`` itself.
"""

from __future__ import annotations

import os

from mri3d.db.store import DatabaseError, Store
from mri3d.errors import StorageError

__all__ = ["DatabaseError", "Store", "open_store"]  # DatabaseError: a storage failure, like StorageError


def open_store(path: str | os.PathLike, create: bool = True) -> Store:
    """The store at ``path``; a database that cannot be opened raises StorageError."""
    try:
        return Store(path, create=create)
    except DatabaseError as exc:
        raise StorageError(str(exc)) from exc
