"""The one error shape of the HTTP API: RFC 9457 problem+json, never HTML, never a traceback."""

from __future__ import annotations

import logging
from pathlib import Path
from urllib.parse import quote, urlencode

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mri3d.api.app import create_app
from mri3d.db.store import Store
from mri3d.errors import DatumError, GeometryError, PoseRejected, StorageError
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest

ROOT = Path(__file__).resolve().parents[2]
MANIFEST = ROOT / "fixtures" / "karlsruhe" / "manifest.json"
PROBLEM = "application/problem+json"
NEAR_1 = "49.0113716292,8.3642036401"  # pair 1's left camera


@pytest.fixture(scope="module")
def db_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("errors") / "mri3d.sqlite"
    with Store(path) as store:
        ingest(store, load_manifest(MANIFEST))
    return path


def raising_app(db_path, **config):
    """The app plus test-only routes that raise each kind of error mri3d can raise."""
    app = create_app({"DB_PATH": str(db_path), "TESTING": True, **config})
    errors = {
        "datum": DatumError("no geoid grid for EGM2008 heights", "height_datum"),
        "geometry": GeometryError("rays are parallel (0.001 deg apart)"),
        "pose": PoseRejected("trajectory_gap", "no trajectory sample within 1.0 s"),
        "storage": StorageError("disk I/O error at /secret/path/mri3d.sqlite"),
        "bug": RuntimeError("secret internal state"),
    }

    @app.get("/test/raise/<kind>")
    def raise_(kind):
        raise errors[kind]

    @app.post("/test/upload")
    def upload():
        from flask import request

        return {"size": len(request.get_data())}

    return app


@pytest.fixture(scope="module")
def client(db_path):
    return raising_app(db_path).test_client()


def assert_problem(response, status: int, field: str | None = None) -> dict:
    text = response.get_data(as_text=True)
    assert response.status_code == status, text
    assert response.headers["Content-Type"] == PROBLEM
    assert "Traceback" not in text and "<html" not in text.lower()
    body = response.get_json(force=True)
    assert {"type", "title", "status", "detail"} <= set(body)
    assert body["status"] == status and body["title"] and body["detail"]
    assert isinstance(body["type"], str) and ":" in body["type"]
    if field is not None:
        assert body["field"] == field
        assert {"name": field, "reason": body["invalid_params"][0]["reason"]} in body["invalid_params"]
        assert all(p["reason"] for p in body["invalid_params"])
    return body


# ---- 404 and 405 -----------------------------------------------------------------------


@pytest.mark.parametrize("url,field", [
    ("/api/v1/pairs/999", "pair_id"),
    ("/api/v1/pairs/0", "pair_id"),
    ("/api/v1/pairs/99999999999999999999999", "pair_id"),
    ("/api/v1/images/999", "image_id"),
    ("/api/v1/images/999/file", "image_id"),
    ("/api/v1/pairs?drive=no_such_drive", "drive"),
])
def test_unknown_ids_are_404_naming_the_field(client, url, field):
    body = assert_problem(client.get(url), 404, field)
    assert body["type"] == "urn:mri3d:problem:not-found"


@pytest.mark.parametrize("url", ["/nope", "/web/nope.js", "/web/../pyproject.toml", "/api/v1", "/api/v1/pair", "/api/v1/pairs/abc", "/api/v1/pairs/-1",
                                 "/api/v2/pairs", "/static/x.css"])
def test_unknown_routes_are_404(client, url):
    body = assert_problem(client.get(url), 404)
    assert body["type"] == "about:blank" and body["instance"] == url.split("?")[0]


@pytest.mark.parametrize("method,url", [("post", "/api/v1/pairs"), ("delete", "/api/v1/pairs/1"),
                                        ("put", "/api/v1/images/1/file"), ("patch", "/api/v1/health"),
                                        ("post", "/api/v1/openapi.json")])
def test_wrong_method_is_405_with_allow(client, method, url):
    response = getattr(client, method)(url)
    body = assert_problem(response, 405)
    assert "GET" in response.headers["Allow"] and method.upper() in body["detail"]


# ---- 400: bad query values -------------------------------------------------------------


@pytest.mark.parametrize("query,field", [
    ({"limit": "0"}, "limit"),
    ({"limit": "1001"}, "limit"),
    ({"limit": "abc"}, "limit"),
    ({"limit": "1.5"}, "limit"),
    ({"offset": "-1"}, "offset"),
    ({"offset": "x"}, "offset"),
    ({"near": NEAR_1, "radius_m": "-1"}, "radius_m"),
    ({"near": NEAR_1, "radius_m": "0"}, "radius_m"),
    ({"near": NEAR_1, "radius_m": "1e9"}, "radius_m"),
    ({"near": NEAR_1, "radius_m": "abc"}, "radius_m"),
    ({"near": NEAR_1, "radius_m": "nan"}, "radius_m"),
    ({"near": "91,0", "radius_m": "10"}, "near"),
    ({"near": "0,181", "radius_m": "10"}, "near"),
    ({"near": "nan,0", "radius_m": "10"}, "near"),
    ({"near": "abc", "radius_m": "10"}, "near"),
    ({"near": "49.0", "radius_m": "10"}, "near"),
    ({"near": "1,2,3", "radius_m": "10"}, "near"),
    ({"near": "", "radius_m": "10"}, "near"),
    ({"bbox": "8,49,9"}, "bbox"),
    ({"bbox": "8,49,9,x"}, "bbox"),
    ({"bbox": "8,-91,9,49"}, "bbox"),
    ({"radius": "10"}, "radius"),  # a typo is refused, not ignored
])
def test_bad_query_values_are_400_naming_the_field(client, query, field):
    body = assert_problem(client.get("/api/v1/pairs?" + urlencode(query)), 400, field)
    assert body["type"] == "urn:mri3d:problem:invalid-input" and field in body["detail"]


@pytest.mark.parametrize("query,field", [
    ({"near": NEAR_1}, "radius_m"),
    ({"radius_m": "10"}, "near"),
    ({"bbox": "9,49,8,50"}, "bbox"),
    ({"bbox": "8,50,9,49"}, "bbox"),
])
def test_rules_across_fields_are_422_naming_the_field(client, query, field):
    """Each value is valid by the OpenAPI document, their combination is not: refused (422), not malformed."""
    body = assert_problem(client.get("/api/v1/pairs?" + urlencode(query)), 422, field)
    assert body["type"] == "urn:mri3d:problem:input-refused" and field in body["detail"]


def test_every_bad_field_is_listed(client):
    body = assert_problem(client.get("/api/v1/pairs?limit=abc&offset=x"), 400)
    assert {p["name"] for p in body["invalid_params"]} == {"limit", "offset"}


# ---- the other statuses ----------------------------------------------------------------


@pytest.mark.parametrize("kind,status,type_", [
    ("datum", 422, "urn:mri3d:problem:datum-refused"),
    ("geometry", 422, "urn:mri3d:problem:geometry-refused"),
    ("pose", 422, "urn:mri3d:problem:geometry-refused"),
    ("storage", 503, "urn:mri3d:problem:storage-unavailable"),
    ("bug", 500, "about:blank"),
])
def test_domain_errors_map_to_their_status(client, kind, status, type_):
    body = assert_problem(client.get(f"/test/raise/{kind}"), status)
    assert body["type"] == type_


def test_refusals_carry_the_reason_and_code(client):
    assert assert_problem(client.get("/test/raise/datum"), 422)["field"] == "height_datum"
    assert "parallel" in assert_problem(client.get("/test/raise/geometry"), 422)["detail"]
    assert assert_problem(client.get("/test/raise/pose"), 422)["code"] == "trajectory_gap"


def test_internal_errors_are_logged_but_not_shown(client, caplog):
    with caplog.at_level(logging.ERROR):
        for kind, status in (("bug", 500), ("storage", 503)):
            text = client.get(f"/test/raise/{kind}").get_data(as_text=True)
            assert "secret" not in text
    assert "secret internal state" in caplog.text and "Traceback" in caplog.text
    assert "/secret/path" in caplog.text


def test_unopenable_database_is_503(tmp_path):
    client = create_app({"DB_PATH": str(tmp_path), "TESTING": True}).test_client()  # a folder, not a file
    body = assert_problem(client.get("/api/v1/health"), 503)
    assert str(tmp_path) not in body["detail"]


def test_a_driver_error_during_a_read_is_503_not_500(db_path, monkeypatch):
    """A raw SQLite failure in the middle of a request (disk I/O, a lock held past the busy timeout) leaves the
    Store as DatabaseError and is answered as storage unavailable, without the driver's message."""
    import sqlite3

    from mri3d.db import records

    def failing_counts(db):
        raise sqlite3.OperationalError("disk I/O error at /secret/path")

    monkeypatch.setattr(records, "counts", failing_counts)
    client = create_app({"DB_PATH": str(db_path), "TESTING": True}).test_client()
    body = assert_problem(client.get("/api/v1/health"), 503)
    assert body["type"] == "urn:mri3d:problem:storage-unavailable" and "secret" not in body["detail"]


def test_too_large_body_is_413(db_path):
    client = raising_app(db_path, MAX_CONTENT_LENGTH=1024).test_client()
    assert client.post("/test/upload", data=b"x" * 100).get_json() == {"size": 100}
    assert_problem(client.post("/test/upload", data=b"x" * 4096), 413)


def test_missing_image_file_is_503(tmp_path):
    path = tmp_path / "mri3d.sqlite"
    with Store(path) as store:
        ingest(store, load_manifest(MANIFEST))
        for blob in store.images_dir.rglob("*.png"):
            blob.unlink()
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    assert_problem(client.get("/api/v1/images/1/file"), 503)


# ---- no query string makes a 5xx ----------------------------------------------------------

PARAMS = ["near", "radius_m", "bbox", "drive", "limit", "offset"]
VALUES = st.one_of(
    st.text(max_size=30),
    st.integers(-10**25, 10**25).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.lists(st.floats(-200, 200).map(repr), min_size=1, max_size=5).map(",".join),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(query=st.dictionaries(st.one_of(st.sampled_from(PARAMS), st.text(max_size=8)), VALUES, max_size=5))
def test_random_queries_never_give_a_server_error(client, query):
    response = client.get("/api/v1/pairs?" + urlencode(query))
    assert response.status_code in (200, 400, 404, 422), response.get_data(as_text=True)
    if response.status_code != 200:
        assert_problem(response, response.status_code)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=st.text(max_size=60))
def test_random_raw_query_strings_never_give_a_server_error(client, raw):
    response = client.get("/api/v1/pairs?" + quote(raw, safe="=&,;%+"))
    assert response.status_code in (200, 400, 404, 422), response.get_data(as_text=True)
    if response.status_code != 200:
        assert_problem(response, response.status_code)


def test_a_drive_number_beyond_sqlite_integers_is_not_found(client):
    """Found by the fuzz test above: drive=2**63 raised OverflowError binding it to SQLite (a 500)."""
    r = client.get("/api/v1/pairs?drive=9223372036854775808")
    assert r.status_code == 404 and r.headers["Content-Type"] == "application/problem+json"
    superscript = client.get("/api/v1/pairs", query_string={"drive": "\u00b2"})   # '²'.isdigit() is True, int() fails
    assert superscript.status_code == 404
