"""The door from the HTTP app to storage: open a store, and the storage errors it may raise.

The services take an open store (``mri3d.db.store.Store`` or ``mri3d.db.postgres.PostgresStore``: the same
interface); the HTTP app opens one per request here and never imports ``mri3d.db`` itself.
"""

from __future__ import annotations

import os

from mri3d.db.common import is_url
from mri3d.db.locations import connect
from mri3d.db.store import DatabaseError, Store
from mri3d.errors import StorageError

__all__ = ["DatabaseError", "Store", "is_url", "open_store"]  # DatabaseError: a storage failure, like StorageError


def open_store(location: str | os.PathLike, create: bool = True, images_dir: str | os.PathLike | None = None):
    """The store at ``location``: an SQLite file path (images beside it unless ``images_dir``) or a
    ``postgresql://`` URL (``images_dir``, else $MRI3D_IMAGES_DIR, required). Cheap per request: PostgreSQL
    connections come from a per-process pool. A location that cannot be opened raises StorageError."""
    try:
        return connect(location, images_dir=images_dir, create=create)
    except DatabaseError as exc:
        raise StorageError(str(exc)) from exc
