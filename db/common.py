"""Small helpers shared by the modules of ``mri3d.db``: its error, timestamps, JSON for matrices and the test
whether a database location is a path or a URL."""

from __future__ import annotations

import json
import re
from datetime import datetime, timezone
from urllib.parse import urlsplit, urlunsplit


class DatabaseError(Exception):
    """A storage failure; ``mri3d`` translates it into its own StorageError."""


class LocationError(DatabaseError):
    """A database location that names no usable store (an unsupported URL, an empty name, no image folder)."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def dumps(value) -> str:
    """JSON for a matrix or list: numpy arrays become nested lists of floats."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    return json.dumps(value, separators=(",", ":"))


URL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")


def is_url(location) -> bool:
    """Whether ``location`` has the form ``scheme://...``."""
    return isinstance(location, str) and URL_RE.match(location) is not None


def scheme(location: str) -> str:
    return location.split("://", 1)[0].lower()


def check_location(location) -> None:
    """DatabaseError unless ``location`` is a non-empty path or a postgresql:// URL."""
    if isinstance(location, str) and not location.strip():
        raise LocationError("no database given: --db needs a file path or a postgresql:// URL")
    if is_url(location) and scheme(location) not in ("postgresql", "postgres"):
        raise LocationError(f"unsupported database URL {scheme(location)}://... (--db takes a file path for SQLite "
                            "or a postgresql://user@host:port/dbname URL)")


def check_path(path) -> None:
    """DatabaseError unless ``path`` can name an SQLite file (not empty, not a ``scheme://`` URL)."""
    check_location(path)
    if is_url(path):
        raise LocationError(f"{scheme(path)}://... is a server URL, not an SQLite file (open it with "
                            "mri3d.storage.open_store)")


def redact(url: str) -> str:
    """The URL without its password (for messages and cache keys)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port:
        host += f":{parts.port}"
    user = parts.username or ""
    return urlunsplit(parts._replace(netloc=f"{user}@{host}" if user else host))
