"""The bad-input corpus of issue 14: every request a client can get wrong is a named 4xx in problem+json.

400: the request breaks the OpenAPI document (type, range, length, pattern, JSON nested too deep);
413: too large (a JSON body, an upload, an image's declared pixels); 415: not an image; 422: valid by the
document but refused (exclude of every control point, an unknown CRS). The oracles are the statuses the
document itself states and strict JSON parsing of every answer (Python's ``json`` with NaN/Infinity refused).
"""

from __future__ import annotations

import io
import json
import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from mri3d.api.app import create_app
from mri3d.api.measure_schemas import MAX_CHECKPOINTS, MAX_CONTROL_POINTS, MAX_OBSERVATIONS, MAX_VERTICES
from mri3d.errors import InputError, PayloadTooLargeError
from tests.conftest import copy_db

PROBLEM = "application/problem+json"
SNOW = [420.0, 270.0]  # a point pair 1 answers (the snow bank left of the lane)
K = [[645.2401, 0.0, 635.9587], [0.0, 645.2401, 194.1291], [0.0, 0.0, 1.0]]
CAMERA = {"K": K, "size": [1344, 372]}
# pixels of pair 1's left image and the points /measure/point gives for them (EPSG:4979: lon, lat, h)
CONTROL_POINTS = [
    {"id": "G0", "px": [420.0, 270.0], "xyz": [8.36430549, 49.01138872, 162.619]},
    {"id": "G1", "px": [790.0, 150.0], "xyz": [8.36457142, 49.01129398, 163.855]},
    {"id": "G2", "px": [300.0, 200.0], "xyz": [8.36428866, 49.01139559, 163.53]},
    {"id": "G3", "px": [900.0, 200.0], "xyz": [8.36439521, 49.01130819, 162.815]}]


def strict_json(text: str):
    """Parse as RFC 8259 JSON: NaN, Infinity and -Infinity are not JSON."""
    def refuse(name):
        raise AssertionError(f"{name} in the response: not JSON")
    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def one_pair_db(karlsruhe_one_pair_db, tmp_path_factory) -> Path:
    """This module's own copy of the one-pair database (its tests may write to it)."""
    return copy_db(karlsruhe_one_pair_db, tmp_path_factory.mktemp("bad_inputs") / "one.sqlite")


@pytest.fixture(scope="module")
def client(one_pair_db):
    return create_app({"DB_PATH": str(one_pair_db), "TESTING": True}).test_client()


def assert_problem(response, status: int, field: str | None = None) -> dict:
    text = response.get_data(as_text=True)
    assert response.status_code == status, text
    assert response.headers["Content-Type"] == PROBLEM, text
    body = strict_json(text)
    assert body["status"] == status and body["detail"] and "Traceback" not in text
    if field is not None:
        assert body["field"] == field, body
    return body


# ---- the corpus of the issue -------------------------------------------------------------------------------


@pytest.mark.parametrize("route", ["/api/v1/measure/point", "/api/v1/accuracy", "/api/v1/resection",
                                   "/api/v1/measure/polygon"])
def test_json_nested_1000_deep_is_400(client, route):
    body = assert_problem(client.post(route, data="[" * 1000 + "]" * 1000, content_type="application/json"),
                          400, "body")
    assert "nested" in body["detail"]
    deep_object = '{"a":' * 1000 + "1" + "}" * 1000
    assert_problem(client.post(route, data=deep_object, content_type="application/json"), 400, "body")


@pytest.mark.parametrize("dist", [[0.1], [0.1, 0.2, 0.3], [0.0] * 6, [0.0] * 7, [0.0] * 9, [0.0] * 13, [0.0] * 15])
def test_resection_dist_of_a_count_opencv_rejects_is_400(client, dist):
    body = {"camera": {**CAMERA, "dist": dist}, "crs": "EPSG:4979", "control_points": CONTROL_POINTS}
    assert_problem(client.post("/api/v1/resection", json=body), 400, "camera.dist")


@pytest.mark.parametrize("dist", [[0.0] * 4, [0.0] * 5, [0.0] * 8, [0.0] * 12, [0.0] * 14])
def test_resection_takes_every_count_opencv_takes(client, dist):
    body = {"camera": {**CAMERA, "dist": dist}, "crs": "EPSG:4979", "control_points": CONTROL_POINTS}
    r = client.post("/api/v1/resection", json=body)
    assert r.status_code == 200, r.get_json()
    assert strict_json(r.get_data(as_text=True))["control_points"] == 4


def test_relocalise_dist_of_a_count_opencv_rejects_is_400(client):
    photo = png_bytes(64, 48)
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(photo), "p.png"),
                                                "camera": json.dumps({"K": K, "dist": [0.1, 0.2, 0.3]})},
                    content_type="multipart/form-data")
    assert_problem(r, 400, "camera.dist")


def test_the_services_refuse_a_bad_dist_themselves():
    """The CLI and other callers reach the same check as the HTTP schema (mri3d.quality.resection.check_dist)."""
    from mri3d.quality.resection import check_dist
    from mri3d.relocalize.query import _query_camera

    for bad in ([0.1, 0.2, 0.3], [0.0] * 6, [np.nan] * 5):
        with pytest.raises(InputError) as err:
            check_dist(bad)
        assert err.value.field == "camera.dist"
        with pytest.raises(InputError):
            _query_camera({"K": K, "dist": bad}, None, (1344, 372))
    assert check_dist([0.0] * 14).shape == (14,)


def test_exclude_of_every_control_point_is_422(client):
    body = {"camera": CAMERA, "crs": "EPSG:4979", "control_points": CONTROL_POINTS,
            "exclude": [p["id"] for p in CONTROL_POINTS]}
    problem = assert_problem(client.post("/api/v1/resection", json=body), 422, "exclude")
    assert problem["type"] == "urn:mri3d:problem:geometry-refused" and "leaves 0 of the 4" in problem["detail"]
    one_left_too_few = {**body, "exclude": ["G0"]}
    assert_problem(client.post("/api/v1/resection", json=one_left_too_few), 422, "exclude")
    unknown = {**body, "exclude": ["nope"]}
    assert_problem(client.post("/api/v1/resection", json=unknown), 422, "exclude")


@pytest.mark.parametrize("url", ["/api/v1/terrain/maps/99999999999999999999",
                                 "/api/v1/terrain/maps/9223372036854775808",
                                 "/api/v1/terrain/maps/99999999999999999999/files/cloud",
                                 "/api/v1/audit/pairs/99999999999999999999",
                                 "/api/v1/audit/relative-orientation/99999999999999999999"])
def test_ids_beyond_sqlite_integers_are_404(client, url):
    assert_problem(client.get(url), 404)


def test_a_terrain_map_written_with_a_relative_out_downloads_and_lists_no_server_path(one_pair_db, tmp_path,
                                                                                     monkeypatch):
    from mri3d.cli import main

    build_dir = tmp_path / "where-the-cli-ran"
    build_dir.mkdir()
    monkeypatch.chdir(build_dir)
    result = CliRunner().invoke(main, ["terrain", "build", "--db", str(one_pair_db), "--out", "map.ply",
                                       "--stride", "8", "--json"])
    assert result.exit_code == 0, result.output
    map_id = json.loads(result.output)["map_id"]
    monkeypatch.chdir(tmp_path)  # the server runs elsewhere
    client = create_app({"DB_PATH": str(one_pair_db), "TESTING": True}).test_client()
    r = client.get(f"/api/v1/terrain/maps/{map_id}/files/cloud")
    assert r.status_code == 200, r.get_data(as_text=True)
    assert r.data == (build_dir / "map.ply").read_bytes() and r.data[:3] == b"ply"
    for url in ("/api/v1/terrain/maps", f"/api/v1/terrain/maps/{map_id}"):
        text = client.get(url).get_data(as_text=True)
        assert str(tmp_path) not in text and "/" not in json.dumps(strict_json(text).get("files", {}))
    item = client.get(f"/api/v1/terrain/maps/{map_id}").get_json()
    assert item["files"]["cloud"] == {"name": "map.ply", "exists": True,
                                      "size_bytes": (build_dir / "map.ply").stat().st_size}
    from mri3d.db.store import Store
    from mri3d.terrain.maps import maps_json

    with Store(one_pair_db) as store:  # the record itself holds the absolute path
        assert maps_json(store, map_id)[0]["files"]["cloud"]["path"] == str(build_dir / "map.ply")
    (build_dir / "map.ply").unlink()
    assert_problem(client.get(f"/api/v1/terrain/maps/{map_id}/files/cloud"), 503)
    assert_problem(client.get(f"/api/v1/terrain/maps/{map_id}/files/nope"), 404, "kind")


@pytest.mark.parametrize("xyz", [[1e308, 0.0, 0.0], [-1e300, 1.0, 1.0]])
def test_accuracy_refuses_coordinates_beyond_its_range(client, xyz):
    body = {"crs": "enu", "points": [{"id": "a", "xyz": xyz, "pair_id": 1, "left_px": SNOW}]}
    assert_problem(client.post("/api/v1/accuracy", json=body), 400, "points.0.xyz.0")


@pytest.mark.parametrize("body", [
    {"crs": "enu", "points": [{"id": "a", "xyz": [9e7, -9e7, 9e7], "pair_id": 1, "left_px": SNOW}]},
    {"crs": "EPSG:4979", "points": [{"id": "a", "xyz": [9e7, 9e7, 0.0], "pair_id": 1, "left_px": SNOW}]},
    {"crs": "EPSG:32632", "points": [{"id": "a", "xyz": [9e7, 9e7, 0.0], "pair_id": 1, "left_px": SNOW}]},
])
def test_accuracy_never_answers_nan_or_infinity(client, body):
    r = client.post("/api/v1/accuracy", json=body)
    assert r.status_code in (200, 422), r.get_data(as_text=True)
    strict_json(r.get_data(as_text=True))  # valid JSON whatever the answer


def test_the_json_encoder_refuses_non_finite_floats(client):
    """allow_nan=False in the app's JSON provider; a non-finite float that reaches it is written as null."""
    app = client.application
    with app.test_request_context("/x"):
        text = app.json.dumps({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}, "e": 2})
        assert strict_json(text) == {"a": None, "b": [1.0, None], "c": {"d": None}, "e": 2}
        with pytest.raises(ValueError):
            json.dumps(float("nan"), allow_nan=False)
        response = app.json.response({"x": float("nan")})
        assert strict_json(response.get_data(as_text=True)) == {"x": None}


def test_accuracy_table_maps_non_finite_figures_to_null():
    from mri3d.measure.accuracy import finite

    assert finite({"a": [1.0, float("nan")], "b": float("inf"), "c": "x", "d": 3}) == \
        {"a": [1.0, None], "b": None, "c": "x", "d": 3}


# ---- more finds: NaN, huge numbers, wrong types, empty and huge lists --------------------------------------


@pytest.mark.parametrize("route,raw,field", [
    ("point", '{"pair_id": 1, "left_px": [NaN, 270]}', "left_px.0"),
    ("point", '{"pair_id": 1, "left_px": [Infinity, 270]}', "left_px.0"),
    ("point", '{"pair_id": 1, "left_px": [420, 270], "sigma_px": NaN}', "sigma_px"),
    ("point", '{"pair_id": 1, "left_px": [1e400, 270]}', "left_px.0"),
    ("point", '{"pair_id": 100000000000000000000000000000, "left_px": [420, 270]}', "pair_id"),
    ("point", '{"pair_id": "1", "left_px": [420, 270]}', "pair_id"),
    ("point", '{"pair_id": 1.5, "left_px": [420, 270]}', "pair_id"),
    ("point", '{"pair_id": true, "left_px": [420, 270]}', "pair_id"),
    ("point", '{"pair_id": 1, "left_px": ["420", 270]}', "left_px.0"),
    ("point", '{"pair_id": 1, "left_px": [420, 270], "sigma_px": 0}', "sigma_px"),
    ("point", '{"pair_id": 1, "left_px": [420, 270], "sigma_px": 1e-300}', "sigma_px"),
    ("point", '{"pair_id": 1, "left_px": []}', "left_px"),
    ("point", '{"pair_id": 1, "left_px": {"u": 1, "v": 2}}', "left_px"),
    ("point", '{"pair_id": 1, "left_px": [420, 270], "observations": [{"image_id": 1, "px": [1, 2]}, '
              '{"image_id": 2, "px": [1, 2]}]}', "pair_id"),
    ("point", '[]', None),
    ("point", '"a string"', None),
    ("point", '{"observations": []}', "observations"),
    ("points", '{"observations": [{"image_id": 1, "px": [1, 2]}]}', "observations"),
    ("polygon", '{"points": []}', "points"),
    ("polygon", '{"points": [{"pair_id": 1, "left_px": [1, 2]}, {"pair_id": 1, "left_px": [3, 4]}], '
                '"closed": 0}', "closed"),
    ("distance", '{"a": {"pair_id": 1, "left_px": [1, 2]}}', "b"),
])
def test_malformed_bodies_are_400_naming_the_field(client, route, raw, field):
    r = client.post(f"/api/v1/measure/{route}", data=raw, content_type="application/json")
    problem = assert_problem(r, 400)
    if field is not None:
        assert problem["field"] == field, problem


def test_a_body_that_is_not_json_is_400(client):
    assert_problem(client.post("/api/v1/measure/point", data="{not json", content_type="application/json"), 400)


@pytest.mark.parametrize("route,make,cap,field", [
    ("/api/v1/measure/points", lambda n: {"observations": [{"image_id": 1, "px": SNOW}] * n}, MAX_OBSERVATIONS,
     "observations"),
    ("/api/v1/measure/point", lambda n: {"observations": [{"image_id": 1, "px": SNOW}] * n}, MAX_OBSERVATIONS,
     "observations"),
    ("/api/v1/measure/polygon", lambda n: {"points": [{"pair_id": 1, "left_px": SNOW}] * n}, MAX_VERTICES,
     "points"),
    ("/api/v1/accuracy", lambda n: {"points": [{"pair_id": 1, "left_px": SNOW, "xyz": [0, 0, 0]}] * n},
     MAX_CHECKPOINTS, "points"),
    ("/api/v1/resection", lambda n: {"camera": CAMERA, "control_points": CONTROL_POINTS * (n // 4 + 1)},
     MAX_CONTROL_POINTS, "control_points"),
])
def test_lists_over_their_cap_are_400_before_any_work(client, route, make, cap, field):
    started = time.perf_counter()
    body = make(cap + 1)
    assert_problem(client.post(route, json=body), 400, field)
    assert time.perf_counter() - started < 5.0


def test_caps_are_in_the_openapi_document(client):
    components = client.get("/api/v1/openapi.json").get_json()["components"]["schemas"]
    assert components["PointsRequest"]["properties"]["observations"]["maxItems"] == MAX_OBSERVATIONS
    assert components["PolygonRequest"]["properties"]["points"]["maxItems"] == MAX_VERTICES
    assert components["AccuracyRequest"]["properties"]["points"]["maxItems"] == MAX_CHECKPOINTS
    assert components["ResectionRequest"]["properties"]["control_points"]["maxItems"] == MAX_CONTROL_POINTS
    dist = components["ResectionCamera"]["properties"]["dist"]
    assert sorted((b["minItems"], b["maxItems"]) for b in dist["anyOf"]) == [(4, 5), (8, 8), (12, 12), (14, 14)]
    assert len(components["PointSpec"]["anyOf"]) == 2 and len(components["ResectionRequest"]["anyOf"]) == 2


def test_a_json_body_over_its_limit_is_413_before_it_is_parsed(one_pair_db):
    client = create_app({"DB_PATH": str(one_pair_db), "TESTING": True, "MAX_JSON_LENGTH": 1000}).test_client()
    body = {"pair_id": 1, "left_px": SNOW, "crs": "x" * 2000}
    problem = assert_problem(client.post("/api/v1/measure/point", json=body), 413, "body")
    assert "1000 bytes" in problem["detail"]
    assert client.post("/api/v1/measure/point", json={"pair_id": 1, "left_px": SNOW}).status_code == 200


def test_a_body_over_max_content_length_is_413_problem_json(one_pair_db):
    client = create_app({"DB_PATH": str(one_pair_db), "TESTING": True, "MAX_CONTENT_LENGTH": 4096}).test_client()
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(b"\x00" * 10_000), "p.png")},
                    content_type="multipart/form-data")
    assert_problem(r, 413)


# ---- image size before decoding ----------------------------------------------------------------------------


def png_bytes(width: int, height: int) -> bytes:
    buffer = io.BytesIO()
    Image.new("L", (width, height), 128).save(buffer, format="PNG")
    return buffer.getvalue()


def png_declaring(width: int, height: int) -> bytes:
    """A tiny PNG whose header declares width x height (its IDAT holds one row: decoding it would try the rest)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)  # 8-bit greyscale
    idat = zlib.compress(b"\x00" + b"\x80" * min(width, 4096))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


@pytest.mark.parametrize("width,height", [(50_000, 50_000), (10_000, 7_000)])
def test_a_decompression_bomb_is_413_without_decoding(client, monkeypatch, width, height):
    import cv2

    decoded = []
    real_imdecode = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a, **k: decoded.append(1) or real_imdecode(*a, **k))
    bomb = png_declaring(width, height)
    assert len(bomb) < 10_000
    started = time.perf_counter()
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(bomb), "bomb.png")},
                    content_type="multipart/form-data")
    assert_problem(r, 413, "photo")
    assert time.perf_counter() - started < 2.0 and decoded == []


def test_image_size_reads_the_header_only():
    from mri3d.relocalize.query import MAX_PIXELS, image_size

    assert image_size(png_bytes(64, 48)) == (64, 48)
    assert image_size(png_declaring(7000, 8000), max_pixels=MAX_PIXELS) == (7000, 8000)  # 56 MP: allowed
    with pytest.raises(PayloadTooLargeError):
        image_size(png_declaring(7000, 9000))
    with pytest.raises(InputError):
        image_size(b"not an image at all")


def test_an_upload_that_is_not_an_image_is_415(client):
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(b"%PDF-1.4 nope"), "x.pdf")},
                    content_type="multipart/form-data")
    assert_problem(r, 415, "photo")


@pytest.mark.parametrize("part,value,field", [
    ("prior", "{not json", "prior"),
    ("prior", "[]", "prior"),
    ("prior", json.dumps({"lat_deg": 91, "lon_deg": 0}), "prior.lat_deg"),
    ("prior", json.dumps({"lat_deg": 49, "lon_deg": 8, "radius_m": 0}), "prior.radius_m"),
    ("camera", json.dumps({"K": [[1, 0], [0, 1]]}), "camera.K.0"),
    ("camera", "[" * 1000 + "]" * 1000, "camera"),
])
def test_bad_relocalise_parts_are_400_naming_the_part(client, part, value, field):
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(png_bytes(64, 48)), "p.png"), part: value},
                    content_type="multipart/form-data")
    assert_problem(r, 400, field)


def test_relocalise_without_a_photo_is_400(client):
    assert_problem(client.post("/api/v1/relocalize", data={}, content_type="multipart/form-data"), 400, "photo")
