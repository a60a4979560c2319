"""Measurement routes: points, n-ray points, distances, polygons (``/api/v1/measure/...``)."""

from __future__ import annotations

from apiflask import APIBlueprint
from marshmallow import RAISE

from mri3d.api.context import get_store
from mri3d.api.measure_schemas import (
    AccuracyRequest,
    AccuracyResult,
    DistanceRequest,
    DistanceResult,
    PointRequest,
    PointResult,
    PointsRequest,
    PolygonRequest,
    PolygonResult,
    ResectionRequest,
    ResectionResult,
)
from mri3d.measure import accuracy, rays
from mri3d.quality import resection

bp = APIBlueprint("measure", __name__, url_prefix="/api/v1/measure", tag="measure")



def point_from(spec: dict) -> rays.PointMeasurement:
    if "observations" in spec:
        return rays.measure_observations(get_store(), spec["observations"], spec.get("sigma_px"))
    return rays.measure_in_pair(get_store(), spec["pair_id"], spec["left_px"], spec.get("right_px"),
                                   spec.get("sigma_px"))


@bp.post("/point")
@bp.input(PointRequest, arg_name="body", unknown=RAISE)
@bp.output(PointResult)
@bp.doc(summary="Measure a point in a stored pair", description="""\
The point's pixel in the pair's left image; its conjugate in the right image is
found by normalised cross-correlation along the epipolar line of the
rectified pair (subpixel), unless `right_px` is given. The rays are
intersected by least squares (lens distortion removed with each camera's
model). The answer carries the covariance from image noise and pose
uncertainty, the residuals, the y-parallax, the intersection angle and the
ranges. A weak or ambiguous match, nearly parallel rays or a point behind a
camera are refused (422) with the reason.""")
def measure_point(body):
    return rays.point_json(point_from(body), body.get("crs"))


@bp.post("/points")
@bp.input(PointsRequest, arg_name="body", unknown=RAISE)
@bp.output(PointResult)
@bp.doc(summary="n-ray intersection of one point in any stored images")
def measure_points(body):
    return rays.point_json(point_from(body), body.get("crs"))


@bp.post("/distance")
@bp.input(DistanceRequest, arg_name="body", unknown=RAISE)
@bp.output(DistanceResult)
@bp.doc(summary="Distance and height difference between two measured points", description="""\
The sigma takes the correlation of shared poses into account: two points of
one pair share its pose error, which mostly cancels in a short distance
(`sigma_distance_if_uncorrelated_m` shows what ignoring it would say).""")
def measure_distance(body):
    a, b = point_from(body["a"]), point_from(body["b"])
    return {"a": rays.point_json(a), "b": rays.point_json(b), **rays.distance(a, b)}


@bp.post("/polygon")
@bp.input(PolygonRequest, arg_name="body", unknown=RAISE)
@bp.output(PolygonResult)
@bp.doc(summary="Perimeter and area of a polygon, or length of a polyline, with sigmas")
def measure_polygon(body):
    points = [point_from(spec) for spec in body["points"]]
    return {"points": [rays.point_json(p) for p in points], **rays.polygon(points, body["closed"])}


accuracy_bp = APIBlueprint("accuracy", __name__, url_prefix="/api/v1", tag="accuracy")


@accuracy_bp.post("/accuracy")
@accuracy_bp.input(AccuracyRequest, arg_name="body", unknown=RAISE)
@accuracy_bp.output(AccuracyResult)
@accuracy_bp.doc(summary="Check-point accuracy (Liu Tables 1-2)", description="""\
Each check point is measured as `/measure/point` or `/measure/points` would
and compared with its true coordinates (`xyz` in `crs`, x/easting first, or
`"crs": "enu"`): the E, N, U error, the object distance, error/sigma and
NEES per point; mean, RMS and largest error.""")
def check_accuracy(body):
    store = get_store()
    return accuracy.accuracy_table(store, accuracy.checkpoints_from(body, store))


@accuracy_bp.post("/resection")
@accuracy_bp.input(ResectionRequest, arg_name="body", unknown=RAISE)
@accuracy_bp.output(ResectionResult)
@accuracy_bp.doc(summary="Space resection of a photo from control points", description="""\
The camera's pose from four or more control points (five with `estimate_focal`):
a PnP start inside RANSAC, then least squares on the collinearity equations.
The answer is in ENU at the control points' centroid (`enu_origin`), ECEF
and geodetic, with sigma0, the 6x6 covariance, the DOPs of DESIGN.md,
per-point residuals, standardized residuals, redundancy numbers, and the
points data snooping flags as blunders.""")
def resect_photo(body):
    points = resection.without(resection.control_points_from_json(body["control_points"]), body.get("exclude"))
    if "image_id" in body:
        return resection.resect_stored_image(get_store(), body["image_id"], points, body["crs"],
                                             sigma_px=body["sigma_px"], apply=body["apply"])
    return resection.resect_photo(body["camera"], points, body["crs"], sigma_px=body["sigma_px"],
                                  estimate_focal=body["estimate_focal"])
