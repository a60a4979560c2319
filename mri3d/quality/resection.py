"""Indirect georeferencing: a camera's pose from control points (space resection), with its quality figures.

Control points come as JSON lists or in the ``gcp_list.txt`` format OpenDroneMap
and OpenSfM use: a first line naming the CRS (a PROJ string, ``EPSG:xxxx`` or
``WGS84``, which means lon, lat, ellipsoidal height, EPSG:4979), then rows
``x y z u v image [name]`` (pixels: (u, v) = (column, row), top-left pixel
centre (0, 0), in the raw image; distortion is removed with the camera's model).
The adjustment is :func:`mri3d.adjustment.resection.resect`; this module converts
the frames and writes the report.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput
from mri3d.adjustment.resection import resect
from mri3d.catalog import attitude_deg
from mri3d.errors import GeometryError, InputError
from mri3d.frames.geodesy import LocalFrame, geodetic_from_crs, parse_crs
from mri3d.vision.rectification import undistorted_pixels


@dataclass(frozen=True)
class ControlPoint:
    id: str
    px: np.ndarray   # (2,) raw pixel
    xyz: np.ndarray  # (3,) in the file's CRS (x/easting/longitude first)


def crs_of_header(text: str) -> str:
    """The CRS a gcp_list header names; ``WGS84`` means EPSG:4979 (lon, lat, ellipsoidal height)."""
    text = text.strip()
    if text.upper() in ("WGS84", "WGS 84", "EPSG:4326"):
        return "EPSG:4979"
    parse_crs(text, "gcp_list header")
    return text


def read_control_points(path: str | Path) -> tuple[str, dict[str, list[ControlPoint]]]:
    """(CRS, control points by image name) from a gcp_list.txt, or a CSV with a header
    ``id,x,y,z,u,v,image`` whose first line is ``# crs: EPSG:xxxx``."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return read_control_point_csv(path)
    return read_gcp_list(path)


def read_control_point_csv(path: Path) -> tuple[str, dict[str, list[ControlPoint]]]:
    import csv

    if not path.is_file():
        raise InputError(f"{path} does not exist", "control_points")
    lines = path.read_text().splitlines()
    if not lines or not lines[0].lower().startswith("# crs:"):
        raise InputError("the first line must be '# crs: <CRS>'", "control_points")
    crs = crs_of_header(lines[0].split(":", 1)[1])
    by_image: dict[str, list[ControlPoint]] = {}
    for k, row in enumerate(csv.DictReader(lines[1:]), start=3):
        try:
            xyz = np.array([float(row[c]) for c in ("x", "y", "z")])
            px = np.array([float(row[c]) for c in ("u", "v")])
            by_image.setdefault(row["image"], []).append(ControlPoint(row["id"], px, xyz))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"line {k}: needs id,x,y,z,u,v,image", "control_points") from exc
    return crs, by_image


def read_gcp_list(path: str | Path) -> tuple[str, dict[str, list[ControlPoint]]]:
    """(CRS, control points by image name) from a gcp_list.txt."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist", "control_points")
    lines = [line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    if len(lines) < 2:
        raise InputError("needs a CRS line and at least one point", "control_points")
    crs = crs_of_header(lines[0])
    by_image: dict[str, list[ControlPoint]] = {}
    for k, line in enumerate(lines[1:], start=2):
        parts = line.split()
        try:
            x, y, z, u, v = (float(p) for p in parts[:5])
            image = parts[5]
        except (ValueError, IndexError) as exc:
            raise InputError(f"line {k}: expected 'x y z u v image [name]'", "control_points") from exc
        name = parts[6] if len(parts) > 6 else f"{x:.7f},{y:.7f},{z:.3f}"
        by_image.setdefault(image, []).append(ControlPoint(name, np.array([u, v]), np.array([x, y, z])))
    return crs, by_image


def control_points_from_json(items) -> list[ControlPoint]:
    if not isinstance(items, list) or not items:
        raise InputError("must be a non-empty list of {id, px, xyz}", "control_points")
    out = []
    for k, item in enumerate(items):
        try:
            px = np.asarray(item["px"], float).reshape(2)
            xyz = np.asarray(item["xyz"], float).reshape(3)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError("must have px [u, v] and xyz [x, y, z]", f"control_points[{k}]") from exc
        if not (np.all(np.isfinite(px)) and np.all(np.isfinite(xyz))):
            raise InputError("must be finite numbers", f"control_points[{k}]")
        out.append(ControlPoint(str(item.get("id", k)), px, xyz))
    return out


DIST_COUNTS = (4, 5, 8, 12, 14)  # the distortion models OpenCV takes: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]]
MIN_CONTROL_POINTS = 4


def check_dist(dist, field: str = "camera.dist") -> np.ndarray:
    """``dist`` as a float array of 4, 5, 8, 12 or 14 finite coefficients (what OpenCV accepts), else InputError."""
    try:
        d = np.asarray(dist, float).ravel()
    except (TypeError, ValueError) as exc:
        raise InputError("must be a list of numbers", field) from exc
    if d.size not in DIST_COUNTS or not np.all(np.isfinite(d)):
        raise InputError(f"must be 4, 5, 8, 12 or 14 finite coefficients (OpenCV's models), not {d.size}", field)
    return d


def _camera(camera: dict) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    try:
        K = np.asarray(camera["K"], float).reshape(3, 3)
        size = tuple(int(v) for v in camera["size"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError("needs K (3x3), size [w, h] and optionally dist", "camera") from exc
    dist = check_dist(camera.get("dist", [0, 0, 0, 0, 0]))
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or len(size) != 2 or min(size) < 1:
        raise InputError("K must be finite with positive focal lengths; size [w, h] positive", "camera")
    return K, dist, size


def resect_stored_image(store, image_id: int, points: list[ControlPoint], crs: str, sigma_px: float = 1.0,
                        apply: bool = False, force: bool = False, by: str | None = None) -> dict:
    """Resect a stored image with its own camera, in its project's ENU frame; ``apply`` makes the result the
    image's current pose (source ``resection``), the earlier (direct) pose kept on record.

    The answer's ``move`` says how far the resection moves the camera from its current pose (metres, degrees
    and in sigma of the current pose, :func:`mri3d.quality.pose_history.pose_move`). ``apply`` refuses a move
    the two poses' covariances do not explain (chi-square, 6 dof, 99 %: PoseMoveRefused, nothing stored) unless
    ``force``. ``by`` (who applied it) goes into the
    pose's note."""
    from mri3d.catalog import project_frame
    from mri3d.measure.rays import load_camera
    from mri3d.quality.pose_history import PoseMoveRefused, current_pose, describe_move, pose_move

    cam = load_camera(store, image_id)
    frame = project_frame(store, cam.project_id)
    out = resect_photo({"K": cam.K.tolist(), "size": list(cam.size_px), "dist": cam.dist.tolist()}, points, crs,
                       frame, sigma_px=sigma_px)
    out["image_id"] = image_id
    out["applied"] = False
    if not apply:
        out["move"] = pose_move(*_current(current_pose(store, image_id)), out["T_enu_from_cam"],
                                out["covariance"]["matrix"])
        return out
    p = out["position"]
    with store.write() as tx:  # the move is measured against the pose current inside the write
        out["move"] = move = pose_move(*_current(current_pose(tx, image_id)), out["T_enu_from_cam"],
                                       out["covariance"]["matrix"])
        if move["beyond_sigma"] and not force:
            raise PoseMoveRefused(f"the resection would move image {image_id} by {describe_move(move)} "
                                  f": the two poses disagree beyond their stated sigmas; nothing applied: check the control points, or apply "
                                  f"anyway with force (CLI --force)", move)
        note = f"{out['control_points']} control points, sigma0 {out['sigma0_px']:.3f} px" + (
            f", forced past {describe_move(move)}" if move["beyond_sigma"] else "") + (f", by {by}" if by else "")
        out["pose_id"] = tx.set_current_pose(
            image_id, "resection", np.array(out["T_enu_from_cam"]), np.array(out["covariance"]["matrix"]), note,
            p["lat_deg"], p["lon_deg"], p["h_m"])
    out["applied"] = True
    return out


def _current(row: dict) -> tuple[list, list]:
    """(T_enu_from_cam, covariance) of an image row's current pose."""
    return row["T_enu_from_cam"], row["pose_covariance"]


def without(points: list[ControlPoint], exclude) -> list[ControlPoint]:
    """The control points minus those named in ``exclude`` (a blunder the user chose to drop)."""
    exclude = set(exclude or ())
    unknown = exclude - {p.id for p in points}
    if unknown:
        raise InputError(f"no control points called {sorted(unknown)}", "exclude")
    kept = [p for p in points if p.id not in exclude]
    if len(kept) < MIN_CONTROL_POINTS:
        raise GeometryError(f"leaves {len(kept)} of the {len(points)} control points; a resection needs at "
                            f"least {MIN_CONTROL_POINTS}", "exclude")
    return kept


def resect_photo(camera: dict, points: list[ControlPoint], crs: str, frame: LocalFrame | None = None,
                 sigma_px: float = 1.0, estimate_focal: bool = False) -> dict:
    """The pose of a photo from its control points, in ENU, ECEF and geodetic, with sigma0, covariance, DOP.

    ``frame`` is the ENU frame to report in; by default the tangent plane at the
    control points' centroid (on the ellipsoid).
    """
    K, dist, (w, h) = _camera(camera)
    needed = MIN_CONTROL_POINTS + int(estimate_focal)
    if len(points) < needed:
        raise GeometryError(f"{len(points)} control points; a resection needs at least {needed}"
                            + (" with estimate_focal" if estimate_focal else ""), "control_points")
    px = np.array([p.px for p in points])
    if np.any(px[:, 0] < -0.5) or np.any(px[:, 0] > w - 0.5) or np.any(px[:, 1] < -0.5) or np.any(px[:, 1] > h - 0.5):
        raise InputError(f"a pixel lies outside the {w}x{h} image", "control_points")
    geo = geodetic_from_crs(crs, np.array([p.xyz for p in points]))
    if frame is None:
        frame = LocalFrame(float(np.mean(geo[:, 0])), float(np.mean(geo[:, 1])), 0.0)
    X_enu = frame.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2])
    uv = undistorted_pixels(px, K, dist)
    try:
        r = resect(K, uv, X_enu, sigma_px=sigma_px, estimate_focal=estimate_focal)
    except DegenerateGeometry as exc:
        raise GeometryError(exc.reason, "control_points") from exc
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc
    return {**pose_report(frame, r.T_world_from_cam, r.covariance), "sigma0_px": r.sigma0_px, "variance_factor": r.sigma0,
            "dop": r.dop,
            "residuals_px": [{"id": p.id, "residual_px": r.residuals_px[k].tolist(),
                              "standardized": r.standardized_residuals[k].tolist(),
                              "redundancy": r.redundancy[k].tolist()} for k, p in enumerate(points)],
            "blunders": [points[k].id for k in r.blunders],
            "iterations": r.iterations,
            "focal_px": r.focal_px, "focal_sigma_px": r.focal_sigma_px,
            "control_points": len(points)}


def pose_report(frame: LocalFrame, T_enu_from_cam: np.ndarray, covariance: np.ndarray) -> dict:
    """A camera pose as the API reports it: position (geodetic, ECEF, ENU), rotation, attitude, covariance, sigmas."""
    T = np.asarray(T_enu_from_cam, float)
    lat, lon, hh = frame.geodetic_from_enu(T[:3, 3][None])[0]
    sigma = np.sqrt(np.diag(covariance))
    return {
        "position": {"lat_deg": float(lat), "lon_deg": float(lon), "h_m": float(hh),
                     "ecef_m": frame.ecef_from_enu(T[:3, 3][None])[0].tolist(), "enu_m": T[:3, 3].tolist()},
        "enu_origin": {"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg, "h_m": frame.h_m},
        "R_enu_from_cam": T[:3, :3].tolist(), "T_enu_from_cam": T.tolist(),
        "attitude_deg": attitude_deg(T[:3, :3]),
        "covariance": {"frame": "enu", "order": ["e_m", "n_m", "u_m", "theta_e_rad", "theta_n_rad", "theta_u_rad"],
                       "matrix": np.asarray(covariance).tolist()},
        "sigma": {"enu_m": sigma[:3].tolist(), "attitude_deg": np.degrees(sigma[3:]).tolist()},
    }
