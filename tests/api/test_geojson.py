"""GeoJSON answers (``?format=geojson``, ``GET /drives/{drive}/track``, ``mri3d pairs --geojson``) on the real
Karlsruhe sample.

Oracles: the python-geojson package validates every answer (RFC 7946 structure), shapely reads the geometries
(ring orientation, area), the JSON answers of the same requests give the values, and the camera positions come
independently from ``GET /pairs/{id}`` (computed from the stored pose, not the listing's columns). The polygon's
area is checked against pyproj's geodesic area of the same vertices.
"""

from __future__ import annotations

import json

import geojson
import numpy as np
import pytest
import shapely.geometry
from click.testing import CliRunner
from pyproj import Geod

from mri3d.api.app import create_app
from mri3d.cli import main

GEO = "application/geo+json"
# left pixels of pair 3 that the matcher answers (a user's clicks on the snow bank and the kerb)
PAIR3 = [[227.44265541294737, 322.06235600865693], [1161.318800207856, 278.4884099874904],
         [1050.369529185068, 307.82374633720616]]


@pytest.fixture(scope="module")
def client(karlsruhe_db):
    return create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()


def valid(response) -> dict:
    """The GeoJSON body of a 200 ``application/geo+json`` answer, checked by python-geojson; no ``crs`` anywhere."""
    assert response.status_code == 200, response.data[:400]
    assert response.headers["Content-Type"] == GEO
    obj = geojson.loads(response.data.decode())
    assert obj.is_valid, obj.errors()
    assert "crs" not in response.data.decode()
    return json.loads(response.data)


def lon_lat_h(position: dict) -> list[float]:
    return [position["lon_deg"], position["lat_deg"], position["h_m"]]


def test_pairs_as_a_feature_collection_with_positions_lon_lat_h(client):
    fc = valid(client.get("/api/v1/pairs?format=geojson&limit=4"))
    page = client.get("/api/v1/pairs?limit=4").get_json()
    assert fc["type"] == "FeatureCollection" and fc["numberMatched"] == page["total"] == 10
    assert fc["numberReturned"] == 4 and [f["id"] for f in fc["features"]] == [i["id"] for i in page["items"]]
    for feature in fc["features"]:
        left = client.get(f"/api/v1/pairs/{feature['id']}").get_json()["left"]["position"]
        np.testing.assert_allclose(feature["geometry"]["coordinates"], lon_lat_h(left), rtol=0, atol=1e-7)
        assert feature["properties"]["kind"] == "pair" and "lat_deg" not in feature["properties"]
    following = fc["links"][0]
    assert following["rel"] == "next" and following["type"] == GEO and "format=geojson" in following["href"]
    rest = valid(client.get(following["href"].replace("http://localhost", "")))
    assert [f["id"] for f in rest["features"]] == [5, 6, 7, 8]


def test_images_near_a_point_as_geojson_keep_their_distances(client):
    query = "near=49.0113716,8.3642036&radius_m=5"
    fc = valid(client.get(f"/api/v1/images?{query}&format=geojson"))
    page = client.get(f"/api/v1/images?{query}").get_json()
    assert [f["properties"]["distance_m"] for f in fc["features"]] == [i["distance_m"] for i in page["items"]]
    assert all(shapely.geometry.shape(f["geometry"]).has_z for f in fc["features"])


def test_the_drive_track_is_a_line_through_the_left_cameras_in_time_order(client):
    pairs = client.get("/api/v1/pairs?limit=100").get_json()["items"]
    for drive in ("2010_03_09_drive_0023", "1"):
        track = valid(client.get(f"/api/v1/drives/{drive}/track"))
        assert track["type"] == "Feature" and track["geometry"]["type"] == "LineString"
        coords = np.array(track["geometry"]["coordinates"])
        assert coords.shape == (10, 3) and track["properties"]["pair_ids"] == [p["id"] for p in pairs]
        times = track["properties"]["time_since_origin_s"]
        assert times == sorted(times)
        lefts = [client.get(f"/api/v1/pairs/{p['id']}").get_json()["left"]["position"] for p in pairs]
        np.testing.assert_allclose(coords, [lon_lat_h(p) for p in lefts], rtol=0, atol=1e-7)
        steps = Geod(ellps="WGS84").inv(coords[:-1, 0], coords[:-1, 1], coords[1:, 0], coords[1:, 1])[2]
        assert track["properties"]["length_horizontal_m"] == pytest.approx(float(np.sum(steps)), rel=1e-9)
        assert 5 < track["properties"]["length_horizontal_m"] < 50      # 10 frames of a slow drive
    missing = client.get("/api/v1/drives/nope/track")
    assert missing.status_code == 404 and missing.headers["Content-Type"] == "application/problem+json"


def test_a_measured_point_is_a_point_feature_with_its_sigmas(client):
    body = {"pair_id": 3, "left_px": PAIR3[0]}
    answer = client.post("/api/v1/measure/point", json=body).get_json()
    feature = valid(client.post("/api/v1/measure/point?format=geojson", json=body))
    assert feature["geometry"] == {"type": "Point", "coordinates": lon_lat_h(answer["position"])}
    props = feature["properties"]
    assert props["sigma_enu_m"] == answer["sigma_enu_m"] and props["covariance_enu_m2"] == answer["covariance_enu_m2"]
    assert props["position_enu_m"] == answer["position"]["enu_m"] and props["dop"] == answer["dop"]


def test_a_distance_is_a_line_string_with_its_sigma(client):
    body = {"a": {"pair_id": 3, "left_px": PAIR3[0]}, "b": {"pair_id": 3, "left_px": PAIR3[1]}}
    answer = client.post("/api/v1/measure/distance", json=body).get_json()
    feature = valid(client.post("/api/v1/measure/distance?format=geojson", json=body))
    ends = [lon_lat_h(answer["a"]["position"]), lon_lat_h(answer["b"]["position"])]
    assert feature["geometry"]["coordinates"] == ends
    assert feature["properties"]["distance_m"] == answer["distance_m"]
    assert feature["properties"]["sigma_distance_m"] == answer["sigma_distance_m"]
    (lon0, lat0, _), (lon1, lat1, _) = feature["geometry"]["coordinates"]
    horizontal = Geod(ellps="WGS84").inv(lon0, lat0, lon1, lat1)[2]
    assert horizontal == pytest.approx(answer["horizontal_distance_m"], abs=2e-3)   # ENU plane vs the ellipsoid


@pytest.mark.parametrize("order", [[0, 1, 2], [0, 2, 1]])
def test_a_polygon_ring_is_closed_and_counter_clockwise_whatever_the_order(client, order):
    body = {"closed": True, "points": [{"pair_id": 3, "left_px": PAIR3[k]} for k in order]}
    answer = client.post("/api/v1/measure/polygon", json=body).get_json()
    feature = valid(client.post("/api/v1/measure/polygon?format=geojson", json=body))
    ring = feature["geometry"]["coordinates"][0]
    assert len(ring) == 4 and ring[0] == ring[-1]
    assert shapely.geometry.Polygon([c[:2] for c in ring]).exterior.is_ccw
    area, _ = Geod(ellps="WGS84").polygon_area_perimeter([c[0] for c in ring], [c[1] for c in ring])
    assert area > 0                                                   # pyproj: positive for counter-clockwise
    assert area == pytest.approx(answer["area_horizontal_m2"], rel=1e-3)
    assert feature["properties"]["sigma_area_horizontal_m2"] == answer["sigma_area_horizontal_m2"]
    assert [p["pair_id"] for p in feature["properties"]["points"]] == [3, 3, 3]


def test_an_open_polyline_is_a_line_string(client):
    body = {"closed": False, "points": [{"pair_id": 3, "left_px": px} for px in PAIR3]}
    answer = client.post("/api/v1/measure/polygon", json=body).get_json()
    feature = valid(client.post("/api/v1/measure/polygon?format=geojson", json=body))
    assert feature["geometry"]["type"] == "LineString"
    assert feature["geometry"]["coordinates"] == [lon_lat_h(p["position"]) for p in answer["points"]]


def test_an_unknown_format_is_400(client):
    for path in ("/api/v1/pairs?format=kml", "/api/v1/images?format=GeoJSON"):
        r = client.get(path)
        assert r.status_code == 400 and r.get_json()["field"] == "format"
    r = client.post("/api/v1/measure/point?format=kml", json={"pair_id": 3, "left_px": PAIR3[0]})
    assert r.status_code == 400 and r.get_json()["field"] == "format"


def test_the_cli_prints_the_same_feature_collection(client, karlsruhe_db):
    result = CliRunner().invoke(main, ["pairs", "--db", str(karlsruhe_db), "--limit", "3", "--geojson"])
    assert result.exit_code == 0, result.output
    obj = geojson.loads(result.output)
    assert obj.is_valid, obj.errors()
    api = valid(client.get("/api/v1/pairs?format=geojson&limit=3"))
    assert json.loads(result.output)["features"] == api["features"]


def test_the_openapi_document_declares_geojson_answers(client):
    spec = client.get("/api/v1/openapi.json").get_json()
    for path, method in [("/api/v1/pairs", "get"), ("/api/v1/images", "get"), ("/api/v1/drives/{drive}/track", "get"),
                         ("/api/v1/measure/point", "post"), ("/api/v1/measure/distance", "post"),
                         ("/api/v1/measure/polygon", "post"), ("/api/v1/relocalize", "post")]:
        assert GEO in spec["paths"][path][method]["responses"]["200"]["content"], (path, method)
