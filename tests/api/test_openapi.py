"""The OpenAPI document tells the truth, and Swagger UI is served by mri3d itself.

Oracles: jsonschema (Draft 2020-12, the dialect of OpenAPI 3.1) for the examples against their own schemas;
the sha256 sums recorded in api/web/vendor/VENDOR.md for the vendored swagger-ui-dist; a real Chromium
(skipped with a reason when absent) that must render the page with every request on the server's origin.
"""

from __future__ import annotations

import hashlib
import re
import threading
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from mri3d.api.app import create_app
from mri3d.api.web_views import SWAGGER_UI, SWAGGER_UI_VERSION

ROOT = Path(__file__).resolve().parents[2]
VENDOR = ROOT / "api" / "web" / "vendor"
METHODS = ("get", "post", "put", "patch", "delete")


@pytest.fixture(scope="module")
def app(karlsruhe_terrain_db):
    """The bundled sample with its terrain map (the monoplot example needs one)."""
    return create_app({"DB_PATH": str(karlsruhe_terrain_db), "TESTING": True})


@pytest.fixture(scope="module")
def spec(app) -> dict:
    return app.test_client().get("/api/v1/openapi.json").get_json()


def operations(spec: dict):
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            if method in METHODS:
                yield path, method, operation


def test_every_operation_documents_its_answer_and_its_errors(spec):
    for path, method, op in operations(spec):
        ok = op["responses"].get("200") or op["responses"].get("201")
        assert ok and ok.get("content"), (method, path)
        for media_type, content in ok["content"].items():
            assert content.get("schema"), (method, path, media_type)
        assert "503" in op["responses"], (method, path)
        if "requestBody" in op:
            assert op["requestBody"]["required"] is True
            assert {"400", "413", "422"} <= set(op["responses"]), (method, path)
        for status, response in op["responses"].items():
            if status[0] in "45":
                assert list(response["content"]) == ["application/problem+json"], (method, path, status)


def test_relocalise_documents_its_200_and_400(spec):
    responses = spec["paths"]["/api/v1/relocalize"]["post"]["responses"]
    assert {"200", "400", "413", "415", "422", "503"} <= set(responses)
    body = spec["paths"]["/api/v1/relocalize"]["post"]["requestBody"]["content"]["multipart/form-data"]
    assert body["encoding"] == {"camera": {"contentType": "application/json"},
                                "prior": {"contentType": "application/json"}}


def test_the_audits_document_their_200(spec):
    for path in ("/api/v1/audit/pairs/{pair_id}", "/api/v1/audit/relative-orientation/{pair_id}",
                 "/api/v1/audit/drives/{drive}"):
        schema = spec["paths"][path]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
        assert schema["type"] == "object" and schema["properties"], path


def _validator(spec: dict, schema: dict):
    from jsonschema import Draft202012Validator

    return Draft202012Validator({**schema, "components": spec["components"]})  # "#/components/..." resolves


def test_every_request_example_is_valid_by_its_own_schema(spec):
    checked = 0
    for path, method, op in operations(spec):
        for media_type, content in op.get("requestBody", {}).get("content", {}).items():
            if "example" in content:
                errors = list(_validator(spec, content["schema"]).iter_errors(content["example"]))
                assert not errors, (method, path, [e.message for e in errors])
                checked += 1
    assert checked >= 6


def test_the_examples_are_answered(app):
    """The request examples are real requests on the bundled Karlsruhe sample: each is answered 200."""
    client = app.test_client()
    spec = client.get("/api/v1/openapi.json").get_json()
    answered = 0
    for path, method, op in operations(spec):
        example = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("example")
        if example is not None and method == "post":
            r = client.post(path, json=example)
            assert r.status_code == 200, (path, r.get_json())
            answered += 1
    assert answered >= 6


def test_either_or_rules_and_ranges_are_in_the_document(spec):
    components = spec["components"]["schemas"]
    for name in ("PointSpec", "PointRequest", "CheckPointSpec", "ResectionRequest"):
        assert len(components[name]["anyOf"]) == 2, name
    sigma = components["PointSpec"]["properties"]["sigma_px"]
    assert sigma["minimum"] == 1e-3 and sigma["maximum"] == 100
    pixel = components["PointSpec"]["properties"]["left_px"]
    assert pixel["minItems"] == pixel["maxItems"] == 2
    params = {p["name"]: p["schema"] for p in spec["paths"]["/api/v1/pairs"]["get"]["parameters"]}
    assert params["limit"]["minimum"] == 1 and params["limit"]["maximum"] == 1000
    assert re.fullmatch(params["near"]["pattern"], "49.0113716292,8.3642036401")
    assert not re.fullmatch(params["near"]["pattern"], "91,0")
    assert not re.fullmatch(params["bbox"]["pattern"], "8,49,181,50")


# ---- Swagger UI from mri3d itself ----------------------------------------------------------------------------


def vendored_sums() -> dict[str, str]:
    text = (VENDOR / "VENDOR.md").read_text()
    return {name: digest for digest, name in re.findall(r"^([0-9a-f]{64})  (\S+)$", text, re.M)}


def test_the_docs_page_references_no_external_host_and_its_assets_are_served(app):
    client = app.test_client()
    r = client.get("/api/v1/docs")
    assert r.status_code == 200
    page = r.get_data(as_text=True)
    urls = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert urls and all(not urlsplit(u).netloc and not u.startswith("//") for u in urls), urls
    code = re.sub(r"^\s*//.*$", "", page, flags=re.M)  # the template's comments cite swagger.io's docs
    assert not re.search(r"https?://", code), code
    csp = r.headers["Content-Security-Policy"]
    assert "default-src 'self'" in csp and "script-src 'self' 'sha256-" in csp and "https:" not in csp
    sums = vendored_sums()
    for name in ("swagger-ui-bundle.js", "swagger-ui-standalone-preset.js", "swagger-ui.css"):
        url = f"{SWAGGER_UI}/{name}"
        assert url in urls
        asset = client.get(url)
        assert asset.status_code == 200 and "immutable" in asset.headers["Cache-Control"]
        assert hashlib.sha256(asset.data).hexdigest() == sums[f"swagger-ui-{SWAGGER_UI_VERSION}/{name}"]
    assert (VENDOR / f"swagger-ui-{SWAGGER_UI_VERSION}" / "LICENSE").is_file()


def test_vendor_md_records_every_swagger_ui_file():
    sums = vendored_sums()
    folder = VENDOR / f"swagger-ui-{SWAGGER_UI_VERSION}"
    for path in sorted(folder.iterdir()):
        assert sums[f"{folder.name}/{path.name}"] == hashlib.sha256(path.read_bytes()).hexdigest(), path.name


@pytest.mark.slow
def test_swagger_ui_renders_in_a_browser_with_no_foreign_request(app):
    from tests.web.browser import CHROMIUM, CHROMIUM_ARGS, browser_missing

    reason = browser_missing()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright
    from werkzeug.serving import make_server

    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{server.server_port}"
    foreign, errors = [], []
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page()

            def route(r):
                if r.request.url.startswith(base):
                    r.continue_()
                else:
                    foreign.append(r.request.url)
                    r.abort()

            page.route("**/*", route)
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(base + "/api/v1/docs")
            page.wait_for_selector(".opblock-summary-path", timeout=30_000)
            paths = page.eval_on_selector_all(".opblock-summary-path", "els => els.map(e => e.textContent)")
            browser.close()
    finally:
        server.shutdown()
        thread.join(timeout=10)
    assert "/api/v1/measure/point" in "".join(paths) and len(paths) >= 20
    assert foreign == [] and errors == [], (foreign, errors)
