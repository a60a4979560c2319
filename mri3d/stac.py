"""A STAC API (SpatioTemporal Asset Catalog, 1.0.0) over the stored images, for GIS clients.

One collection per drive (its extent from the stored camera positions and exposure times), one item per
stored image: the camera's projection centre as a 3D GeoJSON Point (lon, lat, ellipsoidal height),
``datetime`` from the exposure time (UTC; drives on another time scale give ``datetime`` null and the
time since their origin), the image file as the ``image`` asset with ``file:checksum`` (a multihash of its
SHA-256) and ``file:size``. The pose in the fields of the perspective-imagery extension:
``pers:perspective_center`` in ``pers:crs`` 4979 (lon, lat, ellipsoidal h) and ``pers:omega``/``phi``/
``kappa`` (degrees; photogrammetric angles of the camera in the project's ENU frame, as mri3d's
``attitude_deg`` gives them). mri3d's own fields, under the ``mri3d:`` prefix: ``mri3d:R_enu_from_cam``,
``mri3d:K`` (pixels), ``mri3d:dist``, ``mri3d:size_px``, ``mri3d:covariance`` (the 6x6 ENU pose covariance,
``mri3d:covariance_order``), ``mri3d:sigma_enu_m``, ``mri3d:frame_origin`` (the ENU frame), ``mri3d:pose_source``,
``mri3d:time_since_origin_s``, and for an image of a pair ``mri3d:pair_id``, ``mri3d:camera`` and
``mri3d:stereo_mate`` (the other image's item id, also a ``related`` link).

Search (``/stac/search``, GET or POST): ``bbox`` (4 or 6 numbers), ``datetime`` (an RFC 3339 instant or
an interval with open ends), ``intersects`` (a GeoJSON geometry, through shapely), ``ids``,
``collections``, ``limit`` (1-1000, default 10) and ``token`` (the next page, from the ``next`` link).
"""

from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np

from mri3d.catalog import COVARIANCE_ORDER, attitude_deg, project_frame
from mri3d.db.store import Store
from mri3d.errors import InputError, NotFoundError

STAC_VERSION = "1.0.0"
PERS_EXTENSION = "https://stac-extensions.github.io/perspective-imagery/v1.0.0/schema.json"
FILE_EXTENSION = "https://stac-extensions.github.io/file/v2.1.0/schema.json"
CONFORMANCE = [
    "https://api.stacspec.org/v1.0.0/core",
    "https://api.stacspec.org/v1.0.0/collections",
    "https://api.stacspec.org/v1.0.0/item-search",
    "https://api.stacspec.org/v1.0.0/ogcapi-features",
    "http://www.opengis.net/spec/ogcapi-features-1/1.0/conf/core",
    "http://www.opengis.net/spec/ogcapi-features-1/1.0/conf/geojson",
]
DEFAULT_LIMIT, MAX_LIMIT = 10, 1000
GEOJSON = "application/geo+json"


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, tz=timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")


def _absolute_s(row: dict) -> float | None:
    return row["time_origin_s"] + row["t_s"] if row.get("time_scale") == "unix_utc" else None


def item_id(image_id: int) -> str:
    return f"image-{image_id}"


def _image_id(text: str) -> int | None:
    if isinstance(text, str) and text.startswith("image-") and text[6:].isdigit() and len(text) < 26:
        return int(text[6:])
    return None


def item(store: Store, row: dict, base: str, mates: dict[int, tuple[int, int, str]], frame=None) -> dict:
    """The STAC item of one image row (``store.get_image``); ``mates``: image id -> (pair id, mate, camera);
    ``frame``: the row's project frame when the caller has it."""
    frame = frame or project_frame(store, row["project_id"])
    T = np.array(row["T_enu_from_cam"])
    cov = np.array(row["pose_covariance"])
    att = attitude_deg(T[:3, :3])
    t = _absolute_s(row)
    position = [row["lon_deg"], row["lat_deg"], row["h_m"]]
    drive = row["drive_name"]
    props = {
        "datetime": _iso(t) if t is not None else None,
        "pers:perspective_center": position, "pers:crs": 4979,
        "pers:omega": att["omega"], "pers:phi": att["phi"], "pers:kappa": att["kappa"],
        "mri3d:R_enu_from_cam": T[:3, :3].tolist(), "mri3d:K": row["K"], "mri3d:dist": row["dist"],
        "mri3d:size_px": [row["width_px"], row["height_px"]], "mri3d:rectified": bool(row["rectified"]),
        "mri3d:covariance": cov.tolist(), "mri3d:covariance_order": COVARIANCE_ORDER,
        "mri3d:sigma_enu_m": np.sqrt(np.diag(cov)[:3]).tolist(), "mri3d:pose_source": row["pose_source"],
        "mri3d:frame_origin": {"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg, "h_m": frame.h_m},
        "mri3d:time_since_origin_s": row["t_s"], "mri3d:time_scale": row["time_scale"],
        "mri3d:image_id": row["id"],
    }
    if t is None:
        props["start_datetime"] = props["end_datetime"] = None
    links = [{"rel": "self", "type": GEOJSON, "href": f"{base}/collections/{drive}/items/{item_id(row['id'])}"},
             {"rel": "collection", "type": "application/json", "href": f"{base}/collections/{drive}"},
             {"rel": "parent", "type": "application/json", "href": f"{base}/collections/{drive}"},
             {"rel": "root", "type": "application/json", "href": base}]
    if row["id"] in mates:
        pair_id, mate, camera = mates[row["id"]]
        props.update({"mri3d:pair_id": pair_id, "mri3d:camera": camera, "mri3d:stereo_mate": item_id(mate)})
        links.append({"rel": "related", "type": GEOJSON, "title": "the other image of the stereo pair",
                      "href": f"{base}/collections/{drive}/items/{item_id(mate)}"})
    return {
        "type": "Feature", "stac_version": STAC_VERSION, "stac_extensions": [PERS_EXTENSION, FILE_EXTENSION],
        "id": item_id(row["id"]), "collection": drive,
        "geometry": {"type": "Point", "coordinates": position},
        "bbox": position + position, "properties": props, "links": links,
        "assets": {"image": {"href": f"{base.rsplit('/stac', 1)[0]}/api/v1/images/{row['id']}/file",
                             "type": row["media_type"], "roles": ["data"], "title": "the image as ingested",
                             "file:checksum": "1220" + row["blob_sha256"], "file:size": row["size_bytes"]}},
    }


def _mates(store: Store, drive_id: int) -> dict[int, tuple[int, int, str]]:
    out = {}
    for pair in store.pair_ids(drive_id):
        out[pair["left_image_id"]] = (pair["id"], pair["right_image_id"], "left")
        out[pair["right_image_id"]] = (pair["id"], pair["left_image_id"], "right")
    return out


def landing(base: str) -> dict:
    return {"type": "Catalog", "stac_version": STAC_VERSION, "id": "mri3d", "title": "mri3d",
            "description": "Georeferenced stereo images of mobile mapping drives: one collection per drive, one "
                           "item per stored image with its pose and covariance.",
            "conformsTo": CONFORMANCE,
            "links": [{"rel": "self", "type": "application/json", "href": base},
                      {"rel": "root", "type": "application/json", "href": base},
                      {"rel": "conformance", "type": "application/json", "href": f"{base}/conformance"},
                      {"rel": "data", "type": "application/json", "href": f"{base}/collections"},
                      {"rel": "search", "type": GEOJSON, "href": f"{base}/search", "method": "GET"},
                      {"rel": "search", "type": GEOJSON, "href": f"{base}/search", "method": "POST"}]}


def collection(store: Store, name: str, base: str) -> dict:
    drive = store.find_drive(name)
    if drive is None:
        raise NotFoundError(f"no collection {name!r}", "collection_id")
    rows = store.image_ids(drive["id"])
    times = [r["t_s"] for r in rows]
    meta = store.get_images([rows[0]["id"]])[0] if rows else None
    start = end = None
    if meta is not None and meta["time_scale"] == "unix_utc":
        start, end = _iso(meta["time_origin_s"] + min(times)), _iso(meta["time_origin_s"] + max(times))
    bbox = ([min(r["lon_deg"] for r in rows), min(r["lat_deg"] for r in rows), min(r["h_m"] for r in rows),
             max(r["lon_deg"] for r in rows), max(r["lat_deg"] for r in rows), max(r["h_m"] for r in rows)]
            if rows else [-180, -90, 180, 90])
    href = f"{base}/collections/{drive['name']}"
    return {"type": "Collection", "stac_version": STAC_VERSION, "stac_extensions": [], "id": drive["name"],
            "title": drive["name"], "description": f"The stored images of drive {drive['name']}: {len(rows)} images.",
            "license": "other", "extent": {"spatial": {"bbox": [bbox]}, "temporal": {"interval": [[start, end]]}},
            "summaries": {"mri3d:images": [len(rows)]},
            "links": [{"rel": "self", "type": "application/json", "href": href},
                      {"rel": "root", "type": "application/json", "href": base},
                      {"rel": "parent", "type": "application/json", "href": base},
                      {"rel": "items", "type": GEOJSON, "href": f"{href}/items"}]}


def collections(store: Store, base: str) -> dict:
    return {"collections": [collection(store, name, base) for name in store.drive_names()],
            "links": [{"rel": "self", "type": "application/json", "href": f"{base}/collections"},
                      {"rel": "root", "type": "application/json", "href": base}]}


# ---- search --------------------------------------------------------------------------------


def parse_datetime(text: str | None) -> tuple[float, float] | None:
    """(start, end) Unix seconds of an RFC 3339 instant or interval ('a/b', open ends '..' or '')."""
    if text is None:
        return None
    parts = str(text).split("/")
    if len(parts) > 2:
        raise InputError("must be an RFC 3339 date-time or an interval start/end", "datetime")

    def one(p: str, default: float) -> float:
        if p in ("", ".."):
            return default
        try:
            value = datetime.fromisoformat(p.replace("Z", "+00:00").replace("z", "+00:00"))
        except ValueError:
            raise InputError(f"{p!r} is not an RFC 3339 date-time", "datetime") from None
        if value.tzinfo is None:
            raise InputError(f"{p!r} has no time zone (RFC 3339 needs one, e.g. Z)", "datetime")
        return value.timestamp()

    if len(parts) == 1:
        t = one(parts[0], math.nan)
        if math.isnan(t):
            raise InputError("an instant cannot be open", "datetime")
        return t, t
    start, end = one(parts[0], -math.inf), one(parts[1], math.inf)
    if start > end:
        raise InputError("the interval's start is after its end", "datetime")
    return start, end


def parse_bbox(values) -> tuple[float, float, float, float] | None:
    if values is None:
        return None
    if isinstance(values, str):
        try:
            values = [float(v) for v in values.split(",")]
        except ValueError:
            raise InputError("must be 4 or 6 comma-separated numbers", "bbox") from None
    if not isinstance(values, list) or len(values) not in (4, 6) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise InputError("must be 4 or 6 numbers: min lon, min lat, [min h,] max lon, max lat[, max h]", "bbox")
    w, s, e, n = (values[0], values[1], values[2], values[3]) if len(values) == 4 else \
        (values[0], values[1], values[3], values[4])
    if not (-180 <= w <= e <= 180 and -90 <= s <= n <= 90):
        raise InputError("must be within [-180, 180] x [-90, 90] with min <= max (no antimeridian crossing)", "bbox")
    return w, s, e, n


def _geometry(obj):
    if obj is None:
        return None
    import shapely.geometry

    try:
        geom = shapely.geometry.shape(obj)
    except Exception as exc:  # shapely raises several types for a malformed GeoJSON geometry
        raise InputError(f"must be a GeoJSON geometry: {exc}", "intersects") from None
    if geom.is_empty or not geom.is_valid:
        raise InputError("must be a valid, non-empty GeoJSON geometry", "intersects")
    return geom


def _names(values, field: str) -> list[str] | None:
    if values is None:
        return None
    if isinstance(values, str):
        values = [v for v in values.split(",") if v]
    if not isinstance(values, list) or not all(isinstance(v, str) for v in values) or len(values) > 10_000:
        raise InputError("must be a list of strings", field)
    return values


def search(store: Store, base: str, bbox=None, datetime_range=None, intersects=None, ids=None, collections=None,
           limit=DEFAULT_LIMIT, token=None, collection_id: str | None = None) -> dict:
    """Items matching every filter given, in collection then image id order, as a STAC ItemCollection page."""
    box = parse_bbox(bbox)
    when = parse_datetime(datetime_range)
    geom = _geometry(intersects)
    wanted_ids = _names(ids, "ids")
    wanted = _names(collections, "collections")
    if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_LIMIT:
        raise InputError(f"must be an integer in [1, {MAX_LIMIT}]", "limit")
    offset = 0
    if token is not None:
        if not (isinstance(token, str) and token.isdigit() and len(token) < 19):
            raise InputError("must be the token of a next link", "token")
        offset = int(token)
    drives = [store.find_drive(n) for n in (wanted if wanted is not None else store.drive_names())]
    if collection_id is not None:
        drives = [store.find_drive(collection_id)]
        if drives[0] is None:
            raise NotFoundError(f"no collection {collection_id!r}", "collection_id")
    image_ids = None if wanted_ids is None else {i for i in map(_image_id, wanted_ids) if i is not None}
    matches = []
    for drive in drives:
        if drive is None:
            continue
        rows = store.image_ids(drive["id"], None if box is None else (box[1], box[0], box[3], box[2]))
        if box is not None:
            rows = [r for r in rows if box[0] <= r["lon_deg"] <= box[2] and box[1] <= r["lat_deg"] <= box[3]]
        if image_ids is not None:
            rows = [r for r in rows if r["id"] in image_ids]
        if geom is not None:
            import shapely

            rows = [r for r in rows if geom.intersects(shapely.Point(r["lon_deg"], r["lat_deg"]))]
        if when is not None and rows:
            meta = store.get_images([rows[0]["id"]])[0]
            if meta["time_scale"] != "unix_utc":
                rows = []
            else:
                rows = [r for r in rows if when[0] <= meta["time_origin_s"] + r["t_s"] <= when[1]]
        matches += [(drive, r) for r in rows]
    page = matches[offset:offset + limit]
    features = []
    mates_by_drive: dict[int, dict] = {}
    frames: dict = {}
    full = {r["id"]: r for r in store.get_images([r["id"] for _, r in page])}
    for drive, r in page:
        if drive["id"] not in mates_by_drive:
            mates_by_drive[drive["id"]] = _mates(store, drive["id"])
        row = full[r["id"]]
        if row["project_id"] not in frames:
            frames[row["project_id"]] = project_frame(store, row["project_id"])
        features.append(item(store, row, base, mates_by_drive[drive["id"]], frames[row["project_id"]]))
    out = {"type": "FeatureCollection", "features": features, "numberMatched": len(matches),
           "numberReturned": len(features), "links": [{"rel": "root", "type": "application/json", "href": base}]}
    if offset + limit < len(matches):
        out["links"].append({"rel": "next", "type": GEOJSON, "token": str(offset + limit),
                             "offset": offset + limit})
    return out


def get_item(store: Store, base: str, collection_id: str, item_name: str) -> dict:
    """One item of a collection by its id (``image-N``)."""
    drive = store.find_drive(collection_id)
    image_id = _image_id(item_name)
    if drive is None:
        raise NotFoundError(f"no collection {collection_id!r}", "collection_id")
    rows = store.get_images([image_id]) if image_id is not None else []
    if not rows or rows[0]["drive_id"] != drive["id"]:
        raise NotFoundError(f"no item {item_name!r} in collection {collection_id!r}", "item_id")
    return item(store, rows[0], base, _mates(store, drive["id"]))
