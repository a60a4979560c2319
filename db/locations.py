"""Where a database lives: a file path (SQLite) or a ``postgresql://`` URL (PostgreSQL/PostGIS).

:func:`connect` opens the right store for a location; anything else that looks like a URL (``scheme://``)
is refused, so ``--db mysql://...`` is an error instead of a folder named ``mysql:``.
"""

from __future__ import annotations

import os

from pathlib import Path

from mri3d.db.common import DatabaseError, LocationError, check_location, is_url

IMAGES_DIR_ENV = "MRI3D_IMAGES_DIR"


def connect(location: str | os.PathLike, images_dir: str | os.PathLike | None = None, create: bool = True):
    """The store at ``location``: the SQLite ``Store`` for a path (images beside it unless ``images_dir``),
    the ``PostgresStore`` for a postgresql:// URL (``images_dir``, else $MRI3D_IMAGES_DIR, required)."""
    check_location(location)
    if is_url(location):
        images_dir = images_dir or os.environ.get(IMAGES_DIR_ENV) or None
        if not images_dir:
            raise LocationError("a PostgreSQL database needs a folder for its image files: give --images-dir "
                                f"(or set {IMAGES_DIR_ENV})")
        from mri3d.db.postgres import PostgresStore  # psycopg is loaded only when a URL is used

        return PostgresStore(location, images_dir, create=create)
    if not create and not Path(location).resolve().is_file():  # said before numpy and sqlite-utils load
        raise DatabaseError(f"no database at {Path(location).resolve()} (ingest a drive first, or check --db)")
    from mri3d.db.store import Store

    return Store(location, create=create, images_dir=images_dir)
