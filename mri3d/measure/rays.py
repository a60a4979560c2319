"""Measure points in stored images by intersecting rays, with a covariance for every answer.

A point comes from a stored pair and a left pixel (the right pixel found by
area-based matching along the epipolar line, or given), or from any number
of observations in stored images (n-ray, multi-epoch). Its uncertainty has
two parts, both propagated to first order: the image measurement noise and
the stored pose covariance of every camera used.

Pose errors of the two cameras of one pair are one rigid error of the rig:
the stereo extrinsics are calibrated, so a pair's right camera moves with its
left one (``d c_R = d c_L - [c_R - c_L]x d theta``, ``d theta_R = d theta_L``)
and the pair's joint 12x12 covariance follows from the left camera's 6x6.
Pose errors of different exposures are taken as independent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.intersection import Intersection, intersect
from mri3d.catalog import check_id, pair_frame, project_frame
from mri3d.db.store import SUFFIXES, Store
from mri3d.errors import GeometryError, InputError, NotFoundError, StorageError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic, geodetic_from_ecef, transformation_description
from mri3d.frames.rotations import skew
from mri3d.measure.cache import CAMERAS, GRAY_IMAGES, MATCH_SUMS, RECTIFIED_PAIRS
from mri3d.vision.rectification import PairRectification, rectification_for_pair, undistorted_pixels
from mri3d.vision.stereo_match import PairSums, match_point

DEFAULT_SIGMA_PX = 0.5
MIN_RANGE_M = 1.0  # the matcher searches disparities up to those of a point this close
MIN_INTERSECTION_ANGLE_DEG = 0.25  # a 0.5 m stereo baseline reaches it at ~115 m; the covariance says the rest


@dataclass(frozen=True)
class StoredCamera:
    """One stored image as the measurement needs it."""

    image_id: int
    pair_id: int | None
    K: np.ndarray
    dist: np.ndarray
    size_px: tuple[int, int]
    rectified: bool
    T_enu_from_cam: np.ndarray
    covariance: np.ndarray  # (6, 6) (e, n, u, theta_e, theta_n, theta_u)
    path: str
    project_id: int
    pose_id: int | None = None    # the current pose's row id (a new pose is a new id: the caches' key)
    camera_id: int | None = None  # the camera (intrinsics) row id


def load_camera(store: Store, image_id: int, pair_id: int | None = None) -> StoredCamera:
    """The stored image ``image_id`` with its current pose; ``pair_id``: its pair when the caller knows it
    (saves the lookup)."""
    row = store.get_image(check_id(image_id, "image_id"))
    if row is None:
        raise NotFoundError(f"no image with id {image_id}", "image_id")
    if pair_id is None:
        pair = store.pair_of_image(image_id)
        pair_id = pair["id"] if pair else None
    return StoredCamera(
        image_id=row["id"], pair_id=pair_id, K=np.array(row["K"]), dist=np.array(row["dist"]),
        size_px=(row["width_px"], row["height_px"]), rectified=bool(row["rectified"]),
        T_enu_from_cam=np.array(row["T_enu_from_cam"]), covariance=np.array(row["pose_covariance"]),
        path=str(store.blob_path(row["blob_sha256"], SUFFIXES[row["media_type"]])), project_id=row["project_id"],
        pose_id=row.get("pose_id"), camera_id=row.get("camera_id"))


def pair_cameras(store: Store, pair_row: dict) -> tuple[StoredCamera, StoredCamera]:
    """Both cameras of a pair row from ``store.get_pair`` (which names each side's current pose), read from the
    database once per process for each pose (``mri3d.measure.cache.CAMERAS``)."""
    def side(name: str) -> StoredCamera:
        key = (store.location, str(store.images_dir), pair_row[f"{name}_image_id"], pair_row[f"{name}_pose_id"],
               pair_row[f"{name}_camera_id"], str(pair_row[f"{name}_pose_created_at"]))
        return CAMERAS.get_or_compute(key, lambda: load_camera(store, pair_row[f"{name}_image_id"], pair_row["id"]))

    left, right = side("left"), side("right")
    if (left.pose_id, right.pose_id) != (pair_row["left_pose_id"], pair_row["right_pose_id"]):
        CAMERAS.clear()  # a pose was replaced between the two reads: read both again, uncached
        left, right = (load_camera(store, pair_row["left_image_id"], pair_row["id"]),
                       load_camera(store, pair_row["right_image_id"], pair_row["id"]))
    return left, right


def check_pixel(camera: StoredCamera, px, field_name: str) -> np.ndarray:
    """(2,) float pixel inside the image, else InputError naming the field."""
    try:
        uv = np.asarray(px, dtype=float).reshape(2)
    except (TypeError, ValueError) as exc:
        raise InputError("must be [u, v] in pixels", field_name) from exc
    w, h = camera.size_px
    if not np.all(np.isfinite(uv)):
        raise InputError("must be finite numbers", field_name)
    if not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5):
        raise InputError(f"pixel {uv.tolist()} is outside the {w}x{h} image "
                         "((u, v) = (column, row), centre of the top-left pixel at (0, 0))", field_name)
    return uv


def read_gray(camera: StoredCamera) -> np.ndarray:
    """The stored image in grey (uint8 or uint16 as stored), decoded once per process (``mri3d.measure.cache``).

    The array is shared between requests: read it, never write into it.
    """
    return GRAY_IMAGES.get_or_compute(camera.path, lambda: _decode_gray(camera))


def _decode_gray(camera: StoredCamera) -> np.ndarray:
    image = cv2.imread(camera.path, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise StorageError(f"the file of image {camera.image_id} cannot be read from the image store")
    image.setflags(write=False)
    return image


def rig_jacobian(c_ref: np.ndarray, c_other: np.ndarray) -> np.ndarray:
    """(6, 6) maps a rigid rig error expressed at camera ``ref`` to the same error seen at camera ``other``."""
    J = np.eye(6)
    J[:3, 3:] = -skew(c_other - c_ref)
    return J


def joint_pose_covariance(cameras: list[StoredCamera]) -> np.ndarray:
    """(6n, 6n) pose covariance of the cameras: rigid within a pair, independent across exposures."""
    n = len(cameras)
    cov = np.zeros((6 * n, 6 * n))
    reference: dict[int, int] = {}  # pair id -> index of the first camera of that pair in the list
    for i, cam in enumerate(cameras):
        key = cam.pair_id if cam.pair_id is not None else -cam.image_id
        j = reference.setdefault(key, i)
        ref = cameras[j]
        J_i = rig_jacobian(ref.T_enu_from_cam[:3, 3], cam.T_enu_from_cam[:3, 3])
        for k in range(i + 1):
            other = cameras[k]
            key_k = other.pair_id if other.pair_id is not None else -other.image_id
            if key_k != key:
                continue
            J_k = rig_jacobian(ref.T_enu_from_cam[:3, 3], other.T_enu_from_cam[:3, 3])
            block = J_i @ ref.covariance @ J_k.T
            cov[6 * i:6 * i + 6, 6 * k:6 * k + 6] = block
            cov[6 * k:6 * k + 6, 6 * i:6 * i + 6] = block.T
    return cov


@dataclass
class PointMeasurement:
    """A measured point with what is needed to combine it with others (distances, areas)."""

    X_enu: np.ndarray
    result: Intersection
    cameras: list[StoredCamera]
    frame: LocalFrame
    extra: dict = field(default_factory=dict)


def _intersect(cameras: list[StoredCamera], uv_undistorted: np.ndarray, sigma_px) -> Intersection:
    try:
        return intersect(np.array([c.K for c in cameras]), np.array([c.T_enu_from_cam for c in cameras]),
                         uv_undistorted, sigma_px, joint_pose_covariance(cameras),
                         min_angle_deg=MIN_INTERSECTION_ANGLE_DEG)
    except DegenerateGeometry as exc:
        raise GeometryError(exc.reason, "geometry") from exc
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc


def _undistorted(camera: StoredCamera, uv: np.ndarray) -> np.ndarray:
    if camera.rectified or not np.any(camera.dist):
        return uv
    return undistorted_pixels(uv[None], camera.K, camera.dist)[0]


def _check_sigma(sigma_px) -> float | None:
    if sigma_px is None:
        return None
    if not (isinstance(sigma_px, (int, float)) and np.isfinite(sigma_px) and 0 < sigma_px <= 100):
        raise InputError("must be a positive number of pixels (at most 100)", "sigma_px")
    return float(sigma_px)


def measure_in_pair(store: Store, pair_id: int, left_px, right_px=None, sigma_px=None) -> PointMeasurement:
    """Intersect a pair's left pixel with its conjugate (matched along the epipolar line, or given)."""
    row = store.get_pair(check_id(pair_id, "pair_id"))
    if row is None:
        raise NotFoundError(f"no pair with id {pair_id}", "pair_id")
    left, right = pair_cameras(store, row)
    uv_left = check_pixel(left, left_px, "left_px")
    sigma = _check_sigma(sigma_px)
    rect = cached_rectification(left, right)
    uv_left_rect = rect.rect_from_raw("left", uv_left[None])[0]
    extra: dict = {}
    if right_px is None:
        left_img, right_img = rectified_images(left, right)
        max_disparity = (rect.K_rect[0, 0] * rect.baseline_m / MIN_RANGE_M
                         + abs(rect.K_left[0, 2] - rect.K_right[0, 2]) * rect.identity)
        try:
            match = match_point(left_img, right_img, uv_left_rect, max_disparity_px=max_disparity,
                                sums=pair_sums(left, right, left_img, right_img))
        except GeometryError as exc:
            raise GeometryError(f"no trustworthy match for this point: {exc.reason}", "left_px") from exc
        uv_right_rect = match.uv_right_rect
        uv_right = rect.raw_from_rect("right", uv_right_rect[None])[0]
        extra.update(match_score=match.score, match_second_score=match.second_score, match_sigma_px=match.sigma_px)
        sigma = sigma if sigma is not None else match.sigma_px
    else:
        uv_right = check_pixel(right, right_px, "right_px")
        uv_right_rect = rect.rect_from_raw("right", uv_right[None])[0]
        extra.update(match_score=None)
        sigma = sigma if sigma is not None else DEFAULT_SIGMA_PX
    uv = np.array([rect.undistorted_from_raw("left", uv_left[None])[0],
                   rect.undistorted_from_raw("right", uv_right[None])[0]])
    result = _intersect([left, right], uv, sigma)
    y_parallax_px = float(uv_left_rect[1] - uv_right_rect[1])
    depth_rect = float((rect.R_rect_from_left @ left.T_enu_from_cam[:3, :3].T
                        @ (result.X - left.T_enu_from_cam[:3, 3]))[2])
    extra.update(right_px=uv_right.tolist(), y_parallax_px=y_parallax_px,
                 y_parallax_m=y_parallax_px * depth_rect / rect.K_rect[1, 1], sigma_px=sigma, pair_id=row["id"])
    return PointMeasurement(result.X, result, [left, right], pair_frame(row), extra)


def pair_rectification(left: StoredCamera, right: StoredCamera) -> PairRectification:
    T_left_from_right = np.linalg.inv(left.T_enu_from_cam) @ right.T_enu_from_cam
    return rectification_for_pair(left.K, left.dist, right.K, right.dist, left.size_px, T_left_from_right,
                                  left.rectified and right.rectified)


def _pair_key(left: StoredCamera, right: StoredCamera, what: str) -> tuple:
    """The cache key of a pair's rectification: what it is computed from, by value.

    Both files (content-addressed paths), intrinsics, distortion, sizes, flags and current poses
    (``T_enu_from_cam`` bytes, and the pose ids): an adjusted, resected or restored pose changes the key, and
    two databases (or one recreated at the same path) can never share an entry by accident.
    """
    return (what,) + tuple((c.path, c.pose_id, c.camera_id, c.size_px, c.rectified, c.K.tobytes(), c.dist.tobytes(),
                            c.T_enu_from_cam.tobytes()) for c in (left, right))


def cached_rectification(left: StoredCamera, right: StoredCamera) -> PairRectification:
    """:func:`pair_rectification`, computed once per process for the pair's current cameras and poses."""
    return RECTIFIED_PAIRS.get_or_compute(_pair_key(left, right, "rectification"),
                                          lambda: pair_rectification(left, right))


def rectified_images(left: StoredCamera, right: StoredCamera) -> tuple[np.ndarray, np.ndarray]:
    """Both grey images of a pair rectified (read-only arrays), once per process for its cameras and poses."""
    def compute():
        rect = cached_rectification(left, right)
        images = (rect.rectify_image("left", read_gray(left)), rect.rectify_image("right", read_gray(right)))
        rect._maps.clear()  # the remap maps (8 bytes a pixel a side) are not needed once both images are done
        for image in images:
            image.setflags(write=False)
        return images

    return RECTIFIED_PAIRS.get_or_compute(_pair_key(left, right, "images"), compute)


def pair_sums(left: StoredCamera, right: StoredCamera, left_img: np.ndarray, right_img: np.ndarray) -> PairSums:
    """The :class:`PairSums` of the pair's rectified images (from :func:`rectified_images`), once per process."""
    key = _pair_key(left, right, "sums")
    sums = MATCH_SUMS.get_or_compute(key, lambda: PairSums(left_img, right_img))
    if sums.left_rect is not left_img or sums.right_rect is not right_img:  # the images were evicted and remade
        sums = PairSums(left_img, right_img)
        MATCH_SUMS.put(key, sums)
    return sums


def measure_observations(store: Store, observations: list[dict], sigma_px=None) -> PointMeasurement:
    """n-ray intersection of one point observed in any stored images (pairs, epochs, photo sets)."""
    if not isinstance(observations, list) or len(observations) < 2:
        raise InputError("needs at least two observations [{image_id, px}, ...]", "observations")
    cameras, uv = [], []
    for k, obs in enumerate(observations):
        if not isinstance(obs, dict) or "image_id" not in obs or "px" not in obs:
            raise InputError("must be {image_id, px}", f"observations[{k}]")
        if not isinstance(obs["image_id"], int) or isinstance(obs["image_id"], bool):
            raise InputError("must be an integer id", f"observations[{k}].image_id")
        cam = load_camera(store, obs["image_id"])
        cameras.append(cam)
        uv.append(_undistorted(cam, check_pixel(cam, obs["px"], f"observations[{k}].px")))
    if len({c.image_id for c in cameras}) != len(cameras):
        raise InputError("an image appears twice", "observations")
    if len({c.project_id for c in cameras}) != 1:
        raise InputError("images of different projects cannot be combined", "observations")
    sigma = _check_sigma(sigma_px)
    result = _intersect(cameras, np.array(uv), sigma if sigma is not None else DEFAULT_SIGMA_PX)
    return PointMeasurement(result.X, result, cameras, project_frame(store, cameras[0].project_id),
                            {"sigma_px": sigma if sigma is not None else DEFAULT_SIGMA_PX})


# ---- combining points -----------------------------------------------------------------


def joint_covariance(points: list[PointMeasurement]) -> np.ndarray:
    """(3m, 3m) covariance of m measured points, with the cross terms of the poses they share."""
    index: dict[int, int] = {}
    cameras: list[StoredCamera] = []
    for p in points:
        for cam in p.cameras:
            if cam.image_id not in index:
                index[cam.image_id] = len(cameras)
                cameras.append(cam)
    pose_cov = joint_pose_covariance(cameras)
    m = len(points)
    J = np.zeros((3 * m, 6 * len(cameras)))
    C = np.zeros((3 * m, 3 * m))
    for a, p in enumerate(points):
        C[3 * a:3 * a + 3, 3 * a:3 * a + 3] = p.result.cov_image
        for i, cam in enumerate(p.cameras):
            g = index[cam.image_id]
            J[3 * a:3 * a + 3, 6 * g:6 * g + 6] = p.result.J_pose[:, 6 * i:6 * i + 6]
    C += J @ pose_cov @ J.T
    return 0.5 * (C + C.T)


def _sigma_of(gradient: np.ndarray, C: np.ndarray) -> float:
    return float(np.sqrt(max(gradient @ C @ gradient, 0.0)))


def distance(a: PointMeasurement, b: PointMeasurement) -> dict:
    """Slope distance, horizontal distance and height difference (metres) with sigmas, correlation included."""
    C = joint_covariance([a, b])
    d = b.X_enu - a.X_enu
    slope = float(np.linalg.norm(d))
    horizontal = float(np.hypot(d[0], d[1]))
    if slope < 1e-9:
        raise GeometryError("the two points coincide; a distance has no direction", "points")
    g = np.concatenate([-d / slope, d / slope])
    gh = np.concatenate([-np.r_[d[:2], 0] / max(horizontal, 1e-12), np.r_[d[:2], 0] / max(horizontal, 1e-12)])
    gu = np.array([0, 0, -1, 0, 0, 1.0])
    independent = np.zeros_like(C)
    independent[:3, :3], independent[3:, 3:] = C[:3, :3], C[3:, 3:]
    return {"distance_m": slope, "sigma_distance_m": _sigma_of(g, C),
            "sigma_distance_if_uncorrelated_m": _sigma_of(g, independent),
            "horizontal_distance_m": horizontal, "sigma_horizontal_distance_m": _sigma_of(gh, C),
            "height_difference_m": float(d[2]), "sigma_height_difference_m": _sigma_of(gu, C)}


def _polygon_figures(X: np.ndarray, closed: bool) -> np.ndarray:
    """(length, horizontal area, 3D vector area) of the polyline/polygon through the (m, 3) vertices."""
    ring = np.vstack([X, X[:1]]) if closed else X
    length = np.sum(np.linalg.norm(np.diff(ring, axis=0), axis=1))
    if not closed:
        return np.array([length, 0.0, 0.0])
    x, y = X[:, 0], X[:, 1]
    area_h = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    area_3d = 0.5 * np.linalg.norm(np.sum(np.cross(X, np.roll(X, -1, axis=0)), axis=0))
    return np.array([length, area_h, area_3d])


def polygon(points: list[PointMeasurement], closed: bool = True) -> dict:
    """Perimeter (or polyline length), horizontal area and 3D (planar) area with sigmas, correlation included."""
    if len(points) < (3 if closed else 2):
        raise InputError(f"needs at least {3 if closed else 2} points", "points")
    X = np.array([p.X_enu for p in points])
    C = joint_covariance(points)
    f0 = _polygon_figures(X, closed)
    G = np.zeros((3, X.size))
    step = 1e-6
    for k in range(X.size):
        Xp, Xm = X.copy().reshape(-1), X.copy().reshape(-1)
        Xp[k] += step
        Xm[k] -= step
        G[:, k] = (_polygon_figures(Xp.reshape(X.shape), closed) - _polygon_figures(Xm.reshape(X.shape), closed)) / (2 * step)
    sig = [_sigma_of(G[i], C) for i in range(3)]
    out = {"length_m" if not closed else "perimeter_m": float(f0[0]),
           "sigma_length_m" if not closed else "sigma_perimeter_m": sig[0]}
    if closed:
        out.update(area_horizontal_m2=float(f0[1]), sigma_area_horizontal_m2=sig[1],
                   area_3d_m2=float(f0[2]), sigma_area_3d_m2=sig[2])
    return out


# ---- JSON --------------------------------------------------------------------------------


def crs_jacobian(frame: LocalFrame, X_enu: np.ndarray, crs: str, step_m: float = 0.01) -> np.ndarray:
    """(3, 3) d(crs coordinates)/d(ENU metres) at a point, by central differences through pyproj."""
    J = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = step_m
        ends = frame.geodetic_from_enu(np.array([X_enu + d, X_enu - d]))
        xyz = crs_from_geodetic(crs, ends[:, 0], ends[:, 1], ends[:, 2])
        J[:, k] = (xyz[0] - xyz[1]) / (2 * step_m)
    return J


def point_json(p: PointMeasurement, crs: str | None = None) -> dict:
    """The JSON answer for a measured point (README "Measuring"); ``crs`` adds coordinates and covariance there."""
    r = p.result
    ecef = p.frame.ecef_from_enu(p.X_enu[None])
    lat, lon, h = geodetic_from_ecef(ecef)[0]
    R = p.frame.R_ecef_from_enu
    position = {"lat_deg": float(lat), "lon_deg": float(lon), "h_m": float(h),
                "ecef_m": ecef[0].tolist(), "enu_m": p.X_enu.tolist()}
    extra_cov = {}
    if crs:
        position["crs"] = crs
        position["crs_xyz"] = crs_from_geodetic(crs, lat, lon, h)[0].tolist()
        position["crs_transformation"] = transformation_description("EPSG:4979", crs)
        J = crs_jacobian(p.frame, p.X_enu, crs)
        extra_cov["covariance_crs"] = (J @ r.cov_total @ J.T).tolist()
        extra_cov["sigma_crs"] = np.sqrt(np.diag(J @ r.cov_total @ J.T)).tolist()
    out = {
        "position": position,
        "covariance_enu_m2": r.cov_total.tolist(),
        "covariance_ecef_m2": (R @ r.cov_total @ R.T).tolist(),
        "sigma_enu_m": np.sqrt(np.diag(r.cov_total)).tolist(),
        "sigma_image_only_enu_m": np.sqrt(np.diag(r.cov_image)).tolist(),
        "sigma_pose_only_enu_m": np.sqrt(np.diag(r.cov_pose)).tolist(),
        "residuals_px": r.residuals_px.tolist(),
        "sigma0_px": float(np.sqrt(np.sum(r.residuals_px**2) / max(r.residuals_px.size - 3, 1))),
        "variance_factor": r.sigma0,
        "dop": r.dop,
        "intersection_angle_deg": r.intersection_angle_deg,
        "range_m": r.ranges_m.tolist(),
        "image_ids": [c.image_id for c in p.cameras],
        **extra_cov,
    }
    out.update(p.extra)
    return out
