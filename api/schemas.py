"""Request and response schemas of the HTTP API (marshmallow, via APIFlask).

They parse query strings and document the JSON that ``mri3d.catalog`` builds.
Every rule of a single field (type, range, pattern) is here, so the OpenAPI
document states it and a request breaking it is a 400; rules across fields
(``near`` needs ``radius_m``, a box's min <= max) stay with
``catalog.PairQuery`` (a 422). Units are in the field names (``_deg``, ``_m``,
``_px``, ``_s``); frames as in DESIGN.md.
"""

from __future__ import annotations

import re

from apiflask import Schema, fields
from apiflask.validators import Length, OneOf, Range
from marshmallow import ValidationError

MAX_ID = 2**63 - 1          # SQLite's INTEGER: larger ids name nothing
MAX_RADIUS_M = 100_000.0
# decimal degrees as the query parameters take them: a latitude in [-90, 90], a longitude in [-180, 180]
LAT = r"[+-]?(?:90(?:\.0*)?|[1-8]?[0-9](?:\.[0-9]*)?)"
LON = r"[+-]?(?:180(?:\.0*)?|(?:1[0-7][0-9]|[1-9]?[0-9])(?:\.[0-9]*)?)"
H = r"[+-]?(?:[0-9]{1,6}(?:\.[0-9]*)?|\.[0-9]+)"   # a height in metres, |h| < 1e6 (the service refuses > 100 km)

# ---- rules the marshmallow fields cannot state: {component name: JSON Schema keywords} ------------------

SCHEMA_RULES: dict[str, dict] = {}


def schema_rule(**keywords):
    """Class decorator: add JSON Schema keywords (``anyOf`` for either/or rules) to the schema's component."""
    def decorate(cls):
        SCHEMA_RULES[cls.__name__] = keywords
        return cls
    return decorate


def add_schema_rules(spec: dict) -> dict:
    """OpenAPI spec processor: merge ``SCHEMA_RULES`` into the components they name."""
    components = spec.get("components", {}).get("schemas", {})
    for name, keywords in SCHEMA_RULES.items():
        if name in components:
            components[name].update(keywords)
    return spec


class WholeNumber(fields.Integer):
    """An integer as JSON Schema's ``integer`` means it: 3 and 3.0 are accepted, 3.5, "3" and true are not."""

    def _validated(self, value):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not value.is_integer()):
            raise self.make_error("invalid")
        return int(value)


class JsonFloat(fields.Float):
    """A number as JSON has it: not a string of digits (marshmallow's Float also takes "1.5")."""

    def _deserialize(self, value, attr, data, **kwargs):
        if isinstance(value, (str, bytes)):
            raise self.make_error("invalid", input=value)
        return super()._deserialize(value, attr, data, **kwargs)


class JsonBoolean(fields.Boolean):
    """A boolean as JSON has it: true or false only (marshmallow's Boolean also takes 0, 1, "yes", ...)."""

    def _deserialize(self, value, attr, data, **kwargs):
        if value is True or value is False:
            return value
        raise self.make_error("invalid", input=value)


def CrsField(description: str, example: str = "EPSG:32632", **kwargs) -> fields.String:
    """A CRS as PROJ reads it (``EPSG:32632``, a PROJ string, WKT); one PROJ does not know is refused (422)."""
    return fields.String(validate=Length(min=1, max=2000), metadata={"description": description,
                                                                     "example": example}, **kwargs)


def _matrix(description: str, example=None) -> fields.List:
    meta = {"description": description}
    if example is not None:
        meta["example"] = example
    return fields.List(fields.List(fields.Float()), metadata=meta)


class CommaFloats(fields.String):
    """Comma-separated decimal degrees in one query parameter (``parts``: LAT or LON each), loaded as a
    tuple of floats. The pattern is the validator and is in the OpenAPI document."""

    def __init__(self, parts: tuple[str, ...], shape: str, metadata: dict, **kwargs):
        self.shape = shape
        self.pattern = "^" + ",".join({"LAT": LAT, "LON": LON, "H": H}[p] for p in parts) + "$"
        self.n = len(parts)
        super().__init__(metadata={**metadata, "pattern": self.pattern}, **kwargs)

    def _deserialize(self, value, attr, data, **kwargs):
        text = super()._deserialize(value, attr, data, **kwargs)
        if not re.fullmatch(self.pattern, text):
            raise ValidationError(f"must be {self.n} comma-separated numbers {self.shape} "
                                  "(latitudes in [-90, 90], longitudes in [-180, 180] degrees, heights in metres)")
        return tuple(float(p) for p in text.split(","))


# ---- requests -------------------------------------------------------------------------


FORMAT_FIELD_DESCRIPTION = ("`json` (default) or `geojson`: the same answer as an RFC 7946 GeoJSON "
                            "(`application/geo+json`; [lon, lat, ellipsoidal height] positions, no `crs` member).")


class FormatQuery(Schema):
    format = fields.String(load_default="json", validate=OneOf(["json", "geojson"]), metadata={
        "description": FORMAT_FIELD_DESCRIPTION, "example": "json"})


class PairsQuery(Schema):
    near = CommaFloats(("LAT", "LON"), "LAT,LON", metadata={
        "description": "Centre of a circular search, `LAT,LON` in decimal degrees (WGS 84; latitude first). "
                       "Needs `radius_m`. Distances are geodesic on the WGS 84 ellipsoid.",
        "example": "49.0113716,8.3642036"})
    radius_m = fields.Float(allow_nan=False, validate=Range(0, MAX_RADIUS_M, min_inclusive=False), metadata={
        "description": "Search radius around `near`, metres, in (0, 100000]. Needs `near`.", "example": 25.0,
        "exclusiveMinimum": 0})
    bbox = CommaFloats(("LON", "LAT", "LON", "LAT"), "MIN_LON,MIN_LAT,MAX_LON,MAX_LAT", metadata={
        "description": "Box `MIN_LON,MIN_LAT,MAX_LON,MAX_LAT` in decimal degrees, GeoJSON (RFC 7946) order: "
                       "longitude first. min <= max; a box across the antimeridian is not supported.",
        "example": "8.36,49.01,8.37,49.02"})
    drive = fields.String(metadata={"description": "A drive's name or numeric id.",
                                    "example": "2010_03_09_drive_0023"})
    limit = fields.Integer(load_default=100, validate=Range(1, 1000, error="must be between 1 and 1000"),
                           metadata={"description": "Page size, 1 to 1000.", "example": 100})
    offset = fields.Integer(load_default=0, validate=Range(0, MAX_ID, error="must not be negative"), metadata={
        "description": "Items to skip, >= 0. Follow `next` rather than computing it.", "example": 0})
    format = fields.String(load_default="json", validate=OneOf(["json", "geojson"]), metadata={
        "description": FORMAT_FIELD_DESCRIPTION + " A page is a FeatureCollection of camera positions with "
                       "OGC API Features' `numberMatched`, `numberReturned` and `links` (`next`).",
        "example": "json"})


class ImagesQuery(PairsQuery):
    sees = CommaFloats(("LAT", "LON", "H"), "LAT,LON,H", metadata={
        "description": "Only the images whose camera sees this point, `LAT,LON,H` (WGS 84 degrees, height in "
                       "metres above the ellipsoid): in front of the camera, within `max_range_m`, projecting "
                       "inside the image (occlusion is not known). Each item gets `px` (the raw pixel), "
                       "`range_m`, `depth_m`, `pair_sees` and `predicted` (what a measurement in its pair would "
                       "report: `sigma_enu_m`, `sigma_image_only_enu_m`, `dop`, `intersection_angle_deg`), best "
                       "first. Not with `near` or `bbox`.",
        "example": "49.0113937,8.3643073,162.76"})
    max_range_m = fields.Float(allow_nan=False, validate=Range(0, 10_000.0, min_inclusive=False), metadata={
        "description": "With `sees`: the largest camera-to-point distance, metres, in (0, 10000]; default 100.",
        "example": 100.0, "exclusiveMinimum": 0})


class CrsQuery(Schema):
    crs = CrsField("Also give each camera position in this CRS (`position.crs_xyz`, in the CRS's own axis "
                   "units, x/easting first), e.g. a UTM zone.")


# ---- responses ------------------------------------------------------------------------


class Camera(Schema):
    name = fields.String(metadata={"example": "left"})
    K = _matrix("Intrinsic matrix, pixels: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]. Pixel (u, v) = (column, row) "
                "with the centre of the top-left pixel at (0, 0) (OpenCV).",
                [[645.2401, 0.0, 635.9587], [0.0, 645.2401, 194.1291], [0.0, 0.0, 1.0]])
    dist = fields.List(fields.Float(), metadata={
        "description": "OpenCV distortion coefficients (k1, k2, p1, p2[, k3 ...]); zeros for rectified images.",
        "example": [0.0, 0.0, 0.0, 0.0, 0.0]})
    size_px = fields.List(fields.Integer(), metadata={"description": "[width, height], pixels.",
                                                      "example": [1344, 372]})
    rectified = fields.Boolean(metadata={"description": "True if the images are stereo-rectified."})
    T_imu_from_cam = _matrix("4x4 rigid transform, camera frame (OpenCV: x right, y down, z forward) to the "
                             "vehicle body (imu) frame; translation (lever arm) in metres.")
    mount_calibration = fields.Dict(allow_none=True, metadata={
        "description": "The rig's latest applied mount calibration (`mri3d adjust --calibrate`), null when there is "
                       "none: run_id, drive_id, created_at, T_imu_from_cam (this camera's calibrated mount, 4x4, "
                       "m; `T_imu_from_cam` above stays the written one the direct poses were computed with), "
                       "delta_lever_arm_m and delta_boresight_deg (the correction of the rig's left camera, IMU "
                       "axes; boresight a left rotation) with sigma_lever_arm_m and sigma_boresight_deg, "
                       "determined (per component: did the drive's geometry determine it), calibrate (what was "
                       "asked)."})


class Position(Schema):
    lat_deg = fields.Float(allow_none=True, metadata={"description": "Latitude, degrees, WGS 84 (EPSG:4979).",
                                                      "example": 49.0113716292})
    lon_deg = fields.Float(allow_none=True, metadata={"description": "Longitude, degrees, WGS 84 (EPSG:4979).",
                                                      "example": 8.3642036401})
    h_m = fields.Float(allow_none=True, metadata={"description": "Ellipsoidal height, metres (WGS 84), "
                                                                 "not above sea level.", "example": 164.036})
    ecef_m = fields.List(fields.Float(), metadata={
        "description": "Projection centre in ECEF (EPSG:4978) [X, Y, Z], metres.",
        "example": [4147003.801, 609729.091, 4791512.150]})
    enu_m = fields.List(fields.Float(), metadata={
        "description": "Projection centre in the project's local ENU frame [east, north, up], metres.",
        "example": [0.0, 0.0, 0.0]})
    crs = fields.String(metadata={"description": "The CRS asked for with `?crs=`, only then."})
    crs_xyz = fields.List(fields.Float(), metadata={"description": "The position in `crs` (x/easting, "
                                                                   "y/northing, height), only with `?crs=`; "
                                                                   "the height is the CRS's own (geoid grid "
                                                                   "for a compound CRS)."})
    crs_transformation = fields.String(metadata={"description": "The transformation PROJ applied, only with "
                                                                "`?crs=`."})


class Attitude(Schema):
    """Two readings of ``R_enu_from_cam``, degrees."""

    roll = fields.Float(metadata={"description": "Degrees. roll/pitch/yaw are Z-Y-X (yaw, then pitch, then roll) "
                                                 "Euler angles of the camera body (x forward along the optical "
                                                 "axis, y left, z up) in ENU."})
    pitch = fields.Float(metadata={"description": "Degrees, see `roll`."})
    yaw = fields.Float(metadata={"description": "Degrees, see `roll`: 0 looks east, counter-clockwise positive "
                                                "(90 looks north)."})
    omega = fields.Float(metadata={"description": "Degrees. omega/phi/kappa: R_enu_from_photo = Rx(omega) Ry(phi) "
                                                  "Rz(kappa), photo = photogrammetric camera axes (x right, y up, "
                                                  "z backward) = OpenCV axes with y and z flipped."})
    phi = fields.Float(metadata={"description": "Degrees, see `omega`."})
    kappa = fields.Float(metadata={"description": "Degrees, see `omega`."})


class Covariance(Schema):
    frame = fields.String(metadata={"description": "Frame of the covariance.", "example": "enu"})
    order = fields.List(fields.String(), metadata={
        "description": "Meaning of rows and columns: position in metres, then small rotations about the "
                       "E, N, U axes in radians.",
        "example": ["e_m", "n_m", "u_m", "theta_e_rad", "theta_n_rad", "theta_u_rad"]})
    matrix = _matrix("6x6 symmetric positive semi-definite covariance, units of `order` squared.")


class Sigma(Schema):
    enu_m = fields.List(fields.Float(), metadata={"description": "1-sigma of east, north, up, metres."})
    attitude_deg = fields.List(fields.Float(), metadata={
        "description": "1-sigma of the rotations about E, N, U, degrees."})


class FileInfo(Schema):
    sha256 = fields.String(metadata={"description": "SHA-256 of the stored file; also its ETag."})
    media_type = fields.String(metadata={"example": "image/png"})
    size_bytes = fields.Integer()


class Time(Schema):
    scale = fields.String(metadata={"description": "The drive's time scale.", "example": "unix_utc"})
    origin_s = fields.Integer(metadata={"description": "The drive's time origin: whole seconds on the scale.",
                                        "example": 1268139860})
    since_origin_s = fields.Float(metadata={"description": "Exposure time, seconds since the origin (float64 "
                                                           "keeps nanoseconds here).", "example": 0.554795776})
    absolute_s = fields.Float(metadata={"description": "origin_s + since_origin_s on the scale (float64: "
                                                       "about 0.2 microsecond resolution).",
                                        "example": 1268139860.5547957})
    source = fields.String(allow_none=True, metadata={"description": "The timestamp exactly as the source gave it.",
                                                      "example": "1268139860554795776"})


class Image(Schema):
    id = fields.Integer(metadata={"example": 1})
    drive = fields.String(metadata={"description": "Drive name."})
    time = fields.Nested(Time)
    camera = fields.Nested(Camera)
    position = fields.Nested(Position)
    R_enu_from_cam = _matrix("3x3 rotation from the camera frame (OpenCV: x right, y down, z forward) to ENU: "
                             "x_enu = R_enu_from_cam @ x_cam + position.enu_m.")
    T_enu_from_cam = _matrix("4x4 rigid transform camera -> ENU, metres.")
    T_ecef_from_cam = _matrix("4x4 rigid transform camera -> ECEF (EPSG:4978), metres.")
    attitude_deg = fields.Nested(Attitude)
    pose_source = fields.String(metadata={"description": "How the pose was obtained.", "example": "direct"})
    pose_history = fields.List(fields.Dict(), metadata={
        "description": "Every pose the image has had (id, source: direct/resection/imported, created_at, note, "
                       "current), oldest first."})
    covariance = fields.Nested(Covariance)
    sigma = fields.Nested(Sigma)
    file = fields.Nested(FileInfo)


class PairCamera(Image):
    """One camera of a pair, the same fields as ``Image``. (A class of its own because APIFlask
    registers a route's output schema after apispec has auto-named a nested one, which would
    leave a duplicate ``Image1`` in the spec.)"""


class Pair(Schema):
    id = fields.Integer(metadata={"example": 1})
    drive = fields.String(metadata={"example": "2010_03_09_drive_0023"})
    frame = fields.String(allow_none=True, metadata={"description": "Frame name in the source.",
                                                     "example": "000000"})
    time = fields.Nested(Time)
    baseline_m = fields.Float(metadata={"description": "Distance between the projection centres, metres.",
                                        "example": 0.5707})
    T_left_from_right = _matrix("4x4 rigid transform right camera -> left camera (OpenCV axes), metres.")
    left = fields.Nested(PairCamera)
    right = fields.Nested(PairCamera)


class PairSummary(Schema):
    id = fields.Integer(metadata={"example": 1})
    drive_id = fields.Integer(metadata={"example": 1})
    frame = fields.String(allow_none=True, metadata={"example": "000000"})
    time_since_origin_s = fields.Float(metadata={"description": "Exposure time, seconds since the drive's "
                                                                "time origin.", "example": 0.554795776})
    lat_deg = fields.Float(allow_none=True, metadata={"description": "Left camera latitude, degrees (WGS 84).",
                                                      "example": 49.0113716292})
    lon_deg = fields.Float(allow_none=True, metadata={"description": "Left camera longitude, degrees (WGS 84).",
                                                      "example": 8.3642036401})
    h_m = fields.Float(allow_none=True, metadata={"description": "Left camera height, metres above the WGS 84 "
                                                  "ellipsoid.", "example": 163.98})
    distance_m = fields.Float(metadata={"description": "Geodesic distance from `near`, metres; "
                                                       "only with `near`."})


class ImageSummary(Schema):
    id = fields.Integer(metadata={"example": 1})
    drive_id = fields.Integer(metadata={"example": 1})
    camera = fields.String(metadata={"example": "left"})
    pair_id = fields.Integer(allow_none=True, metadata={"description": "The pair it belongs to, if any."})
    time_since_origin_s = fields.Float(metadata={"description": "Exposure time, seconds since the drive's "
                                                                "time origin.", "example": 0.554795776})
    lat_deg = fields.Float(metadata={"description": "Camera latitude, degrees (WGS 84)."})
    lon_deg = fields.Float(metadata={"description": "Camera longitude, degrees (WGS 84)."})
    h_m = fields.Float(metadata={"description": "Camera height, metres above the WGS 84 ellipsoid."})
    distance_m = fields.Float(metadata={"description": "Geodesic distance from `near`, metres; only with `near`."})
    drive = fields.String(metadata={"description": "The drive's name.", "example": "2010_03_09_drive_0023"})
    pose_source = fields.String(metadata={
        "description": "How the current pose was obtained: `direct` (GNSS/INS), `imported` (a manifest's poses), "
                       "`resection` or `adjusted` (after `mri3d adjust`), as in `GET /images/{image_id}`.",
        "example": "direct"})
    yaw_deg = fields.Float(metadata={
        "description": "Yaw of the optical axis, degrees: 0 = looking east, positive counter-clockwise "
                       "(`attitude_deg.yaw` of `GET /images/{image_id}`).", "example": -4.397})
    sigma_enu_m = fields.List(fields.Float(), metadata={
        "description": "Position sigmas east, north, up, metres (`sigma.enu_m` of `GET /images/{image_id}`).",
        "example": [0.05, 0.05, 0.1]})
    covariance_en_m2 = fields.List(fields.List(fields.Float()), metadata={
        "description": "Horizontal position covariance [[ee, en], [ne, nn]], square metres: the east/north "
                       "block of the 6x6 ENU pose covariance (a map's error ellipse).",
        "example": [[0.0025, 0.0], [0.0, 0.0025]]})
    px = fields.List(fields.Float(), metadata={"description": "With `sees`: the point's pixel (u, v) in this image "
                                                              "as stored (lens distortion applied), pixels."})
    range_m = fields.Float(metadata={"description": "With `sees`: camera-to-point distance, metres."})
    depth_m = fields.Float(metadata={"description": "With `sees`: the point's depth along the optical axis, metres."})
    pair_sees = fields.Boolean(metadata={"description": "With `sees`: the pair's other camera sees the point too."})
    predicted = fields.Dict(allow_none=True, metadata={
        "description": "With `sees`: what a measurement of the point in this image's pair would report "
                       "(`sigma_px` assumed, `sigma_enu_m`, `sigma_image_only_enu_m`, `sigma_3d_m`, `dop`, "
                       "`intersection_angle_deg`, `image_ids`; `refused` with the reason for rays too close to "
                       "parallel); null when the pair cannot measure it."})


class Page(Schema):
    total = fields.Integer(metadata={"description": "Items matching the query, over all pages."})
    limit = fields.Integer()
    offset = fields.Integer()
    next = fields.String(allow_none=True, metadata={
        "description": "Absolute URL of the next page with the same filters, or null on the last page."})


class ImagePage(Page):
    items = fields.List(fields.Nested(ImageSummary))


class PairPage(Page):
    items = fields.List(fields.Nested(PairSummary))


class Health(Schema):
    status = fields.String(metadata={"example": "ok"})
    version = fields.String(metadata={"example": "0.1.0"})
    counts = fields.Dict(keys=fields.String(), values=fields.Integer(), metadata={
        "description": "Rows per table.", "example": {"project": 1, "drive": 1, "image": 20, "pair": 10}})


class InvalidParam(Schema):
    name = fields.String(metadata={"example": "limit"})
    reason = fields.String(metadata={"example": "must be between 1 and 1000"})


class Problem(Schema):
    """RFC 9457 problem details, served as ``application/problem+json``."""

    type = fields.String(metadata={"description": "URI of the problem type; `about:blank` for plain HTTP "
                                                  "errors.", "example": "urn:mri3d:problem:invalid-input"})
    title = fields.String(metadata={"example": "Invalid input"})
    status = fields.Integer(metadata={"example": 400})
    detail = fields.String(metadata={"example": "limit: must be between 1 and 1000"})
    instance = fields.String(metadata={"description": "The request path.", "example": "/api/v1/pairs"})
    field = fields.String(allow_none=True, metadata={"description": "Input errors: the offending field.",
                                                     "example": "limit"})
    invalid_params = fields.List(fields.Nested(InvalidParam), metadata={
        "description": "Input errors: every offending field with its reason."})
    code = fields.String(metadata={"description": "Refused poses: a short reason key "
                                                  "(`outside_trajectory`, `trajectory_gap`, `poor_fix`, ...).",
                                   "example": "trajectory_gap"})


# ---- GeoJSON (RFC 7946) answers, as JSON Schema for the OpenAPI document -------------------------

_POSITION = {"type": "array", "minItems": 2, "maxItems": 3, "items": {"type": "number"},
             "description": "[longitude, latitude] or [longitude, latitude, height]: WGS 84 degrees, height in "
                            "metres above the ellipsoid."}


def _geometry(kind: str, coordinates: dict) -> dict:
    return {"type": "object", "required": ["type", "coordinates"], "properties": {
        "type": {"type": "string", "enum": [kind]}, "coordinates": coordinates}}


GEOJSON_GEOMETRY = {"oneOf": [
    _geometry("Point", _POSITION),
    _geometry("LineString", {"type": "array", "minItems": 2, "items": _POSITION}),
    _geometry("Polygon", {"type": "array", "minItems": 1, "items": {"type": "array", "minItems": 4,
                                                                     "items": _POSITION}})]}
GEOJSON_FEATURE = {"type": "object", "required": ["type", "geometry", "properties"], "properties": {
    "type": {"type": "string", "enum": ["Feature"]},
    "id": {"type": ["integer", "string"]},
    "geometry": {"oneOf": [*GEOJSON_GEOMETRY["oneOf"], {"type": "null"}]},
    "properties": {"type": ["object", "null"], "additionalProperties": True}}}
GEOJSON_FEATURE_COLLECTION = {"type": "object", "required": ["type", "features"], "properties": {
    "type": {"type": "string", "enum": ["FeatureCollection"]},
    "features": {"type": "array", "items": GEOJSON_FEATURE},
    "numberMatched": {"type": "integer"}, "numberReturned": {"type": "integer"},
    "links": {"type": "array", "items": {"type": "object", "properties": {
        "rel": {"type": "string"}, "type": {"type": "string"}, "href": {"type": "string"}}}}}}
