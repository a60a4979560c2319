"""Measurement routes: points, n-ray points, distances, polygons (``/api/v1/measure/...``)."""

from __future__ import annotations

from apiflask import APIBlueprint
from marshmallow import RAISE

from mri3d import geojson
from mri3d.api import auth, geojson_out
from mri3d.api.context import get_store
from mri3d.api.heavy import heavy
from mri3d.api.measure_schemas import (
    EXAMPLE_CONTROL_POINTS,
    EXAMPLE_K,
    EXAMPLE_LEFT_PX,
    EXAMPLE_PAIR_ID,
    AccuracyRequest,
    AccuracyResult,
    DistanceRequest,
    DistanceResult,
    MonoplotRequest,
    MonoplotResult,
    PointRequest,
    PointResult,
    PointsRequest,
    PolygonRequest,
    PolygonResult,
    ResectionRequest,
    ResectionResult,
)
from mri3d.api.schemas import FormatQuery
from mri3d.measure import accuracy, rays
from mri3d.quality import resection
from mri3d.terrain import monoplot

bp = APIBlueprint("measure", __name__, url_prefix="/api/v1/measure", tag="measure")
PAIR_POINT = {"pair_id": EXAMPLE_PAIR_ID, "left_px": EXAMPLE_LEFT_PX}
MEASURED = {404: "Unknown pair or image",
            422: "Refused: a pixel outside its image, no trustworthy match, rays that do not intersect well, "
                 "an unknown CRS"}

def point_from(spec: dict) -> rays.PointMeasurement:
    if "observations" in spec:
        return rays.measure_observations(get_store(), spec["observations"], spec.get("sigma_px"))
    return rays.measure_in_pair(get_store(), spec["pair_id"], spec["left_px"], spec.get("right_px"),
                                   spec.get("sigma_px"))


@bp.post("/point")
@bp.input(PointRequest, arg_name="body", unknown=RAISE, example={**PAIR_POINT, "crs": "EPSG:32632"})
@bp.output(PointResult)
@bp.doc(summary="Measure a point in a stored pair", responses=MEASURED, description="""\
The point's pixel in the pair's left image; its conjugate in the right image is
found by normalised cross-correlation along the epipolar line of the
rectified pair (subpixel), unless `right_px` is given. The rays are
intersected by least squares (lens distortion removed with each camera's
model). The answer carries the covariance from image noise and pose
uncertainty, the residuals, the y-parallax, the intersection angle and the
ranges. A weak or ambiguous match, nearly parallel rays or a point behind a
camera are refused (422) with the reason.""")
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def measure_point(body, query):
    answer = rays.point_json(point_from(body), body.get("crs"))
    return geojson_out.respond(geojson.measured_point(answer)) if geojson_out.wants_geojson(query) else answer


@bp.post("/points")
@bp.input(PointsRequest, arg_name="body", unknown=RAISE, example={"observations": [
    {"image_id": 1, "px": EXAMPLE_LEFT_PX}, {"image_id": 2, "px": [395.3, 270.0]}]})
@bp.output(PointResult)
@bp.doc(summary="n-ray intersection of one point in any stored images", responses=MEASURED)
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def measure_points(body, query):
    answer = rays.point_json(point_from(body), body.get("crs"))
    return geojson_out.respond(geojson.measured_point(answer)) if geojson_out.wants_geojson(query) else answer


@bp.post("/distance")
@bp.input(DistanceRequest, arg_name="body", unknown=RAISE,
          example={"a": PAIR_POINT, "b": {"pair_id": EXAMPLE_PAIR_ID, "left_px": [790.0, 150.0]}})
@bp.output(DistanceResult)
@bp.doc(summary="Distance and height difference between two measured points", responses=MEASURED, description="""\
The sigma takes the correlation of shared poses into account: two points of
one pair share its pose error, which mostly cancels in a short distance
(`sigma_distance_if_uncorrelated_m` shows what ignoring it would say).""")
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def measure_distance(body, query):
    a, b = point_from(body["a"]), point_from(body["b"])
    answer = {"a": rays.point_json(a), "b": rays.point_json(b), **rays.distance(a, b)}
    return geojson_out.respond(geojson.measured_distance(answer)) if geojson_out.wants_geojson(query) else answer


@bp.post("/polygon")
@bp.input(PolygonRequest, arg_name="body", unknown=RAISE, example={"closed": True, "points": [
    {"pair_id": EXAMPLE_PAIR_ID, "left_px": px} for px in (EXAMPLE_LEFT_PX, [790.0, 150.0], [900.0, 200.0])]})
@bp.output(PolygonResult)
@bp.doc(summary="Perimeter and area of a polygon, or length of a polyline, with sigmas",
        responses={**MEASURED, 422: MEASURED[422] + "; a closed polygon of fewer than three points"})
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def measure_polygon(body, query):
    points = [point_from(spec) for spec in body["points"]]
    answer = {"points": [rays.point_json(p) for p in points], **rays.polygon(points, body["closed"])}
    if geojson_out.wants_geojson(query):
        return geojson_out.respond(geojson.measured_polygon(answer, body["closed"]))
    return answer


@bp.post("/monoplot")
@bp.input(MonoplotRequest, arg_name="body", unknown=RAISE, example={"image_id": 5, "px": [640.0, 330.0]})
@bp.output(MonoplotResult)
@bp.doc(summary="Measure a point from one image and a terrain model (monoplotting)", responses={
    404: "Unknown image or terrain map, or no terrain map with an elevation grid for the image's drive",
    422: "Refused: a pixel outside its image, a camera below the surface, a ray that leaves the DSM or "
         "grazes it, no hit within max_range_m",
    503: "The terrain map's grid file is gone from disk"}, description="""\
The ray of the pixel (lens distortion removed) is followed from the camera until it meets the elevation
grid of a terrain map of the drive (`terrain_map_id`, default the drive's newest map with a grid): sampled
every half cell, the first crossing refined to 1e-6 m. The covariance follows to first order from the
pose covariance, the pixel's `sigma_px` and the DSM's own height sigma `sigma_dsm_m` through the
surface's tangent plane; each part is reported. `format=geojson` gives a Point Feature.""")
@bp.input(FormatQuery, location="query", arg_name="query", unknown=RAISE)
def measure_monoplot(body, query):
    answer = monoplot.monoplot(get_store(), body["image_id"], body["px"], body.get("terrain_map_id"),
                               sigma_px=body.get("sigma_px"), sigma_dsm_m=body.get("sigma_dsm_m"),
                               max_range_m=body.get("max_range_m"))
    return geojson_out.respond(geojson.measured_point(answer)) if geojson_out.wants_geojson(query) else answer


accuracy_bp = APIBlueprint("accuracy", __name__, url_prefix="/api/v1", tag="accuracy")


@accuracy_bp.post("/accuracy")
@accuracy_bp.input(AccuracyRequest, arg_name="body", unknown=RAISE, example={"crs": "enu", "points": [
    {"id": "P1", **PAIR_POINT, "xyz": [8.5, 1.8, -1.4]}]})
@accuracy_bp.output(AccuracyResult)
@accuracy_bp.doc(summary="Check-point accuracy (Liu Tables 1-2)", responses={
    404: "Unknown pair or image",
    422: "Refused: no check point could be measured, a true coordinate outside its CRS, an unknown CRS"},
    description="""\
Each check point is measured as `/measure/point` or `/measure/points` would
and compared with its true coordinates (`xyz` in `crs`, x/easting first, or
`"crs": "enu"`): the E, N, U error, the object distance, error/sigma and
NEES per point; mean, RMS and largest error. A figure that is not finite is
null (strict JSON). Up to 100 matched points: it runs in the heavy pool
(503 `heavy-busy` / `heavy-timeout` like the audits).""")
@heavy
def check_accuracy(body):
    store = get_store()
    return accuracy.accuracy_table(store, accuracy.checkpoints_from(body, store))


@accuracy_bp.post("/resection")
@accuracy_bp.input(ResectionRequest, arg_name="body", unknown=RAISE, example={
    "camera": {"K": EXAMPLE_K, "size": [1344, 372],
               "dist": [0.0, 0.0, 0.0, 0.0, 0.0]},
    "crs": "EPSG:4979", "control_points": EXAMPLE_CONTROL_POINTS})
@accuracy_bp.output(ResectionResult)
@accuracy_bp.doc(summary="Space resection of a photo from control points", responses={
    404: "Unknown image", 403: auth.RESPONSES[403],
    422: "Refused: fewer than four control points left after `exclude`, an id `exclude` does not know, a pixel "
         "outside the photo, K without positive focal lengths, degenerate geometry, an unknown CRS; with `apply`, a "
         "a move the two poses' covariances do not explain (chi-square, 6 dof, 99 %) (`code` move_beyond_sigma; nothing applied unless `force`)"},
    description="""\
The camera's pose from four or more control points (five with `estimate_focal`):
a PnP start inside RANSAC, then least squares on the collinearity equations.
The answer is in ENU at the control points' centroid (`enu_origin`), ECEF
and geodetic, with sigma0, the 6x6 covariance, the DOPs of DESIGN.md,
per-point residuals, standardized residuals, redundancy numbers, and the
points data snooping flags as blunders. With `image_id`, `move` says how far
the resection moves the camera from its current pose (metres, degrees, sigma).
`apply` needs an editor token and refuses a move the current and the new pose's
stated covariances do not explain (chi-square, 6 dof, 99 %) unless `force`.""",
                 security=auth.OPTIONAL)
@auth.requires_role("editor", when=lambda body, **_: body["apply"])
def resect_photo(body):
    points = resection.without(resection.control_points_from_json(body["control_points"]), body.get("exclude"))
    if "image_id" in body:
        return resection.resect_stored_image(get_store(), body["image_id"], points, body["crs"],
                                             sigma_px=body["sigma_px"], apply=body["apply"], force=body["force"],
                                             by=f"token {auth.token_name()}" if body["apply"] else None)
    return resection.resect_photo(body["camera"], points, body["crs"], sigma_px=body["sigma_px"],
                                  estimate_focal=body["estimate_focal"])
