"""The HTTP API: an APIFlask application factory and the ``/api/v1`` blueprint.

Views parse and validate the request, call one ``mri3d.catalog`` function and
serialise its dict; there is no math and no SQL here. The store comes from
``mri3d.api.context`` (an SQLite store per server thread, a pooled PostgreSQL
store per request). Errors are RFC 9457 problem+json (``mri3d.api.problems``).
Heavy endpoints (audits, relocalisation) run in a bounded, niced process pool
(``mri3d.api.heavy``).

Config: ``DB_PATH`` (path or ``postgresql://`` URL; default ``$MRI3D_DB``, else
``./mri3d.sqlite``), ``IMAGES_DIR`` (default ``$MRI3D_IMAGES_DIR``, else None:
SQLite's folder beside the file), ``MAX_CONTENT_LENGTH`` (bytes, default 32 MiB),
``PUBLIC_URL`` (the origin clients use, ``https://host[:port]``, for the ``next``
links; ``""``: links relative to the server's root; None (the library default,
for tests and embedding): from the request's Host header, which a client
controls -- ``mri3d serve`` never leaves it None), the heavy pool's
``HEAVY_PROCESSES`` / ``HEAVY_QUEUE`` / ``HEAVY_TIMEOUT_S`` / ``HEAVY_NICE`` /
``AUDIT_CACHE_DIR`` (``mri3d.api.heavy``), ``PROXY_HOPS`` and
``FORWARDED_ALLOW_IPS`` (X-Forwarded-* trusted from those peers only; 0 hops:
never). Every response names the worker process that answered it in
``X-Mri3d-Worker`` (its pid).
"""

from __future__ import annotations

import os
from importlib.metadata import version

from apiflask import APIBlueprint, APIFlask
from flask import current_app, request, send_file, url_for
from marshmallow import RAISE

from mri3d import catalog, geojson
from mri3d.api import (audit_views, auth, geojson_out, heavy, measure_views, pose_views, problems,
                       relocalize_views, stac_views, terrain_views, web_views)
from mri3d.api.context import close_store, discard_thread_store, get_store, stored_id
from mri3d.api.proxy import TrustedProxyFix
from mri3d.api.schemas import CrsQuery, Health, Image, ImagePage, ImagesQuery, Pair, PairPage, PairsQuery, Problem
from mri3d.errors import InputError
from mri3d.measure import visibility
from mri3d.errors import StorageError

IMMUTABLE_MAX_AGE_S = 365 * 24 * 3600

CONVENTIONS = """\
A database of georeferenced stereo pairs (mri3d).

**Units.** Angles in degrees, lengths in metres, times in seconds; the unit is
in every field name (`lat_deg`, `h_m`, `since_origin_s`, `size_px`). Heights are
ellipsoidal (WGS 84), not above sea level.

**Frames.** `geodetic`: WGS 84 latitude, longitude, ellipsoidal height
(EPSG:4979); query parameters and JSON give latitude first, except `bbox`,
which is GeoJSON order (longitude first). `ecef`: Earth-centred Earth-fixed
(EPSG:4978). `enu`: the project's local east-north-up tangent plane.
`cam`: OpenCV camera axes, x right, y down, z forward (the optical axis).
Transforms are named `<dst>_from_<src>`: x_enu = R_enu_from_cam @ x_cam + t.
Attitudes are given as roll/pitch/yaw of the camera's forward axis and as
photogrammetric omega/phi/kappa.

**Pixels.** (u, v) = (column, row); the centre of the top-left pixel is (0, 0)
(OpenCV); `size_px` is [width, height].

**Uncertainty.** Each pose carries a 6x6 covariance in ENU (metres, radians)
and the 1-sigma values derived from it.

**Errors.** Every error is RFC 9457 `application/problem+json` with `type`,
`title`, `status`, `detail`, `instance`; input errors name the `field` and list
`invalid_params`. 400: bad input (malformed or out of range); 404: unknown id,
drive or route; 405: wrong method; 413: body too large; 422: a datum or
geometric answer mri3d refuses; 503: storage unavailable; 500: unexpected
(logged, never with a traceback).
"""

bp = APIBlueprint("api", __name__, url_prefix="/api/v1", tag="mri3d")


def listing(list_fn, query: dict, kind: str):
    """One page of ``list_fn`` (a catalog listing) for the parsed query, with its ``next`` link; a GeoJSON
    FeatureCollection with ``format=geojson``."""
    q = catalog.PairQuery(near=query.get("near"), radius_m=query.get("radius_m"), bbox=query.get("bbox"),
                          drive=query.get("drive"), limit=query["limit"], offset=query["offset"])
    page = list_fn(get_store(), q)
    page = {**page, "next": next_page_url(page)}
    return geojson_out.respond(geojson.listing(page, kind)) if geojson_out.wants_geojson(query) else page


def next_page_url(page: dict) -> str | None:
    """The absolute URL of the page after ``page`` with the request's filters, or None."""
    offset = page["offset"] + page["limit"]
    if offset >= page["total"]:
        return None
    args = request.args.to_dict(flat=True)
    args.update(offset=offset, limit=page["limit"])
    public_url = current_app.config.get("PUBLIC_URL")
    if public_url is None:
        return url_for(request.endpoint, _external=True, **args)
    return public_url.rstrip("/") + url_for(request.endpoint, _external=False, **args)


@bp.get("/pairs")
@bp.input(PairsQuery, location="query", arg_name="query", unknown=RAISE)
@bp.output(PairPage)
@bp.doc(summary="List stored pairs", responses={404: "Unknown drive"}, description="""\
Stored stereo pairs in id order (nearest first with `near`), optionally filtered by a circle (`near` +
`radius_m`, geodesic distance on WGS 84), a box (`bbox`, GeoJSON lon/lat order)
and a drive. A pair's position is its left camera's projection centre
(WGS 84 degrees). With `near`, each item also has `distance_m`. Pages hold at
most `limit` items; `next` is the URL of the following page (null on the
last). Unknown query parameters are refused (400) rather than ignored.""")
def list_pairs(query):
    return listing(catalog.list_pairs, query, "pair")


@bp.get("/pairs/<int:pair_id>")
@bp.output(Pair)
@bp.doc(summary="One stereo pair with both camera poses", description="""\
Both cameras of the pair: intrinsics `K` (pixels; (u, v) = (column, row),
centre of the top-left pixel at (0, 0)), position in WGS 84 degrees and
ellipsoidal metres, ECEF (EPSG:4978) and local ENU metres, the rotation
`R_enu_from_cam` from OpenCV camera axes (x right, y down, z forward) to ENU,
attitude in degrees (roll/pitch/yaw and omega/phi/kappa), the 6x6 ENU pose
covariance (metres, radians) and its sigmas (metres, degrees).""")
@bp.input(CrsQuery, location="query", arg_name="query", unknown=RAISE)
def get_pair(pair_id: int, query):
    return catalog.pair_json(get_store(), stored_id(pair_id, "pair_id"), crs=query.get("crs"))


@bp.get("/images/<int:image_id>")
@bp.output(Image)
@bp.doc(summary="One stored image and its pose", description="One camera of a pair, as in `GET /pairs/{pair_id}`.")
@bp.input(CrsQuery, location="query", arg_name="query", unknown=RAISE)
def get_image(image_id: int, query):
    return catalog.image_json(get_store(), stored_id(image_id, "image_id"), crs=query.get("crs"))


@bp.get("/images")
@bp.input(ImagesQuery, location="query", arg_name="query", unknown=RAISE)
@bp.output(ImagePage)
@bp.doc(summary="List stored images", responses={404: "Unknown drive"}, description="""\
Every stored image (of a pair or not), filtered and paginated exactly like
`GET /pairs`: a circle (`near` + `radius_m`), a box (`bbox`, lon/lat order), a
drive. The position is the camera's projection centre. Each item also has
what a map needs to draw the camera without one request per image: the pose's
source (`direct`, `imported`, `resection`, `adjusted`), the yaw of the
optical axis, the ENU position sigmas and the east/north covariance block.

With `sees=LAT,LON,H`: only the images whose camera sees that point (in front, within `max_range_m`,
inside the image; occlusion is not known), each with the point's raw pixel `px`, `range_m`, `depth_m`,
and `predicted`, the precision a measurement in its pair would have there (the intersection of the
exact projections with 0.5 px of image noise and the pair's pose covariance: `sigma_enu_m`,
`sigma_image_only_enu_m`, `sigma_3d_m`, `dop`, `intersection_angle_deg`; null when the pair's other
camera does not see the point). Best first: by `predicted.sigma_3d_m`, then by range.""")
def list_images(query):
    if query.get("sees") is None:
        if query.get("max_range_m") is not None:
            raise InputError("goes with sees", "max_range_m")
        return listing(catalog.list_images, query, "image")
    if query.get("near") is not None or query.get("bbox") is not None:
        raise InputError("sees cannot be combined with near or bbox (max_range_m bounds the search)", "sees")
    lat, lon, h = query["sees"]
    page = visibility.images_seeing(get_store(), lat, lon, h, query.get("max_range_m") or visibility.DEFAULT_RANGE_M,
                                    query.get("drive"), query["limit"], query["offset"])
    page = {**page, "next": next_page_url(page)}
    return geojson_out.respond(geojson.listing(page, "image")) if geojson_out.wants_geojson(query) else page


@bp.get("/drives/<drive>/track")
@bp.doc(summary="A drive's track as GeoJSON", responses={404: "Unknown drive"}, description="""\
An RFC 7946 Feature (`application/geo+json`): a LineString through the projection centre of each
exposure's first camera (a pair's left image; an image of no pair, itself) in time order, positions
[lon, lat, ellipsoidal height] (WGS 84 degrees, metres). `properties` hold the drive's name and id, the
image and pair ids and times of the exposures in the same order and the horizontal geodesic length
(`length_horizontal_m`). A drive of one exposure is a Point; of none, a null geometry.""")
def drive_track(drive: str):
    return geojson_out.respond(geojson.track(catalog.drive_track(get_store(), drive)))


@bp.get("/images/<int:image_id>/file")
@bp.doc(summary="The stored image file", description="""\
The file as ingested, with its media type. The ETag is the file's SHA-256
(content-addressed storage), so the response is cacheable as immutable and
`If-None-Match` is answered with 304.""", responses={
    200: {"description": "The image file.",
          "content": {m: {"schema": {"type": "string", "format": "binary"}}
                      for m in ("image/png", "image/jpeg", "image/tiff")}},
    304: {"description": "Not modified (If-None-Match matched the ETag); no body."},
    503: "The file is missing from the image store."})
def get_image_file(image_id: int):
    path, media_type, sha256 = catalog.image_file(get_store(), stored_id(image_id, "image_id"))
    try:
        response = send_file(path, mimetype=media_type, etag=sha256, conditional=True,
                             max_age=IMMUTABLE_MAX_AGE_S, download_name=f"image-{image_id}{path.suffix}")
    except FileNotFoundError as exc:
        raise StorageError(f"image {image_id}: stored file {path} is missing") from exc
    response.cache_control.immutable = True
    return response


@bp.get("/health")
@bp.output(Health)
@bp.doc(summary="Liveness and row counts", responses={503: "The database cannot be opened."})
def health():
    return {"status": "ok", "version": current_app.version, "counts": catalog.counts(get_store())}


def create_app(test_config: dict | None = None) -> APIFlask:
    """The mri3d API application; ``test_config`` overrides the defaults."""
    app = APIFlask(__name__, title="mri3d", version=version("mri3d"), spec_path="/api/v1/openapi.json",
                   docs_path="/api/v1/docs", static_folder=None)
    app.description = CONVENTIONS
    app.config.from_mapping(
        DB_PATH=os.environ.get("MRI3D_DB", "mri3d.sqlite"),
        IMAGES_DIR=os.environ.get("MRI3D_IMAGES_DIR") or None,
        PUBLIC_URL=None,
        PROXY_HOPS=0,
        FORWARDED_ALLOW_IPS="127.0.0.1,::1",
        MAX_CONTENT_LENGTH=32 * 1024 * 1024,
        REQUIRE_TOKEN_FOR_READS=False,  # mri3d.api.auth: reads need a live token when true
        VALIDATION_ERROR_STATUS_CODE=400,
        VALIDATION_ERROR_DESCRIPTION="Invalid input",
        VALIDATION_ERROR_SCHEMA=Problem,
        HTTP_ERROR_SCHEMA=Problem,
    )
    if test_config:
        app.config.from_mapping(test_config)
    app.register_blueprint(bp)
    app.register_blueprint(measure_views.bp)
    app.register_blueprint(measure_views.accuracy_bp)
    app.register_blueprint(audit_views.bp)
    app.register_blueprint(terrain_views.bp)
    app.register_blueprint(relocalize_views.bp)
    app.register_blueprint(web_views.bp)
    app.register_blueprint(pose_views.bp)
    app.register_blueprint(stac_views.bp)
    app.teardown_appcontext(close_store)
    problems.register(app)
    auth.register(app)  # bearer tokens before every request; the security scheme in the OpenAPI document
    earlier = app.spec_callback  # APIFlask keeps one spec processor: chain the GeoJSON media types after the others
    app.spec_processor(lambda spec: geojson_out.declare(earlier(spec) if earlier else spec))
    heavy.register(app, create_app)
    app.after_request(_after_request)
    if app.config["PROXY_HOPS"]:
        app.wsgi_app = TrustedProxyFix(app.wsgi_app, app.config["PROXY_HOPS"], app.config["FORWARDED_ALLOW_IPS"])
    return app


def _after_request(response):
    """Name the worker process; a storage failure drops this thread's store (reopened by the next request)."""
    response.headers["X-Mri3d-Worker"] = str(os.getpid())
    if (response.status_code == 503 and response.mimetype == problems.MEDIA_TYPE
            and b"storage-unavailable" in response.get_data()):
        discard_thread_store()
    return response
