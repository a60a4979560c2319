"""Heavy endpoints in their own bounded pool (mri3d.api.heavy): queue limit, time budget, cheap requests
answered meanwhile, errors carried back, audits cached until their data change.

One app for the module with one niced heavy process (started once: it imports mri3d), no queue. The
drive audit of the 10 Karlsruhe pairs (SIFT on every pair: ~2.4 s on one core, more niced) is the slow
request; the pool's own counters (``running``, ``tasks``) say when it runs, so nothing waits on a clock.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest import copy_db

from mri3d.api.app import create_app
from mri3d.db.store import Store

DRIVE = "2010_03_09_drive_0023"
WAIT_S = 120.0


@pytest.fixture(scope="module")
def app(karlsruhe_db, tmp_path_factory):
    work = tmp_path_factory.mktemp("heavy")
    path = copy_db(karlsruhe_db, work / "k.sqlite")
    app = create_app({"DB_PATH": str(path), "TESTING": True, "HEAVY_PROCESSES": 1, "HEAVY_QUEUE": 0,
                      "HEAVY_TIMEOUT_S": 60.0, "AUDIT_CACHE_DIR": str(work / "cache"), "HEAVY_RETRY_AFTER_S": 7})
    pool = app.extensions["mri3d_heavy"].pool
    pool.start()
    yield app
    app.extensions["mri3d_heavy"].shutdown()


def wait_until(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def problem(response, status: int, slug: str) -> dict:
    assert response.status_code == status, response.get_data(as_text=True)
    assert response.mimetype == "application/problem+json"
    body = response.get_json()
    assert body["type"] == f"urn:mri3d:problem:{slug}" and body["status"] == status
    return body


def test_busy_pool_refuses_with_retry_after_and_cheap_ones_are_answered_meanwhile(app):
    pool = app.extensions["mri3d_heavy"].pool
    slow: dict = {}
    worker = threading.Thread(target=lambda: slow.setdefault(
        "r", app.test_client().get(f"/api/v1/audit/drives/{DRIVE}?sigma_px=1.01")))
    worker.start()
    wait_until(lambda: pool.running == 1, "the drive audit to run in the heavy process")
    client = app.test_client()
    busy = client.get("/api/v1/audit/pairs/3")                    # a second heavy request: no room, no queue
    health = client.get("/api/v1/health")                         # cheap requests are answered meanwhile
    point = client.post("/api/v1/measure/point", json={"pair_id": 2, "left_px": [420.0, 270.0]})
    still_running = pool.running == 1
    worker.join(WAIT_S)
    assert still_running, "the drive audit ended before the other requests were answered: no overlap tested"
    body = problem(busy, 503, "heavy-busy")
    assert busy.headers["Retry-After"] == "7" and "retry" in body["detail"]
    assert health.status_code == 200 and point.status_code == 200
    assert slow["r"].status_code == 200


def test_the_time_budget_stops_a_slow_request_and_its_process_is_replaced(app):
    """A drive audit (SIFT on 20 images: over a second even on a fast core) against a 0.2 s budget."""
    pool = app.extensions["mri3d_heavy"].pool
    app.config["HEAVY_TIMEOUT_S"] = 0.2
    started = pool.started
    try:
        slow = app.test_client().get(f"/api/v1/audit/drives/{DRIVE}?sigma_px=1.02")
    finally:
        app.config["HEAVY_TIMEOUT_S"] = 60.0
    body = problem(slow, 503, "heavy-timeout")
    assert "0.2 s" in body["detail"] and "HEAVY_TIMEOUT_S" in body["detail"]
    assert app.test_client().get("/api/v1/audit/pairs/999999").status_code == 404   # the pool works again
    assert pool.started == started + 1                                               # with a fresh process


def test_errors_raised_in_the_heavy_process_are_the_usual_problems(app):
    body = problem(app.test_client().get("/api/v1/audit/pairs/999999"), 404, "not-found")
    assert body["field"] == "pair_id" or "999999" in body["detail"]
    problem(app.test_client().get("/api/v1/audit/drives/no-such-drive"), 404, "not-found")


def test_a_pair_audit_is_computed_once_until_a_pose_of_the_pair_changes(app):
    pool = app.extensions["mri3d_heavy"].pool
    client = app.test_client()
    tasks = pool.tasks
    first = client.get("/api/v1/audit/pairs/4")
    assert first.status_code == 200 and pool.tasks == tasks + 1
    second = client.get("/api/v1/audit/pairs/4")
    assert second.status_code == 200 and pool.tasks == tasks + 1    # from the cache: no heavy process involved
    assert second.get_json() == first.get_json()
    assert client.get("/api/v1/audit/pairs/4?sigma_px=2").status_code == 200 and pool.tasks == tasks + 2
    with Store(app.config["DB_PATH"]) as store:
        image = store.get_image(store.get_pair(4)["left_image_id"])
        with store.write() as tx:
            tx.set_current_pose(image["id"], "resection", image["T_enu_from_cam"],
                                np.array(image["pose_covariance"]) * 4.0, "test: 2x the sigmas",
                                image["lat_deg"], image["lon_deg"], image["h_m"])
    third = client.get("/api/v1/audit/pairs/4")
    assert third.status_code == 200 and pool.tasks == tasks + 3      # the pose changed: audited again
    assert third.get_json() != first.get_json()


def test_the_heavy_process_is_niced_and_is_not_the_worker(app):
    pool = app.extensions["mri3d_heavy"].pool
    child = pool._take()
    try:
        import os

        assert child.process.pid != os.getpid()
        assert os.getpriority(os.PRIO_PROCESS, child.process.pid) >= os.getpriority(os.PRIO_PROCESS, 0) + 10 \
            or os.getpriority(os.PRIO_PROCESS, child.process.pid) == 19
    finally:
        pool._give_back(child)


def test_a_relocalisation_in_the_heavy_process_answers_as_inline(app, karlsruhe_db):
    """The multipart body (photo + JSON parts) is rebuilt around the view in the heavy process."""
    with Store(app.config["DB_PATH"]) as store:
        photo = store.blob_path(store.get_image(3)["blob_sha256"], ".png").read_bytes()
    form = {"prior": '{"lat_deg": 49.0113716, "lon_deg": 8.3642036, "radius_m": 200}'}

    def post(target):
        import io

        data = {**form, "photo": (io.BytesIO(photo), "photo.png", "image/png")}
        return target.test_client().post("/api/v1/relocalize", data=data, content_type="multipart/form-data")

    tasks = app.extensions["mri3d_heavy"].pool.tasks
    pooled = post(app)
    assert app.extensions["mri3d_heavy"].pool.tasks == tasks + 1, pooled.get_data(as_text=True)
    inline = post(create_app({"DB_PATH": app.config["DB_PATH"], "TESTING": True}))
    assert pooled.status_code == inline.status_code
    assert pooled.get_json().keys() == inline.get_json().keys()
    if pooled.status_code == 200:
        assert np.allclose(pooled.get_json()["position"]["enu_m"], inline.get_json()["position"]["enu_m"])
    else:
        assert pooled.get_json()["detail"] == inline.get_json()["detail"]


def test_a_check_point_table_runs_in_the_heavy_process_and_answers_as_inline(app):
    body = {"crs": "enu", "points": [{"id": "P1", "pair_id": 2, "left_px": [420.0, 270.0], "xyz": [8.5, 1.8, -1.4]},
                                     {"id": "P2", "pair_id": 1, "left_px": [420.0, 270.0], "xyz": [7.0, 1.0, -1.0]}]}
    tasks = app.extensions["mri3d_heavy"].pool.tasks
    pooled = app.test_client().post("/api/v1/accuracy", json=body)
    assert app.extensions["mri3d_heavy"].pool.tasks == tasks + 1
    inline = create_app({"DB_PATH": app.config["DB_PATH"], "TESTING": True}).test_client().post("/api/v1/accuracy",
                                                                                                 json=body)
    assert pooled.status_code == inline.status_code == 200, pooled.get_data(as_text=True)
    assert pooled.get_json() == inline.get_json()


def test_the_audit_cache_is_used_only_in_a_private_folder(tmp_path):
    """A folder others can write (or a symlink to one) could serve forged audits, and pruning it would delete
    what it points at: such a cache is not used."""
    import os

    from mri3d.api.heavy import ResultCache

    own = ResultCache({"AUDIT_CACHE_DIR": str(tmp_path / "own")}, ["k"])
    assert own.usable and (os.stat(tmp_path / "own").st_mode & 0o777) == 0o700
    own.put({"a": 1})
    assert own.get() == {"a": 1}
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    (shared / "other.json").write_text("{}")
    open_cache = ResultCache({"AUDIT_CACHE_DIR": str(shared), "AUDIT_CACHE_FILES": 0}, ["k"])
    open_cache.put({"a": 2})
    assert not open_cache.usable and open_cache.get() is None and (shared / "other.json").exists()
    (tmp_path / "link").symlink_to(tmp_path / "own")
    assert not ResultCache({"AUDIT_CACHE_DIR": str(tmp_path / "link")}, ["k"]).usable

