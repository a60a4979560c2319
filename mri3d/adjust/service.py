"""Adjusting a stored drive (integrated sensor orientation, issue 12): the service around the bundle engine.

:func:`adjust_stored_drive` builds the drive's problem (``mri3d.adjust.problem.build_problem``: navigation
poses, tie-point tracks, control and check points), runs ``mri3d.adjustment.bundle.adjust_drive`` with the
drive-wide navigation bias always estimated and the mount correction when ``calibrate`` asks for it, and
answers a JSON report. With ``apply`` it writes, in one transaction,

* every adjusted image's pose as its current pose (source ``adjusted``; the direct pose stays in the
  history). The left camera's 6x6 covariance is the engine's marginal; the right camera is rigidly tied to
  the left in the engine, so its covariance is the left one propagated through ``T_left_from_right``
  (``mri3d.measure.rays.rig_jacobian``: the same dtheta, and dt_right = dt_left - [c_right - c_left]x dtheta);
* each adjusted image's landmark row, replaced by the multi-view landmarks it observes as an inlier (its
  observation's Huber weight > 0.5, and the landmark kept by at least two such observations; control and
  check point observations, which are no stored keypoints, left out), with the engine's 3x3 marginal
  covariance, so relocalisation uses them;
* the run (options, report, mount correction) in ``adjustment_run``.

Measurement and relocalisation read the current pose, so they use the adjusted poses from then on.

A requested mount component the drive's geometry does not determine is refused (GeometryError naming the
components) unless only the report is asked for (``apply=False``): it is then reported in ``refused``.
"""

from __future__ import annotations

import math
import time

import numpy as np

from mri3d.errors import GeometryError, InputError, NotFoundError

_AXES = ("x", "y", "z")
_MOUNT_NAMES = {"boresight": tuple(f"mount.boresight_{a}" for a in _AXES),
                "lever-arm": tuple(f"mount.lever_arm_{a}" for a in _AXES),
                **{f"boresight-{a}": (f"mount.boresight_{a}",) for a in _AXES},
                **{f"lever-arm-{a}": (f"mount.lever_arm_{a}",) for a in _AXES}}
CALIBRATE_CHOICES = tuple(_MOUNT_NAMES)  # a whole part, or one of its components along an IMU axis
DEFAULT_MAX_TRACKS = 2000  # the longest tie-point tracks kept (see adjust_stored_drive)
INLIER_WEIGHT = 0.5  # an observation with a lower Huber weight is an outlier for the stored landmarks
Y_PARALLAX_DEFINITION = ("v residual of the left observation minus v residual of the right observation of one "
                         "landmark in one exposure (pixels, raw image rows; equals the y-parallax of the rectified "
                         "frame for a rectified rig)")


def build_problem(store, drive: str, **kwargs):
    """``mri3d.adjust.problem.build_problem`` (imported on call; tests may replace this name)."""
    from mri3d.adjust.problem import build_problem as build

    return build(store, drive, **kwargs)


def _check_calibrate(calibrate) -> tuple[str, ...]:
    if isinstance(calibrate, str):
        calibrate = [c for c in calibrate.split(",") if c.strip()]
    out = []
    for c in calibrate or ():
        c = str(c).strip().lower().replace("_", "-")
        if c not in CALIBRATE_CHOICES:
            raise InputError(f"{c!r} is not one of {', '.join(CALIBRATE_CHOICES)} (IMU axes: x forward, y left, "
                             "z up)", "calibrate")
        if c not in out:
            out.append(c)
    return tuple(out)


def _clean(value):
    """JSON-safe: numpy to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _stats(values) -> dict:
    """count, RMS, median, max of |values| (None when empty)."""
    a = np.abs(np.asarray(values, float).ravel())
    if a.size == 0:
        return {"count": 0, "rms": None, "median": None, "max": None}
    return {"count": int(a.size), "rms": float(np.sqrt(np.mean(a ** 2))), "median": float(np.median(a)),
            "max": float(a.max())}


def _rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """(N,) angle of R_a R_b' in degrees."""
    c = (np.einsum("nij,nij->n", R_a, R_b) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _y_parallax(obs, residuals: np.ndarray) -> np.ndarray:
    """v(left) - v(right) residuals of the landmarks seen by both cameras of one exposure, pixels."""
    n_landmarks = int(obs.landmark.max()) + 1 if obs.count else 0
    key = obs.exposure.astype(np.int64) * (n_landmarks + 1) + obs.landmark
    left, right = np.flatnonzero(obs.camera == 0), np.flatnonzero(obs.camera == 1)
    _, il, ir = np.intersect1d(key[left], key[right], assume_unique=True, return_indices=True)
    return residuals[left[il], 1] - residuals[right[ir], 1]


def _bias_json(bias, names) -> dict | None:
    if bias is None:
        return None
    sigma = np.sqrt(np.clip(np.diag(bias.covariance), 0.0, None))
    return {
        "frame": "enu", "components": list(names),
        "position_m": bias.t_enu_m, "sigma_position_m": sigma[:3],
        "attitude_deg": np.degrees(bias.theta_enu_rad), "sigma_attitude_deg": np.degrees(sigma[3:]),
        "sigma_geometry": {"position_m": bias.sigma_geometry[:3],
                           "attitude_deg": np.degrees(bias.sigma_geometry[3:])},
        "determined": dict(zip(names, bias.determined.tolist())),
    }


def _mount_json(mount, names, requested, bias_names) -> dict | None:
    if mount is None:
        return None
    sigma = np.sqrt(np.clip(np.diag(mount.covariance), 0.0, None))
    return {
        "frame": "imu", "requested": list(requested), "components": list(names),
        "lever_arm_m": mount.delta_lever_arm_m, "sigma_lever_arm_m": sigma[:3],
        "boresight_deg": np.degrees(mount.delta_boresight_rad), "sigma_boresight_deg": np.degrees(sigma[3:]),
        "sigma_geometry": {"lever_arm_m": mount.sigma_geometry[:3],
                           "boresight_deg": np.degrees(mount.sigma_geometry[3:])},
        "determined": dict(zip(names, mount.determined.tolist())),
        "correlation_with_bias": (None if mount.correlation_with_bias is None else
                                  {"rows": list(names), "columns": list(bias_names),
                                   "matrix": mount.correlation_with_bias}),
        "T_imu_from_left": mount.T_imu_from_left,
    }


def _points_json(names, residuals: np.ndarray) -> dict:
    r = np.asarray(residuals, float).reshape(-1, 3)
    d = np.linalg.norm(r, axis=1)
    return {"count": int(len(r)), "rms_m": float(np.sqrt(np.mean(d ** 2))) if len(r) else None,
            "rms_enu_m": np.sqrt(np.mean(r ** 2, axis=0)) if len(r) else None,
            "points": [{"name": (names[k] if k < len(names) else str(k)), "residual_enu_m": r[k], "residual_m": d[k]}
                       for k in range(len(r))]}


def _inlier_observations(obs, weights: np.ndarray) -> np.ndarray:
    """(M,) bool: the observation's Huber weight > 0.5 and its landmark has >= 2 such observations."""
    ok = np.asarray(weights) > INLIER_WEIGHT
    n_landmarks = int(obs.landmark.max()) + 1 if obs.count else 0
    per_landmark = np.bincount(obs.landmark[ok], minlength=n_landmarks)
    return ok & (per_landmark[obs.landmark] >= 2)


def _run_engine(problem, mount_prior):
    from mri3d.adjustment.bundle import BundleOptions, adjust_drive
    from mri3d.adjustment.errors import DegenerateGeometry, InvalidInput

    try:
        return adjust_drive(problem.navigation, problem.rig, problem.observations,
                            landmarks_enu=problem.landmarks_enu, control=problem.control, check=problem.check,
                            bias=problem.bias_prior, mount=mount_prior,
                            options=BundleOptions(landmark_covariances=True))
    except DegenerateGeometry as exc:
        raise GeometryError(exc.reason, "geometry") from exc
    except InvalidInput as exc:
        raise InputError(exc.reason, exc.field) from exc


def adjust_stored_drive(store, drive: str, *, calibrate=(), gcp_file: str | None = None, check_names=(),
                        window: int = 3, max_tracks: int | None = DEFAULT_MAX_TRACKS, apply: bool = True) -> dict:
    """Adjust one stored drive (name or id) and, with ``apply``, store its adjusted poses, landmarks and the run.

    calibrate : subset of :data:`CALIBRATE_CHOICES`: "boresight", "lever-arm", or one component along an IMU
        axis ("boresight-x", ..., "lever-arm-z"); any of them estimates the mount correction (all six components
        are in the model then, each with its stored prior; the request decides which must be determined).
    gcp_file : control points (as ``mri3d resect`` reads them), tied to tracks by ``build_problem``;
        check_names : those of them held out as check points.
    window : each exposure is matched with the next ``window`` exposures (``build_problem``).
    max_tracks : keep the longest this many tracks (``build_problem``; None: all). On the bundled 10 Karlsruhe
        pairs all 5,217 tracks converge in 32 iterations (7 s of adjusting), the longest 2,000 in 25 (3 s).

    Returns the report (JSON-able dict; see the README section "Adjusting a drive"). Raises NotFoundError for
    an unknown drive, InputError for bad options, GeometryError when the engine refuses the geometry or a
    requested mount component is not determined and ``apply`` is set (nothing is written then).
    """
    calibrate = _check_calibrate(calibrate)
    check_names = tuple(str(n) for n in (check_names or ()))
    if not (isinstance(window, (int, np.integer)) and not isinstance(window, bool) and window >= 1):
        raise InputError("must be a whole number >= 1", "window")
    if max_tracks is not None and not (isinstance(max_tracks, (int, np.integer)) and max_tracks >= 20):
        raise InputError("must be a whole number >= 20, or None for every track", "max_tracks")
    row = store.find_drive(str(drive))
    if row is None:
        raise NotFoundError(f"no drive {drive!r}", "drive")
    options = {"calibrate": list(calibrate), "gcp_file": None if gcp_file is None else str(gcp_file),
               "check_names": list(check_names), "window": int(window),
               "max_tracks": None if max_tracks is None else int(max_tracks), "apply": bool(apply),
               "huber_k": 1.345, "inlier_weight": INLIER_WEIGHT}
    timings = {}
    t0 = time.perf_counter()
    problem = build_problem(store, row["name"], window=int(window), gcp_file=gcp_file, check_names=check_names,
                            max_tracks=options["max_tracks"])
    timings["build_problem"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = _run_engine(problem, problem.mount_prior if calibrate else None)
    timings["adjust"] = time.perf_counter() - t0

    report = _report(row, problem, result, calibrate, options)
    missing = list(dict.fromkeys(name for c in calibrate for name in _MOUNT_NAMES[c] if name in result.undetermined))
    if missing:
        hint = ("; on level ground a boresight yaw and a heading bias turn the cameras alike, so the yaw is known "
                "only to the INS heading-bias prior, with control points or without" if "mount.boresight_z" in missing
                else "")
        hint += ("; a lever arm shifts every camera alike on a straight drive, which only the GNSS position-bias "
                 "prior can tell apart" if any(n.startswith("mount.lever_arm") for n in missing) else "")
        reason = (f"the drive's geometry does not determine {', '.join(missing)} (asked for by calibrate="
                  f"{','.join(calibrate)}){hint}; nothing was applied: drop it from --calibrate, or run with "
                  f"--no-apply to see the report")
        report["refused"] = {"components": missing, "reason": reason}
        if apply:
            raise GeometryError(reason, "calibrate")
    report["applied"] = bool(apply)
    report["timings_s"] = _clean(timings)
    report["run_id"] = None
    if apply:
        t0 = time.perf_counter()
        report["run_id"] = _apply(store, row, problem, result, options, report)
        timings["store"] = time.perf_counter() - t0
        report["timings_s"] = _clean(timings)
    return report


def _report(row, problem, result, calibrate, options) -> dict:
    from mri3d.adjustment.bundle import BIAS_COMPONENTS, MOUNT_COMPONENTS

    obs = problem.observations
    inlier = _inlier_observations(obs, result.robust_weights)
    before = np.linalg.norm(result.residuals_before_px, axis=1)
    after = np.linalg.norm(result.residuals_after_px, axis=1)
    G = problem.navigation.G_enu_from_left
    X = result.T_enu_from_left
    shift = X[:, :3, 3] - G[:, :3, 3]
    rot = _rotation_deg(X[:, :3, :3], G[:, :3, :3])
    sigma_after = np.sqrt(np.clip(np.einsum("nii->ni", result.covariance), 0.0, None))
    direct = problem.navigation.covariance if problem.direct_covariance is None else problem.direct_covariance
    sigma_before = np.sqrt(np.clip(np.einsum("nii->ni", direct), 0.0, None))
    exposures = [{"pair_id": int(problem.pair_ids[i]), "left_image_id": int(problem.image_ids[i, 0]),
                  "right_image_id": int(problem.image_ids[i, 1]), "shift_enu_m": shift[i],
                  "shift_m": float(np.linalg.norm(shift[i])), "rotation_deg": float(rot[i]),
                  "sigma_before_enu_m": sigma_before[i, :3], "sigma_after_enu_m": sigma_after[i, :3],
                  "observations": int(np.sum(obs.exposure == i))}
                 for i in range(len(problem.pair_ids))]
    control_res = (result.landmarks_enu[problem.control.index] - problem.control.xyz_enu
                   if problem.control is not None else np.zeros((0, 3)))
    report = {
        "drive": {"id": row["id"], "name": row["name"]},
        "options": options,
        "exposures": int(len(problem.pair_ids)),
        "images": int(problem.image_ids.size),
        "observations": int(obs.count),
        "inlier_observations": int(inlier.sum()),
        "landmarks": int(len(result.landmarks_enu)),
        "image_residuals_px": {
            "definition": "norm of observed minus projected (u, v), undistorted pixels",
            "before": _stats(before), "after": _stats(after), "after_inliers": _stats(after[inlier]),
        },
        "y_parallax_px": {"definition": Y_PARALLAX_DEFINITION,
                          "before": _stats(_y_parallax(obs, result.residuals_before_px)),
                          "after": _stats(_y_parallax(obs, result.residuals_after_px))},
        "pose_corrections": {
            "definition": "adjusted minus navigation (direct) pose of the left camera: position shift (ENU m) "
                          "and rotation angle of R_adjusted R_direct' (deg)",
            "position_m": _stats(np.linalg.norm(shift, axis=1)), "rotation_deg": _stats(rot),
            "exposures": exposures,
        },
        "bias": _bias_json(result.bias, BIAS_COMPONENTS),
        "mount": _mount_json(result.mount, MOUNT_COMPONENTS, calibrate, BIAS_COMPONENTS),
        "determined": list(result.determined), "undetermined": list(result.undetermined),
        "control": _points_json(list(problem.control_names), control_res),
        "check": _points_json(list(problem.check_names), result.check_residuals_m),
        "iterations": result.iterations, "initial_error": result.initial_error, "final_error": result.final_error,
        "sigma0": result.sigma0, "factor_counts": dict(result.factor_counts),
        "problem": dict(problem.statistics or {}),
        "refused": None,
    }
    return _clean(report)


def _apply(store, row, problem, result, options, report) -> int:
    from mri3d.catalog import project_frame
    from mri3d.measure.rays import rig_jacobian

    frame = project_frame(store, row["project_id"])
    obs = problem.observations
    inlier = _inlier_observations(obs, result.robust_weights)
    L, cov_L = result.landmarks_enu, result.landmark_covariance
    if cov_L is None:
        raise GeometryError("the engine gave no landmark covariances", "landmarks")
    keypoints = np.asarray(problem.keypoint_index, np.int64)
    Xl, Xr = result.T_enu_from_left, result.T_enu_from_right
    mount = None
    if result.mount is not None:
        m = result.mount
        mount = {"delta_lever_arm_m": m.delta_lever_arm_m, "delta_boresight_rad": m.delta_boresight_rad,
                 "T_imu_from_left": m.T_imu_from_left, "covariance": m.covariance, "determined": m.determined}
    stored_options = _clean(options)
    with store.write() as tx:
        run_id = tx.insert_adjustment_run(row["id"], row["rig_id"], stored_options, report, True, mount)
        note = (f"adjustment run {run_id}: {report['exposures']} exposures, {report['observations']} observations, "
                f"sigma0 {result.sigma0:.3f}")
        for i in range(len(problem.pair_ids)):
            J = rig_jacobian(Xl[i, :3, 3], Xr[i, :3, 3])
            cov_left = result.covariance[i]
            for c, (T, cov) in enumerate(((Xl[i], cov_left), (Xr[i], J @ cov_left @ J.T))):
                image_id = int(problem.image_ids[i, c])
                cov = 0.5 * (cov + cov.T)
                lat, lon, h = frame.geodetic_from_enu(np.asarray(T[:3, 3])[None])[0]
                tx.set_current_pose(image_id, "adjusted", np.asarray(T), cov, note, float(lat), float(lon), float(h))
                sel = np.flatnonzero((obs.exposure == i) & (obs.camera == c) & inlier & (keypoints >= 0))
                kp, first = np.unique(keypoints[sel], return_index=True)
                sel = sel[first]
                lm = obs.landmark[sel]
                tx.put_landmarks(image_id, kp, L[lm], cov_L[lm])
    return int(run_id)


def adjustment_summary(store, drive_id: int, exposures: bool = False) -> dict | None:
    """The latest adjustment run of a drive as the drive audit shows it (None when there is none): run id,
    created_at, applied, options, and the report without its per-exposure list (kept with ``exposures``:
    the audit report's plot of the pose corrections along the track draws it)."""
    run = store.latest_adjustment(int(drive_id))
    if run is None:
        return None
    rep = dict(run["report"] or {})
    corrections = dict(rep.get("pose_corrections") or {})
    if not exposures:
        corrections.pop("exposures", None)
    rep["pose_corrections"] = corrections
    for key in ("options", "drive"):
        rep.pop(key, None)
    return {"run_id": run["id"], "created_at": run["created_at"], "applied": run["applied"],
            "options": run["options"], "report": rep}
