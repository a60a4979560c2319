"""The measuring page (issue 13): ``/`` and its static files under ``/web/`` (``api/web/``).

Everything the page needs is served from here, so it works with no network:
the script, the styles and the vendored map library (``api/web/vendor/``,
see VENDOR.md). A basemap is off unless ``BASEMAP_URL`` (app config) or
``$MRI3D_BASEMAP_URL`` names a tile URL template such as
``https://tile.openstreetmap.org/{z}/{x}/{y}.png`` (with ``BASEMAP_ATTRIBUTION``
/ ``$MRI3D_BASEMAP_ATTRIBUTION``); the Content-Security-Policy then allows that
one origin for images, and nothing else.

Caching: the page and its own files are ``no-cache`` with an ETag (revalidated,
answered 304 when unchanged); the vendored files sit under a versioned path and
are immutable for a year.

Swagger UI (``/api/v1/docs``, APIFlask's page) loads the vendored
swagger-ui-dist (``SWAGGER_UI_VERSION``) from here too, not from a CDN: the
blueprint points APIFlask's ``SWAGGER_UI_*`` settings at ``/web/vendor/`` when
it is registered (unless the app config names other URLs), turns off the
online validator badge, and serves the page with a Content-Security-Policy that
allows its own origin only, plus the page's one inline script by its hash.
"""

from __future__ import annotations

import base64
import hashlib
import html
import os
import re
from pathlib import Path
from urllib.parse import urlsplit

from apiflask import APIBlueprint
from flask import Response, abort, current_app, request, send_from_directory

WEB_DIR = Path(__file__).resolve().parent / "web"
VENDOR_MAX_AGE_S = 365 * 24 * 3600

MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".map": "application/json; charset=utf-8",
    ".json": "application/json; charset=utf-8",
    ".md": "text/markdown; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}
BASEMAP_PLACEHOLDER = 'data-basemap=""'

bp = APIBlueprint("web", __name__, enable_openapi=False)
SWAGGER_UI_VERSION = "5.36.0"
SWAGGER_UI = f"/web/vendor/swagger-ui-{SWAGGER_UI_VERSION}"
SWAGGER_UI_SETTINGS = {
    "SWAGGER_UI_BUNDLE_JS": f"{SWAGGER_UI}/swagger-ui-bundle.js",
    "SWAGGER_UI_STANDALONE_PRESET_JS": f"{SWAGGER_UI}/swagger-ui-standalone-preset.js",
    "SWAGGER_UI_CSS": f"{SWAGGER_UI}/swagger-ui.css",
    "DOCS_FAVICON": "/favicon.ico",
}
INLINE_SCRIPT = re.compile(rb"<script>(.*?)</script>", re.S)


@bp.record_once
def _local_swagger_ui(state) -> None:
    """Point APIFlask's Swagger UI at the vendored files (settings still at APIFlask's CDN defaults only)."""
    config = state.app.config
    for key, url in SWAGGER_UI_SETTINGS.items():
        if str(config.get(key, "")).startswith(("http://", "https://")) or not config.get(key):
            config[key] = url
    config["SWAGGER_UI_CONFIG"] = {"validatorUrl": None, **(config.get("SWAGGER_UI_CONFIG") or {})}


@bp.after_app_request
def _secure_docs(response: Response) -> Response:
    """The Swagger UI page: this origin only; its inline start-up script allowed by its SHA-256."""
    if request.endpoint != "openapi.docs" or response.status_code != 200:
        return response
    hashes = " ".join("'sha256-" + base64.b64encode(hashlib.sha256(m).digest()).decode() + "'"
                      for m in INLINE_SCRIPT.findall(response.get_data()))
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "no-referrer"
    response.headers["Content-Security-Policy"] = (
        f"default-src 'self'; script-src 'self' {hashes}; style-src 'self' 'unsafe-inline'; "
        "img-src 'self' data:; connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; "
        "frame-ancestors 'self'; form-action 'self'")
    return response


def basemap() -> tuple[str, str]:
    """The configured tile URL template and its attribution ('' when there is no basemap)."""
    url = current_app.config.get("BASEMAP_URL") or os.environ.get("MRI3D_BASEMAP_URL") or ""
    attribution = (current_app.config.get("BASEMAP_ATTRIBUTION") or os.environ.get("MRI3D_BASEMAP_ATTRIBUTION")
                   or "")
    return url, attribution


def content_security_policy(tile_url: str) -> str:
    img = "'self' data: blob:"
    if tile_url:
        parts = urlsplit(tile_url.replace("{s}", "a"))
        if parts.scheme in ("http", "https") and parts.netloc:
            host = parts.netloc if "{s}" not in tile_url else "*." + parts.netloc.split(".", 1)[-1]
            img += f" {parts.scheme}://{host}"
    return ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
            f"img-src {img}; connect-src 'self'; font-src 'self'; object-src 'none'; base-uri 'none'; "
            "frame-ancestors 'self'; form-action 'self'")


def secured(response: Response, tile_url: str = "") -> Response:
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Content-Security-Policy"] = content_security_policy(tile_url)
    response.headers["Referrer-Policy"] = "no-referrer"
    return response


@bp.get("/")
def index():
    """The page; the basemap setting is written into it (empty: no basemap)."""
    tile_url, attribution = basemap()
    text = (WEB_DIR / "index.html").read_text(encoding="utf-8")
    text = text.replace(BASEMAP_PLACEHOLDER, f'data-basemap="{html.escape(tile_url, quote=True)}" '
                                             f'data-basemap-attribution="{html.escape(attribution, quote=True)}"')
    response = Response(text, mimetype="text/html")
    response.headers["Content-Type"] = MEDIA_TYPES[".html"]
    response.cache_control.no_cache = True
    response.add_etag()
    response.make_conditional(request)
    return secured(response, tile_url)


@bp.get("/web/<path:path>")
def static_file(path: str):
    """A file of ``api/web/`` with its media type; unknown kinds and missing files are 404."""
    media_type = MEDIA_TYPES.get(Path(path).suffix.lower())
    if media_type is None or path.startswith(".") or "/." in path:
        abort(404)
    vendored = path.startswith("vendor/")
    response = send_from_directory(WEB_DIR, path, mimetype=media_type.split(";")[0], conditional=True,
                                   etag=True, max_age=VENDOR_MAX_AGE_S if vendored else None)
    response.headers["Content-Type"] = media_type
    if vendored:
        response.cache_control.public = True
        response.cache_control.immutable = True
    else:
        response.cache_control.no_cache = True
        response.cache_control.max_age = None
    return secured(response)


@bp.get("/favicon.ico")
def favicon():
    response = send_from_directory(WEB_DIR, "favicon.svg", mimetype="image/svg+xml", conditional=True)
    response.cache_control.no_cache = True
    return secured(response)
