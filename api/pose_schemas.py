"""Schemas of the pose-history routes (``/api/v1/images/{image_id}/poses``, ``.../pose/restore``)."""

from __future__ import annotations

from apiflask import Schema, fields
from apiflask.validators import Range

from mri3d.api.context import MAX_ID


class PosePosition(Schema):
    lat_deg = fields.Float(metadata={"description": "WGS 84 latitude of the projection centre, degrees."})
    lon_deg = fields.Float()
    h_m = fields.Float(metadata={"description": "Ellipsoidal height, metres."})
    enu_m = fields.List(fields.Float(), metadata={"description": "Projection centre in the project's ENU frame."})


class PoseSigma(Schema):
    enu_m = fields.List(fields.Float())
    attitude_deg = fields.List(fields.Float())


class PoseRecord(Schema):
    id = fields.Integer()
    source = fields.String(metadata={"description": "direct, imported, resection or adjusted."})
    created_at = fields.String(metadata={"description": "ISO 8601 UTC."})
    note = fields.String(allow_none=True)
    current = fields.Boolean()
    position = fields.Nested(PosePosition)
    T_enu_from_cam = fields.List(fields.List(fields.Float()), metadata={"description": "4x4, ENU metres."})
    covariance = fields.List(fields.List(fields.Float()), metadata={
        "description": "6x6 (e, n, u, theta_e, theta_n, theta_u), m^2 and rad^2."})
    sigma = fields.Nested(PoseSigma)


class PoseHistory(Schema):
    image_id = fields.Integer()
    current_pose_id = fields.Integer()
    poses = fields.List(fields.Nested(PoseRecord), metadata={"description": "Oldest first."})


class RestoreRequest(Schema):
    pose_id = fields.Integer(required=True, strict=True, validate=Range(min=1, max=MAX_ID), metadata={
        "description": "An earlier pose of this image (from `GET /images/{image_id}/poses`).", "example": 1})


class PoseMove(Schema):
    position_m = fields.Float(metadata={"description": "Distance the projection centre moves, metres."})
    position_enu_m = fields.List(fields.Float())
    rotation_deg = fields.Float(metadata={"description": "Angle of the rotation from the old attitude to the new."})
    rotation_enu_deg = fields.List(fields.Float(), metadata={"description": "That rotation about the ENU axes."})
    sigma = fields.Dict(metadata={"description": "The move in sigma: `mahalanobis` = sqrt(`chi2`) "
                                                 "(full 6x6, null when not positive definite), `chi2_bound`, "
                                                 "`per_axis` (in sigma of the replaced pose)."})
    beyond_sigma = fields.Boolean()


class RestoreResult(Schema):
    image_id = fields.Integer()
    pose_id = fields.Integer(metadata={"description": "The new pose row, now current."})
    restored_from = fields.Integer()
    source = fields.String()
    note = fields.String()
    position = fields.Nested(PosePosition)
    move = fields.Nested(PoseMove, metadata={"description": "How far the restore moved the camera."})
