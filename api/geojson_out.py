"""GeoJSON answers (``?format=geojson``): the response and its place in the OpenAPI document.

The conversion itself is :mod:`mri3d.geojson`; here it becomes an ``application/geo+json`` response written by
the app's strict JSON provider (no NaN or Infinity), and every operation that can answer GeoJSON declares
that media type for its 200 in the OpenAPI document, with the RFC 7946 schema of what it returns.
"""

from __future__ import annotations

from flask import current_app

from mri3d.api.schemas import GEOJSON_FEATURE, GEOJSON_FEATURE_COLLECTION
from mri3d.geojson import MEDIA_TYPE

OPERATIONS = {
    ("/api/v1/pairs", "get"): GEOJSON_FEATURE_COLLECTION,
    ("/api/v1/images", "get"): GEOJSON_FEATURE_COLLECTION,
    ("/api/v1/drives/{drive}/track", "get"): GEOJSON_FEATURE,
    ("/api/v1/measure/point", "post"): GEOJSON_FEATURE,
    ("/api/v1/measure/points", "post"): GEOJSON_FEATURE,
    ("/api/v1/measure/distance", "post"): GEOJSON_FEATURE,
    ("/api/v1/measure/polygon", "post"): GEOJSON_FEATURE,
    ("/api/v1/measure/monoplot", "post"): GEOJSON_FEATURE,
    ("/api/v1/relocalize", "post"): GEOJSON_FEATURE,
}
"""(path, method) -> the JSON Schema of its GeoJSON answer."""


def wants_geojson(query: dict | None) -> bool:
    return bool(query) and query.get("format") == "geojson"


def respond(obj: dict):
    """``obj`` (a GeoJSON dict) as an ``application/geo+json`` response."""
    return current_app.response_class(current_app.json.dumps(obj), status=200, mimetype=MEDIA_TYPE)


def declare(spec: dict) -> dict:
    """Add ``application/geo+json`` to the 200 answer of every operation in :data:`OPERATIONS`."""
    for (path, method), schema in OPERATIONS.items():
        operation = spec.get("paths", {}).get(path, {}).get(method)
        if operation is None:
            continue
        ok = operation.setdefault("responses", {}).setdefault("200", {"description": "Successful response"})
        ok.setdefault("content", {})[MEDIA_TYPE] = {"schema": schema}
    return spec
