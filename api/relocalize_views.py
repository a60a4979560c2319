"""Relocalisation: where was this photo taken (``POST /api/v1/relocalize``)."""

from __future__ import annotations

import json

from apiflask import APIBlueprint
from flask import request

from mri3d.api.context import get_store
from mri3d.errors import InputError

bp = APIBlueprint("relocalize", __name__, url_prefix="/api/v1", tag="relocalize")



@bp.post("/relocalize")
@bp.doc(summary="Relocalise a photo against the stored images", description="""\
multipart/form-data with the image file as `photo` (JPEG or PNG, any size up
to the server's limit: larger gives 413) and optionally a JSON part `camera`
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
an image: 415.""", responses={413: "Upload too large", 415: "Not an image", 422: "Refused: too little evidence"})
def relocalize_photo():
    from mri3d.relocalize.query import relocalize

    upload = request.files.get("photo")
    if upload is None:
        raise InputError("a multipart file part named 'photo' is required", "photo")
    camera, prior = _json_part("camera"), _json_part("prior")
    return relocalize(get_store(), upload.read(), camera=camera, prior=prior)  # not an image: 415 from there


def _json_part(name: str):
    if name not in request.form:
        return None
    try:
        return json.loads(request.form[name])
    except json.JSONDecodeError as exc:
        raise InputError(f"is not valid JSON: {exc}", name) from exc
