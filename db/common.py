"""Small helpers shared by the modules of ``mri3d.db``: its error, timestamps and JSON for matrices."""

from __future__ import annotations

import json
from datetime import datetime, timezone


class DatabaseError(Exception):
    """A storage failure; ``mri3d`` translates it into its own StorageError."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def dumps(value) -> str:
    """JSON for a matrix or list: numpy arrays become nested lists of floats."""
    if hasattr(value, "tolist"):
        value = value.tolist()
    return json.dumps(value, separators=(",", ":"))
