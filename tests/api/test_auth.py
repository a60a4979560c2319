"""Nobody writes without a key: bearer tokens on the HTTP API, pose restore over HTTP, the resection move check.

The database is one synthetic KITTI pair with exactly known poses (tests/synthetic/posed_db.py); control
points computed from the synthetic world resect image 1 exactly onto its true pose, and shifting the world by
a vector moves the resected camera by exactly that vector -- the independent number the move report is
checked against.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import copy_db

from mri3d.api.app import create_app
from mri3d.storage import open_store
from mri3d.tokens import create_token, revoke_token
from tests.synthetic.posed_db import build_posed_db

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    """The posed database with four tokens: editor, reader, admin and a revoked editor (their secrets)."""
    posed = build_posed_db(tmp_path_factory.mktemp("posed"))
    with open_store(posed.path) as store:
        secrets = {name: create_token(store, name, role)["secret"]
                   for name, role in [("ed", "editor"), ("rd", "reader"), ("ad", "admin"), ("old", "editor")]}
        revoke_token(store, "old")
    return posed, secrets


@pytest.fixture
def db(posed, tmp_path):
    """A private copy of the posed database (tests here write to it)."""
    return copy_db(posed[0].path, tmp_path / "copy.sqlite")


def client_for(db, **config):
    return create_app({"DB_PATH": str(db), "TESTING": True, **config}).test_client()


def bearer(secret: str) -> dict:
    return {"Authorization": f"Bearer {secret}"}


def current_T(client, image_id=1) -> np.ndarray:
    return np.array(client.get(f"/api/v1/images/{image_id}").get_json()["T_enu_from_cam"])


def apply_body(posed, shift=(0.0, 0.0, 0.0), **extra) -> dict:
    return {"image_id": 1, "control_points": posed.control_points(shift), "apply": True, **extra}


def assert_refused(response, status: int, error: str | None = None):
    assert response.status_code == status, response.get_json()
    assert response.headers["Content-Type"] == PROBLEM
    challenge = response.headers.get("WWW-Authenticate", "")
    assert challenge.startswith("Bearer ")
    if error:
        assert f'error="{error}"' in challenge
    body = response.get_json()
    assert body["status"] == status and body["detail"]


def test_apply_needs_a_live_editor_token(posed, db):
    posed_db, secrets = posed
    client = client_for(db)
    before = current_T(client)
    body = apply_body(posed_db)
    assert_refused(client.post("/api/v1/resection", json=body), 401)
    assert_refused(client.post("/api/v1/resection", json=body, headers={"Authorization": "Basic eDp5"}), 401,
                   "invalid_request")
    assert_refused(client.post("/api/v1/resection", json=body, headers=bearer(secrets["ed"] + "x")), 401,
                   "invalid_token")
    assert_refused(client.post("/api/v1/resection", json=body, headers=bearer(secrets["old"])), 401,
                   "invalid_token")  # revoked
    assert_refused(client.post("/api/v1/resection", json=body, headers=bearer(secrets["rd"])), 403,
                   "insufficient_scope")
    assert np.array_equal(current_T(client), before)  # nothing of the refused requests was stored
    assert len(client.get("/api/v1/images/1/poses").get_json()["poses"]) == 1

    r = client.post("/api/v1/resection", json=apply_body(posed_db, (0.01, 0.0, 0.0)), headers=bearer(secrets["ed"]))
    assert r.status_code == 200, r.get_json()
    answer = r.get_json()
    assert answer["applied"] is True and answer["move"]["beyond_sigma"] is False
    after = current_T(client)
    np.testing.assert_allclose(after[:3, 3] - posed_db.T_enu_from_cam[:3, 3], [0.01, 0.0, 0.0], atol=1e-6)
    history = client.get("/api/v1/images/1/poses").get_json()
    assert [p["source"] for p in history["poses"]] == ["direct", "resection"]
    assert history["current_pose_id"] == answer["pose_id"] and history["poses"][-1]["note"].endswith("by token ed")
    # revoking works at once, also for a server that has the database open
    with open_store(db) as store:
        secret = create_token(store, "temp", "editor")["secret"]
    assert client.post("/api/v1/images/1/pose/restore", json={"pose_id": 99}, headers=bearer(secret)).status_code == 404
    with open_store(db) as store:
        revoke_token(store, "temp")
    assert_refused(client.post("/api/v1/images/1/pose/restore", json={"pose_id": 99}, headers=bearer(secret)), 401)
    # an admin may do what an editor may
    r = client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}, headers=bearer(secrets["ad"]))
    assert r.status_code == 200 and r.get_json()["note"] == "restored from pose 1 by token ad"


def test_reads_are_open_and_a_resection_without_apply_is_a_read(posed, db):
    client = client_for(db)
    assert client.get("/api/v1/pairs").status_code == 200
    assert client.get("/api/v1/images/1/poses").status_code == 200
    r = client.post("/api/v1/resection", json=dict(apply_body(posed[0]), apply=False))
    assert r.status_code == 200 and r.get_json()["applied"] is False
    # POST /measure/point is a read too
    point = {"pair_id": 1, "left_px": [700.0, 250.0], "right_px": [650.0, 250.0]}
    assert client.post("/api/v1/measure/point", json=point).status_code == 200


def test_closed_reads_need_any_live_token(posed, db):
    _, secrets = posed
    client = client_for(db, REQUIRE_TOKEN_FOR_READS=True)
    assert_refused(client.get("/api/v1/pairs"), 401)
    assert_refused(client.get("/api/v1/images/1/poses", headers=bearer(secrets["old"])), 401, "invalid_token")
    assert client.get("/api/v1/pairs", headers=bearer(secrets["rd"])).status_code == 200
    assert client.get("/api/v1/pairs", headers=bearer(secrets["ed"])).status_code == 200
    # the description of the API and the measuring page stay readable
    assert client.get("/api/v1/openapi.json").status_code == 200
    assert client.get("/").status_code == 200
    # a reader still cannot write when reads are closed
    assert_refused(client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}, headers=bearer(secrets["rd"])),
                   403)


def test_openapi_declares_the_bearer_scheme_on_the_guarded_operations(db):
    spec = client_for(db).get("/api/v1/openapi.json").get_json()
    assert spec["components"]["securitySchemes"]["BearerAuth"] == {
        "type": "http", "scheme": "bearer", "description": spec["components"]["securitySchemes"]["BearerAuth"][
            "description"]}
    restore = spec["paths"]["/api/v1/images/{image_id}/pose/restore"]["post"]
    assert restore["security"] == [{"BearerAuth": []}]
    resection = spec["paths"]["/api/v1/resection"]["post"]
    assert {"BearerAuth": []} in resection["security"] and {} in resection["security"]  # only with apply
    for operation in (restore, resection):
        assert {"401", "403"} <= set(operation["responses"])
    assert "security" not in spec["paths"]["/api/v1/pairs"]["get"]
    assert "security" not in spec["paths"]["/api/v1/images/{image_id}/poses"]["get"]

    closed = client_for(db, REQUIRE_TOKEN_FOR_READS=True).get("/api/v1/openapi.json").get_json()
    assert closed["paths"]["/api/v1/pairs"]["get"]["security"] == [{"BearerAuth": []}]
    assert "401" in closed["paths"]["/api/v1/pairs"]["get"]["responses"]
    assert closed["paths"]["/api/v1/resection"]["post"]["security"] == [{"BearerAuth": []}]


def test_restore_over_http_brings_the_old_pose_back_and_measurement_uses_it(posed, db):
    posed_db, secrets = posed
    client = client_for(db)
    point = {"pair_id": 1, "left_px": [700.0, 250.0], "right_px": [650.0, 250.0]}
    measured_direct = client.post("/api/v1/measure/point", json=point).get_json()["position"]["enu_m"]
    direct = client.get("/api/v1/images/1").get_json()

    # a wrong resection (the world shifted 1 m east), forced past its move check
    r = client.post("/api/v1/resection", json=apply_body(posed_db, (1.0, 0.0, 0.0), force=True),
                    headers=bearer(secrets["ed"]))
    assert r.status_code == 200 and r.get_json()["move"]["beyond_sigma"] is True
    measured_wrong = client.post("/api/v1/measure/point", json=point).get_json()["position"]["enu_m"]
    assert np.linalg.norm(np.subtract(measured_wrong, measured_direct)) > 0.05  # the left camera moved 1 m

    assert_refused(client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}), 401)
    r = client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}, headers=bearer(secrets["ed"]))
    assert r.status_code == 200, r.get_json()
    restored = r.get_json()
    assert restored["restored_from"] == 1 and restored["source"] == "direct"
    np.testing.assert_allclose(restored["move"]["position_enu_m"], [-1.0, 0.0, 0.0], atol=1e-6)

    image = client.get("/api/v1/images/1").get_json()
    assert image["T_enu_from_cam"] == direct["T_enu_from_cam"]
    assert image["covariance"]["matrix"] == direct["covariance"]["matrix"]
    assert image["position"]["lat_deg"] == pytest.approx(direct["position"]["lat_deg"], abs=1e-9)
    assert image["position"]["h_m"] == pytest.approx(direct["position"]["h_m"], abs=1e-6)
    history = client.get("/api/v1/images/1/poses").get_json()
    assert [p["source"] for p in history["poses"]] == ["direct", "resection", "direct"]
    assert history["poses"][-1]["note"] == "restored from pose 1 by token ed" and history["poses"][-1]["current"]
    measured_again = client.post("/api/v1/measure/point", json=point).get_json()["position"]["enu_m"]
    np.testing.assert_allclose(measured_again, measured_direct, atol=1e-9)


def test_restore_refusals(posed, db):
    _, secrets = posed
    client, ed = client_for(db), bearer(secrets["ed"])
    other = client.get("/api/v1/images/2").get_json()["pose_history"][0]["id"]
    r = client.post("/api/v1/images/1/pose/restore", json={"pose_id": other}, headers=ed)
    assert r.status_code == 422 and "belongs to image 2" in r.get_json()["detail"]
    r = client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}, headers=ed)
    assert r.status_code == 422 and "current pose already" in r.get_json()["detail"]
    assert client.post("/api/v1/images/1/pose/restore", json={"pose_id": 9999}, headers=ed).status_code == 404
    assert client.post("/api/v1/images/999/pose/restore", json={"pose_id": 1}, headers=ed).status_code == 404
    assert client.get("/api/v1/images/999/poses").status_code == 404
    r = client.post("/api/v1/images/1/pose/restore", json={"pose_id": "1"}, headers=ed)
    assert r.status_code == 400 and r.headers["Content-Type"] == PROBLEM
    # without a token the body is not even read: 401 before 400
    assert_refused(client.post("/api/v1/images/1/pose/restore", json={"pose_id": "1"}), 401)
    assert len(client.get("/api/v1/images/1/poses").get_json()["poses"]) == 1  # nothing was written


def test_a_resection_the_sigmas_do_not_explain_is_refused_unless_forced(posed, db):
    posed_db, secrets = posed
    client, ed = client_for(db), bearer(secrets["ed"])
    image = client.get("/api/v1/images/1").get_json()
    C = np.array(image["covariance"]["matrix"])
    sigma_e = np.sqrt(C[0, 0])

    far = (10.0 * sigma_e, 0.0, 0.0)
    r = client.post("/api/v1/resection", json=apply_body(posed_db, far), headers=ed)
    assert r.status_code == 422 and r.headers["Content-Type"] == PROBLEM
    problem = r.get_json()
    assert problem["code"] == "move_beyond_sigma" and "force" in problem["detail"]
    assert np.array_equal(current_T(client), np.array(image["T_enu_from_cam"]))  # nothing applied

    # the same request as a read reports the move: 10 sigma east, checked against the planted shift, and the
    # chi-square with both poses' covariances, computed here with numpy's inverse (not the service's Cholesky)
    answer = client.post("/api/v1/resection", json=apply_body(posed_db, far, apply=False)).get_json()
    move, C_res = answer["move"], np.array(answer["covariance"]["matrix"])
    true_d = np.concatenate([np.array(far) + posed_db.T_enu_from_cam[:3, 3] - np.array(image["T_enu_from_cam"])[:3, 3],
                             np.zeros(3)])
    np.testing.assert_allclose(move["position_enu_m"], true_d[:3], atol=1e-6)
    assert move["rotation_deg"] < 1e-6
    assert move["sigma"]["per_axis"][0] == pytest.approx(10.0, rel=0.01)
    d = np.concatenate([move["position_enu_m"], np.radians(move["rotation_enu_deg"])])
    assert move["sigma"]["chi2"] == pytest.approx(float(d @ np.linalg.inv(C + C_res) @ d), rel=1e-6)
    assert move["sigma"]["chi2"] > move["sigma"]["chi2_bound"] and move["beyond_sigma"] is True

    r = client.post("/api/v1/resection", json=apply_body(posed_db, far, force=True), headers=ed)
    assert r.status_code == 200 and r.get_json()["applied"] is True
    assert "forced past" in client.get("/api/v1/images/1/poses").get_json()["poses"][-1]["note"]

    # 1.5 sigma of the direct pose (restored first) is well inside chi-square(6) at 99 %: applied without force
    assert client.post("/api/v1/images/1/pose/restore", json={"pose_id": 1}, headers=ed).status_code == 200
    r = client.post("/api/v1/resection", json=apply_body(posed_db, (1.5 * sigma_e, 0, 0)), headers=ed)
    assert r.status_code == 200 and r.get_json()["applied"] is True
    assert r.get_json()["move"]["sigma"]["per_axis"][0] == pytest.approx(1.5, rel=0.05)
    assert r.get_json()["move"]["beyond_sigma"] is False