"""The per-process measurement caches (mri3d.measure.cache) and the API's per-thread store.

Oracles: the same measurement computed with every cache emptied (nothing reused), and a pose moved by a
known amount through the Store (``set_current_pose``): the next measurement must see the new pose, over
the Python API and over HTTP (where the server thread's store stays open between requests).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import copy_db

from mri3d.api.app import create_app
from mri3d.db.store import Store
from mri3d.measure import cache, rays
from mri3d.measure.cache import ByteLRU

PAIR = 2
LEFT_PX = [420.0, 270.0]  # the snow bank ~8 m ahead in pair 2 (tests/api/test_measure_api.py), matched automatically


def test_byte_lru_evicts_the_least_recently_used_by_bytes():
    lru = ByteLRU(max_bytes=3000, size_of=lambda v: v.nbytes)
    a, b, c = (np.zeros(1000, np.uint8) for _ in range(3))
    lru.put("a", a)
    lru.put("b", b)
    assert lru.get_or_compute("a", lambda: pytest.fail("a is cached")) is a   # a is now the most recent
    lru.put("c", c)
    lru.put("d", np.zeros(1000, np.uint8))                                      # 4000 bytes > 3000: b goes
    assert len(lru) == 3 and lru.bytes == 3000
    assert "b" not in lru and "a" in lru and "c" in lru and "d" in lru
    new_b = np.ones(1000, np.uint8)
    assert lru.get_or_compute("b", lambda: new_b) is new_b                      # recomputed, and now cached
    assert "b" in lru and "a" not in lru and "c" in lru                         # a was the least recent
    lru.put("huge", np.zeros(5000, np.uint8))                                   # larger than the budget: not kept
    assert "huge" not in lru and lru.bytes <= 3000


def _moved_right_camera(store: Store, dx_m: float) -> int:
    """Move pair 2's right camera by ``dx_m`` along its own x axis (a longer baseline); the new pose id."""
    pair = store.get_pair(PAIR)
    image = store.get_image(pair["right_image_id"])
    T = np.array(image["T_enu_from_cam"])
    T[:3, 3] += T[:3, 0] * dx_m
    with store.write() as tx:
        return tx.set_current_pose(image["id"], "resection", T, np.array(image["pose_covariance"]), "test move",
                                   image["lat_deg"], image["lon_deg"], image["h_m"])


def _fresh(store: Store) -> rays.PointMeasurement:
    cache.clear_all()
    return rays.measure_in_pair(store, PAIR, LEFT_PX)


def test_cached_measurement_equals_a_fresh_one_and_follows_a_new_pose(karlsruhe_db, tmp_path):
    path = copy_db(karlsruhe_db, tmp_path / "k.sqlite")
    with Store(path) as store:
        fresh = _fresh(store)
        hits, camera_hits, sums_hits = cache.RECTIFIED_PAIRS.hits, cache.CAMERAS.hits, cache.MATCH_SUMS.hits
        cached = rays.measure_in_pair(store, PAIR, LEFT_PX)                     # images and rectification reused
        assert cache.RECTIFIED_PAIRS.hits == hits + 2
        assert cache.CAMERAS.hits == camera_hits + 2 and cache.MATCH_SUMS.hits == sums_hits + 1
        assert np.array_equal(cached.X_enu, fresh.X_enu)
        _moved_right_camera(store, 0.10)
        misses = cache.CAMERAS.misses
        after = rays.measure_in_pair(store, PAIR, LEFT_PX)
        assert cache.CAMERAS.misses == misses + 1                               # the moved camera is read again
        assert np.linalg.norm(after.X_enu - fresh.X_enu) > 0.05                # a 10 cm longer baseline: farther
        assert np.allclose(after.X_enu, _fresh(store).X_enu, rtol=0, atol=1e-12)


def test_the_api_thread_store_sees_a_pose_changed_by_another_connection(karlsruhe_db, tmp_path):
    path = copy_db(karlsruhe_db, tmp_path / "k.sqlite")
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    body = {"pair_id": PAIR, "left_px": LEFT_PX}
    before = client.post("/api/v1/measure/point", json=body).get_json()
    again = client.post("/api/v1/measure/point", json=body).get_json()
    assert before["position"]["enu_m"] == again["position"]["enu_m"]
    with Store(path) as store:
        _moved_right_camera(store, 0.10)
        expected = _fresh(store).X_enu
    after = client.post("/api/v1/measure/point", json=body).get_json()
    assert np.allclose(after["position"]["enu_m"], expected, rtol=0, atol=1e-9)
    assert np.linalg.norm(np.subtract(after["position"]["enu_m"], before["position"]["enu_m"])) > 0.05


def test_a_replaced_database_file_is_reopened(karlsruhe_db, tmp_path):
    """The thread's store follows the file at DB_PATH: a database replaced there (same path) is the one read."""
    path = copy_db(karlsruhe_db, tmp_path / "k.sqlite")
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    assert client.get("/api/v1/health").get_json()["counts"]["pair"] == 10
    empty = tmp_path / "empty.sqlite"
    Store(empty).close()
    empty.replace(path)
    assert client.get("/api/v1/health").get_json()["counts"]["pair"] == 0
