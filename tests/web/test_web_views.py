"""The page's static files as served (no browser): media types, caching, the CSP, the optional basemap."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import pytest

from mri3d.api.app import create_app

WEB = Path(__file__).resolve().parents[2] / "api" / "web"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    return create_app({"DB_PATH": str(tmp_path_factory.mktemp("web") / "none.sqlite"), "TESTING": True}).test_client()


def test_the_page_is_served_at_the_root_without_a_basemap(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["Content-Type"] == "text/html; charset=utf-8"
    assert "no-cache" in r.headers["Cache-Control"] and r.headers["ETag"]
    assert client.get("/", headers={"If-None-Match": r.headers["ETag"]}).status_code == 304
    text = r.get_data(as_text=True)
    assert 'data-role="map"' in text and 'data-basemap=""' in text
    csp = r.headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "connect-src 'self'" in csp and "http" not in csp
    # every script, style and icon the page names is local
    for ref in re.findall(r'(?:src|href)="([^"]+)"', text):
        assert ref.startswith("/"), ref
        if ref.startswith("/web/"):
            assert client.get(ref).status_code == 200, ref


@pytest.mark.parametrize("path,media_type,immutable", [
    ("/web/app.js", "text/javascript; charset=utf-8", False),
    ("/web/app.css", "text/css; charset=utf-8", False),
    ("/web/favicon.svg", "image/svg+xml", False),
    ("/web/vendor/leaflet-1.9.4/leaflet.js", "text/javascript; charset=utf-8", True),
    ("/web/vendor/leaflet-1.9.4/leaflet.css", "text/css; charset=utf-8", True),
    ("/web/vendor/leaflet-1.9.4/images/layers.png", "image/png", True),
])
def test_static_files_have_their_media_type_and_cache_policy(client, path, media_type, immutable):
    r = client.get(path)
    assert r.status_code == 200 and r.headers["Content-Type"] == media_type
    assert r.headers["X-Content-Type-Options"] == "nosniff"
    cc = r.headers["Cache-Control"]
    if immutable:
        assert "immutable" in cc and "max-age=31536000" in cc
    else:
        assert "no-cache" in cc and "immutable" not in cc
    assert client.get(path, headers={"If-None-Match": r.headers["ETag"]}).status_code == 304


@pytest.mark.parametrize("path", ["/web/nope.js", "/web/../app.py", "/web/%2e%2e/app.py", "/web/web_views.py",
                                  "/web/vendor/", "/web/.hidden.js"])
def test_anything_else_under_web_is_a_404_problem(client, path):
    r = client.get(path)
    assert r.status_code == 404 and r.headers["Content-Type"] == "application/problem+json"


def test_the_page_is_not_in_the_openapi_document(client):
    paths = client.get("/api/v1/openapi.json").get_json()["paths"]
    assert all(p.startswith("/api/v1/") for p in paths)


def test_a_configured_basemap_is_written_into_the_page_and_allowed_by_the_csp(tmp_path):
    url = "https://tile.example.org/{z}/{x}/{y}.png"
    app = create_app({"DB_PATH": str(tmp_path / "none.sqlite"), "BASEMAP_URL": url,
                      "BASEMAP_ATTRIBUTION": "© example"})
    r = app.test_client().get("/")
    assert f'data-basemap="{url}"' in r.get_data(as_text=True)
    assert "img-src 'self' data: blob: https://tile.example.org;" in r.headers["Content-Security-Policy"]


def test_the_vendored_files_are_recorded():
    text = (WEB / "vendor" / "VENDOR.md").read_text()
    assert "Leaflet" in text and "1.9.4" in text and "BSD-2-Clause" in text
    for sha, name in re.findall(r"^([0-9a-f]{64})  (\S+)$", text, flags=re.MULTILINE):
        assert hashlib.sha256((WEB / "vendor" / name).read_bytes()).hexdigest() == sha, name
    assert (WEB / "vendor" / "leaflet-1.9.4" / "LICENSE").exists()


def test_the_images_listing_has_what_the_map_draws_equal_to_each_image(karlsruhe_db):
    """GET /images gives each camera's drive name, pose source, yaw of the optical axis, ENU sigmas and east/north
    covariance: the same values as GET /images/<id> (so the page needs no request per camera)."""
    import numpy as np

    client = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()
    listing = client.get("/api/v1/images?limit=1000").get_json()
    assert listing["total"] == len(listing["items"]) == 20
    for item in listing["items"]:
        image = client.get(f"/api/v1/images/{item['id']}").get_json()
        assert item["drive"] == image["drive"]
        assert item["pose_source"] == image["pose_source"] == "direct"
        assert item["yaw_deg"] == image["attitude_deg"]["yaw"]
        R = np.array(image["R_enu_from_cam"])
        assert item["yaw_deg"] == pytest.approx(np.degrees(np.arctan2(R[1, 2], R[0, 2])), abs=1e-9)  # optical axis
        assert item["sigma_enu_m"] == image["sigma"]["enu_m"]
        cov = np.array(image["covariance"]["matrix"])
        assert item["covariance_en_m2"] == cov[:2, :2].tolist()
    # the same with a filter and a page: the fields come with every page's items
    near = listing["items"][0]
    page = client.get(f"/api/v1/images?near={near['lat_deg']},{near['lon_deg']}&radius_m=5&limit=1").get_json()
    assert page["items"][0]["id"] == near["id"] and page["items"][0]["covariance_en_m2"] == near["covariance_en_m2"]
    assert set(page["items"][0]) >= {"pose_source", "yaw_deg", "sigma_enu_m", "covariance_en_m2", "drive", "distance_m"}
    # and they are documented in the OpenAPI document
    props = client.get("/api/v1/openapi.json").get_json()["components"]["schemas"]["ImageSummary"]["properties"]
    for name in ("pose_source", "yaw_deg", "sigma_enu_m", "covariance_en_m2", "drive"):
        assert props[name]["description"], name
