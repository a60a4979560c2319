"""Measurement over HTTP and the CLI, on the real Karlsruhe pairs."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from mri3d.api.app import create_app
from mri3d.cli import main
from mri3d.sources.karlsruhe import CAMERA_HEIGHT_ABOVE_ROAD_M

PROBLEM = "application/problem+json"
SNOW = [420.0, 270.0]     # the snow bank left of the lane, ~8 m ahead, in pair 2's left image
CAR = [790.0, 150.0]      # the parked white car's rear window, ~27 m ahead
FACADE = [160.0, 160.0]   # a shop front on the left, ~30 m


@pytest.fixture(scope="module")
def client(karlsruhe_db):
    return create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()


def post(client, route, body):
    return client.post(f"/api/v1/measure/{route}", json=body)


def test_point_by_matching(client):
    r = post(client, "point", {"pair_id": 2, "left_px": SNOW, "crs": "EPSG:32632"})
    assert r.status_code == 200, r.get_json()
    p = r.get_json()
    assert set(p) >= {"position", "covariance_enu_m2", "sigma_enu_m", "sigma_image_only_enu_m", "right_px",
                      "match_score", "y_parallax_px", "y_parallax_m", "residuals_px", "intersection_angle_deg",
                      "range_m", "dop"}
    assert p["match_score"] > 0.8 and abs(p["y_parallax_px"]) < 1.0  # SOURCE.md: rectified, median 0.26 px
    assert 6.0 < p["range_m"][0] < 10.0
    C = np.array(p["covariance_enu_m2"])
    assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.all(np.array(p["sigma_image_only_enu_m"]) <= np.array(p["sigma_enu_m"]) + 1e-12)
    assert p["position"]["crs"] == "EPSG:32632" and 450_000 < p["position"]["crs_xyz"][0] < 460_000
    # UTM is conformal with a scale near 0.9996 and a grid convergence of ~1 deg here: sigmas nearly the ENU ones
    np.testing.assert_allclose(sorted(p["sigma_crs"][:2]), sorted(p["sigma_enu_m"][:2]), rtol=0.01)
    assert p["sigma_crs"][2] == pytest.approx(p["sigma_enu_m"][2], rel=1e-3)
    # the snow bank lies a little above the road, the road 1.57 m below the camera
    camera_up = client.get("/api/v1/pairs/2").get_json()["left"]["position"]["enu_m"][2]
    height_over_road = p["position"]["enu_m"][2] - (camera_up - CAMERA_HEIGHT_ABOVE_ROAD_M)
    assert 0.0 < height_over_road < 0.6


def test_given_right_pixel_reproduces_the_match(client):
    matched = post(client, "point", {"pair_id": 2, "left_px": CAR}).get_json()
    given = post(client, "point", {"pair_id": 2, "left_px": CAR, "right_px": matched["right_px"],
                                   "sigma_px": matched["sigma_px"]}).get_json()
    np.testing.assert_allclose(given["position"]["enu_m"], matched["position"]["enu_m"], atol=1e-9)
    assert given["match_score"] is None


def test_n_ray_across_two_epochs(client):
    """The car in the left images of pairs 2 and 4 (frames 1 and 3): a 4-ray, 2-epoch intersection."""
    a = post(client, "point", {"pair_id": 2, "left_px": CAR}).get_json()
    b_pixel = None
    pair4 = client.get("/api/v1/pairs/4").get_json()
    # project the pair-2 point into pair 4's left camera to find the same feature there
    T = np.array(pair4["left"]["T_enu_from_cam"])
    K = np.array(pair4["left"]["camera"]["K"])
    x = np.linalg.inv(T) @ np.r_[a["position"]["enu_m"], 1.0]
    b_pixel = (K @ (x[:3] / x[2]))[:2].tolist()
    body = {"observations": [{"image_id": 3, "px": CAR}, {"image_id": 4, "px": a["right_px"]},
                             {"image_id": 7, "px": b_pixel}]}
    r = post(client, "points", body)
    assert r.status_code == 200, r.get_json()
    p = r.get_json()
    assert len(p["residuals_px"]) == 3 and p["image_ids"] == [3, 4, 7]
    np.testing.assert_allclose(p["position"]["enu_m"], a["position"]["enu_m"], atol=0.05)


def test_distance_and_polygon(client):
    d = post(client, "distance", {"a": {"pair_id": 2, "left_px": SNOW}, "b": {"pair_id": 2, "left_px": CAR}})
    assert d.status_code == 200, d.get_json()
    d = d.get_json()
    A, B = np.array(d["a"]["position"]["enu_m"]), np.array(d["b"]["position"]["enu_m"])
    assert d["distance_m"] == pytest.approx(np.linalg.norm(B - A), rel=1e-9)
    assert d["height_difference_m"] == pytest.approx(B[2] - A[2], abs=1e-9)
    assert d["sigma_distance_m"] < d["sigma_distance_if_uncorrelated_m"]
    poly = post(client, "polygon", {"points": [{"pair_id": 2, "left_px": q} for q in (SNOW, CAR, FACADE)]})
    assert poly.status_code == 200, poly.get_json()
    out = poly.get_json()
    assert out["area_horizontal_m2"] > 0 and out["sigma_area_horizontal_m2"] > 0 and len(out["points"]) == 3


@pytest.mark.parametrize("body, status, field", [
    ({"pair_id": 2, "left_px": [5000, 10]}, 422, "left_px"),  # valid by the schema, outside this pair's image
    ({"pair_id": 2, "left_px": [1, 2, 3]}, 400, "left_px"),
    ({"pair_id": 2}, 400, "left_px"),
    ({"pair_id": 99, "left_px": SNOW}, 404, "pair_id"),
    ({"pair_id": 2, "left_px": [672.0, 20.0]}, 422, None),  # the sky: nothing to match
    ({"pair_id": 2, "left_px": SNOW, "sigma_px": -1}, 400, "sigma_px"),
    ({"pair_id": 2, "left_px": SNOW, "colour": "red"}, 400, "colour"),
])
def test_refusals_are_problems(client, body, status, field):
    r = post(client, "point", body)
    assert r.status_code == status and r.headers["Content-Type"] == PROBLEM, r.get_json()
    if field:
        assert r.get_json()["field"] == field


def test_a_click_on_a_road_sign(client):
    """The parking sign in frame 2 (pair 3), about 10 px wide 33 m ahead, before the facade 100 m behind it.

    Its centre is answered (disparity ~12 px; the facade's ~2 px); a click on its rim, where every
    window also holds the facade, is refused as a depth edge rather than answered with either depth.
    """
    r = post(client, "point", {"pair_id": 3, "left_px": [848.0, 92.0]})
    assert r.status_code == 200, r.get_json()
    p = r.get_json()
    assert 28.0 < min(p["range_m"]) < 38.0 and 10.0 < 848.0 - p["right_px"][0] < 14.0
    rim = post(client, "point", {"pair_id": 3, "left_px": [850.0, 100.0]})
    assert rim.status_code == 422 and "depth edge" in rim.get_json()["detail"]


def test_openapi_lists_the_measurement_routes(client):
    paths = client.get("/api/v1/openapi.json").get_json()["paths"]
    for route in ("point", "points", "distance", "polygon"):
        assert "post" in paths[f"/api/v1/measure/{route}"]


def test_cli_measure(karlsruhe_db):
    result = CliRunner().invoke(main, ["measure", "point", "2", "420,270", "--db", str(karlsruhe_db), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["match_score"] > 0.8
    result = CliRunner().invoke(main, ["measure", "distance", "2", "420,270", "790,150", "--db", str(karlsruhe_db)])
    assert result.exit_code == 0 and "distance" in result.output
    result = CliRunner().invoke(main, ["measure", "point", "2", "672,20", "--db", str(karlsruhe_db)])
    assert result.exit_code == 1 and result.output.startswith("mri3d: error: ")
