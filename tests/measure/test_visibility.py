"""Which stored images see a point (``GET /images?sees=LAT,LON,H``, ``mri3d.measure.visibility``).

Oracles: a point measured in the real Karlsruhe drive (pair 3) must be seen by the pairs that face it, at the
pixels an independent pinhole projection of each camera's pose from ``GET /pairs/{id}`` gives (the sample is
rectified: no distortion), and not by the cameras that have driven past it (it is behind them there). The
predicted precision must equal what ``POST /measure/point`` reports when given the two predicted pixels (the
same intersection at the same geometry). A synthetic camera with strong barrel distortion checks that a point
beyond the distortion model's fold, whose projection lands inside the image, is not taken as seen.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mri3d.api.app import create_app
from mri3d.measure.rays import StoredCamera
from mri3d.measure.visibility import _view

CLICK = {"pair_id": 3, "left_px": [227.44265541294737, 322.06235600865693]}   # a kerb 6 m ahead, matched


@pytest.fixture(scope="module")
def client(karlsruhe_db):
    return create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()


@pytest.fixture(scope="module")
def point(client):
    return client.post("/api/v1/measure/point", json=CLICK).get_json()["position"]


def sees(client, p, extra=""):
    return client.get(f"/api/v1/images?sees={p['lat_deg']},{p['lon_deg']},{p['h_m']}{extra}")


def pinhole(camera: dict, X_enu) -> tuple[np.ndarray, float]:
    """(pixel, depth) of an ENU point in a camera of GET /pairs/{id}: K (R_enu_from_cam' (X - c))."""
    R, c = np.array(camera["R_enu_from_cam"]), np.array(camera["position"]["enu_m"])
    x = R.T @ (np.asarray(X_enu) - c)
    p = np.array(camera["camera"]["K"]) @ x
    return p[:2] / p[2], float(x[2])


def test_the_pairs_facing_a_measured_point_see_it_at_the_projected_pixels(client, point):
    r = sees(client, point)
    assert r.status_code == 200, r.get_json()
    page = r.get_json()
    items = {it["id"]: it for it in page["items"]}
    for pair_id in range(1, 11):
        pair = client.get(f"/api/v1/pairs/{pair_id}").get_json()
        for side in ("left", "right"):
            cam = pair[side]
            px, depth = pinhole(cam, point["enu_m"])
            w, h = cam["camera"]["size_px"]
            visible = depth > 0 and -0.5 <= px[0] <= w - 0.5 and -0.5 <= px[1] <= h - 0.5
            assert (cam["id"] in items) == visible, (pair_id, side, px, depth)
            if visible:
                np.testing.assert_allclose(items[cam["id"]]["px"], px, rtol=0, atol=1e-6)
                assert items[cam["id"]]["depth_m"] == pytest.approx(depth, abs=1e-9)
    assert {it["pair_id"] for it in page["items"]} == {1, 2, 3}      # pairs 4-10 have driven past it
    clicked = items[5]["px"]
    assert abs(clicked[0] - CLICK["left_px"][0]) < 1e-3 and abs(clicked[1] - CLICK["left_px"][1]) < 0.5  # y-parallax
    sigmas = [it["predicted"]["sigma_3d_m"] for it in page["items"]]
    assert sigmas == sorted(sigmas) and page["items"][0]["pair_id"] == 3            # nearest pair best here


def test_the_prediction_is_what_a_measurement_at_those_pixels_reports(client, point):
    items = sees(client, point).get_json()["items"]
    for pair_id in (1, 2, 3):
        left, right = sorted((it for it in items if it["pair_id"] == pair_id), key=lambda it: it["id"])
        measured = client.post("/api/v1/measure/point", json={"pair_id": pair_id, "left_px": left["px"],
                                                               "right_px": right["px"]}).get_json()
        predicted = left["predicted"]
        np.testing.assert_allclose(measured["position"]["enu_m"], point["enu_m"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(predicted["sigma_enu_m"], measured["sigma_enu_m"], rtol=1e-9)
        np.testing.assert_allclose(predicted["sigma_image_only_enu_m"], measured["sigma_image_only_enu_m"], rtol=1e-6)
        assert predicted["dop"] == pytest.approx(measured["dop"], rel=1e-6)
        assert predicted["intersection_angle_deg"] == pytest.approx(measured["intersection_angle_deg"], rel=1e-9)
        assert predicted["sigma_px"] == measured["sigma_px"] == 0.5


def test_range_drive_paging_and_geojson(client, point):
    near = sees(client, point, "&max_range_m=6.5").get_json()
    assert {it["pair_id"] for it in near["items"]} == {3} and all(it["range_m"] <= 6.5 for it in near["items"])
    cut = sees(client, point, "&max_range_m=7").get_json()["items"]     # pair 2's left at 6.94 m, its right at 7.21
    lone = [it for it in cut if it["pair_id"] == 2]
    assert [it["camera"] for it in lone] == ["left"] and not lone[0]["pair_sees"] and lone[0]["predicted"] is None
    assert cut[-1] is lone[0]                                            # no prediction: after those with one
    assert sees(client, point, "&drive=2010_03_09_drive_0023&limit=2").get_json()["total"] == 6
    page = sees(client, point, "&limit=2&offset=2").get_json()
    assert [it["pair_id"] for it in page["items"]] == [2, 2] and "offset=4" in page["next"]
    fc = json.loads(sees(client, point, "&format=geojson").data)
    assert fc["numberMatched"] == 6 and fc["features"][0]["properties"]["predicted"]["sigma_3d_m"] > 0
    far = client.get("/api/v1/images?sees=10.0,10.0,0").get_json()
    assert far["total"] == 0 and far["items"] == []


@pytest.mark.parametrize("query, status, field", [
    ("sees=91,8,100", 400, "sees"), ("sees=49,8", 400, "sees"), ("sees=49,8,1e9", 400, "sees"),
    ("sees=49,8,200000", 422, "sees"), ("sees=49,8,100&near=49,8&radius_m=5", 422, "sees"),
    ("sees=49,8,100&max_range_m=0", 400, "max_range_m"), ("max_range_m=50", 422, "max_range_m"),
    ("sees=49,8,100&drive=nope", 404, "drive")])
def test_bad_sees_queries_are_named(client, query, status, field):
    r = client.get(f"/api/v1/images?{query}")
    assert r.status_code == status and r.get_json()["field"] == field, r.get_json()


def test_a_point_beyond_the_distortion_fold_is_not_seen():
    """Barrel distortion k1 = -0.35: the projection folds back at r^2 = 1/(3 |k1|) in normalised coordinates, so
    a point far off the axis projects inside the image although the camera cannot see it."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    dist = np.array([-0.35, 0, 0, 0, 0])
    camera = StoredCamera(image_id=1, pair_id=None, K=K, dist=dist, size_px=(640, 480), rectified=False,
                          T_enu_from_cam=np.eye(4), covariance=np.eye(6), path="", project_id=1)
    inside = _view(camera, np.array([0.3, 0.1, 1.0]), 100.0)
    expected = cv2.projectPoints(np.array([[0.3, 0.1, 1.0]]), np.zeros(3), np.zeros(3), K, dist)[0].reshape(2)
    assert inside is not None and np.allclose(inside["px"], expected)
    folded = np.array([1.6, 0.0, 1.0])                   # r = 1.6 > 1 / sqrt(3 * 0.35) = 0.976
    ghost = cv2.projectPoints(folded[None], np.zeros(3), np.zeros(3), K, dist)[0].reshape(2)
    assert 0 <= ghost[0] <= 639                           # its pixel lies inside the image ...
    assert _view(camera, folded, 100.0) is None           # ... but the camera does not see it
    assert _view(camera, np.array([0.3, 0.1, -1.0]), 100.0) is None   # behind
    assert _view(camera, np.array([0.3, 0.1, 1.0]), 1.0) is None      # beyond the range


def test_the_cli_lists_the_same_images(client, point, karlsruhe_db):
    from click.testing import CliRunner

    from mri3d.cli import main

    where = f"{point['lat_deg']},{point['lon_deg']},{point['h_m']}"
    result = CliRunner().invoke(main, ["images", "--db", str(karlsruhe_db), "--sees", where, "--json"])
    assert result.exit_code == 0, result.output
    api = sees(client, point).get_json()
    assert [it["id"] for it in json.loads(result.output)["items"]] == [it["id"] for it in api["items"]]
    text = CliRunner().invoke(main, ["images", "--db", str(karlsruhe_db), "--sees", where])
    assert "pair measures it to" in text.output and text.output.startswith("6 images")
    bad = CliRunner().invoke(main, ["images", "--db", str(karlsruhe_db), "--max-range-m", "5"])
    assert bad.exit_code == 2 and "max_range_m: goes with --sees" in bad.output
