"""Pose history of a stored image, and restoring an earlier pose (``/api/v1/images/{image_id}/...``)."""

from __future__ import annotations

from apiflask import APIBlueprint
from marshmallow import RAISE

from mri3d.api import auth
from mri3d.api.context import get_store, stored_id
from mri3d.api.pose_schemas import PoseHistory, RestoreRequest, RestoreResult
from mri3d.quality import pose_history

bp = APIBlueprint("poses", __name__, url_prefix="/api/v1", tag="poses")


@bp.get("/images/<int:image_id>/poses")
@bp.output(PoseHistory)
@bp.doc(summary="Every pose an image has had", responses={404: "Unknown image"}, description="""\
Oldest first, with each pose's source, note, 4x4 `T_enu_from_cam`, 6x6 covariance (ENU, m and rad), sigmas and
projection centre; `current` marks the one in use. Poses are never overwritten: a resection, an adjustment or a
restore adds a row.""")
def list_poses(image_id: int):
    return pose_history.pose_history(get_store(), stored_id(image_id, "image_id"))


@bp.post("/images/<int:image_id>/pose/restore")
@bp.input(RestoreRequest, arg_name="body", unknown=RAISE)
@bp.output(RestoreResult)
@bp.doc(summary="Make an earlier pose of an image current again", security=auth.REQUIRED, responses={
    403: auth.RESPONSES[403], 404: "Unknown image or pose",
    422: "The pose belongs to another image, or is the current pose already"}, description="""\
Needs an editor token. Appends a copy of pose `pose_id` (same source, matrices and covariance; note "restored
from pose N by <token name>") and makes it current, with the image's geodetic position recomputed; the history
grows by one. The answer says how far the camera moved (`move`).""")
@auth.requires_role("editor")
def restore_pose(image_id: int, body):
    return pose_history.restore_pose(get_store(), stored_id(image_id, "image_id"), body["pose_id"],
                                     by=f"token {auth.token_name()}")
