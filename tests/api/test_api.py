"""The HTTP API over the 10 real Karlsruhe pairs of fixtures/karlsruhe.

Oracles independent of mri3d: pyproj (Geod for distances, EPSG:4979 -> 4978
for ECEF), the stereo baseline from the sequence's own calib.txt (P2_roi),
the fixture PNG files themselves (sha256, Pillow decoding), and the catalog
dicts (the API must serve them unchanged).
"""

from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from importlib.metadata import version
from pathlib import Path
from urllib.parse import urlencode

import cv2
import numpy as np
import pytest
from pyproj import Geod, Transformer

from mri3d import catalog
from mri3d.api.app import create_app
from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest

ROOT = Path(__file__).resolve().parents[2]
SEQUENCE = ROOT / "fixtures" / "karlsruhe" / "2010_03_09_drive_0023"
MANIFEST = ROOT / "fixtures" / "karlsruhe" / "manifest.json"
DRIVE = "2010_03_09_drive_0023"
N_PAIRS = 10
GEOD = Geod(ellps="WGS84")
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def db_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("api") / "mri3d.sqlite"
    with Store(path) as store:
        ingest(store, load_manifest(MANIFEST))
    return path


@pytest.fixture(scope="module")
def client(db_path):
    return create_app({"DB_PATH": str(db_path), "TESTING": True}).test_client()


@pytest.fixture(scope="module")
def store(db_path):
    with Store(db_path) as s:
        yield s


def get_json(client, url: str, status: int = 200) -> dict:
    r = client.get(url)
    assert r.status_code == status, r.get_data(as_text=True)
    return r.get_json()


def pairs_url(**params) -> str:
    return "/api/v1/pairs" + ("?" + urlencode(params) if params else "")


@pytest.fixture(scope="module")
def left_positions(client) -> dict[int, tuple[float, float]]:
    """Pair id -> (lat_deg, lon_deg) of its left camera, read from each pair's JSON."""
    out = {}
    for pid in range(1, N_PAIRS + 1):
        p = get_json(client, f"/api/v1/pairs/{pid}")["left"]["position"]
        out[pid] = (p["lat_deg"], p["lon_deg"])
    return out


def geod_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Geodesic distance between two (lat, lon) points, metres (pyproj takes lon, lat)."""
    return GEOD.inv(a[1], a[0], b[1], b[0])[2]


# ---- listing ---------------------------------------------------------------------------


def test_lists_all_ten_pairs(client):
    page = get_json(client, pairs_url())
    assert page["total"] == N_PAIRS
    assert [item["id"] for item in page["items"]] == list(range(1, N_PAIRS + 1))
    assert (page["limit"], page["offset"], page["next"]) == (100, 0, None)
    assert set(page["items"][0]) == {"id", "drive_id", "frame", "time_since_origin_s", "lat_deg", "lon_deg", "h_m"}


def test_listing_is_the_catalog_dict_plus_next(client, store):
    page = get_json(client, pairs_url(limit=4, offset=2))
    expected = catalog.list_pairs(store, catalog.PairQuery(limit=4, offset=2))
    assert {k: v for k, v in page.items() if k != "next"} == expected


@pytest.mark.parametrize("limit", [1, 3, 4, 10])
def test_next_links_walk_every_pair_exactly_once(client, limit):
    url, seen, pages = pairs_url(limit=limit, drive=DRIVE), [], 0
    while url is not None:
        page = get_json(client, url)
        assert page["total"] == N_PAIRS and page["limit"] == limit
        assert 1 <= len(page["items"]) <= limit
        seen += [item["id"] for item in page["items"]]
        url = page["next"]
        if url is not None:
            assert url.startswith("http://localhost/api/v1/pairs?")
            assert f"drive={DRIVE}" in url  # the filters travel with the link
        pages += 1
        assert pages <= N_PAIRS
    assert seen == list(range(1, N_PAIRS + 1))
    assert pages == -(-N_PAIRS // limit)


def test_offset_past_the_end_is_an_empty_last_page(client):
    page = get_json(client, pairs_url(offset=50))
    assert (page["items"], page["total"], page["next"]) == ([], N_PAIRS, None)


# ---- spatial filters -------------------------------------------------------------------


def test_near_pair_one_finds_pair_one_first_at_zero_distance(client, left_positions):
    lat, lon = left_positions[1]
    page = get_json(client, pairs_url(near=f"{lat!r},{lon!r}", radius_m=1000))
    assert page["total"] == N_PAIRS
    first = page["items"][0]
    assert first["id"] == 1 and first["distance_m"] == pytest.approx(0.0, abs=1e-6)
    for item in page["items"]:
        assert item["distance_m"] == pytest.approx(geod_m((lat, lon), left_positions[item["id"]]), abs=1e-6)


@pytest.mark.parametrize("radius_m", [0.5, 2.0, 5.0])
def test_small_radius_finds_exactly_the_pairs_pyproj_puts_inside(client, left_positions, radius_m):
    centre = left_positions[1]
    distances = {pid: geod_m(centre, pos) for pid, pos in left_positions.items()}
    assert min(abs(d - radius_m) for d in distances.values()) > 0.05  # no pair sits on the circle
    expected = sorted(pid for pid, d in distances.items() if d <= radius_m)
    assert 1 in expected and len(expected) < N_PAIRS  # the radius really cuts
    page = get_json(client, pairs_url(near=f"{centre[0]!r},{centre[1]!r}", radius_m=radius_m))
    assert [item["id"] for item in page["items"]] == expected
    assert page["total"] == len(expected)


def test_bbox_finds_the_pairs_inside(client, left_positions):
    lons = sorted((pos[1], pid) for pid, pos in left_positions.items())
    inner = [pid for _, pid in lons[3:7]]
    west = (lons[2][0] + lons[3][0]) / 2  # box edges halfway between neighbours (about 1 m)
    east = (lons[6][0] + lons[7][0]) / 2
    lats = [pos[0] for pos in left_positions.values()]
    bbox = f"{west!r},{min(lats) - 1e-4!r},{east!r},{max(lats) + 1e-4!r}"
    page = get_json(client, pairs_url(bbox=bbox))
    assert sorted(item["id"] for item in page["items"]) == sorted(inner)
    for item in page["items"]:
        assert west <= item["lon_deg"] <= east


def test_bbox_is_lon_lat_order(client, left_positions):
    lat, lon = left_positions[1]
    right_order = f"{lon - 1e-3!r},{lat - 1e-3!r},{lon + 1e-3!r},{lat + 1e-3!r}"
    swapped = f"{lat - 1e-3!r},{lon - 1e-3!r},{lat + 1e-3!r},{lon + 1e-3!r}"
    assert get_json(client, pairs_url(bbox=right_order))["total"] == N_PAIRS
    assert get_json(client, pairs_url(bbox=swapped))["total"] == 0


def test_bbox_edge_is_exact(client, left_positions):
    lat, lon = left_positions[1]
    # A box whose north edge is 1e-6 degrees (~0.1 m) south of pair 1; pair 2 is ~0.1 m further south.
    bbox = f"{lon - 1e-3!r},{lat - 1e-3!r},{lon + 1e-3!r},{lat - 1e-6!r}"
    page = get_json(client, pairs_url(bbox=bbox))
    outside = [item["id"] for item in page["items"] if item["lat_deg"] > lat - 1e-6]
    assert outside == []


def test_near_and_bbox_together(client, left_positions):
    lat, lon = left_positions[1]
    lons = sorted(pos[1] for pos in left_positions.values())
    west = (lons[1] + lons[2]) / 2  # keeps pairs 3..10 only
    page = get_json(client, pairs_url(near=f"{lat!r},{lon!r}", radius_m=5, bbox=f"{west!r},-90,180,90"))
    expected = sorted(pid for pid, pos in left_positions.items()
                      if pos[1] >= west and geod_m((lat, lon), pos) <= 5)
    assert [item["id"] for item in page["items"]] == expected and expected


@pytest.mark.parametrize("drive", [DRIVE, "1"])
def test_drive_filter_by_name_or_id(client, drive):
    page = get_json(client, pairs_url(drive=drive))
    assert page["total"] == N_PAIRS and all(item["drive_id"] == 1 for item in page["items"])


# ---- one pair ----------------------------------------------------------------------------


def test_pair_json_is_the_catalog_dict(client, store):
    assert get_json(client, "/api/v1/pairs/3") == catalog.pair_json(store, 3)
    assert get_json(client, "/api/v1/images/5") == catalog.image_json(store, 5)


@pytest.mark.parametrize("pair_id", [1, 7])
def test_pair_json_has_every_camera_figure(client, pair_id):
    pair = get_json(client, f"/api/v1/pairs/{pair_id}")
    assert pair["id"] == pair_id and isinstance(pair["time"]["since_origin_s"], float)
    assert pair["time"]["scale"] == "unix_utc" and pair["time"]["origin_s"] == 1268139860
    assert pair["drive"] == DRIVE
    for side in ("left", "right"):
        cam = pair[side]
        assert isinstance(cam["id"], int)
        assert cam["time"] == pair["time"]
        assert np.array(cam["camera"]["K"]).shape == (3, 3)
        assert cam["camera"]["size_px"] == [1344, 372]
        pos = cam["position"]
        assert set(pos) >= {"lat_deg", "lon_deg", "h_m", "ecef_m", "enu_m"}
        assert len(pos["ecef_m"]) == 3 and len(pos["enu_m"]) == 3
        R = np.array(cam["R_enu_from_cam"])
        assert R.shape == (3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        assert set(cam["attitude_deg"]) == {"roll", "pitch", "yaw", "omega", "phi", "kappa"}
        cov = np.array(cam["covariance"]["matrix"])
        assert cov.shape == (6, 6)
        np.testing.assert_array_equal(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() >= -1e-12
        assert cam["covariance"]["frame"] == "enu"
        np.testing.assert_allclose(cam["sigma"]["enu_m"], np.sqrt(np.diag(cov)[:3]), rtol=1e-12)
        np.testing.assert_allclose(cam["sigma"]["attitude_deg"], np.degrees(np.sqrt(np.diag(cov)[3:])),
                                   rtol=1e-12)


def test_ecef_is_pyprojs_ecef_of_the_same_geodetic_position(client):
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    for pair_id in range(1, N_PAIRS + 1):
        pair = get_json(client, f"/api/v1/pairs/{pair_id}")
        for side in ("left", "right"):
            p = pair[side]["position"]
            expected = np.array(to_ecef.transform(p["lon_deg"], p["lat_deg"], p["h_m"]))
            assert np.linalg.norm(np.array(p["ecef_m"]) - expected) < 1e-3
            swapped = np.array(to_ecef.transform(p["lat_deg"], p["lon_deg"], p["h_m"]))
            assert np.linalg.norm(np.array(p["ecef_m"]) - swapped) > 1e5  # the check sees a lat/lon swap


def calib_baseline_m() -> float:
    """Stereo baseline from calib.txt: P2_roi = K [I | -b e_x], so b = -P2[0, 3] / fx."""
    for line in (SEQUENCE / "calib.txt").read_text().splitlines():
        if line.startswith("P2_roi:"):
            P2 = np.array([float(v) for v in line.split(":", 1)[1].split()]).reshape(3, 4)
            return -P2[0, 3] / P2[0, 0]
    raise AssertionError("no P2_roi in calib.txt")


def test_right_camera_sits_one_baseline_right_of_the_left(client):
    b = calib_baseline_m()
    assert 0.570 < b < 0.572
    for pair_id in range(1, N_PAIRS + 1):
        pair = get_json(client, f"/api/v1/pairs/{pair_id}")
        left, right = pair["left"], pair["right"]
        ecef_gap = np.array(right["position"]["ecef_m"]) - np.array(left["position"]["ecef_m"])
        assert np.linalg.norm(ecef_gap) == pytest.approx(b, abs=1e-5)
        enu_gap = np.array(right["position"]["enu_m"]) - np.array(left["position"]["enu_m"])
        in_left_cam = np.array(left["R_enu_from_cam"]).T @ enu_gap  # OpenCV axes: +x is to the right
        np.testing.assert_allclose(in_left_cam, [b, 0.0, 0.0], atol=1e-5)
        assert pair["baseline_m"] == pytest.approx(b, abs=1e-5)


# ---- image files -------------------------------------------------------------------------


@pytest.mark.parametrize("pair_id,side,source", [(1, "left", "I1_000000.png"), (10, "right", "I2_000009.png")])
def test_image_file_is_the_ingested_png(client, pair_id, side, source):
    cam = get_json(client, f"/api/v1/pairs/{pair_id}")[side]
    r = client.get(f"/api/v1/images/{cam['id']}/file")
    assert r.status_code == 200
    data = r.get_data()
    digest = hashlib.sha256(data).hexdigest()
    original = (SEQUENCE / f"{DRIVE}_Images" / source).read_bytes()
    assert digest == cam["file"]["sha256"] == hashlib.sha256(original).hexdigest()
    assert r.headers["Content-Type"] == "image/png"
    assert r.headers["ETag"] == f'"{digest}"'
    assert "immutable" in r.headers["Cache-Control"]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert pixels.shape == (372, 1344) and pixels.dtype == np.uint8  # 1344x372, one gray channel
    again = client.get(f"/api/v1/images/{cam['id']}/file", headers={"If-None-Match": r.headers["ETag"]})
    assert again.status_code == 304 and again.get_data() == b""


# ---- health and OpenAPI ------------------------------------------------------------------


def test_health_reports_ok_and_counts(client):
    health = get_json(client, "/api/v1/health")
    assert health["status"] == "ok" and health["version"] == version("mri3d")
    assert health["counts"]["pair"] == N_PAIRS and health["counts"]["image"] == 2 * N_PAIRS


ROUTES = ["/api/v1/pairs", "/api/v1/pairs/{pair_id}", "/api/v1/images/{image_id}",
          "/api/v1/images/{image_id}/file", "/api/v1/health", "/api/v1/images"]


@pytest.fixture(scope="module")
def spec(client) -> dict:
    return get_json(client, "/api/v1/openapi.json")


def test_openapi_document_lists_every_route(spec):
    assert spec["openapi"].startswith("3.")
    assert spec["info"]["title"] == "mri3d" and spec["info"]["version"] == version("mri3d")
    assert set(ROUTES) <= set(spec["paths"])
    for route in ROUTES:
        operation = spec["paths"][route]["get"]
        assert operation["summary"] and "200" in operation["responses"]
    for route in ROUTES[1:4]:
        params = spec["paths"][route]["get"]["parameters"]
        assert [(p["in"], p["schema"]["type"]) for p in params if p["in"] == "path"] == [("path", "integer")]
    for route in ROUTES[1:3]:
        names = [p["name"] for p in spec["paths"][route]["get"]["parameters"] if p["in"] == "query"]
        assert names == ["crs"]


def test_openapi_refs_resolve_and_errors_are_problem_json(spec):
    text = json.dumps(spec)
    for ref in set(part.split('"')[0] for part in text.split('"$ref": "#/components/schemas/')[1:]):
        assert ref in spec["components"]["schemas"], ref
    for route in ROUTES:
        for status, response in spec["paths"][route]["get"]["responses"].items():
            if status[0] in "45":
                assert list(response["content"]) == [PROBLEM], (route, status)
                assert response["content"][PROBLEM]["schema"] == {"$ref": "#/components/schemas/Problem"}


def test_openapi_documents_units_frames_and_pixels(spec):
    pairs = spec["paths"]["/api/v1/pairs"]["get"]
    params = {p["name"]: p for p in pairs["parameters"]}
    assert set(params) == {"near", "radius_m", "bbox", "drive", "limit", "offset", "format"}
    for p in params.values():
        assert p["description"] and "example" in p["schema"]
    assert "degrees" in params["near"]["description"] and "metres" in params["radius_m"]["description"]
    assert params["limit"]["schema"]["default"] == 100 and params["limit"]["schema"]["maximum"] == 1000
    text = spec["info"]["description"] + spec["paths"]["/api/v1/pairs/{pair_id}"]["get"]["description"]
    for word in ("degrees", "metres", "ENU", "ECEF", "OpenCV", "x right, y down, z forward", "top-left pixel"):
        assert word in text, word
    camera = spec["components"]["schemas"]["Camera"]["properties"]
    assert "(0, 0)" in camera["K"]["description"] and camera["size_px"]["example"] == [1344, 372]


def test_openapi_document_passes_the_validator(spec):
    validator = pytest.importorskip("openapi_spec_validator")
    validator.validate(spec)


# ---- the real server ---------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mri3d_serve_answers_over_http(db_path, client):
    port = free_port()
    base = f"http://127.0.0.1:{port}/api/v1"
    mri3d = Path(sys.executable).with_name("mri3d")
    cmd = [str(mri3d)] if mri3d.exists() else [sys.executable, "-c", "from mri3d.cli import main; main()"]
    # a relative --db, as `make demo` passes it: file paths must not be resolved against Flask's root
    proc = subprocess.Popen(cmd + ["serve", "--db", db_path.name, "--host", "127.0.0.1", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=db_path.parent)
    try:
        deadline = time.monotonic() + 15
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()
            try:
                with urllib.request.urlopen(f"{base}/health", timeout=1) as r:
                    assert json.load(r)["status"] == "ok"
                break
            except (urllib.error.URLError, ConnectionError):
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.1)
        with urllib.request.urlopen(f"{base}/pairs/1", timeout=5) as r:
            assert r.headers["Content-Type"] == "application/json"
            assert json.load(r) == client.get("/api/v1/pairs/1").get_json()
        with urllib.request.urlopen(f"{base}/images/1/file", timeout=5) as r:
            assert r.status == 200 and r.headers["Content-Type"] == "image/png"
            assert hashlib.sha256(r.read()).hexdigest() == client.get("/api/v1/images/1").get_json()["file"]["sha256"]
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"{base}/pairs?limit=abc", timeout=5)
        assert err.value.code == 400 and err.value.headers["Content-Type"] == PROBLEM
        assert json.load(err.value)["field"] == "limit"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def test_images_listing_near_a_point(client, left_positions):
    lat, lon = left_positions[1]
    page = get_json(client, f"/api/v1/images?near={lat!r},{lon!r}&radius_m=1.0")
    # the left camera of pair 1 (0 m) and its right camera (the 0.571 m baseline away)
    assert [(i["pair_id"], i["camera"]) for i in page["items"]] == [(1, "left"), (1, "right")]
    assert page["items"][1]["distance_m"] == pytest.approx(0.5707, abs=2e-3)
    assert get_json(client, "/api/v1/images?limit=7")["total"] == 2 * N_PAIRS


def test_position_in_a_projected_crs(client):
    pair = get_json(client, "/api/v1/pairs/1?crs=EPSG:32632")
    pos = pair["left"]["position"]
    from pyproj import Transformer

    e, n = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(pos["lon_deg"], pos["lat_deg"])
    assert pos["crs"] == "EPSG:32632" and pos["crs_xyz"][:2] == pytest.approx([e, n], abs=1e-6)
    response = client.get("/api/v1/pairs/1?crs=EPSG:0")  # well formed, but PROJ knows no such CRS: refused
    assert response.status_code == 422 and response.get_json()["field"] == "crs"
