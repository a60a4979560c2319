"""GeoJSON (RFC 7946) views of mri3d's answers, for a GIS: lists, a drive's track, measurements, relocalisations.

Positions are ``[longitude, latitude, height]``: WGS 84 degrees, longitude first, and the height in metres
above the WGS 84 ellipsoid, which is what RFC 7946 section 4 asks for and what mri3d's ``h_m`` is. There is
no ``crs`` member (RFC 7946 removed it; a foreign CRS would break every reader). Polygon rings are closed and
counter-clockwise seen from above (the right-hand rule of section 3.1.6). Everything else an answer holds
(sigmas, covariances, DOP, ids, times) goes into the Feature's ``properties`` unchanged, so nothing is lost
against the JSON answer. Functions take the dicts the JSON API returns and return plain dicts.
"""

from __future__ import annotations

MEDIA_TYPE = "application/geo+json"


def position(lon_deg: float, lat_deg: float, h_m: float | None = None) -> list[float]:
    """An RFC 7946 position: [lon, lat] or [lon, lat, ellipsoidal height]."""
    return [float(lon_deg), float(lat_deg)] + ([] if h_m is None else [float(h_m)])


def geodetic_position(p: dict) -> list[float]:
    """The position of a dict with ``lat_deg``, ``lon_deg`` and optionally ``h_m`` (mri3d's field names)."""
    return position(p["lon_deg"], p["lat_deg"], p.get("h_m"))


def feature(geometry: dict | None, properties: dict, feature_id: int | str | None = None) -> dict:
    out = {"type": "Feature", "geometry": geometry, "properties": properties}
    if feature_id is not None:
        out["id"] = feature_id
    return out


def point_geometry(p: dict) -> dict:
    return {"type": "Point", "coordinates": geodetic_position(p)}


def listing(page: dict, kind: str) -> dict:
    """A page of ``GET /pairs`` or ``GET /images`` as a FeatureCollection of camera positions (Points).

    Each item becomes a Feature with its id, its position as the geometry and every other field in
    ``properties`` (plus ``kind``: "pair" or "image"). The page itself is described by the foreign members
    of OGC API Features: ``numberMatched`` (all matches), ``numberReturned`` and ``links`` (``next``).
    """
    features = []
    for item in page["items"]:
        props = {k: v for k, v in item.items() if k not in ("lat_deg", "lon_deg", "h_m")}
        props["kind"] = kind
        geometry = point_geometry(item) if item.get("lat_deg") is not None else None
        features.append(feature(geometry, props, item["id"]))
    links = [{"rel": "next", "type": MEDIA_TYPE, "href": page["next"]}] if page.get("next") else []
    return {"type": "FeatureCollection", "features": features, "numberMatched": page["total"],
            "numberReturned": len(features), "links": links}


def track(track: dict) -> dict:
    """A drive's track (``mri3d.catalog.drive_track``) as one Feature: a LineString through the exposures in
    time order (a Point for a single exposure, null geometry for none), with the exposures' ids and times."""
    points = track["points"]
    coordinates = [geodetic_position(p) for p in points]
    if len(coordinates) >= 2:
        geometry = {"type": "LineString", "coordinates": coordinates}
    elif coordinates:
        geometry = {"type": "Point", "coordinates": coordinates[0]}
    else:
        geometry = None
    props = {"drive": track["drive"], "drive_id": track["drive_id"], "exposures": len(points),
             "image_ids": [p["image_id"] for p in points], "pair_ids": [p["pair_id"] for p in points],
             "time_since_origin_s": [p["time_since_origin_s"] for p in points],
             "length_horizontal_m": track["length_horizontal_m"]}
    return feature(geometry, props, track["drive_id"])


def _point_properties(answer: dict) -> dict:
    """A measured point's properties: the answer without its geodetic position, which is the geometry."""
    props = {k: v for k, v in answer.items() if k != "position"}
    pos = answer["position"]
    for k in ("enu_m", "ecef_m", "crs_xyz", "crs"):
        if k in pos:
            props[f"position_{k}"] = pos[k]
    return props


def measured_point(answer: dict) -> dict:
    """``POST /measure/point`` (or ``/measure/points``, ``/relocalize``): a Point Feature at ``position``."""
    return feature(point_geometry(answer["position"]), _point_properties(answer))


def measured_distance(answer: dict) -> dict:
    """``POST /measure/distance``: a LineString from ``a`` to ``b``; the distance, height difference and their
    sigmas in ``properties``, each end's answer under ``a`` and ``b``."""
    ends = [answer["a"]["position"], answer["b"]["position"]]
    props = {k: v for k, v in answer.items() if k not in ("a", "b")}
    props["a"], props["b"] = _point_properties(answer["a"]), _point_properties(answer["b"])
    return feature({"type": "LineString", "coordinates": [geodetic_position(p) for p in ends]}, props)


def measured_polygon(answer: dict, closed: bool = True) -> dict:
    """``POST /measure/polygon``: a Polygon through the measured points (closed, counter-clockwise in the local
    east/north plane), or a LineString for an open polyline (``closed`` false); areas, perimeter or length and
    their sigmas in ``properties``, the vertices' answers under ``points`` in the order given."""
    points = answer["points"]
    line = [geodetic_position(p["position"]) for p in points]
    props = {k: v for k, v in answer.items() if k != "points"}
    props["points"] = [_point_properties(p) for p in points]
    if not closed:
        return feature({"type": "LineString", "coordinates": line}, props)
    en = [p["position"]["enu_m"][:2] for p in points]
    twice_area = sum(en[k][0] * en[(k + 1) % len(en)][1] - en[(k + 1) % len(en)][0] * en[k][1]
                     for k in range(len(en)))
    if twice_area < 0:                      # clockwise as given: RFC 7946 wants the exterior ring counter-clockwise
        line.reverse()
    return feature({"type": "Polygon", "coordinates": [line + [list(line[0])]]}, props)
