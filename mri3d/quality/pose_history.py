"""A stored image's pose history: listing it, restoring an earlier pose, and how far a new pose moves the camera.

Poses are append-only: every change of an image's pose (ingest, resection, adjustment, restoring) adds a row
and makes it current; nothing is overwritten. Restoring pose N adds a copy of N (same source, matrices and
covariance, note "restored from pose N by <who>") and recomputes the image's geodetic position from it.

Frames and units: ``T_enu_from_cam`` is 4x4 in the project's ENU frame (metres); the 6x6 covariance is in
(e, n, u, theta_e, theta_n, theta_u), metres and radians, the attitude error a small rotation about the ENU
axes applied on the left (``R_true = exp(theta) @ R_enu_from_cam``), as ``mri3d.pose.georeference`` and the
resection state it.
"""

from __future__ import annotations

import numpy as np

from mri3d.adjustment import so3
from mri3d.catalog import check_id, project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, Mri3dError, NotFoundError

MOVE_CHI2_BOUND = 16.8119  # chi-square, 6 degrees of freedom, 99 %: a consistent new pose exceeds it 1 % of the time


class PoseMoveRefused(GeometryError):
    """A new pose moves the camera further than both poses' stated uncertainties explain; ``move`` holds the
    figures."""

    code = "move_beyond_sigma"

    def __init__(self, reason: str, move: dict):
        self.move = move
        super().__init__(reason, "apply")


def pose_move(T_enu_from_cam_current, covariance_current, T_enu_from_cam_new, covariance_new=None) -> dict:
    """How far ``T_enu_from_cam_new`` moves the camera from ``T_enu_from_cam_current`` (4x4), in metres, degrees, in
    units of the current pose's stated sigmas, and whether the two poses are consistent.

    The move is d = (c_new - c_current, log(R_new R_current^T)): ENU metres and the small ENU rotation taking
    the current attitude to the new one, the parametrisation of the 6x6 covariances (m^2, rad^2).
    ``sigma.per_axis`` is |d_i| / sigma_i of the current pose (which axis moved, and by how many of its own
    sigmas). The test: two independent estimates of one pose differ by d with covariance C = C_current +
    C_new, so m2 = d' C^-1 d follows chi-square with 6 degrees of freedom; the move is "beyond sigma"
    (inconsistent) when m2 exceeds :data:`MOVE_CHI2_BOUND` (99 %: a correct new pose is refused 1 % of the
    time). ``sigma.mahalanobis`` is sqrt(m2). When C is not positive definite the move cannot be tested:
    mahalanobis is None and any non-zero move counts as beyond.
    """
    T_old, T_new = np.asarray(T_enu_from_cam_current, float), np.asarray(T_enu_from_cam_new, float)
    C0 = np.asarray(covariance_current, float)
    C = C0 + (np.zeros((6, 6)) if covariance_new is None else np.asarray(covariance_new, float))
    dt = T_new[:3, 3] - T_old[:3, 3]  # ENU m
    theta = so3.log(T_new[:3, :3] @ T_old[:3, :3].T)  # rad, about the ENU axes
    d = np.concatenate([dt, theta])
    sigma = np.sqrt(np.clip(np.diag(C0), 0.0, None))
    try:
        L = np.linalg.cholesky(C)
        m2 = float(np.sum(np.linalg.solve(L, d) ** 2))
    except np.linalg.LinAlgError:
        m2 = None
    per_axis = [float(abs(v) / s) if s > 0 else None for v, s in zip(d, sigma)]
    beyond = (m2 > MOVE_CHI2_BOUND) if m2 is not None else bool(np.any(d != 0))
    return {
        "position_m": float(np.linalg.norm(dt)), "position_enu_m": dt.tolist(),
        "rotation_deg": float(np.degrees(np.linalg.norm(theta))), "rotation_enu_deg": np.degrees(theta).tolist(),
        "sigma": {"mahalanobis": None if m2 is None else float(np.sqrt(m2)), "chi2": m2, "chi2_bound": MOVE_CHI2_BOUND,
                  "per_axis": per_axis,
                  "order": ["e_m", "n_m", "u_m", "theta_e_rad", "theta_n_rad", "theta_u_rad"],
                  "test": ("chi-square (6 dof, 99 %) of the move with the sum of the current and the new pose's "
                           "6x6 covariances" if covariance_new is not None else
                           "chi-square (6 dof, 99 %) of the move with the current pose's 6x6 covariance")},
        "beyond_sigma": beyond,
    }


def describe_move(move: dict) -> str:
    """One line: '1.020 m and 0.051 deg (chi-square 48.2 against 16.8 at 99 %; 6.1 sigma of the current pose
    along e_m)'."""
    s = move["sigma"]
    if s["chi2"] is None:
        return (f"{move['position_m']:.3f} m and {move['rotation_deg']:.4f} deg (no usable covariance to test it "
                f"against)")
    ratios = [(r, name) for r, name in zip(s["per_axis"], s["order"]) if r is not None]
    worst = max(ratios) if ratios else None
    along = f"; {worst[0]:.3g} sigma of the current pose along {worst[1]}" if worst else ""
    return (f"{move['position_m']:.3f} m and {move['rotation_deg']:.4f} deg (chi-square {s['chi2']:.3g} against "
            f"{s['chi2_bound']:.3g} at 99 %{along})")


def current_pose(store: Store, image_id: int) -> dict:
    """The image row (as ``Store.get_image``); NotFoundError for an unknown image."""
    row = store.get_image(check_id(image_id, "image_id"))
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    return row


def _pose_json(frame, pose: dict, current: bool) -> dict:
    T_enu_from_cam = np.array(pose["T_enu_from_cam"], float)
    cov = np.array(pose["covariance"], float)
    lat, lon, h = frame.geodetic_from_enu(T_enu_from_cam[:3, 3][None])[0]
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return {"id": pose["id"], "source": pose["source"], "created_at": pose["created_at"], "note": pose["note"],
            "current": current,
            "position": {"lat_deg": float(lat), "lon_deg": float(lon), "h_m": float(h),
                         "enu_m": T_enu_from_cam[:3, 3].tolist()},
            "T_enu_from_cam": T_enu_from_cam.tolist(), "covariance": cov.tolist(),
            "sigma": {"enu_m": sigma[:3].tolist(), "attitude_deg": np.degrees(sigma[3:]).tolist()}}


def pose_history(store: Store, image_id: int) -> dict:
    """Every pose the image has had, oldest first, with matrices, covariance, sigmas and position (WGS 84 deg,
    ellipsoidal m, ENU m): {image_id, current_pose_id, poses: [...]}."""
    row = current_pose(store, image_id)
    frame = project_frame(store, row["project_id"])
    poses = [_pose_json(frame, store.get_pose(p["id"]), bool(p["current"])) for p in store.pose_history(image_id)]
    return {"image_id": image_id, "current_pose_id": row["pose_id"], "poses": poses}


def restore_pose(store: Store, image_id: int, pose_id: int, by: str) -> dict:
    """Make a copy of the image's earlier pose ``pose_id`` its current pose (a new row: the history stays
    append-only), with the geodetic position recomputed from it; ``by`` names who asked (a token name, a user).

    NotFoundError for an unknown image or pose; Mri3dError (refused) when the pose is another image's or is the
    current one already. Returns {image_id, pose_id (the new row), restored_from, source, note, position, move}.
    """
    with store.write() as tx:
        row = current_pose(tx, image_id)
        old = tx.get_pose(check_id(pose_id, "pose_id"))
        if old is None:
            raise NotFoundError(f"no pose with id {pose_id}", "pose_id")
        if old["image_id"] != image_id:
            raise Mri3dError(f"pose {pose_id} belongs to image {old['image_id']}, not to image {image_id}", "pose_id")
        if row["pose_id"] == pose_id:
            raise Mri3dError(f"pose {pose_id} is image {image_id}'s current pose already", "pose_id")
        frame = project_frame(tx, row["project_id"])
        T_enu_from_cam = np.array(old["T_enu_from_cam"], float)
        lat, lon, h = (float(v) for v in frame.geodetic_from_enu(T_enu_from_cam[:3, 3][None])[0])
        move = pose_move(row["T_enu_from_cam"], row["pose_covariance"], T_enu_from_cam)
        note = f"restored from pose {pose_id} by {by}"
        new_id = tx.set_current_pose(image_id, old["source"], T_enu_from_cam, np.array(old["covariance"], float),
                                     note, lat, lon, h)
    return {"image_id": image_id, "pose_id": new_id, "restored_from": pose_id, "source": old["source"], "note": note,
            "position": {"lat_deg": lat, "lon_deg": lon, "h_m": h, "enu_m": T_enu_from_cam[:3, 3].tolist()},
            "move": move}
