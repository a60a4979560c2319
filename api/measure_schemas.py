"""Request and response schemas of the measurement routes.

The request schemas hold every rule the server checks before mri3d does: types, ranges, lengths and the
either/or rules (``schema_rule``: ``anyOf`` in the OpenAPI document), so the document says exactly which
requests are well formed (400 otherwise). What depends on the stored data (a pixel inside that pair's image)
or on several fields at once beyond that is mri3d's to refuse (422).

Caps (bounded work per request; they appear in the document as ``maxItems``): ``MAX_OBSERVATIONS`` rays per
point, ``MAX_VERTICES`` points per polygon or polyline, ``MAX_CHECKPOINTS`` check points per accuracy
request, ``MAX_CONTROL_POINTS`` control points per resection.
"""

from __future__ import annotations

from apiflask import Schema, fields
from apiflask.validators import Length, Range
from marshmallow import ValidationError, validates_schema

from mri3d.api.schemas import MAX_ID, CrsField, JsonBoolean, JsonFloat, WholeNumber, schema_rule

MAX_OBSERVATIONS = 32
MAX_VERTICES = 64
MAX_CHECKPOINTS = 100
MAX_CONTROL_POINTS = 1000
MAX_COORDINATE = 1e8      # |x|, |y|, |z| of a true coordinate (metres or degrees): 100,000 km
MAX_PIXEL = 1e6           # |u|, |v| of a pixel
DIST_COUNTS = (4, 5, 8, 12, 14)  # distortion coefficient counts OpenCV takes
MIN_SIGMA_PX = 1e-3        # image noise below a thousandth of a pixel is no measurement (and 1/sigma^2 overflows)
SIGMA_PX = {"validate": Range(min=MIN_SIGMA_PX, max=100)}

EXAMPLE_PAIR_ID = 1
EXAMPLE_LEFT_PX = [420.0, 270.0]   # the snow bank left of the lane in the Karlsruhe demo's first pairs
EXAMPLE_K = [[645.2401, 0.0, 635.9587], [0.0, 645.2401, 194.1291], [0.0, 0.0, 1.0]]   # its left camera


class Pixel(fields.List):
    """[u, v] in pixels: (column, row), the centre of the top-left pixel at (0, 0)."""

    def __init__(self, description: str, example=EXAMPLE_LEFT_PX, **kwargs):
        super().__init__(JsonFloat(allow_nan=False, validate=Range(-MAX_PIXEL, MAX_PIXEL)),
                         validate=Length(equal=2, error="must be [u, v]: two numbers, pixels"),
                         metadata={"description": description, "example": example}, **kwargs)


def _stored_id(description: str, example: int = EXAMPLE_PAIR_ID, **kwargs) -> fields.Integer:
    return WholeNumber(validate=Range(min=1, max=MAX_ID),
                          metadata={"description": description, "example": example}, **kwargs)


class Observation(Schema):
    image_id = _stored_id("A stored image.", required=True)
    px = Pixel("The point in that image, pixels ((u, v) = (column, row); top-left pixel centre (0, 0)).",
               required=True)


def _observations(**kwargs) -> fields.List:
    return fields.List(fields.Nested(Observation), validate=Length(min=2, max=MAX_OBSERVATIONS), metadata={
        "description": f"n-ray intersection: the point in 2 to {MAX_OBSERVATIONS} stored images of any pairs "
                       "or epochs (each image once, all of one project).",
        "example": [{"image_id": 1, "px": [420.0, 270.0]}, {"image_id": 2, "px": [395.3, 270.0]}]}, **kwargs)


BY_PAIR = ("pair_id", "left_px", "right_px")
ONE_KIND = {"anyOf": [
    {"required": ["pair_id", "left_px"], "not": {"required": ["observations"]}},
    {"required": ["observations"], "not": {"anyOf": [{"required": [name]} for name in BY_PAIR]}},
], "description": "A point: `pair_id` with `left_px` (and optionally `right_px`), or `observations`; "
                  "not both."}


@schema_rule(**ONE_KIND)
class PointSpec(Schema):
    """A point: a pair and a left pixel (right pixel matched or given), or observations in any images."""

    pair_id = _stored_id("A stored pair.")
    left_px = Pixel("The point in the pair's left image, pixels.")
    right_px = Pixel("Its conjugate in the right image, pixels; found by matching along the epipolar line "
                     "when left out.", example=[395.3, 270.0])
    observations = _observations()
    sigma_px = JsonFloat(allow_nan=False, **SIGMA_PX, metadata={
        "description": "1-sigma image measurement noise, pixels, in [0.001, 100]; default: the matcher's estimate, "
                       "else 0.5.", "example": 0.5})

    @validates_schema
    def one_kind(self, data, **kwargs):
        by_pair = any(name in data for name in BY_PAIR)
        if by_pair == ("observations" in data):
            raise ValidationError("give either pair_id with left_px, or observations", "pair_id")
        if by_pair and not ("pair_id" in data and "left_px" in data):
            raise ValidationError("pair_id and left_px go together", "left_px" if "pair_id" in data else "pair_id")


@schema_rule(**ONE_KIND)
class PointRequest(PointSpec):
    crs = CrsField("Also give the point in this CRS (`position.crs_xyz`).")


class PointsRequest(Schema):
    observations = _observations(required=True)
    sigma_px = JsonFloat(allow_nan=False, **SIGMA_PX, metadata={"description": "As in `/measure/point`."})
    crs = CrsField("Also give the point in this CRS (`position.crs_xyz`).")


class DistanceRequest(Schema):
    a = fields.Nested(PointSpec, required=True)
    b = fields.Nested(PointSpec, required=True)


class PolygonRequest(Schema):
    points = fields.List(fields.Nested(PointSpec), required=True, validate=Length(min=2, max=MAX_VERTICES),
                         metadata={"description": f"Vertices in order, at most {MAX_VERTICES}: three or more for "
                                                  "a polygon, two or more for a polyline."})
    closed = JsonBoolean(load_default=True, metadata={"description": "A polygon (true) or a polyline (false)."})


class MonoplotRequest(Schema):
    image_id = _stored_id("The stored image (any camera: a pair's left or right, or a single photo).", required=True)
    px = Pixel("The point in that image as stored (raw: lens distortion is removed with the camera's model), "
               "pixels.", required=True)
    terrain_map_id = _stored_id("The terrain map whose elevation grid is the DSM (`GET /terrain/maps`; built "
                                "with `mri3d terrain build --grid`); default: the newest map of the image's drive "
                                "that has one.")
    sigma_px = JsonFloat(allow_nan=False, **SIGMA_PX, metadata={
        "description": "1-sigma of the pixel, pixels (default 0.5).", "example": 0.5})
    sigma_dsm_m = JsonFloat(allow_nan=False, validate=Range(min=0, max=1000, min_inclusive=False), metadata={
        "description": "The DSM's own 1-sigma height error, metres (default 0.10): a GeoTIFF does not carry it.",
        "example": 0.1, "exclusiveMinimum": 0})
    max_range_m = JsonFloat(allow_nan=False, validate=Range(min=0, max=10_000, min_inclusive=False), metadata={
        "description": "How far along the ray to look for the surface, metres (default 200).", "example": 200.0,
        "exclusiveMinimum": 0})


class MeasuredPosition(Schema):
    lat_deg = JsonFloat()
    lon_deg = JsonFloat()
    h_m = JsonFloat(metadata={"description": "Ellipsoidal height (WGS 84), metres."})
    ecef_m = fields.List(JsonFloat())
    enu_m = fields.List(JsonFloat())
    crs = fields.String()
    crs_xyz = fields.List(JsonFloat(), metadata={
        "description": "The point in `crs`; z is that CRS's own height (above its vertical datum, through the "
                       "geoid grid, for a compound CRS; ellipsoidal for a 2D CRS)."})
    crs_transformation = fields.String(metadata={
        "description": "The transformation PROJ applied, e.g. 'WGS 84 to EGM96 height (1) + UTM zone 32N'."})


class PointResult(Schema):
    position = fields.Nested(MeasuredPosition)
    covariance_enu_m2 = fields.List(fields.List(JsonFloat()), metadata={
        "description": "3x3 covariance in ENU (m^2): image noise and pose uncertainty."})
    covariance_ecef_m2 = fields.List(fields.List(JsonFloat()))
    covariance_crs = fields.List(fields.List(JsonFloat()), metadata={
        "description": "3x3 covariance in the asked CRS's units (first-order, through pyproj), only with `crs`."})
    sigma_crs = fields.List(JsonFloat(), metadata={"description": "1-sigma per CRS axis, only with `crs`."})
    sigma_enu_m = fields.List(JsonFloat(), metadata={"description": "1-sigma east, north, up (m)."})
    sigma_image_only_enu_m = fields.List(JsonFloat(), metadata={"description": "1-sigma from image noise only."})
    sigma_pose_only_enu_m = fields.List(JsonFloat(), metadata={"description": "1-sigma from pose errors only."})
    residuals_px = fields.List(fields.List(JsonFloat()), metadata={"description": "Per ray, observed - "
                                                                                     "projected, pixels."})
    sigma0_px = JsonFloat(metadata={"description": "A-posteriori sigma of unit weight (pixels)."})
    dop = fields.Dict(metadata={"description": "XDOP, YDOP, ZDOP, PDOP (ENU axes), metres per pixel."})
    intersection_angle_deg = JsonFloat()
    range_m = fields.List(JsonFloat(), metadata={"description": "Distance from each camera, metres."})
    image_ids = fields.List(fields.Integer())
    right_px = fields.List(JsonFloat(), metadata={"description": "The right image's pixel used."})
    match_score = JsonFloat(allow_none=True, metadata={"description": "NCC of the match (null if given)."})
    match_second_score = JsonFloat(metadata={"description": "Best NCC elsewhere on the epipolar line."})
    match_sigma_px = JsonFloat()
    sigma_px = JsonFloat(metadata={"description": "The image noise used, pixels."})
    y_parallax_px = JsonFloat(metadata={"description": "Vertical parallax in the rectified pair, pixels."})
    y_parallax_m = JsonFloat(metadata={"description": "The same at the point's range, metres."})
    pair_id = fields.Integer()


class DistanceResult(Schema):
    a = fields.Nested(PointResult)
    b = fields.Nested(PointResult)
    distance_m = JsonFloat()
    sigma_distance_m = JsonFloat(metadata={"description": "With the correlation of shared poses."})
    sigma_distance_if_uncorrelated_m = JsonFloat(metadata={"description": "As if the points were independent."})
    horizontal_distance_m = JsonFloat()
    sigma_horizontal_distance_m = JsonFloat()
    height_difference_m = JsonFloat(metadata={"description": "b minus a, up, metres."})
    sigma_height_difference_m = JsonFloat()


class PolygonResult(Schema):
    points = fields.List(fields.Nested(PointResult))
    perimeter_m = JsonFloat()
    sigma_perimeter_m = JsonFloat()
    length_m = JsonFloat()
    sigma_length_m = JsonFloat()
    area_horizontal_m2 = JsonFloat(metadata={"description": "Area projected on the ENU horizontal plane."})
    sigma_area_horizontal_m2 = JsonFloat()
    area_3d_m2 = JsonFloat(metadata={"description": "Area of the (planar) polygon in 3D."})
    sigma_area_3d_m2 = JsonFloat()


def _xyz(description: str, example) -> fields.List:
    return fields.List(JsonFloat(allow_nan=False, validate=Range(-MAX_COORDINATE, MAX_COORDINATE)),
                       required=True, validate=Length(equal=3, error="must be [x, y, z]: three numbers"),
                       metadata={"description": description, "example": example})


@schema_rule(**ONE_KIND)
class CheckPointSpec(PointSpec):
    id = fields.String(validate=Length(max=200), metadata={"example": "P1"})
    xyz = _xyz("True coordinates in `crs` (x/easting/longitude first; `enu`: metres in the project's frame).",
               [8.5, 1.8, -1.4])


class AccuracyRequest(Schema):
    crs = CrsField("CRS of the true coordinates, or `enu` (the project's own frame, metres).", load_default="enu",
                   example="enu")
    points = fields.List(fields.Nested(CheckPointSpec), required=True,
                         validate=Length(min=1, max=MAX_CHECKPOINTS), metadata={
                             "description": f"1 to {MAX_CHECKPOINTS} check points.",
                             "example": [{"id": "P1", "pair_id": EXAMPLE_PAIR_ID, "left_px": EXAMPLE_LEFT_PX,
                                          "xyz": [8.5, 1.8, -1.4]}]})


class AccuracyResult(Schema):
    points = fields.List(fields.Dict(), metadata={"description": "Per point: id, error_enu_m, error_3d_m, "
                                                                 "object_distance_m, sigma_enu_m, normalised_error, "
                                                                 "nees, measured_enu_m, true_enu_m."})
    summary = fields.Dict(metadata={"description": "count, refused, mean_m, rms_m, max_abs_m, rms_3d_m, "
                                                   "rms_normalised, mean_nees."})


def _dist_length(value) -> None:
    if len(value) not in DIST_COUNTS:
        raise ValidationError(f"must have {', '.join(map(str, DIST_COUNTS[:-1]))} or {DIST_COUNTS[-1]} "
                              "coefficients (OpenCV's models)")


DIST_DOC = {"anyOf": [{"type": "array", "minItems": lo, "maxItems": hi} for lo, hi in ((4, 5), (8, 8), (12, 12),
                                                                                   (14, 14))]}


def dist_field(**kwargs) -> fields.List:
    """OpenCV distortion coefficients: 4, 5, 8, 12 or 14 finite numbers."""
    return fields.List(JsonFloat(allow_nan=False, validate=Range(-1e6, 1e6)), validate=_dist_length, metadata={
        "description": "OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]]): "
                       "4, 5, 8, 12 or 14 numbers. Default: none.", "example": [0.0, 0.0, 0.0, 0.0, 0.0],
        **DIST_DOC}, **kwargs)


def matrix3x3(description: str, example, **kwargs) -> fields.List:
    row = fields.List(JsonFloat(allow_nan=False, validate=Range(-1e9, 1e9)), validate=Length(equal=3))
    return fields.List(row, validate=Length(equal=3, error="must be 3x3"),
                       metadata={"description": description, "example": example}, **kwargs)



class ResectionCamera(Schema):
    K = matrix3x3("3x3 intrinsics, pixels: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], fx and fy > 0.", EXAMPLE_K,
                  required=True)
    size = fields.List(WholeNumber(validate=Range(1, 100_000)), required=True,
                       validate=Length(equal=2), metadata={"description": "[width, height], pixels.",
                                                           "example": [1344, 372]})
    dist = dist_field()


class ControlPointSchema(Schema):
    id = fields.String(validate=Length(max=200), metadata={"example": "P1"})
    px = Pixel("The control point in the photo, raw pixels.", required=True)
    xyz = _xyz("Its true coordinates in `crs` (x/easting/longitude first).", [8.3645, 49.0114, 113.2])


CAMERA_OR_IMAGE = {"anyOf": [
    {"required": ["camera"], "not": {"anyOf": [{"required": ["image_id"]}, {"required": ["apply"],
                                                                           "properties": {"apply": {"enum": [True]}}}]}},
    {"required": ["image_id"], "not": {"required": ["camera"]}},
], "description": "Give `camera` (a photo) or `image_id` (a stored image, which `apply` may update); not both."}
# pixels of pair 1's left image (Karlsruhe demo) and the points /measure/point answers for them: a resection
# of that camera from these answers 200
EXAMPLE_CONTROL_POINTS = [
    {"id": "G0", "px": [420.0, 270.0], "xyz": [8.36430549, 49.01138872, 162.619]},
    {"id": "G1", "px": [790.0, 150.0], "xyz": [8.36457142, 49.01129398, 163.855]},
    {"id": "G2", "px": [300.0, 200.0], "xyz": [8.36428866, 49.01139559, 163.53]},
    {"id": "G3", "px": [900.0, 200.0], "xyz": [8.36439521, 49.01130819, 162.815]}]


@schema_rule(**CAMERA_OR_IMAGE)
class ResectionRequest(Schema):
    camera = fields.Nested(ResectionCamera, metadata={"description": "The photo's camera; or give image_id."})
    image_id = _stored_id("Resect a stored image with its own camera, in its project's ENU frame.")
    apply = JsonBoolean(load_default=False, metadata={
        "description": "With image_id: make the resection the image's current pose (the direct one stays on record). "
                       "Needs an editor token (`Authorization: Bearer ...`). Refused (422, code "
                       "`move_beyond_sigma`) when the move is beyond the two poses' stated sigmas: d' (C_current + "
                       "C_new)^-1 d above the 99 % chi-square bound for 6 dof (16.81), unless `force`."})
    force = JsonBoolean(load_default=False, metadata={
        "description": "With apply: apply even a move beyond the poses' stated sigmas (see `move` in the answer)."})
    control_points = fields.List(fields.Nested(ControlPointSchema), required=True,
                                 validate=Length(min=4, max=MAX_CONTROL_POINTS), metadata={
                                     "description": f"4 to {MAX_CONTROL_POINTS} control points (5 or more with "
                                                    "`estimate_focal`), after `exclude`.",
                                     "example": EXAMPLE_CONTROL_POINTS})
    crs = CrsField("CRS of the control points' `xyz`.", load_default="EPSG:4979", example="EPSG:4979")
    sigma_px = JsonFloat(load_default=1.0, allow_nan=False, **SIGMA_PX, metadata={
        "description": "1-sigma of the control points' pixels, in [0.001, 100]."})
    estimate_focal = JsonBoolean(load_default=False)
    exclude = fields.List(fields.String(validate=Length(max=200)), validate=Length(max=MAX_CONTROL_POINTS),
                          metadata={"description": "Control point ids to leave out (blunders); at least four "
                                                   "(five with `estimate_focal`) must remain.", "example": []})

    @validates_schema
    def camera_or_image(self, data, **kwargs):
        if ("camera" in data) == ("image_id" in data):
            raise ValidationError("give either camera or image_id", "camera")
        if data.get("apply") and "image_id" not in data:
            raise ValidationError("apply needs image_id", "apply")


class ResectionResult(Schema):
    position = fields.Nested(MeasuredPosition)
    enu_origin = fields.Dict()
    R_enu_from_cam = fields.List(fields.List(JsonFloat()))
    T_enu_from_cam = fields.List(fields.List(JsonFloat()))
    attitude_deg = fields.Dict()
    sigma0_px = JsonFloat(metadata={"description": "A-posteriori RMS residual, pixels (Liu Eq. 5)."})
    variance_factor = JsonFloat()
    covariance = fields.Dict(metadata={"description": "6x6 sigma0^2 (A'PA)^-1 in ENU (m, rad)."})
    sigma = fields.Dict()
    dop = fields.Dict(metadata={"description": "XDOP, YDOP, ZDOP, PDOP (m/px), omegaDOP, phiDOP, kappaDOP, ADOP "
                                               "(deg/px): sqrt diag (A'A)^-1 with unit weights."})
    residuals_px = fields.List(fields.Dict())
    blunders = fields.List(fields.String(), metadata={"description": "Points failing data snooping (|w| > 3.29)."})
    iterations = fields.Integer()
    focal_px = JsonFloat(allow_none=True)
    focal_sigma_px = JsonFloat(allow_none=True)
    control_points = fields.Integer()
    image_id = fields.Integer()
    applied = JsonBoolean()
    pose_id = fields.Integer()
    move = fields.Dict(metadata={
        "description": "With image_id: how far the resection moves the camera from its current pose: position_m, "
                       "position_enu_m, rotation_deg, rotation_enu_deg, sigma {mahalanobis = sqrt(chi2), chi2 "
                       "(with the sum of the two poses' 6x6 covariances; null when not positive definite), "
                       "chi2_bound (16.81: 6 dof, 99 %), per_axis (|d| / sigma of the current pose)} and "
                       "beyond_sigma (chi2 > chi2_bound: apply is refused without force)."})


class DsmUsed(Schema):
    source = fields.String(metadata={"description": "Which DSM: the terrain map's id and drive."})
    heights = fields.String(metadata={"description": "`enu` (the project frame's up, mri3d's terrain grids) or "
                                                     "`ellipsoidal`."})
    cell_m = JsonFloat(metadata={"description": "The DSM's cell size, metres."})
    sigma_m = JsonFloat(metadata={"description": "The DSM height sigma used, metres."})


class MonoplotResult(Schema):
    position = fields.Nested(MeasuredPosition)
    covariance_enu_m2 = fields.List(fields.List(JsonFloat()), metadata={
        "description": "3x3 covariance in ENU (m^2): pose, pixel and DSM height errors."})
    covariance_ecef_m2 = fields.List(fields.List(JsonFloat()))
    sigma_enu_m = fields.List(JsonFloat())
    sigma_pose_only_enu_m = fields.List(JsonFloat())
    sigma_pixel_only_enu_m = fields.List(JsonFloat())
    sigma_dsm_only_enu_m = fields.List(JsonFloat())
    range_m = JsonFloat(metadata={"description": "Camera to point, metres."})
    incidence_deg = JsonFloat(metadata={"description": "Angle between the ray and the surface normal, degrees "
                                                       "(90: grazing; refused within 1 degree of it)."})
    slope_deg = JsonFloat(metadata={"description": "The surface's slope at the point, degrees."})
    image_id = fields.Integer()
    px = fields.List(JsonFloat())
    sigma_px = JsonFloat()
    dsm = fields.Nested(DsmUsed)
