"""The STAC API at /stac, used as a GIS user would: pystac-client against a real HTTP server on 127.0.0.1.

The app is served by werkzeug's threaded server in this process (a real socket; pystac-client speaks HTTP
through requests). Oracles: pystac validates every item and collection against the STAC JSON Schemas of its
version where it can (core; the extension schemas need the network, so they are checked by hand here),
the JSON API (``GET /images/{id}``) gives the positions, poses, files and times, and the counts of the
bundled Karlsruhe drive (10 pairs, 20 images) the expected search answers.
"""

from __future__ import annotations

import hashlib
import json
import threading
from datetime import datetime, timezone

import numpy as np
import pystac
import pytest
from pystac_client import Client
from werkzeug.serving import make_server

from mri3d.api.app import create_app

DRIVE = "2010_03_09_drive_0023"


def validate_core(item: pystac.Item) -> None:
    """pystac's validation against the STAC core item schema (bundled); the extension schemas live on the network,
    which the tests do not reach, so their fields are checked one by one below."""
    d = item.to_dict(include_self_link=False, transform_hrefs=False)
    d["stac_extensions"] = []
    pystac.validation.validate_dict(d)


@pytest.fixture(scope="module")
def server(karlsruhe_db):
    app = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True})
    httpd = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_port}", app.test_client()
    httpd.shutdown()


def test_the_landing_page_conformance_and_collections(server):
    url, client = server
    cat = Client.open(f"{url}/stac")
    assert cat.conforms_to("ITEM_SEARCH") and cat.conforms_to("COLLECTIONS") and cat.conforms_to("FEATURES")
    collections = list(cat.get_collections())
    assert [c.id for c in collections] == [DRIVE]
    col = collections[0]
    col.validate()                                            # STAC core JSON Schema, through pystac
    lons = [client.get(f"/api/v1/images/{i}").get_json()["position"]["lon_deg"] for i in range(1, 21)]
    bbox = col.extent.spatial.bboxes[0]
    assert bbox[0] == pytest.approx(min(lons), abs=1e-12) and bbox[3] == pytest.approx(max(lons), abs=1e-12)
    first = client.get("/api/v1/images/1").get_json()["time"]["absolute_s"]
    start, end = col.extent.temporal.intervals[0]
    assert abs(start.timestamp() - first) < 1e-6 and end > start


def test_items_carry_the_pose_file_and_time(server):
    url, client = server
    cat = Client.open(f"{url}/stac")
    items = list(cat.get_collection(DRIVE).get_items())
    assert len(items) == 20
    for it in items[:4]:
        validate_core(it)
        image_id = it.properties["mri3d:image_id"]
        ref = client.get(f"/api/v1/images/{image_id}").get_json()
        p = ref["position"]
        assert it.geometry == {"type": "Point", "coordinates": [p["lon_deg"], p["lat_deg"], p["h_m"]]}
        assert it.properties["pers:perspective_center"] == [p["lon_deg"], p["lat_deg"], p["h_m"]]
        assert it.properties["pers:crs"] == 4979
        assert it.properties["pers:omega"] == pytest.approx(ref["attitude_deg"]["omega"])
        assert it.properties["mri3d:R_enu_from_cam"] == ref["R_enu_from_cam"]
        assert it.properties["mri3d:covariance"] == ref["covariance"]["matrix"]
        assert abs(it.datetime.timestamp() - ref["time"]["absolute_s"]) < 1e-6
        asset = it.assets["image"]
        body = client.get(asset.href.replace(url, "")).data
        assert asset.extra_fields["file:checksum"] == "1220" + hashlib.sha256(body).hexdigest()
        assert asset.extra_fields["file:size"] == len(body) and asset.media_type == ref["file"]["media_type"]
        mate = it.properties["mri3d:stereo_mate"]
        related = [link.href for link in it.links if link.rel == "related"]
        assert related and related[0].endswith(f"/items/{mate}")
        assert any(e.startswith("https://stac-extensions.github.io/perspective-imagery/") for e in it.stac_extensions)


def test_search_by_bbox_datetime_intersects_ids_and_paging(server):
    url, client = server
    cat = Client.open(f"{url}/stac")
    everything = cat.search(collections=[DRIVE], max_items=100)
    assert everything.matched() == 20 and len(list(everything.items())) == 20
    paged = cat.search(collections=[DRIVE], limit=3)          # pystac-client follows the next links
    assert [i.id for i in paged.items()] == [f"image-{k}" for k in range(1, 21)]
    ref = [client.get(f"/api/v1/images/{k}").get_json() for k in (1, 2)]
    lon, lat = ref[0]["position"]["lon_deg"], ref[0]["position"]["lat_deg"]
    near = cat.search(bbox=[lon - 1e-6, lat - 1e-6, lon + 1e-6, lat + 1e-6])
    assert [i.id for i in near.items()] == ["image-1"]
    t0 = ref[0]["time"]["absolute_s"]
    first_pair = cat.search(datetime=[datetime.fromtimestamp(t0 - 1e-3, tz=timezone.utc),
                                      datetime.fromtimestamp(t0 + 1e-3, tz=timezone.utc)])
    assert sorted(i.id for i in first_pair.items()) == ["image-1", "image-2"]
    disk = {"type": "Polygon", "coordinates": [[[lon - 1e-6, lat - 1e-6], [lon + 1e-6, lat - 1e-6],
                                                [lon + 1e-6, lat + 1e-6], [lon - 1e-6, lat + 1e-6],
                                                [lon - 1e-6, lat - 1e-6]]]}
    assert [i.id for i in cat.search(intersects=disk).items()] == ["image-1"]
    assert sorted(i.id for i in cat.search(ids=["image-3", "image-7"]).items()) == ["image-3", "image-7"]
    assert cat.search(collections=["nope"]).matched() == 0
    get = client.get(f"/stac/search?bbox={lon - 1e-6},{lat - 1e-6},{lon + 1e-6},{lat + 1e-6}&limit=1").get_json()
    assert get["numberMatched"] == 1 and get["features"][0]["id"] == "image-1"


def test_one_item_and_bad_requests(server):
    url, client = server
    one = client.get(f"/stac/collections/{DRIVE}/items/image-5")
    assert one.status_code == 200 and one.headers["Content-Type"] == "application/geo+json"
    item = pystac.Item.from_file(f"{url}/stac/collections/{DRIVE}/items/image-5")
    validate_core(item)
    assert item.properties["mri3d:pair_id"] == 3 and item.properties["mri3d:camera"] == "left"
    assert json.loads(one.data)["properties"]["mri3d:stereo_mate"] == "image-6"
    for path, field in [(f"/stac/collections/{DRIVE}/items/image-999", "item_id"),
                        ("/stac/collections/nope", "collection_id"), (f"/stac/collections/{DRIVE}/items/x", "item_id")]:
        r = client.get(path)
        assert r.status_code == 404 and r.get_json()["field"] == field, path
    for query, field in [("bbox=1,2,3", "bbox"), ("bbox=10,5,1,6", "bbox"), ("datetime=yesterday", "datetime"),
                         ("datetime=2010-03-09T00:00:00", "datetime"), ("limit=0", "limit"), ("limit=x", "limit"),
                         ("intersects={bad", "intersects"), ("token=-3", "token"), ("colour=red", "colour")]:
        r = client.get(f"/stac/search?{query}")
        assert r.status_code == 400 and r.get_json()["field"] == field, (query, r.get_json())
    r = client.post("/stac/search", json={"intersects": {"type": "Polygon", "coordinates": [[[0, 0], [1, 1]]]}})
    assert r.status_code == 400 and r.get_json()["field"] == "intersects"
    r = client.post("/stac/search", data="[1, 2]", content_type="application/json")
    assert r.status_code == 400


def test_closed_reads_close_the_stac_api_too(karlsruhe_db):
    app = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True, "REQUIRE_TOKEN_FOR_READS": True})
    client = app.test_client()
    assert client.get("/stac").status_code == 401
    assert client.get("/stac/search").status_code == 401


def test_the_stac_routes_are_not_in_the_openapi_document(server):
    spec = server[1].get("/api/v1/openapi.json").get_json()
    assert not [p for p in spec["paths"] if p.startswith("/stac")]
    assert np.isfinite(len(spec["paths"]))
