"""The storage interface (``mri3d.db.store.Store`` and its ``Transaction``) on a small real database.

Reads return plain types only -- dicts, lists, tuples, str, int, float, None and numpy arrays of the
documented dtypes and shapes, never a sqlite3 or sqlite-utils object; writes exist only on the
transaction of ``store.write()`` and are refused outside it; a transaction that fails leaves nothing.
"""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from mri3d.db.store import ConflictError, DatabaseError, Store, Transaction, _Reads
from mri3d.relocalize.retrieval import VOCABULARY_NAME

PLAIN = (str, int, float, bool, type(None), bytes)


def assert_plain(value, where="value"):
    """Recursively: only plain Python values and numpy arrays (of numbers) inside."""
    if isinstance(value, PLAIN):
        return
    if isinstance(value, np.ndarray):
        assert value.dtype.kind in "biuf", f"{where}: array of {value.dtype}"
        return
    if isinstance(value, dict):
        assert type(value) is dict, f"{where}: {type(value)}"
        for k, v in value.items():
            assert isinstance(k, str), f"{where}: key {k!r}"
            assert_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            assert_plain(v, f"{where}[{i}]")
        return
    raise AssertionError(f"{where}: {type(value).__module__}.{type(value).__qualname__} is not a plain type")


BACKENDS = ["sqlite", "postgresql"]  # the same tests on both stores (PostgreSQL skips when not installed)


def transaction_class(store):
    """The Transaction class of ``store``'s backend."""
    if isinstance(store, Store):
        return Transaction
    from mri3d.db.postgres import PostgresTransaction

    return PostgresTransaction


@pytest.fixture(scope="module", params=BACKENDS)
def store(request, karlsruhe_db):
    """The Karlsruhe database (10 pairs) on each backend, opened read-only in spirit."""
    if request.param == "sqlite":
        with Store(karlsruhe_db, create=False) as s:
            yield s
        return
    from mri3d.db.postgres import PostgresStore, release
    from tests.pgcluster import create_database, drop_database

    cluster = request.getfixturevalue("pg_cluster")
    _, images = request.getfixturevalue("pg_karlsruhe")
    url = create_database(cluster, "repository_reads", template="karlsruhe")
    with PostgresStore(url, images, create=False) as s:
        yield s
    release(url)
    drop_database(cluster, "repository_reads")


@pytest.fixture(params=BACKENDS)
def copy(request, karlsruhe_db, tmp_path):
    """A private copy of the Karlsruhe database (the session one is shared by other tests), on each backend."""
    if request.param == "postgresql":
        from mri3d.db.postgres import PostgresStore

        url, images = request.getfixturevalue("pg_copy")
        with PostgresStore(url, images, create=False) as s:
            yield s
        return
    src, dst = sqlite3.connect(karlsruhe_db), sqlite3.connect(tmp_path / "copy.sqlite")
    src.backup(dst)
    src.close()
    dst.close()
    with Store(tmp_path / "copy.sqlite") as s:
        yield s


def test_every_read_returns_plain_types(store):
    drive = store.find_drive(store.drive_names()[0])
    pair = store.get_pair(1)
    left, right = pair["left_image_id"], pair["right_image_id"]
    image = store.get_image(left)
    lat, lon = image["lat_deg"], image["lon_deg"]
    box = (lat - 1e-3, lon - 1e-3, lat + 1e-3, lon + 1e-3)
    calls = {
        "counts": store.counts(),
        "get_project": store.get_project(drive["project_id"]),
        "camera_rig_id": store.camera_rig_id(image["camera_id"]),
        "get_camera": store.get_camera(image["camera_id"]),
        "find_drive": store.find_drive(str(drive["id"])),
        "drive_names": store.drive_names(),
        "drive_project_id": store.drive_project_id(drive["id"]),
        "pair_count": store.pair_count(drive["id"]),
        "sample_times": store.sample_times(drive["id"]),
        "ingest_runs": store.ingest_runs(drive["id"]),
        "stored_at": store.stored_at("pair", drive["id"], pair["t_s"]),
        "adjustment_runs": store.adjustment_runs(drive["id"]),
        "latest_adjustment": store.latest_adjustment(drive["id"]),
        "latest_mount_calibration": store.latest_mount_calibration(drive["rig_id"]),
        "get_image": image,
        "get_images": store.get_images([left, right, 10**6]),
        "get_pair": pair,
        "pair_of_image": store.pair_of_image(right),
        "pair_ids": store.pair_ids(drive["id"], box),
        "image_ids": store.image_ids(None, box),
        "pose_history": store.pose_history(left),
        "direct_pose": store.direct_pose(left),
        "resection_poses": store.resection_poses(drive["id"]),
        "terrain_maps": store.terrain_maps(),
        "get_pose": store.get_pose(image["pose_id"]),
        "tokens": store.tokens(),
        "token_by_hash": store.token_by_hash("0" * 64),
        "get_features": store.get_features(left),
        "images_with_features_among": store.images_with_features_among([left, right, 10**6]),
        "images_missing": store.images_missing("landmark"),
        "get_landmarks": store.get_landmarks(left),
        "retrieval_vectors": store.retrieval_vectors(VOCABULARY_NAME),
        "retrieval_generation": store.retrieval_generation(),
        "retrieval_ids": store.retrieval_ids(VOCABULARY_NAME),
    }
    public = {n for n in vars(_Reads) if not n.startswith("_") and callable(getattr(_Reads, n))}
    assert public == set(calls), f"reads not covered here: {public - set(calls)}"
    for name, value in calls.items():
        assert_plain(value, name)

    assert calls["get_images"] == [calls["get_image"], store.get_image(right)]
    assert calls["retrieval_ids"].tolist() == calls["retrieval_vectors"][0].tolist()
    assert calls["counts"]["pair"] == 10 and calls["counts"]["image"] == 20
    assert calls["pair_count"] == 10 and calls["drive_project_id"] == drive["project_id"]
    assert calls["find_drive"] == drive and calls["drive_names"] == [drive["name"]]
    assert calls["adjustment_runs"] == [] and calls["latest_adjustment"] is None
    assert calls["get_camera"]["T_imu_from_cam"] == image["T_imu_from_cam"] and store.get_camera(10**6) is None
    assert len(calls["get_camera"]["sigma_lever_arm_m"]) == 3 and len(calls["get_camera"]["sigma_boresight_rad"]) == 3
    assert calls["direct_pose"]["T_enu_from_cam"] == image["T_enu_from_cam"] and store.direct_pose(10**6) is None
    assert calls["stored_at"] == 1 and store.stored_at("image", drive["id"], -1.0) is None
    assert calls["pair_of_image"] == {"id": 1, "left_image_id": left, "right_image_id": right}
    assert 1 in [r["id"] for r in calls["pair_ids"]] and left in [r["id"] for r in calls["image_ids"]]
    assert calls["images_with_features_among"] == [left, right] and calls["images_missing"] == []
    assert len(calls["pose_history"]) == 1 and calls["pose_history"][0]["current"] == 1
    assert np.array(image["T_enu_from_cam"]).shape == (4, 4) and np.array(image["pose_covariance"]).shape == (6, 6)
    assert np.array(image["K"]).shape == (3, 3)

    t = calls["sample_times"]
    assert t.dtype == np.float64 and t.ndim == 1 and len(t) > 10 and np.all(np.diff(t) > 0)
    kp, desc = calls["get_features"]
    assert kp.dtype == np.float32 and kp.shape[1] == 2 and desc.dtype == np.uint8 and desc.shape == (len(kp), 128)
    idx, xyz, cov = calls["get_landmarks"]
    n = len(idx)
    assert n > 0 and idx.dtype == np.int64 and xyz.dtype == np.float64 and xyz.shape == (n, 3)
    assert cov.dtype == np.float64 and cov.shape == (n, 3, 3) and np.allclose(cov, cov.transpose(0, 2, 1))
    assert idx.max() < len(kp)
    ids, vecs = calls["retrieval_vectors"]
    assert ids.dtype == np.int64 and list(ids) == list(range(1, 21)) and vecs.dtype == np.float32
    assert vecs.shape[0] == 20
    ids2, vecs2 = store.retrieval_vectors(VOCABULARY_NAME, [right, left])
    assert list(ids2) == sorted([left, right]) and np.array_equal(vecs2[0], vecs[ids == min(left, right)][0])
    e_ids, e_vecs = store.retrieval_vectors("no such vocabulary")
    assert e_ids.shape == (0,) and e_vecs.shape == (0, 0)

    assert store.get_pair(10**6) is None and store.get_image(10**6) is None and store.get_features(10**6) is None
    assert store.get_landmarks(10**6) is None and store.find_drive("no such drive") is None
    assert store.pair_of_image(10**6) is None and store.drive_project_id(10**6) is None
    pose = calls["get_pose"]
    assert pose["id"] == image["pose_id"] and pose["image_id"] == left and pose["source"] == "direct"
    assert pose["T_enu_from_cam"] == image["T_enu_from_cam"] and pose["covariance"] == image["pose_covariance"]
    assert store.get_pose(10**6) is None
    assert calls["token_by_hash"] is None and all("sha256" not in t for t in calls["tokens"])


def test_no_sql_or_driver_handle_on_the_store(store):
    for name in ("db", "one", "all", "query", "execute"):
        assert not hasattr(store, name), name
    for write in ("insert_pair", "put_features", "set_current_pose", "ensure_project"):
        assert not hasattr(store, write) and hasattr(transaction_class(store), write)


def test_a_transaction_is_refused_after_its_block(copy):
    before = copy.counts()
    with copy.write() as tx:
        assert isinstance(tx, transaction_class(copy))
    with pytest.raises(DatabaseError, match="transaction is over"):
        tx.ensure_project("late", 49.0, 8.4, 100.0)
    with pytest.raises(DatabaseError, match="transaction is over"):
        tx.get_pair(1)
    assert copy.counts() == before


def test_a_failed_transaction_leaves_nothing(copy):
    before = copy.counts()
    kp0, desc0 = copy.get_features(1)
    history0 = copy.pose_history(1)
    with pytest.raises(RuntimeError, match="boom"):
        with copy.write() as tx:
            project = tx.ensure_project("other", 48.0, 8.0, 100.0)
            assert tx.get_project(project["id"])["name"] == "other"  # reads inside see the writes
            tx.put_features(1, kp0[:5], desc0[:5], 1600)
            assert len(tx.get_features(1)[0]) == 5
            raise RuntimeError("boom")
    assert copy.counts() == before and copy.get_project(project["id"]) is None
    kp, desc = copy.get_features(1)
    assert np.array_equal(kp, kp0) and np.array_equal(desc, desc0)

    # a storage error inside (the pose source trigger) arrives as DatabaseError and undoes the whole block
    T = np.array(copy.get_image(1)["T_enu_from_cam"])
    with pytest.raises(DatabaseError, match="pose.source"):
        with copy.write() as tx:
            tx.put_features(1, kp0[:5], desc0[:5], 1600)
            tx.set_current_pose(1, "guessed", T, np.eye(6), None, 49.0, 8.4, 100.0)
    assert copy.pose_history(1) == history0 and len(copy.get_features(1)[0]) == len(kp0)
    assert copy.counts() == before


def test_a_committed_transaction_is_kept(copy):
    image = copy.get_image(1)
    T = np.array(image["T_enu_from_cam"])
    with copy.write() as tx:
        pose_id = tx.set_current_pose(1, "resection", T, np.eye(6) * 1e-4, "test", image["lat_deg"],
                                      image["lon_deg"], image["h_m"])
    history = copy.pose_history(1)
    assert [p["id"] for p in history][-1] == pose_id and history[-1]["current"] == 1
    assert copy.resection_poses(image["drive_id"])[-1]["pose_id"] == pose_id
    assert np.allclose(copy.get_image(1)["pose_covariance"], np.eye(6) * 1e-4)


def test_tokens_are_kept_by_hash_and_revoked_by_name(copy):
    with copy.write() as tx:
        first = tx.insert_token("alice", "editor", "a" * 64)
        second = tx.insert_token("bob", "reader", "b" * 64)
        assert tx.token_by_hash("a" * 64)["name"] == "alice"  # reads inside see the writes
    assert second > first
    assert copy.token_by_hash("b" * 64) == {"id": second, "name": "bob", "role": "reader",
                                            "created_at": copy.tokens()[1]["created_at"]}
    with pytest.raises(ConflictError, match="alice"):
        with copy.write() as tx:
            tx.insert_token("alice", "admin", "c" * 64)
    with pytest.raises(DatabaseError):  # a role outside reader/editor/admin is refused by the schema
        with copy.write() as tx:
            tx.insert_token("carol", "owner", "d" * 64)
    with copy.write() as tx:
        assert tx.revoke_token("alice") is True
        assert tx.revoke_token("alice") is False and tx.revoke_token("nobody") is False
    assert copy.token_by_hash("a" * 64) is None and copy.token_by_hash("b" * 64)["name"] == "bob"
    listed = copy.tokens()
    assert [t["name"] for t in listed] == ["alice", "bob"] and listed[0]["revoked_at"] is not None
    assert listed[1]["revoked_at"] is None and all(set(t) == {"id", "name", "role", "created_at", "revoked_at"}
                                                   for t in listed)
