"""Relocalisation: where was this photo taken (``POST /api/v1/relocalize``).

The form is validated by ``RelocalizeForm`` (its JSON parts parsed and checked there, so a bad ``camera``
or ``prior`` is a 400 naming the field); the photo's size is read from its header before anything decodes
it (``mri3d.relocalize.query.image_size``: over 60 megapixels is a 413).
"""

from __future__ import annotations

import json

from apiflask import APIBlueprint, Schema, fields
from apiflask.validators import Range
from marshmallow import RAISE, ValidationError

from mri3d import geojson
from mri3d.api import geojson_out
from mri3d.api.context import get_store
from mri3d.api.heavy import heavy
from mri3d.api.measure_schemas import dist_field, matrix3x3
from mri3d.api.schemas import MAX_RADIUS_M, FormatQuery, JsonFloat

bp = APIBlueprint("relocalize", __name__, url_prefix="/api/v1", tag="relocalize")
MAX_PART_BYTES = 100_000


class RelocalizeCamera(Schema):
    K = matrix3x3("3x3 intrinsics of the photo at full resolution, pixels; fx, fy > 0.",
                  [[2759.48, 0.0, 1520.69], [0.0, 2764.16, 1006.81], [0.0, 0.0, 1.0]], required=True)
    dist = dist_field()


class RelocalizePrior(Schema):
    lat_deg = JsonFloat(required=True, allow_nan=False, validate=Range(-90, 90),
                           metadata={"description": "WGS 84 latitude, degrees.", "example": 49.0113716})
    lon_deg = JsonFloat(required=True, allow_nan=False, validate=Range(-180, 180),
                           metadata={"description": "WGS 84 longitude, degrees.", "example": 8.3642036})
    radius_m = JsonFloat(allow_nan=False, validate=Range(0, MAX_RADIUS_M, min_inclusive=False),
                            metadata={"description": "Search radius, metres (default 100).", "example": 100.0,
                                      "exclusiveMinimum": 0})


class JsonPart(fields.Nested):
    """A multipart form part holding a JSON object, loaded with ``schema`` (its errors name the part). The
    OpenAPI document shows the object's schema, with the part's ``encoding`` application/json."""

    def __init__(self, schema: type[Schema], description: str, **kwargs):
        super().__init__(schema, metadata={"description": description + " A JSON object."}, **kwargs)

    def _deserialize(self, value, attr, data, **kwargs):
        if isinstance(value, (str, bytes)):
            if len(value) > MAX_PART_BYTES:
                raise ValidationError(f"must be at most {MAX_PART_BYTES} bytes of JSON")
            try:
                value = json.loads(value)
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
                raise ValidationError(f"is not valid JSON: {exc}") from exc
        if not isinstance(value, dict):
            raise ValidationError("must be a JSON object")
        return super()._deserialize(value, attr, data, **kwargs)


class RelocalizeForm(Schema):
    photo = fields.File(required=True, metadata={"description": "The photo: JPEG, PNG or TIFF, at most 60 "
                                                               "megapixels (by its header) and the server's "
                                                               "upload limit (MAX_CONTENT_LENGTH)."})
    camera = JsonPart(RelocalizeCamera, "The photo's camera, else the EXIF focal length or a search.")
    prior = JsonPart(RelocalizePrior, "Where to search, else the photo's EXIF GNSS with 100 m.")


RELOCALIZED = {"type": "object", "additionalProperties": True, "properties": {
    "position": {"$ref": "#/components/schemas/MeasuredPosition"},
    "R_enu_from_cam": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
    "T_enu_from_cam": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
    "attitude_deg": {"type": "object"}, "covariance": {"type": "object"}, "sigma": {"type": "object"},
    "dop": {"type": "object"}, "inliers": {"type": "integer"}, "reprojection_rms_px": {"type": "number"},
    "focal_px": {"type": "number"}, "matched_images": {"type": "array", "items": {"type": "object"}},
    "camera_source": {"type": "string", "enum": ["given", "exif", "guess"]}}}


@bp.post("/relocalize")
@bp.input(RelocalizeForm, location="form_and_files", arg_name="form")
@bp.doc(summary="Relocalise a photo against the stored images", description="""\
multipart/form-data with the image file as `photo` (JPEG or PNG, at most 60
megapixels as its header declares and the server's upload limit: larger gives
413 before anything is decoded) and optionally a JSON part `camera`
(`{"K": 3x3, "dist": [...]}`; without it the EXIF focal length is the start
value, else the focal length is searched; either way it is estimated with the
pose) and a JSON part `prior` (`{"lat_deg", "lon_deg", "radius_m"}`; default:
the photo's EXIF GNSS, 100 m). The stored images nearest by VLAD (FAISS) are
retrieved, their landmarks matched (RootSIFT, ratio test, mutual check) and
verified by PnP RANSAC per image (look-alike places are refused), the pose
found by PnP inside RANSAC and refined by resection; the covariance includes
the stored poses' error. The answer has `position`, `R_enu_from_cam`,
`attitude_deg`, `covariance`, `dop`, `inliers`, `reprojection_rms_px` and
`matched_images`; too little evidence is refused (422) with the figures. Not
an image: 415.""", responses={
    200: {"description": "The photo's pose with its covariance.",
          "content": {"application/json": {"schema": RELOCALIZED}}},
    400: "Invalid input: no `photo` part, or a `camera` or `prior` that is not valid JSON of its schema",
    413: "Upload too large, or an image of more than 60 megapixels",
    415: "Not an image",
    422: "Refused: too little evidence, look-alike places, or a camera the photo contradicts"})
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def relocalize_photo(form, query):
    answer = relocalize_in_pool(form)
    return geojson_out.respond(geojson.measured_point(answer)) if geojson_out.wants_geojson(query) else answer


@heavy
def relocalize_in_pool(form):
    """The relocalisation itself, in the worker's heavy pool (JSON-able answer)."""
    from mri3d.relocalize.query import relocalize

    photo = form["photo"]
    return relocalize(get_store(), photo.read(), camera=form.get("camera"), prior=form.get("prior"))
