"""Quality audit routes (``/api/v1/audit/...``): y-parallax, DOP and pose sigmas of pairs and drives, and the
drive's latest adjustment.

The drive audit is computed on request (SIFT on every pair: about half a second
a pair) and answered as JSON; ``mri3d audit`` writes the same as a report.
"""

from __future__ import annotations

from apiflask import APIBlueprint, Schema
from apiflask.fields import Float, Integer
from apiflask.validators import Range
from marshmallow import RAISE

from mri3d.adjust.service import adjustment_summary
from mri3d.api.context import get_store, stored_id
from mri3d.api.heavy import drive_version, heavy, pair_version
from mri3d.quality import audit

bp = APIBlueprint("audit", __name__, url_prefix="/api/v1/audit", tag="audit")


def answer(description: str, **properties: str) -> dict:
    """A 200 response documented as a JSON object with these top-level properties (name: JSON type)."""
    schema = {"type": "object", "required": sorted(properties), "additionalProperties": True,
              "properties": {name: {"type": kind} for name, kind in properties.items()}}
    return {"description": description, "content": {"application/json": {"schema": schema}}}


PAIR_AUDIT = answer("The pair's audit.", pair_id="integer", drive="string", frame="string", time="object",
                    baseline_m="number", f_px="number", position="object", pose_sigma="object", y_parallax="object",
                    dop="array")
RELATIVE_ORIENTATION = answer("The estimated relative orientation and both y-parallaxes.", pair_id="integer",
                              tie_points="integer", inliers="integer", sigma0_px="number",
                              calibration_ok="boolean", y_parallax_stored="object", y_parallax_estimated="object",
                              T_left_from_right_estimated="array", rotation_change_deg="array")
DRIVE_AUDIT = answer("The drive's audit.", drive="object", pairs="array", summary="object", failing="array",
                     adjustment="object")
DRIVE_AUDIT["content"]["application/json"]["schema"]["properties"]["adjustment"]["nullable"] = True


class PairAuditQuery(Schema):
    sigma_px = Float(load_default=1.0, allow_nan=False, validate=Range(min=1e-3, max=100),
                     metadata={"description": "Image noise for the predicted sigmas, pixels, in [0.001, 100]."})


class DriveAuditQuery(PairAuditQuery):
    max_rms_px = Float(load_default=audit.Thresholds.max_rms_px, allow_nan=False,
                       validate=Range(min=0, min_inclusive=False, max=1e6), metadata={"exclusiveMinimum": 0})
    min_tie_points = Integer(load_default=audit.Thresholds.min_tie_points, validate=Range(min=0, max=10**9))
    max_sigma_h_m = Float(load_default=audit.Thresholds.max_sigma_h_m, allow_nan=False,
                          validate=Range(min=0, min_inclusive=False, max=1e9), metadata={"exclusiveMinimum": 0})



@bp.get("/pairs/<int:pair_id>")
@bp.input(PairAuditQuery, location="query", arg_name="query", unknown=RAISE)
@bp.doc(summary="Quality audit of one pair", responses={200: PAIR_AUDIT, 404: "Unknown pair"}, description="""\
SIFT tie-point y-parallax in the rectified frame (median |y|, RMS, largest;
pixels, and metres at each tie point's depth), the 1-sigma pose of both
cameras, and at 5, 10, 20 and 40 m on the left optical axis the DOP of the
forward intersection (unit image noise, ENU axes, metres per pixel; the depth
DOP with the stereo formula sqrt(2) Z^2/(f b)) and the predicted 1-sigma of a
point measured there (`sigma_px` image noise and the stored pose covariance:
total and image-only, ENU metres).""")
@heavy(cache_key=pair_version)
def audit_pair(pair_id: int, query):
    return audit.audit_pair(get_store(), stored_id(pair_id, "pair_id"), sigma_px=query["sigma_px"])


@bp.get("/relative-orientation/<int:pair_id>")
@bp.doc(summary="Relative orientation of a pair from its SIFT tie points",
        responses={200: RELATIVE_ORIENTATION, 404: "Unknown pair", 422: "Too few tie points to estimate it"},
        description="""\
The coplanarity adjustment (5 parameters: rotation and baseline direction) of
the right camera relative to the left from the pair's tie points, and the
tie-point y-parallax (pixels) in the rectified frame of the stored calibration
and of the estimated one. A rig whose calibration has drifted shows a stored
y-parallax well above the estimated one (`calibration_ok` false).""")
@heavy(cache_key=pair_version)
def relative_orientation(pair_id: int):
    from mri3d.quality.relative_orientation import pair_relative_orientation

    return pair_relative_orientation(get_store(), stored_id(pair_id, "pair_id"))


@bp.get("/drives/<drive>")
@bp.input(DriveAuditQuery, location="query", arg_name="query", unknown=RAISE)
@bp.doc(summary="Quality audit of a drive", responses={200: DRIVE_AUDIT, 404: "Unknown drive"}, description="""\
The pair audit of every pair of the drive (name or id) along the track, a
summary (y-parallax medians and maxima, a histogram of every tie point's
y-parallax, median PDOP by range), the pairs failing the thresholds with the
reasons, the drive's ingest runs with the pairs skipped at ingest by
reason, and `adjustment`: the drive's latest adjustment run (`mri3d adjust`),
null when it has none -- `run_id`, `created_at`, `applied`, `options`
(calibrate, gcp_file, check_names, window) and `report`: exposures,
observations, image residuals before/after (pixels: count, rms, median,
max), y-parallax before/after (v residual left minus right of one landmark
in one exposure, pixels), pose corrections (position m, rotation deg),
the navigation bias (ENU m and deg) and mount correction (IMU axes: lever
arm m, boresight deg) with sigmas and `determined` flags, control and check
point residuals (ENU m), iterations, sigma0, factor counts, timings.""")
@heavy(cache_key=drive_version)
def audit_drive(drive: str, query):
    thresholds = audit.Thresholds(query["max_rms_px"], query["min_tie_points"], query["max_sigma_h_m"])
    store = get_store()
    result = audit.audit_drive(store, drive, thresholds, sigma_px=query["sigma_px"])
    result["adjustment"] = adjustment_summary(store, result["drive"]["id"])
    return result
