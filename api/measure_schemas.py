"""Request and response schemas of the measurement routes (types only; mri3d checks the rest)."""

from __future__ import annotations

from apiflask import Schema, fields
from marshmallow import ValidationError, validates_schema


class Pixel(fields.List):
    """[u, v] in pixels: (column, row), the centre of the top-left pixel at (0, 0)."""

    def __init__(self, description: str, **kwargs):
        super().__init__(fields.Float(allow_nan=False), metadata={"description": description,
                                                                 "example": [640.5, 200.25]}, **kwargs)

    def _deserialize(self, value, attr, data, **kwargs):
        out = super()._deserialize(value, attr, data, **kwargs)
        if len(out) != 2:
            raise ValidationError("must be [u, v]: two numbers, pixels")
        return out


class Observation(Schema):
    image_id = fields.Integer(required=True, strict=True, metadata={"example": 1})
    px = Pixel("The point in that image, pixels ((u, v) = (column, row); top-left pixel centre (0, 0)).",
               required=True)


class PointSpec(Schema):
    """A point: a pair and a left pixel (right pixel matched or given), or observations in any images."""

    pair_id = fields.Integer(strict=True, metadata={"description": "A stored pair.", "example": 1})
    left_px = Pixel("The point in the pair's left image, pixels.")
    right_px = Pixel("Its conjugate in the right image, pixels; found by matching along the epipolar line "
                     "when left out.")
    observations = fields.List(fields.Nested(Observation), metadata={
        "description": "n-ray intersection instead: the point in two or more stored images of any pairs or epochs."})
    sigma_px = fields.Float(allow_nan=False, metadata={
        "description": "1-sigma image measurement noise, pixels; default: the matcher's estimate, else 0.5."})

    @validates_schema
    def one_kind(self, data, **kwargs):
        by_pair = "pair_id" in data or "left_px" in data
        if by_pair == ("observations" in data):
            raise ValidationError("give either pair_id with left_px, or observations", "pair_id")
        if by_pair and not ("pair_id" in data and "left_px" in data):
            raise ValidationError("pair_id and left_px go together", "left_px" if "pair_id" in data else "pair_id")


class PointRequest(PointSpec):
    crs = fields.String(metadata={"description": "Also give the point in this CRS (`position.crs_xyz`).",
                                  "example": "EPSG:32632"})


class PointsRequest(Schema):
    observations = fields.List(fields.Nested(Observation), required=True)
    sigma_px = fields.Float(allow_nan=False)
    crs = fields.String()


class DistanceRequest(Schema):
    a = fields.Nested(PointSpec, required=True)
    b = fields.Nested(PointSpec, required=True)


class PolygonRequest(Schema):
    points = fields.List(fields.Nested(PointSpec), required=True, metadata={
        "description": "Vertices in order; three or more for a polygon, two or more for a polyline."})
    closed = fields.Boolean(load_default=True, metadata={"description": "A polygon (true) or a polyline (false)."})


class MeasuredPosition(Schema):
    lat_deg = fields.Float()
    lon_deg = fields.Float()
    h_m = fields.Float(metadata={"description": "Ellipsoidal height (WGS 84), metres."})
    ecef_m = fields.List(fields.Float())
    enu_m = fields.List(fields.Float())
    crs = fields.String()
    crs_xyz = fields.List(fields.Float(), metadata={
        "description": "The point in `crs`; z is that CRS's own height (above its vertical datum, through the "
                       "geoid grid, for a compound CRS; ellipsoidal for a 2D CRS)."})
    crs_transformation = fields.String(metadata={
        "description": "The transformation PROJ applied, e.g. 'WGS 84 to EGM96 height (1) + UTM zone 32N'."})


class PointResult(Schema):
    position = fields.Nested(MeasuredPosition)
    covariance_enu_m2 = fields.List(fields.List(fields.Float()), metadata={
        "description": "3x3 covariance in ENU (m^2): image noise and pose uncertainty."})
    covariance_ecef_m2 = fields.List(fields.List(fields.Float()))
    covariance_crs = fields.List(fields.List(fields.Float()), metadata={
        "description": "3x3 covariance in the asked CRS's units (first-order, through pyproj), only with `crs`."})
    sigma_crs = fields.List(fields.Float(), metadata={"description": "1-sigma per CRS axis, only with `crs`."})
    sigma_enu_m = fields.List(fields.Float(), metadata={"description": "1-sigma east, north, up (m)."})
    sigma_image_only_enu_m = fields.List(fields.Float(), metadata={"description": "1-sigma from image noise only."})
    sigma_pose_only_enu_m = fields.List(fields.Float(), metadata={"description": "1-sigma from pose errors only."})
    residuals_px = fields.List(fields.List(fields.Float()), metadata={"description": "Per ray, observed - "
                                                                                     "projected, pixels."})
    sigma0_px = fields.Float(metadata={"description": "A-posteriori sigma of unit weight (pixels)."})
    dop = fields.Dict(metadata={"description": "XDOP, YDOP, ZDOP, PDOP (ENU axes), metres per pixel."})
    intersection_angle_deg = fields.Float()
    range_m = fields.List(fields.Float(), metadata={"description": "Distance from each camera, metres."})
    image_ids = fields.List(fields.Integer())
    right_px = fields.List(fields.Float(), metadata={"description": "The right image's pixel used."})
    match_score = fields.Float(allow_none=True, metadata={"description": "NCC of the match (null if given)."})
    match_second_score = fields.Float(metadata={"description": "Best NCC elsewhere on the epipolar line."})
    match_sigma_px = fields.Float()
    sigma_px = fields.Float(metadata={"description": "The image noise used, pixels."})
    y_parallax_px = fields.Float(metadata={"description": "Vertical parallax in the rectified pair, pixels."})
    y_parallax_m = fields.Float(metadata={"description": "The same at the point's range, metres."})
    pair_id = fields.Integer()


class DistanceResult(Schema):
    a = fields.Nested(PointResult)
    b = fields.Nested(PointResult)
    distance_m = fields.Float()
    sigma_distance_m = fields.Float(metadata={"description": "With the correlation of shared poses."})
    sigma_distance_if_uncorrelated_m = fields.Float(metadata={"description": "As if the points were independent."})
    horizontal_distance_m = fields.Float()
    sigma_horizontal_distance_m = fields.Float()
    height_difference_m = fields.Float(metadata={"description": "b minus a, up, metres."})
    sigma_height_difference_m = fields.Float()


class PolygonResult(Schema):
    points = fields.List(fields.Nested(PointResult))
    perimeter_m = fields.Float()
    sigma_perimeter_m = fields.Float()
    length_m = fields.Float()
    sigma_length_m = fields.Float()
    area_horizontal_m2 = fields.Float(metadata={"description": "Area projected on the ENU horizontal plane."})
    sigma_area_horizontal_m2 = fields.Float()
    area_3d_m2 = fields.Float(metadata={"description": "Area of the (planar) polygon in 3D."})
    sigma_area_3d_m2 = fields.Float()


class CheckPointSpec(PointSpec):
    id = fields.String(metadata={"example": "P1"})
    xyz = fields.List(fields.Float(allow_nan=False), required=True, metadata={
        "description": "True coordinates in `crs` (x/easting/longitude first).", "example": [8.5, 1.8, -1.4]})


class AccuracyRequest(Schema):
    crs = fields.String(load_default="enu", metadata={"description": "CRS of the true coordinates, or 'enu'.",
                                                      "example": "EPSG:32632"})
    points = fields.List(fields.Nested(CheckPointSpec), required=True)


class AccuracyResult(Schema):
    points = fields.List(fields.Dict(), metadata={"description": "Per point: id, error_enu_m, error_3d_m, "
                                                                 "object_distance_m, sigma_enu_m, normalised_error, "
                                                                 "nees, measured_enu_m, true_enu_m."})
    summary = fields.Dict(metadata={"description": "count, refused, mean_m, rms_m, max_abs_m, rms_3d_m, "
                                                   "rms_normalised, mean_nees."})


class ResectionCamera(Schema):
    K = fields.List(fields.List(fields.Float()), required=True, metadata={"description": "3x3 intrinsics, pixels."})
    size = fields.List(fields.Integer(), required=True, metadata={"description": "[width, height], pixels."})
    dist = fields.List(fields.Float(), metadata={"description": "OpenCV distortion coefficients."})


class ControlPointSchema(Schema):
    id = fields.String()
    px = Pixel("The control point in the photo, raw pixels.", required=True)
    xyz = fields.List(fields.Float(allow_nan=False), required=True, metadata={
        "description": "Its true coordinates in `crs` (x/easting/longitude first)."})


class ResectionRequest(Schema):
    camera = fields.Nested(ResectionCamera, metadata={"description": "The photo's camera; or give image_id."})
    image_id = fields.Integer(strict=True, metadata={"description": "Resect a stored image with its own camera, "
                                                                    "in its project's ENU frame."})
    apply = fields.Boolean(load_default=False, metadata={
        "description": "With image_id: make the resection the image's current pose (the direct one stays on record)."})
    control_points = fields.List(fields.Nested(ControlPointSchema), required=True)
    crs = fields.String(load_default="EPSG:4979", metadata={"example": "EPSG:32632"})
    sigma_px = fields.Float(load_default=1.0)
    estimate_focal = fields.Boolean(load_default=False)
    exclude = fields.List(fields.String(), metadata={"description": "Control point ids to leave out (blunders)."})

    @validates_schema
    def camera_or_image(self, data, **kwargs):
        if ("camera" in data) == ("image_id" in data):
            raise ValidationError("give either camera or image_id", "camera")
        if data.get("apply") and "image_id" not in data:
            raise ValidationError("apply needs image_id", "apply")


class ResectionResult(Schema):
    position = fields.Nested(MeasuredPosition)
    enu_origin = fields.Dict()
    R_enu_from_cam = fields.List(fields.List(fields.Float()))
    T_enu_from_cam = fields.List(fields.List(fields.Float()))
    attitude_deg = fields.Dict()
    sigma0_px = fields.Float(metadata={"description": "A-posteriori RMS residual, pixels (Liu Eq. 5)."})
    variance_factor = fields.Float()
    covariance = fields.Dict(metadata={"description": "6x6 sigma0^2 (A'PA)^-1 in ENU (m, rad)."})
    sigma = fields.Dict()
    dop = fields.Dict(metadata={"description": "XDOP, YDOP, ZDOP, PDOP (m/px), omegaDOP, phiDOP, kappaDOP, ADOP "
                                               "(deg/px): sqrt diag (A'A)^-1 with unit weights."})
    residuals_px = fields.List(fields.Dict())
    blunders = fields.List(fields.String(), metadata={"description": "Points failing data snooping (|w| > 3.29)."})
    iterations = fields.Integer()
    focal_px = fields.Float(allow_none=True)
    focal_sigma_px = fields.Float(allow_none=True)
    control_points = fields.Integer()
    image_id = fields.Integer()
    applied = fields.Boolean()
    pose_id = fields.Integer()
