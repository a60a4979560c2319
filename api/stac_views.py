"""The STAC API at ``/stac`` (STAC API 1.0.0: core, collections, OGC API Features, item search).

Views only: ``mri3d.stac`` builds every document. The links are absolute, built from ``PUBLIC_URL`` when it
is set (``mri3d serve`` sets it), else from the request. The STAC API is described by the STAC
specification itself, not in mri3d's OpenAPI document (its routes are hidden there).
"""

from __future__ import annotations

from urllib.parse import urlencode as url_encode

from apiflask import APIBlueprint
from flask import current_app, request

from mri3d import stac
from mri3d.api.context import get_store
from mri3d.errors import InputError

bp = APIBlueprint("stac", __name__, url_prefix="/stac", tag="stac")
JSON = "application/json"


def base_url() -> str:
    public = current_app.config.get("PUBLIC_URL")
    root = request.url_root if public is None else (public or "/")
    return root.rstrip("/") + "/stac"


def respond(obj: dict, media_type: str = JSON):
    return current_app.response_class(current_app.json.dumps(obj), status=200, mimetype=media_type)


def _limit(value) -> int:
    if value is None:
        return stac.DEFAULT_LIMIT
    try:
        return int(value)
    except (TypeError, ValueError):
        raise InputError(f"must be an integer in [1, {stac.MAX_LIMIT}]", "limit") from None


def _query_args() -> dict:
    """GET search parameters as ``mri3d.stac.search`` takes them."""
    args = request.args
    known = {"bbox", "datetime", "intersects", "ids", "collections", "limit", "token"}
    unknown = sorted(set(args) - known)
    if unknown:
        raise InputError(f"unknown search parameter(s) {unknown}", unknown[0])
    intersects = args.get("intersects")
    if intersects is not None:
        import json

        try:
            intersects = json.loads(intersects)
        except ValueError:
            raise InputError("must be a GeoJSON geometry (JSON)", "intersects") from None
    return {"bbox": args.get("bbox"), "datetime_range": args.get("datetime"), "intersects": intersects,
            "ids": args.get("ids"), "collections": args.get("collections"), "limit": _limit(args.get("limit")),
            "token": args.get("token")}


def _with_next_link(page: dict, path: str, body: dict | None = None) -> dict:
    """Replace the search's bare next token by a link a client follows (GET: the URL; POST: the body)."""
    for link in page["links"]:
        if link.get("rel") == "next":
            token = link.pop("token")
            link.pop("offset", None)
            if body is None:
                args = {**request.args.to_dict(flat=True), "token": token}
                link["href"] = f"{base_url()}{path}?{url_encode(args)}"
            else:
                link.update(href=f"{base_url()}{path}", method="POST", body={**body, "token": token}, merge=False)
    page["links"].insert(0, {"rel": "self", "type": stac.GEOJSON, "href": request.url})
    return page


@bp.get("")
@bp.doc(hide=True)
def landing():
    doc = stac.landing(base_url())
    for name in get_store().drive_names():
        doc["links"].append({"rel": "child", "type": JSON, "href": f"{base_url()}/collections/{name}"})
    return respond(doc)


@bp.get("/conformance")
@bp.doc(hide=True)
def conformance():
    return respond({"conformsTo": stac.CONFORMANCE})


@bp.get("/collections")
@bp.doc(hide=True)
def collections():
    return respond(stac.collections(get_store(), base_url()))


@bp.get("/collections/<collection_id>")
@bp.doc(hide=True)
def collection(collection_id: str):
    return respond(stac.collection(get_store(), collection_id, base_url()))


@bp.get("/collections/<collection_id>/items")
@bp.doc(hide=True)
def items(collection_id: str):
    args = _query_args()
    named = args.pop("collections")
    if named is not None and [c for c in str(named).split(",") if c] != [collection_id]:
        raise InputError(f"can only name this collection ({collection_id!r}) here; use /stac/search",
                         "collections")
    page = stac.search(get_store(), base_url(), collection_id=collection_id, **args)
    return respond(_with_next_link(page, f"/collections/{collection_id}/items"), stac.GEOJSON)


@bp.get("/collections/<collection_id>/items/<item_id>")
@bp.doc(hide=True)
def item(collection_id: str, item_id: str):
    return respond(stac.get_item(get_store(), base_url(), collection_id, item_id), stac.GEOJSON)


@bp.get("/search")
@bp.doc(hide=True)
def search_get():
    page = stac.search(get_store(), base_url(), **_query_args())
    return respond(_with_next_link(page, "/search"), stac.GEOJSON)


@bp.post("/search")
@bp.doc(hide=True)
def search_post():
    body = request.get_json(silent=True)
    if not isinstance(body, dict):
        raise InputError("must be a JSON object of search parameters", "body")
    known = {"bbox", "datetime", "intersects", "ids", "collections", "limit", "token"}
    unknown = sorted(set(body) - known)
    if unknown:
        raise InputError(f"unknown search parameter(s) {unknown}", unknown[0])
    page = stac.search(get_store(), base_url(), bbox=body.get("bbox"), datetime_range=body.get("datetime"),
                       intersects=body.get("intersects"), ids=body.get("ids"), collections=body.get("collections"),
                       limit=body.get("limit", stac.DEFAULT_LIMIT), token=body.get("token"))
    return respond(_with_next_link(page, "/search", body={k: v for k, v in body.items() if k != "token"}),
                   stac.GEOJSON)
