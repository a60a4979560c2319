"""API tokens and single pose rows, as plain dicts. Private to ``mri3d.db``: the rest of mri3d calls the
methods of ``Store`` and its ``Transaction``, which call these.

A token row holds the SHA-256 (hex) of its secret, never the secret: a copy of the database file does not
let anyone in. Lookups go by that hash (an index on a unique column).
"""

from __future__ import annotations

import json

from sqlite_utils import Database

from mri3d.db.common import now_iso
from mri3d.db.records import ConflictError


def tokens(db: Database) -> list[dict]:
    """Every token without its hash (id, name, role, created_at, revoked_at), in id order."""
    return list(db.query("SELECT id, name, role, created_at, revoked_at FROM token ORDER BY id"))


def token_by_hash(db: Database, sha256_hex: str) -> dict | None:
    """The unrevoked token (id, name, role, created_at) whose secret has this SHA-256, or None."""
    rows = list(db.query("SELECT id, name, role, created_at FROM token WHERE sha256 = ? AND revoked_at IS NULL",
                         [sha256_hex]))
    return rows[0] if rows else None


def insert_token(db: Database, name: str, role: str, sha256_hex: str) -> int:
    """A new token row; ConflictError when a token (live or revoked) has this name."""
    if list(db.query("SELECT 1 FROM token WHERE name = ?", [name])):
        raise ConflictError(f"a token called {name!r} exists (names stay taken after revoking)")
    cursor = db.execute("INSERT INTO token (name, role, sha256, created_at) VALUES (?, ?, ?, ?)",
                        [name, role, sha256_hex, now_iso()])
    return cursor.lastrowid


def revoke_token(db: Database, name: str) -> bool:
    """Mark the live token called ``name`` revoked now; False when there is none."""
    cursor = db.execute("UPDATE token SET revoked_at = ? WHERE name = ? AND revoked_at IS NULL", [now_iso(), name])
    return cursor.rowcount > 0


def get_pose(db: Database, pose_id: int) -> dict | None:
    """One pose row (id, image_id, source, T_enu_from_cam 4x4, covariance 6x6, created_at, note), or None."""
    rows = list(db.query("SELECT id, image_id, source, T_enu_from_cam, covariance, created_at, note FROM pose "
                         "WHERE id = ?", [pose_id]))
    if not rows:
        return None
    return dict(rows[0], T_enu_from_cam=json.loads(rows[0]["T_enu_from_cam"]),
                covariance=json.loads(rows[0]["covariance"]))
