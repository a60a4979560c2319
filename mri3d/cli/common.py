"""What every command shares: the ``mri3d`` click group, ``--db``, error reporting, JSON output.

Every command takes ``--db PATH`` (default ``$MRI3D_DB``, else
``./mri3d.sqlite``). Errors print one line to stderr and exit non-zero:
2 for bad input, 1 for anything else mri3d refused.
"""

from __future__ import annotations

import functools
import json
import os
import sys

import click

from mri3d.db.store import DatabaseError, Store
from mri3d.errors import InputError, Mri3dError

DEFAULT_DB = "mri3d.sqlite"


def db_option(fn):
    return click.option("--db", "db_path", type=click.Path(dir_okay=False), show_default="$MRI3D_DB or ./mri3d.sqlite",
                        default=lambda: os.environ.get("MRI3D_DB", DEFAULT_DB),
                        help="The mri3d database file.")(fn)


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
    """The store at ``db_path``; only ingest commands create a new one."""
    try:
        return Store(db_path, create=create)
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
