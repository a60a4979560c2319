"""What every command shares: the ``mri3d`` click group, ``--db``, error reporting, JSON output.

Every command takes ``--db PATH_OR_URL`` (default ``$MRI3D_DB``, else
``./mri3d.sqlite``): an SQLite file, or a ``postgresql://user@host:port/dbname``
URL together with ``--images-dir`` (default ``$MRI3D_IMAGES_DIR``), the folder
of its image files. Errors print one line to stderr and exit non-zero:
2 for bad input, 1 for anything else mri3d refused.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from typing import TYPE_CHECKING

import click

from mri3d.db.common import DatabaseError, LocationError
from mri3d.errors import InputError, Mri3dError

if TYPE_CHECKING:
    from mri3d.db.store import Store

DEFAULT_DB = "mri3d.sqlite"


IMAGES_DIR_META = "mri3d.images_dir"  # where the --images-dir value of the running command is kept (ctx.meta)


def _keep_images_dir(ctx: click.Context, _param, value):
    ctx.meta[IMAGES_DIR_META] = value or None
    return value


def images_dir_option(fn):
    """``--images-dir DIR`` (default $MRI3D_IMAGES_DIR): kept in click's context for :func:`images_dir`, so
    the commands' own signatures do not change."""
    return click.option("--images-dir", type=click.Path(file_okay=False), expose_value=False, is_eager=True,
                        default=lambda: os.environ.get("MRI3D_IMAGES_DIR") or None, callback=_keep_images_dir,
                        show_default="$MRI3D_IMAGES_DIR; beside an SQLite file",
                        help="Folder of the image files (content-addressed; required with a postgresql:// --db, "
                             "may be shared by several servers).")(fn)


def db_option(fn):
    fn = images_dir_option(fn)
    return click.option("--db", "db_path", type=click.Path(dir_okay=False), metavar="PATH_OR_URL",
                        show_default="$MRI3D_DB or ./mri3d.sqlite",
                        default=lambda: os.environ.get("MRI3D_DB", DEFAULT_DB),
                        help="The mri3d database: an SQLite file path or a postgresql://user@host:port/dbname URL "
                             "(with --images-dir).")(fn)


def images_dir() -> str | None:
    """The running command's --images-dir (or $MRI3D_IMAGES_DIR), or None (outside a command too)."""
    ctx = click.get_current_context(silent=True)
    return ctx.meta.get(IMAGES_DIR_META) if ctx is not None else None


def reports_errors(fn):
    """Turn mri3d's errors into a one-line message and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            click.echo(f"mri3d: error: {exc}", err=True)
            sys.exit(2)
        except (Mri3dError, DatabaseError) as exc:
            click.echo(f"mri3d: error: {exc}", err=True)
            sys.exit(1)

    return wrapper


def open_store(db_path: str, create: bool = False) -> Store:
    """The store at ``db_path`` (a path or a postgresql:// URL, with the command's --images-dir); only ingest
    commands create a new one."""
    from mri3d.db.locations import connect  # numpy and sqlite-utils: not for --help or --version

    try:
        return connect(db_path, images_dir=images_dir(), create=create)
    except LocationError as exc:  # bad input: exit 2
        raise InputError(str(exc), "--db") from exc
    except DatabaseError as exc:
        raise Mri3dError(str(exc)) from exc


def echo_json(obj) -> None:
    click.echo(json.dumps(obj, indent=2))


@click.group()
@click.version_option(package_name="mri3d")
def main():
    """mri3d: a database of georeferenced, measurable stereo images."""


def parse_floats(text: str | None, n: int, field: str):
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError as exc:
        raise InputError(f"must be {n} comma-separated numbers", field) from exc
    if len(values) != n:
        raise InputError(f"must be {n} comma-separated numbers", field)
    return values
