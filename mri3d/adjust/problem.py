"""The inputs of a drive's bundle adjustment, assembled from storage (issue 12).

:func:`build_problem` reads a stored drive only through the Store's read methods and returns a
:class:`Problem` whose fields are exactly what :func:`mri3d.adjustment.bundle.adjust_drive` takes.

Tie points across epochs
    For every exposure k the STORED SIFT features (``Store.get_features``; a drive without them is
    refused, ``mri3d index`` adds them) are matched by the one matcher
    (:func:`mri3d.vision.features.match`: RootSIFT, ratio 0.8, mutual) left-right within the pair,
    and left/right of k with left/right of k+1 .. k+``window``. Keypoints are undistorted with each
    camera's K and dist (identity for rectified images) before any geometry. A match is kept when

    * within a pair: its symmetric epipolar distance under the calibrated rig extrinsic
      ``T_left_from_right`` is below ``PAIR_EPIPOLAR_PX`` (the rig is rigid: no pose error enters);
    * across exposures: its epipolar distance under the stored DIRECT poses is below
      ``EPIPOLAR_BASE_PX + EPIPOLAR_K * f * (sigma_rot + min(1, sigma_pos / b))`` pixels, where
      sigma_rot and sigma_pos are the largest 1-sigma of the RELATIVE attitude and position of the
      two exposures from the white part of the navigation covariance (the drive-wide bias is common
      to both and cancels), b the distance between the two camera centres, f the focal length. It is
      generous by design (the stored poses may be metres off); to remove the gross mismatches it
      lets through, the survivors must then also agree with a five-point RANSAC essential matrix of
      the image pair (``cv2.findEssentialMat``, threshold ``RANSAC_PX``), which does not use the
      stored poses. An image pair with fewer than ``MIN_PAIR_MATCHES`` survivors gives no matches.

    Each test's rejections are counted in :attr:`Problem.statistics`. The matches are chained into
    tracks by union-find over (image id, keypoint index) (:mod:`mri3d.adjust.tracks`); a track with
    two keypoints in one image is dropped as inconsistent. Each track is triangulated from the
    direct poses (least squares of the distances to its rays); it is dropped when its rays span less
    than ``MIN_RAY_ANGLE_DEG`` (the smallest eigenvalue of sum(I - d d') below 1 - cos(angle), the
    engine's own test; 1 deg, not less: on the 40 Karlsruhe pairs a track at 80 m spanning 0.65 deg ran
    to 110 km in the adjustment, as the poses turned within their degree-level sigmas, and left the
    normal matrix singular; at 1 deg none does), when it lands behind, or nearer than ``MIN_DEPTH_M`` to, any camera that
    sees it, and when one of its observations reprojects more than ``MAX_START_RESIDUAL_PX`` from
    the start (a wrong chain: on Karlsruhe 1 % of the tracks, up to 1500 px; matches near the
    epipole of a forward-moving camera pass every epipolar test). Smaller misfits are left to the
    bundle's Huber weights. ``max_tracks`` keeps only the longest tracks (for speed).

    Measured on the 10 bundled Karlsruhe pairs (stored poses: sigma 1.4 m horizontal, up to 3 deg
    roll): the cross-epoch stored-pose threshold comes out at its cap-free worst (the position
    sigma exceeds the 1 m between exposures), so it rejects nothing there and RANSAC does the work;
    with a well-known trajectory it does reject (the planted-match test shows it).

Navigation covariance (a model assumption; no data were fitted)
    The stored direct-pose covariance is the camera's, propagated from the GNSS/INS covariance and
    the mount sigmas (:func:`mri3d.pose.georeference.camera_pose`). The mount part is taken out
    again (``R_enu_from_imu diag(sigma^2) R_enu_from_imu'`` for lever arm and boresight, as that
    function added it; eigenvalues floored at ``COVARIANCE_FLOOR`` of the largest) because the
    mount is its own unknown with its own prior (:class:`MountPrior`). What remains is GNSS/INS
    error, which is correlated in time; it is modelled as ``bias_share`` of its variance in ONE
    drive-wide bias (BiasPrior sigmas = sqrt(bias_share * diagonal), averaged over the drive,
    ENU position and attitude) and ``(1 - bias_share)`` of the covariance as white noise per epoch
    (:attr:`Navigation.covariance`). bias_share = 0.5 is a default, not a measured value.

Control and check points
    ``gcp_file`` (``gcp_list.txt`` or CSV, :func:`mri3d.quality.resection.read_control_points`):
    image names are matched to the drive's stored images by the end of their source path;
    coordinates go from the file's CRS to the project's ENU (pyproj via
    :mod:`mri3d.frames.geodesy`). Each named point becomes one track of its undistorted image
    observations, with the known position as its starting landmark. Neither file format carries a
    sigma, so every control point gets ``control_sigma_m`` (default 0.01 m) on each ENU axis.
    Names in ``check_names`` become check points (in the problem, not in the adjustment). A point
    seen in fewer than two of the drive's images cannot be a track and is skipped (counted).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mri3d.adjust.tracks import TrackBuilder
from mri3d.adjustment.bundle_inputs import (
    BiasPrior,
    CheckPoints,
    ControlPoints,
    MountPrior,
    Navigation,
    Observations,
    StereoRig,
)
from mri3d.adjustment.errors import InvalidInput
from mri3d.catalog import project_frame
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.frames.geodesy import geodetic_from_crs
from mri3d.quality.resection import read_control_points
from mri3d.relocalize.landmarks import View, epipolar_distance_px, feature_scale
from mri3d.vision.features import MAX_SIDE_PX, match
from mri3d.vision.rectification import undistorted_pixels

__all__ = ["Problem", "build_problem", "epipolar_filter", "split_navigation_covariance", "PAIR_EPIPOLAR_PX",
           "EPIPOLAR_BASE_PX", "EPIPOLAR_K", "RANSAC_PX", "MIN_RAY_ANGLE_DEG", "MIN_TRACKS"]

PAIR_EPIPOLAR_PX = 2.0     # within a pair (calibrated rig), feature pixels
EPIPOLAR_BASE_PX = 3.0     # across exposures: the image part of the threshold, feature pixels
EPIPOLAR_K = 3.0           # across exposures: sigmas of projected relative pose uncertainty allowed
MAX_EPIPOLAR_PX = 1e4      # the cross-epoch threshold never exceeds this (it may be that generous)
RANSAC_PX = 2.0            # five-point RANSAC threshold across exposures, feature pixels
RANSAC_CONFIDENCE = 0.999
MIN_PAIR_MATCHES = 8       # an image pair with fewer surviving matches contributes none
MIN_RAY_ANGLE_DEG = 1.0    # a track whose rays span less is dropped (see the module docstring)
MIN_DEPTH_M = 0.5          # a track nearer than this to (or behind) any camera seeing it is dropped
MAX_START_RESIDUAL_PX = 20.0  # a track with a larger reprojection residual at the start is dropped, feature pixels
MIN_TRACKS = 20            # fewer tracks: refused
COVARIANCE_FLOOR = 1e-6    # eigenvalue floor (relative) after the mount part is taken out
DEFAULT_CONTROL_SIGMA_M = 0.01


@dataclass(frozen=True)
class Problem:
    """A drive's bundle inputs (see the module docstring); arrays in ENU metres, radians, pixels.

    pair_ids (N,) and image_ids (N, 2) (left, right) of the exposures in time order; navigation,
    rig, observations, landmarks_enu, control, check, bias_prior, mount_prior as
    :func:`mri3d.adjustment.bundle.adjust_drive` takes them; keypoint_index (M,) the index of each
    observation's keypoint in ``store.get_features(image_ids[exposure, camera])`` (-1 for control
    and check point observations, which are not stored keypoints); control_names / check_names the
    names of the control / check landmarks in the order of ``control.index`` / ``check.index``;
    direct_covariance (N, 6, 6) the stored direct-pose covariance of each left camera as read;
    statistics: counts of every step (JSON-ready).
    """

    drive_id: int
    pair_ids: np.ndarray
    image_ids: np.ndarray
    navigation: Navigation
    rig: StereoRig
    observations: Observations
    keypoint_index: np.ndarray
    landmarks_enu: np.ndarray
    control: ControlPoints | None
    check: CheckPoints | None
    control_names: list[str]
    check_names: list[str]
    bias_prior: BiasPrior
    mount_prior: MountPrior
    statistics: dict
    direct_covariance: np.ndarray | None = None


# ---------- reading the drive -------------------------------------------------------------------

@dataclass(frozen=True)
class _Image:
    image_id: int
    camera_id: int
    K: np.ndarray
    dist: np.ndarray
    size_px: tuple[int, int]
    T_imu_from_cam: np.ndarray
    T_enu_from_cam: np.ndarray     # the direct pose
    covariance: np.ndarray         # the direct pose's covariance
    source_path: str


def _direct_pose(store, image_id: int) -> tuple[np.ndarray, np.ndarray]:
    """The image's direct (GNSS/INS) pose and covariance, whatever its current pose is."""
    pose = store.direct_pose(image_id)
    if pose is None:
        raise GeometryError(f"image {image_id} has no direct (GNSS/INS) pose to adjust", "drive")
    return np.array(pose["T_enu_from_cam"], float), np.array(pose["covariance"], float)


def _mount_sigmas(store, camera_id: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(sigma_lever_arm_m, sigma_boresight_rad) of a stored camera, or None when it has none."""
    cam = store.get_camera(camera_id)
    if cam is None or cam.get("sigma_lever_arm_m") is None:
        return None
    return np.array(cam["sigma_lever_arm_m"], float), np.array(cam["sigma_boresight_rad"], float)


def _image(store, image_id: int) -> _Image:
    row = store.get_image(image_id)
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    T, cov = _direct_pose(store, image_id)
    return _Image(int(row["id"]), int(row["camera_id"]), np.array(row["K"], float), np.array(row["dist"], float),
                  (int(row["width_px"]), int(row["height_px"])), np.array(row["T_imu_from_cam"], float), T, cov,
                  str(row.get("source_path") or ""))


# ---------- the covariance split ----------------------------------------------------------------

def _floor_psd(S: np.ndarray) -> np.ndarray:
    S = 0.5 * (S + S.T)
    w, V = np.linalg.eigh(S)
    w = np.maximum(w, COVARIANCE_FLOOR * max(w.max(), np.finfo(float).tiny))
    return (V * w) @ V.T


def split_navigation_covariance(G: np.ndarray, covariance: np.ndarray, T_imu_from_left: np.ndarray,
                                sigma_lever_arm_m, sigma_boresight_rad, bias_share: float):
    """(white (N, 6, 6), bias sigmas (6,), GNSS/INS covariance (N, 6, 6)) of the direct poses G.

    The mount part that :func:`mri3d.pose.georeference.camera_pose` added is taken out (the mount is
    estimated separately); of the GNSS/INS covariance that remains, ``bias_share`` of the variance is
    a drive-wide bias (sigmas: the square root of bias_share times the drive's mean diagonal) and
    ``1 - bias_share`` of the covariance white noise per epoch. A model assumption, not a fit.
    """
    if not (0.0 <= float(bias_share) < 1.0):
        raise InputError(f"must be in [0, 1), got {bias_share!r}", "bias_share")
    R_imu = G[:, :3, :3] @ T_imu_from_left[:3, :3].T                  # R_enu_from_imu of each exposure
    lever = np.einsum("nij,j,nkj->nik", R_imu, np.asarray(sigma_lever_arm_m, float) ** 2, R_imu)
    bore = np.einsum("nij,j,nkj->nik", R_imu, np.asarray(sigma_boresight_rad, float) ** 2, R_imu)
    nav = np.array(covariance, float).copy()
    nav[:, :3, :3] -= lever
    nav[:, 3:, 3:] -= bore
    nav = np.stack([_floor_psd(S) for S in nav])
    white = (1.0 - float(bias_share)) * nav
    sigma_bias = np.sqrt(float(bias_share) * np.mean(np.diagonal(nav, axis1=1, axis2=2), axis=0))
    return white, sigma_bias, nav


# ---------- matching ----------------------------------------------------------------------------

def epipolar_filter(K_a, T_enu_from_a, uv_a, K_b, T_enu_from_b, uv_b, threshold_px: float) -> np.ndarray:
    """(n,) bool: undistorted matches (n, 2) of two posed cameras whose larger distance to each other's
    epipolar line (pixels) is below ``threshold_px``."""
    if len(uv_a) == 0:
        return np.zeros(0, bool)
    d = epipolar_distance_px(View(np.asarray(K_a, float), np.zeros(5), np.asarray(T_enu_from_a, float), (1, 1)),
                             View(np.asarray(K_b, float), np.zeros(5), np.asarray(T_enu_from_b, float), (1, 1)),
                             np.asarray(uv_a, float), np.asarray(uv_b, float))
    return np.isfinite(d) & (d < threshold_px)


def _rel_sigma(C_a, C_b, block):
    w = np.linalg.eigvalsh(C_a[block, block] + C_b[block, block])
    return float(np.sqrt(max(w.max(), 0.0)))


def cross_epoch_threshold_px(f_px, T_a, C_a, T_b, C_b, base_px):
    """Epipolar threshold (pixels) of two exposures with independent white pose covariances."""
    sigma_rot = _rel_sigma(C_a, C_b, slice(3, 6))
    sigma_pos = _rel_sigma(C_a, C_b, slice(0, 3))
    b = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    direction = 1.0 if b <= 0 else min(1.0, sigma_pos / b)
    return float(min(MAX_EPIPOLAR_PX, base_px + EPIPOLAR_K * f_px * (sigma_rot + direction)))


def _ransac(K_a, uv_a, K_b, uv_b, threshold_px) -> np.ndarray:
    """(n,) bool inliers of a five-point RANSAC essential matrix (normalised coordinates)."""
    n = len(uv_a)
    if n < 5:
        return np.zeros(n, bool)
    xa = cv2.undistortPoints(uv_a.reshape(-1, 1, 2).astype(np.float64), K_a, None).reshape(-1, 2)
    xb = cv2.undistortPoints(uv_b.reshape(-1, 1, 2).astype(np.float64), K_b, None).reshape(-1, 2)
    f = 0.5 * (K_a[0, 0] + K_b[0, 0])
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=RANSAC_CONFIDENCE,
                                   threshold=threshold_px / f)
    if E is None or mask is None:
        return np.zeros(n, bool)
    return mask.ravel().astype(bool)


# ---------- triangulation -----------------------------------------------------------------------

def _triangulate(C, R, Kinv, uv, track, n_tracks):
    """(T, 3) least-squares ray intersections and (T,) smallest eigenvalue of sum(I - d d')."""
    d = np.einsum("mij,mjk,mk->mi", R, Kinv, np.c_[uv, np.ones(len(uv))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3) - d[:, :, None] * d[:, None, :]
    A = np.zeros((n_tracks, 3, 3))
    b = np.zeros((n_tracks, 3))
    np.add.at(A, track, P)
    np.add.at(b, track, np.einsum("mij,mj->mi", P, C))
    smallest = np.linalg.eigvalsh(A)[:, 0]
    X = np.full((n_tracks, 3), np.nan)
    ok = smallest > 1e-12
    X[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    return X, smallest


# ---------- the problem -------------------------------------------------------------------------

def build_problem(store, drive: str, *, window: int = 3, gcp_file: str | None = None, check_names=(),
                  bias_share: float = 0.5, sigma_px: float = 1.0,
                  control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M, max_tracks: int | None = None) -> Problem:
    """The bundle inputs of stored drive ``drive`` (name or id); see the module docstring.

    window : each exposure is matched with the next ``window`` exposures (>= 1).
    gcp_file : control points (gcp_list.txt or CSV); check_names : their names to keep as check points.
    bias_share : share of the GNSS/INS variance put in the drive-wide bias, in [0, 1).
    sigma_px : image noise of every tie point (pixels); control_sigma_m : sigma of each control
    point's known position on each ENU axis (m).
    max_tracks : keep at most this many tie-point tracks, the longest (most observations) first; None keeps all.

    Raises NotFoundError (unknown drive), InputError (bad arguments, no stored features, a check
    name not in the file, fewer than 2 exposures), GeometryError (no direct pose, fewer than
    ``MIN_TRACKS`` tracks).
    """
    t0 = time.perf_counter()
    if not isinstance(window, (int, np.integer)) or isinstance(window, bool) or window < 1:
        raise InputError(f"must be an integer >= 1, got {window!r}", "window")
    if max_tracks is not None and (not isinstance(max_tracks, (int, np.integer)) or isinstance(max_tracks, bool)
                                   or max_tracks < MIN_TRACKS):
        raise InputError(f"must be None or an integer >= {MIN_TRACKS}, got {max_tracks!r}", "max_tracks")
    if not (isinstance(sigma_px, (int, float)) and np.isfinite(sigma_px) and sigma_px > 0):
        raise InputError(f"must be a positive number of pixels, got {sigma_px!r}", "sigma_px")
    if not (isinstance(control_sigma_m, (int, float)) and np.isfinite(control_sigma_m) and control_sigma_m > 0):
        raise InputError(f"must be a positive number of metres, got {control_sigma_m!r}", "control_sigma_m")
    if not (isinstance(bias_share, (int, float)) and 0.0 <= bias_share < 1.0):
        raise InputError(f"must be in [0, 1), got {bias_share!r}", "bias_share")
    check_names = [str(c) for c in check_names]
    if check_names and gcp_file is None:
        raise InputError("check points need a gcp_file", "check_names")
    row = store.find_drive(str(drive))
    if row is None:
        raise NotFoundError(f"no drive named {drive!r}", "drive")
    drive_id = int(row["id"])
    pairs = sorted((store.get_pair(int(p["id"])) for p in store.pair_ids(drive_id)),
                   key=lambda p: (p["t_s"], p["id"]))
    if len(pairs) < 2:
        raise InputError(f"drive {row['name']!r} has {len(pairs)} stereo pair(s); adjusting needs at least 2", "drive")
    pair_ids = np.array([p["id"] for p in pairs], np.int64)
    image_ids = np.array([[p["left_image_id"], p["right_image_id"]] for p in pairs], np.int64)
    n = len(pairs)
    images = [[_image(store, int(i)) for i in ids] for ids in image_ids]
    with_features = {int(i) for i in store.images_with_features_among([int(i) for i in image_ids.ravel()])}
    missing = [int(i) for i in image_ids.ravel() if int(i) not in with_features]
    if missing:
        raise InputError(f"{len(missing)} of the drive's {2 * n} images have no stored SIFT features "
                         f"(first: image {missing[0]}); run `mri3d index` to add them", "drive")
    features = {}
    for ids, ims in zip(image_ids, images):
        for i, im in zip(ids, ims):
            kp, desc = store.get_features(int(i))
            uv = undistorted_pixels(np.asarray(kp, float).reshape(-1, 2), im.K, im.dist) if len(kp) else np.zeros((0, 2))
            features[int(i)] = (uv, desc)

    # navigation and rig
    left0, right0 = images[0]
    T_imu_from_left, T_imu_from_right = left0.T_imu_from_cam, right0.T_imu_from_cam
    for ims in images:
        if not (np.allclose(ims[0].T_imu_from_cam, T_imu_from_left) and np.allclose(ims[1].T_imu_from_cam, T_imu_from_right)
                and np.allclose(ims[0].K, left0.K) and np.allclose(ims[1].K, right0.K)):
            raise InputError("the drive's pairs do not all share one rig calibration", "drive")
    T_left_from_right = np.linalg.inv(T_imu_from_left) @ T_imu_from_right
    G = np.stack([ims[0].T_enu_from_cam for ims in images])
    cov_direct = np.stack([ims[0].covariance for ims in images])
    sigmas = _mount_sigmas(store, left0.camera_id)
    mount_source = "stored camera"
    if sigmas is None:
        sigmas = (np.full(3, 0.05), np.full(3, np.radians(0.5)))
        mount_source = "default 0.05 m / 0.5 deg (the camera has no stored sigmas)"
    white, sigma_bias, _ = split_navigation_covariance(G, cov_direct, T_imu_from_left, *sigmas, bias_share)
    try:
        navigation = Navigation(G, white, T_imu_from_left)
        rig = StereoRig(left0.K, right0.K, T_left_from_right)
        bias_prior = BiasPrior(np.maximum(sigma_bias[:3], 1e-6), np.maximum(sigma_bias[3:], 1e-9))
        mount_prior = MountPrior(np.maximum(sigmas[0], 1e-6), np.maximum(sigmas[1], 1e-9))
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc
    T_left_from_cam = (np.eye(4), T_left_from_right)   # camera 0 (left), 1 (right)
    Ks = (left0.K, right0.K)
    T_enu_from_cam = np.stack([[G[k] @ T_left_from_cam[c] for c in (0, 1)] for k in range(n)])  # (N, 2, 4, 4) direct

    # tie points
    stats = {"exposures": n, "window": int(window), "image_pairs": 0, "image_pairs_matched": 0, "matches": 0,
             "epipolar_rejected_in_pair": 0, "epipolar_rejected_across": 0, "ransac_rejected": 0,
             "image_pairs_too_few": 0, "matches_kept": 0}
    builder = TrackBuilder()
    scale = max(feature_scale(left0.size_px, MAX_SIDE_PX), feature_scale(right0.size_px, MAX_SIDE_PX))
    for k in range(n):
        jobs = [((k, 0), (k, 1))]
        for j in range(k + 1, min(n, k + window + 1)):
            jobs += [((k, a), (j, b)) for a in (0, 1) for b in (0, 1)]
        for (ka, ca), (kb, cb) in jobs:
            ia, ib = int(image_ids[ka, ca]), int(image_ids[kb, cb])
            (uv_a, desc_a), (uv_b, desc_b) = features[ia], features[ib]
            stats["image_pairs"] += 1
            m = match(desc_a, desc_b)
            stats["matches"] += len(m)
            pa, pb = uv_a[m[:, 0]], uv_b[m[:, 1]]
            if ka == kb:
                keep = epipolar_filter(Ks[ca], T_enu_from_cam[ka, ca], pa, Ks[cb], T_enu_from_cam[kb, cb], pb, PAIR_EPIPOLAR_PX * scale)
                stats["epipolar_rejected_in_pair"] += int(np.sum(~keep))
            else:
                thr = cross_epoch_threshold_px(max(Ks[ca][0, 0], Ks[cb][0, 0]), T_enu_from_cam[ka, ca], white[ka],
                                               T_enu_from_cam[kb, cb], white[kb], EPIPOLAR_BASE_PX * scale)
                keep = epipolar_filter(Ks[ca], T_enu_from_cam[ka, ca], pa, Ks[cb], T_enu_from_cam[kb, cb], pb, thr)
                stats["epipolar_rejected_across"] += int(np.sum(~keep))
                inl = _ransac(Ks[ca], pa[keep], Ks[cb], pb[keep], RANSAC_PX * scale)
                stats["ransac_rejected"] += int(np.sum(~inl))
                keep[np.flatnonzero(keep)[~inl]] = False
            if np.sum(keep) < MIN_PAIR_MATCHES:
                stats["image_pairs_too_few"] += 1
                continue
            stats["image_pairs_matched"] += 1
            stats["matches_kept"] += int(np.sum(keep))
            builder.add(ia, ib, m[keep, 0], m[keep, 1])
    tr = builder.tracks()
    stats["tracks_chained"] = tr.count
    stats["tracks_inconsistent"] = tr.inconsistent

    # observations of the tracks
    where = {int(i): (k, c) for k in range(n) for c in (0, 1) for i in [image_ids[k, c]]}
    exp = np.array([where[int(i)][0] for i in tr.image_id], np.int64)
    cam = np.array([where[int(i)][1] for i in tr.image_id], np.int64)
    uv = np.array([features[int(i)][0][int(j)] for i, j in zip(tr.image_id, tr.keypoint_index)]).reshape(-1, 2)
    kp_index = tr.keypoint_index.copy()
    track = tr.track.copy()

    X, stats_t = _keep_triangulated(T_enu_from_cam, Ks, exp, cam, uv, track, tr.count,
                                    MAX_START_RESIDUAL_PX * scale)
    stats.update(stats_t)
    keep_track = np.isfinite(X[:, 0])
    if max_tracks is not None and keep_track.sum() > max_tracks:
        length = np.bincount(track, minlength=tr.count)
        rank = np.lexsort((np.arange(tr.count), -length))          # longest first, then first chained
        rank = rank[keep_track[rank]][:max_tracks]
        stats["tracks_over_max_tracks"] = int(keep_track.sum() - max_tracks)
        keep_track = np.zeros(tr.count, bool)
        keep_track[rank] = True
    renumber = np.cumsum(keep_track) - 1
    sel = keep_track[track]
    exp, cam, uv, kp_index, track = exp[sel], cam[sel], uv[sel], kp_index[sel], renumber[track[sel]]
    X = X[keep_track]
    n_tie = X.shape[0]
    stats["tracks"] = int(n_tie)
    if n_tie < MIN_TRACKS:
        raise GeometryError(f"only {n_tie} tie-point tracks survive matching and triangulation (at least {MIN_TRACKS} "
                            "are needed); the drive's images overlap too little or its features are too few", "drive")

    # control and check points
    control = check = None
    control_names: list[str] = []
    found_check: list[str] = []
    if gcp_file is not None:
        cp = _control_tracks(store, gcp_file, check_names, images, image_ids, T_enu_from_cam, Ks, stats)
        if cp["uv"].shape[0]:
            base = n_tie
            exp = np.concatenate([exp, cp["exposure"]])
            cam = np.concatenate([cam, cp["camera"]])
            uv = np.concatenate([uv, cp["uv"]])
            kp_index = np.concatenate([kp_index, np.full(len(cp["uv"]), -1, np.int64)])
            track = np.concatenate([track, base + cp["track"]])
            X = np.concatenate([X, cp["xyz"]])
            names = cp["names"]
            is_check = np.array([nm in set(check_names) for nm in names], bool)
            ctrl_idx = base + np.flatnonzero(~is_check)
            chk_idx = base + np.flatnonzero(is_check)
            control_names = [names[i] for i in np.flatnonzero(~is_check)]
            found_check = [names[i] for i in np.flatnonzero(is_check)]
            if ctrl_idx.size:
                control = ControlPoints(ctrl_idx, X[ctrl_idx], np.tile(np.eye(3) * control_sigma_m ** 2,
                                                                        (ctrl_idx.size, 1, 1)))
            if chk_idx.size:
                check = CheckPoints(chk_idx, X[chk_idx])

    order = np.lexsort((cam, exp, track))
    exp, cam, uv, kp_index, track = exp[order], cam[order], uv[order], kp_index[order], track[order]
    try:
        observations = Observations(exp, cam, track, uv, float(sigma_px))
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc

    span = np.zeros(X.shape[0], np.int64)
    seen = np.unique(np.stack([track, exp], 1), axis=0)
    np.add.at(span, seen[:, 0], 1)
    stats.update({
        "observations": int(len(track)),
        "observations_per_exposure": np.bincount(exp, minlength=n).tolist(),
        "tracks_by_exposures_seen": {str(s): int(c) for s, c in zip(*np.unique(span[:n_tie], return_counts=True))},
        "tracks_in_3_or_more_exposures": int(np.sum(span[:n_tie] >= 3)),
        "cross_epoch_tracks": int(np.sum(span[:n_tie] >= 2)),
        "bias_share": float(bias_share),
        "bias_prior_sigma": sigma_bias.tolist(),
        "mount_prior_source": mount_source,
        "seconds": round(time.perf_counter() - t0, 3),
    })
    kp_index.setflags(write=False)
    X.setflags(write=False)
    return Problem(drive_id, pair_ids, image_ids, navigation, rig, observations, kp_index, X, control, check,
                   control_names, found_check, bias_prior, mount_prior, stats, cov_direct)


def _keep_triangulated(T_enu_from_cam, Ks, exp, cam, uv, track, n_tracks, max_residual_px):
    """(T, 3) landmarks (NaN rows: dropped tracks) and counts of the dropped ones by reason."""
    if n_tracks == 0:
        return np.zeros((0, 3)), {"tracks_parallel": 0, "tracks_behind": 0, "tracks_start_residual": 0}
    Tm = T_enu_from_cam[exp, cam]
    Kinv = np.linalg.inv(np.stack(Ks))[cam]
    X, smallest = _triangulate(Tm[:, :3, 3], Tm[:, :3, :3], Kinv, uv, track, n_tracks)
    parallel = ~(smallest >= 1.0 - np.cos(np.radians(MIN_RAY_ANGLE_DEG)))
    x_cam = np.einsum("mji,mj->mi", Tm[:, :3, :3], np.nan_to_num(X[track]) - Tm[:, :3, 3])  # metres, camera axes
    near = np.zeros(n_tracks, bool)
    np.logical_or.at(near, track, ~(x_cam[:, 2] >= MIN_DEPTH_M))
    behind = near & ~parallel
    p = np.einsum("mij,mj->mi", np.stack(Ks)[cam], x_cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.linalg.norm(p[:, :2] / p[:, 2:3] - uv, axis=1)
    worst = np.zeros(n_tracks)
    np.maximum.at(worst, track, np.where(np.isfinite(r), r, np.inf))
    gross = (worst > max_residual_px) & ~parallel & ~behind
    X[parallel | behind | gross] = np.nan
    return X, {"tracks_parallel": int(np.sum(parallel)), "tracks_behind": int(np.sum(behind)),
               "tracks_start_residual": int(np.sum(gross))}


def image_for_name(stored: list, name: str):
    """The entry of ``stored`` ([(source path parts, value)]) whose source path ends with the parts of ``name``,
    or None. A KITTI drive's left and right files share their basename (image_02/data/0000000007.png,
    image_03/data/0000000007.png), so a name that fits two stored images is refused, not tied to one of them."""
    parts = Path(name).parts
    hits = [v for sp, v in stored if len(sp) >= len(parts) and sp[len(sp) - len(parts):] == parts]
    if len(hits) > 1:
        raise InputError(f"image {name!r} names {len(hits)} of the drive's images; give more of its path "
                         f"(e.g. image_02/data/{Path(name).name})", "gcp_file")
    return hits[0] if hits else None


def _control_tracks(store, gcp_file, check_names, images, image_ids, T_enu_from_cam, Ks, stats) -> dict:
    """Control / check point observations in the drive's images (by the trailing parts of the source path)."""
    crs, by_image = read_control_points(gcp_file)
    stored = [(Path(im.source_path).parts, (k, c, im)) for k, ims in enumerate(images)
              for c, im in enumerate(ims) if im.source_path]
    obs: dict[str, list] = {}
    xyz_of: dict[str, np.ndarray] = {}
    unmatched = 0
    for name, points in by_image.items():
        hit = image_for_name(stored, name)
        if hit is None:
            unmatched += len(points)
            continue
        k, c, im = hit
        for p in points:
            w, h = im.size_px
            if not (-0.5 <= p.px[0] <= w - 0.5 and -0.5 <= p.px[1] <= h - 0.5):
                raise InputError(f"point {p.id}: pixel {p.px.tolist()} lies outside the {w}x{h} image {name}",
                                 "gcp_file")
            old = xyz_of.setdefault(p.id, p.xyz)
            if np.max(np.abs(old - p.xyz)) > 1e-6:
                raise InputError(f"point {p.id} has two different coordinates in the file", "gcp_file")
            uv = undistorted_pixels(p.px[None].astype(float), im.K, im.dist)[0]
            obs.setdefault(p.id, []).append((k, c, uv))
    unknown = sorted(set(check_names) - set(xyz_of))
    if unknown:
        raise InputError(f"{unknown[0]!r} names no point of the file seen in this drive's images", "check_names")
    names = [nm for nm in sorted(obs) if len({(k, c) for k, c, _ in obs[nm]}) >= 2]
    stats["control_points_in_file"] = len({p.id for pts in by_image.values() for p in pts})
    stats["control_observations_unmatched_image"] = int(unmatched)
    stats["control_points_too_few_images"] = len(obs) - len(names)
    if not names:
        e = np.zeros(0, np.int64)
        return {"exposure": e, "camera": e, "uv": np.zeros((0, 2)), "track": e, "xyz": np.zeros((0, 3)), "names": []}
    frame = project_frame(store, _project_id(store, image_ids))
    geo = geodetic_from_crs(crs, np.array([xyz_of[nm] for nm in names]))
    xyz = frame.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2]).reshape(-1, 3)
    e, c, u, t = [], [], [], []
    for j, nm in enumerate(names):
        seen = set()
        for k, cc, uv in obs[nm]:
            if (k, cc) in seen:
                raise InputError(f"point {nm} is given twice in one image", "gcp_file")
            seen.add((k, cc))
            T = T_enu_from_cam[k, cc]
            depth = (T[:3, :3].T @ (xyz[j] - T[:3, 3]))[2]
            if not depth > 0:
                raise GeometryError(f"control point {nm} lies behind the camera of image {int(image_ids[k, cc])} "
                                    f"at its direct pose (depth {depth:.3g} m); check its coordinates and CRS",
                                    "gcp_file")
            e.append(k), c.append(cc), u.append(uv), t.append(j)
    stats["control_points_used"] = len(names)
    return {"exposure": np.array(e, np.int64), "camera": np.array(c, np.int64), "uv": np.array(u, float),
            "track": np.array(t, np.int64), "xyz": xyz, "names": names}


def _project_id(store, image_ids) -> int:
    return int(store.get_image(int(image_ids[0, 0]))["project_id"])
