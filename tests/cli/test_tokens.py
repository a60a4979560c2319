"""``mri3d token create|list|revoke``, ``mri3d pose history|restore``, ``mri3d resect --apply [--force]`` and the
warning of ``mri3d serve`` on a non-loopback host, on a small posed database (tests/synthetic/posed_db.py)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import copy_db

from mri3d.cli import main
from mri3d.cli.tokens import exposure_warning, is_loopback
from mri3d.db.store import Store
from tests.synthetic.posed_db import build_posed_db


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    return build_posed_db(tmp_path_factory.mktemp("posed"))


@pytest.fixture
def db(posed, tmp_path):
    return copy_db(posed.path, tmp_path / "copy.sqlite")


def run(*args, ok=True):
    result = CliRunner().invoke(main, [str(a) for a in args])
    if ok:
        assert result.exit_code == 0, result.output + str(result.exception)
    return result


def database_bytes(path) -> bytes:
    """The database file and its WAL (where a fresh write sits until a checkpoint)."""
    return b"".join(p.read_bytes() for p in (path, path.with_name(path.name + "-wal")) if p.exists())


def test_create_list_revoke(db):
    created = run("token", "create", "alice", "--role", "editor", "--db", db)
    secret = created.stdout.strip()
    assert len(created.stdout.splitlines()) == 1 and secret.startswith("mri3d_") and len(secret) >= 40
    assert "shown only this once" in created.stderr and "Authorization: Bearer" in created.stderr
    run("token", "create", "bob", "--db", db)  # the default role is the least: reader

    # the secret is nowhere in the database's bytes, its SHA-256 is (the grep can see what is stored)
    stored = database_bytes(db)
    assert secret.encode() not in stored and secret[6:].encode() not in stored
    assert hashlib.sha256(secret.encode()).hexdigest().encode() in stored

    listed = json.loads(run("token", "list", "--json", "--db", db).stdout)
    assert [(t["name"], t["role"], t["live"]) for t in listed] == [("alice", "editor", True), ("bob", "reader", True)]
    assert all("sha256" not in t and "secret" not in t for t in listed)
    with Store(db) as store:
        assert store.token_by_hash(hashlib.sha256(secret.encode()).hexdigest())["name"] == "alice"

    assert run("token", "revoke", "alice", "--db", db).stdout.strip() == "revoked token 'alice'"
    text = run("token", "list", "--db", db).stdout
    assert "alice" in text and "revoked 20" in text and "bob" in text and "live" in text
    with Store(db) as store:
        assert store.token_by_hash(hashlib.sha256(secret.encode()).hexdigest()) is None

    again = run("token", "revoke", "alice", "--db", db, ok=False)
    assert again.exit_code == 2 and "revoked already" in again.stderr and len(again.stderr.splitlines()) == 1
    taken = run("token", "create", "alice", "--db", db, ok=False)
    assert taken.exit_code == 2 and "exists already" in taken.stderr
    bad = run("token", "create", "no spaces", "--db", db, ok=False)
    assert bad.exit_code == 2 and "name" in bad.stderr
    assert run("token", "create", "x", "--role", "owner", "--db", db, ok=False).exit_code == 2


def test_serve_warns_on_a_public_host_without_tokens(db):
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("[::1]")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5") and not is_loopback("example.org")
    with Store(db) as store:
        assert exposure_warning(store, "127.0.0.1") is None
        warning = exposure_warning(store, "0.0.0.0")
        assert "WARNING" in warning and "mri3d token create" in warning
    run("token", "create", "ed", "--role", "editor", "--db", db)
    with Store(db) as store:
        assert exposure_warning(store, "0.0.0.0") is None
    run("token", "revoke", "ed", "--db", db)
    with Store(db) as store:
        assert exposure_warning(store, "0.0.0.0") is not None  # a revoked token does not count


def test_pose_history_and_restore(posed, db, tmp_path):
    gcp = posed.gcp_list(tmp_path / "gcp.txt", shift_enu_m=(2.0, 0.0, 0.0))
    refused = run("resect", gcp, "--image", "left.png", "--image-id", 1, "--apply", "--db", db, ok=False)
    assert refused.exit_code == 1 and "nothing applied" in refused.stderr and "--force" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    with Store(db) as store:
        direct = store.get_image(1)
        assert len(store.pose_history(1)) == 1

    forced = run("resect", gcp, "--image", "left.png", "--image-id", 1, "--apply", "--force", "--db", db)
    assert "beyond the stated sigmas" in forced.stdout and "applied as pose" in forced.stdout
    with Store(db) as store:
        moved = np.array(store.get_image(1)["T_enu_from_cam"])
    np.testing.assert_allclose(moved[:3, 3] - posed.T_enu_from_cam[:3, 3], [2.0, 0.0, 0.0], atol=1e-6)

    history = json.loads(run("pose", "history", 1, "--json", "--db", db).stdout)
    assert [p["source"] for p in history["poses"]] == ["direct", "resection"]
    text = run("pose", "history", 1, "--db", db).stdout
    assert text.splitlines()[0] == f"image 1: 2 poses, current {history['current_pose_id']}"
    assert text.splitlines()[2].startswith("*")

    restored = run("pose", "restore", 1, "--to", 1, "--db", db)
    assert "pose 1 restored as pose" in restored.stdout and "2.000 m" in restored.stdout
    with Store(db) as store:
        now = store.get_image(1)
        assert now["T_enu_from_cam"] == direct["T_enu_from_cam"]
        assert now["pose_covariance"] == direct["pose_covariance"]
        assert now["lat_deg"] == pytest.approx(direct["lat_deg"], abs=1e-9)
        assert now["lon_deg"] == pytest.approx(direct["lon_deg"], abs=1e-9)
        history = store.pose_history(1)
    assert [p["source"] for p in history] == ["direct", "resection", "direct"] and history[-1]["current"] == 1
    assert history[-1]["note"].startswith("restored from pose 1 by ") and history[-1]["note"].endswith("(command line)")

    again = run("pose", "restore", 1, "--to", history[-1]["id"], "--db", db, ok=False)
    assert again.exit_code == 1 and "current pose already" in again.stderr
    unknown = run("pose", "restore", 1, "--to", 999, "--db", db, ok=False)
    assert unknown.exit_code == 2 and "no pose with id 999" in unknown.stderr
    assert run("pose", "history", 999, "--db", db, ok=False).exit_code == 2
