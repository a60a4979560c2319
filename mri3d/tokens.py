"""API tokens: who may write. Creating, listing and revoking them, and recognising a presented secret.

A token is a random secret (``mri3d_`` + ``secrets.token_urlsafe(32)``: 32 random bytes, 43 URL-safe
characters) shown once, when it is created. The database keeps only the SHA-256 of the secret (hex), so a
copy of the database file lets nobody in. Each token has a role; the roles are ordered
``reader < editor < admin``: an editor may do what a reader may, an admin what an editor may.

A presented secret is recognised by looking its SHA-256 up in a unique index. That lookup need not be
constant-time: its timing could at most tell an attacker something about the *hash* of the secret they sent,
and learning hashes does not bring them closer to a valid secret (SHA-256 is preimage-resistant, and the
secrets have 256 bits of entropy), unlike comparing the secret itself byte by byte.
"""

from __future__ import annotations

import hashlib
import re
import secrets

from mri3d.db.store import ConflictError, Store
from mri3d.errors import InputError, NotFoundError

ROLES = ("reader", "editor", "admin")  # in increasing order of what they may do
SECRET_PREFIX = "mri3d_"
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")


def secret_hash(secret: str) -> str:
    """The SHA-256 (hex) of a token's secret, as the database stores it."""
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def role_allows(have: str, need: str) -> bool:
    """Whether a token of role ``have`` may do what needs role ``need`` (reader < editor < admin)."""
    return ROLES.index(have) >= ROLES.index(need)


def check_role(role: str) -> str:
    if role not in ROLES:
        raise InputError(f"must be one of {', '.join(ROLES)}", "role")
    return role


def check_name(name: str) -> str:
    if not NAME_PATTERN.fullmatch(name or ""):
        raise InputError("must be 1-64 characters: letters, digits and . _ @ - (starting with a letter or digit)",
                         "name")
    return name


def create_token(store: Store, name: str, role: str) -> dict:
    """A new token called ``name`` with ``role``: {id, name, role, secret}. The secret is returned only here
    and stored only as its hash."""
    check_name(name)
    check_role(role)
    secret = SECRET_PREFIX + secrets.token_urlsafe(32)
    try:
        with store.write() as tx:
            token_id = tx.insert_token(name, role, secret_hash(secret))
    except ConflictError as exc:
        raise InputError(f"a token called {name!r} exists already (names stay taken after revoking; "
                         f"choose another)", "name") from exc
    return {"id": token_id, "name": name, "role": role, "secret": secret}


def list_tokens(store: Store) -> list[dict]:
    """Every token (id, name, role, created_at, revoked_at, live), without hashes or secrets, in id order."""
    return [dict(t, live=t["revoked_at"] is None) for t in store.tokens()]


def live_token_count(store: Store) -> int:
    """How many tokens are live (not revoked)."""
    return sum(t["revoked_at"] is None for t in store.tokens())


def revoke_token(store: Store, name: str) -> None:
    """Revoke the live token called ``name`` (it stops working at once); NotFoundError when there is none."""
    with store.write() as tx:
        if not tx.revoke_token(name):
            known = {t["name"]: t for t in tx.tokens()}
            state = "is revoked already" if name in known else "does not exist"
            raise NotFoundError(f"no live token called {name!r} (it {state})", "name")


def authenticate(store: Store, secret: str) -> dict | None:
    """The live token (id, name, role, created_at) whose secret this is, or None (unknown or revoked)."""
    if not secret:
        return None
    return store.token_by_hash(secret_hash(secret))
