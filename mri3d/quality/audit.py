"""Quality audits of stored pairs and drives: the figures a surveyor signs off.

Liu et al. judge georeferenced stereo by two figures: the vertical (y-)
parallax left after rectification, and the dilution of precision (DOP) of a
forward intersection. Per pair this module gives

* the SIFT tie-point y-parallax statistics (``mri3d.quality.tie_points``), pixels and
  metres at each tie point's depth;
* the stored 1-sigma pose of both cameras, and the horizontal 1-sigma
  ``sqrt(s_e^2 + s_n^2)`` of the left camera;
* at each range of ``ranges_m``: a point on the left camera's optical axis at
  that range, projected exactly into both cameras and intersected
  (``mri3d.adjustment.intersection.intersect``). With unit image noise (1 px)
  and no pose covariance this gives the DOP (metres per pixel, ENU axes, and
  the depth DOP along the left optical axis, to compare with the stereo
  formula ``sqrt(2) Z^2 / (f b)``); with the pair's joint pose covariance it
  gives the predicted 1-sigma of a point measured there (ENU metres, image
  noise ``sigma_px``), total and image-only.

A drive audit repeats this along the track, summarises it, flags the pairs
failing :class:`Thresholds` with the reasons, and adds the drive's ingest
reports (pairs skipped at ingest, by reason).
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from dataclasses import asdict, dataclass

import numpy as np

from mri3d import catalog
from mri3d.adjustment.errors import DegenerateGeometry
from mri3d.adjustment.intersection import intersect, project
from mri3d.db.store import Store
from mri3d.errors import InputError, NotFoundError
from mri3d.measure.rays import MIN_INTERSECTION_ANGLE_DEG, joint_pose_covariance, load_camera
from mri3d.quality.tie_points import pair_tie_points

DEFAULT_RANGES_M = (5.0, 10.0, 20.0, 40.0)
HIST_EDGES_PX = np.round(np.arange(-2.0, 2.0 + 1e-9, 0.05), 10)  # y-parallax histogram bins, pixels


@dataclass(frozen=True)
class Thresholds:
    """A pair fails the audit when any of these is exceeded.

    max_rms_px: RMS tie-point y-parallax, pixels (a well-rectified pair is well below 1 px).
    min_tie_points: fewer tie points than this make the y-parallax statistics untrustworthy.
    max_sigma_h_m: horizontal 1-sigma of the left camera position, metres (sqrt(s_e^2 + s_n^2));
        the default is a coarse GNSS bound: tighten it for survey work.
    """

    max_rms_px: float = 1.0
    min_tie_points: int = 50
    max_sigma_h_m: float = 3.0

    def __post_init__(self):
        for name in ("max_rms_px", "max_sigma_h_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise InputError("must be a positive number", name)
        if not (isinstance(self.min_tie_points, int) and self.min_tie_points >= 0):
            raise InputError("must be a whole number >= 0", "min_tie_points")


def _check_ranges(ranges_m) -> list[float]:
    try:
        ranges = [float(r) for r in ranges_m]
    except (TypeError, ValueError) as exc:
        raise InputError("must be a list of distances in metres", "ranges_m") from exc
    if not ranges or not all(math.isfinite(r) and 0 < r <= 10_000 for r in ranges):
        raise InputError("must be distances in (0, 10000] metres", "ranges_m")
    return ranges


def _sigmas(cov: np.ndarray) -> dict:
    s = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return {"enu_m": s.tolist(), "horizontal_m": float(math.hypot(s[0], s[1])), "total_m": float(np.sqrt(np.trace(cov)))}


def dop_at_ranges(left, right, ranges_m, sigma_px: float = 1.0) -> list[dict]:
    """DOP and predicted sigmas at points on the left optical axis (see the module docstring).

    ``left``, ``right`` are :class:`mri3d.measure.rays.StoredCamera`. A range whose rays are
    too nearly parallel (or otherwise degenerate) gets ``error`` instead of numbers.
    """
    cams = [left, right]
    K = np.array([c.K for c in cams])
    T = np.array([c.T_enu_from_cam for c in cams])
    S = joint_pose_covariance(cams)
    R_left = left.T_enu_from_cam[:3, :3]
    c_left = left.T_enu_from_cam[:3, 3]
    baseline = float(np.linalg.norm(right.T_enu_from_cam[:3, 3] - c_left))
    f = float(left.K[0, 0])
    out = []
    for r in ranges_m:
        X = c_left + r * R_left[:, 2]
        entry: dict = {"range_m": float(r)}
        try:
            uv = project(K, T, X)
            unit = intersect(K, T, uv, sigma_px=1.0, min_angle_deg=MIN_INTERSECTION_ANGLE_DEG)
            meas = intersect(K, T, uv, sigma_px=sigma_px, pose_covariance=S,
                             min_angle_deg=MIN_INTERSECTION_ANGLE_DEG)
        except DegenerateGeometry as exc:
            entry["error"] = str(exc)
            out.append(entry)
            continue
        Q_cam = R_left.T @ unit.cov_image @ R_left  # unit weights: cov_image is (A'A)^-1
        entry.update(
            dop=unit.dop,
            depth_dop=float(np.sqrt(Q_cam[2, 2])),
            depth_dop_stereo_formula=float(np.sqrt(2.0) * r**2 / (f * baseline)) if baseline > 0 else None,
            intersection_angle_deg=unit.intersection_angle_deg,
            sigma_px=float(sigma_px),
            predicted_sigma_total=_sigmas(meas.cov_total),
            predicted_sigma_image_only=_sigmas(meas.cov_image),
        )
        out.append(entry)
    return out


def _y_histogram(y: np.ndarray) -> dict:
    counts, _ = np.histogram(y, bins=HIST_EDGES_PX)
    return {"edges_px": HIST_EDGES_PX.tolist(), "counts": counts.tolist(),
            "below": int(np.sum(y < HIST_EDGES_PX[0])), "above": int(np.sum(y > HIST_EDGES_PX[-1]))}


def _pair_audit(store: Store, pair_id: int, ranges: list[float], sigma_px: float, with_histogram: bool) -> dict:
    pj = catalog.pair_json(store, pair_id)  # NotFoundError for an unknown id
    row = store.get_pair(pj["id"])
    left, right = load_camera(store, row["left_image_id"]), load_camera(store, row["right_image_id"])
    tp = pair_tie_points(store, pj["id"])
    stats = tp.statistics()
    audit = {
        "pair_id": pj["id"], "drive": pj["drive"], "frame": pj["frame"], "time": pj["time"],
        "position": {k: pj["left"]["position"][k] for k in ("lat_deg", "lon_deg", "h_m", "enu_m")},
        "baseline_m": pj["baseline_m"], "f_px": float(left.K[0, 0]),
        "y_parallax": stats,
        "pose_sigma": {"left": pj["left"]["sigma"], "right": pj["right"]["sigma"],
                       "left_horizontal_m": float(math.hypot(*pj["left"]["sigma"]["enu_m"][:2]))},
        "dop": dop_at_ranges(left, right, ranges, sigma_px),
    }
    if with_histogram:
        audit["y_parallax_histogram"] = _y_histogram(tp.y_parallax_px)
    return audit


def audit_pair(store: Store, pair_id: int, ranges_m=DEFAULT_RANGES_M, sigma_px: float = 1.0) -> dict:
    """Audit of one stored pair: y-parallax, pose sigmas and DOP at each range (module docstring)."""
    if not (isinstance(sigma_px, (int, float)) and math.isfinite(sigma_px) and 0 < sigma_px <= 100):
        raise InputError("must be a positive number of pixels (at most 100)", "sigma_px")
    return _pair_audit(store, pair_id, _check_ranges(ranges_m), float(sigma_px), with_histogram=False)


def failures(pair_audit: dict, thresholds: Thresholds) -> list[str]:
    """Why a pair fails the thresholds (empty when it passes)."""
    reasons = []
    y = pair_audit["y_parallax"]
    if y["tie_points"] < thresholds.min_tie_points:
        reasons.append(f"too few tie points: {y['tie_points']} < {thresholds.min_tie_points}")
    if y.get("rms_px") is not None and y["rms_px"] > thresholds.max_rms_px:
        reasons.append(f"y-parallax RMS {y['rms_px']:.3f} px > {thresholds.max_rms_px:g} px")
    s_h = pair_audit["pose_sigma"]["left_horizontal_m"]
    if s_h > thresholds.max_sigma_h_m:
        reasons.append(f"horizontal pose sigma {s_h:.3f} m > {thresholds.max_sigma_h_m:g} m")
    return reasons


def _median(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _max(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.max(v)) if v else None


def audit_drive(store: Store, drive: str, thresholds: Thresholds | None = None, ranges_m=DEFAULT_RANGES_M,
                sigma_px: float = 1.0, progress: bool = False) -> dict:
    """Audit of every pair of a drive (name or id), a summary, the failing pairs and the ingest reports.

    The tie-point y-parallaxes of the whole drive are kept only as a histogram
    (``summary.y_parallax_histogram``, bins of 0.05 px over +-2 px, counts outside).
    """
    thresholds = thresholds or Thresholds()
    ranges = _check_ranges(ranges_m)
    row = store.find_drive(str(drive))
    if row is None:
        raise NotFoundError(f"no drive {drive!r}", "drive")
    ids = [r["id"] for r in store.pair_ids(row["id"])]
    iterator = ids
    if progress:
        from tqdm import tqdm

        iterator = tqdm(ids, desc=f"audit {row['name']}", unit="pair", file=sys.stderr)
    pairs = []
    for pid in iterator:
        a = _pair_audit(store, pid, ranges, float(sigma_px), with_histogram=True)
        a["failures"] = failures(a, thresholds)
        pairs.append(a)
    hist_counts = np.zeros(len(HIST_EDGES_PX) - 1, dtype=int)
    below = above = 0
    for a in pairs:
        h = a.pop("y_parallax_histogram")
        hist_counts += np.array(h["counts"])
        below += h["below"]
        above += h["above"]
    runs = store.ingest_runs(row["id"])
    skipped = Counter()
    for run in runs:
        for reason, n in ((run.get("report") or {}).get("skipped_by_reason") or {}).items():
            skipped[reason] += n
    ys = [a["y_parallax"] for a in pairs]
    failing = [{"pair_id": a["pair_id"], "frame": a["frame"], "reasons": a["failures"]} for a in pairs if a["failures"]]
    pdop = {}
    for k, r in enumerate(ranges):
        pdop[f"{r:g}"] = _median(a["dop"][k].get("dop", {}).get("PDOP") for a in pairs)
    summary = {
        "pairs": len(pairs), "passing": len(pairs) - len(failing), "failing": len(failing),
        "tie_points": int(sum(y["tie_points"] for y in ys)),
        "y_parallax_median_abs_px": {"median": _median(y.get("median_abs_px") for y in ys),
                                     "max": _max(y.get("median_abs_px") for y in ys)},
        "y_parallax_rms_px": {"median": _median(y.get("rms_px") for y in ys), "max": _max(y.get("rms_px") for y in ys)},
        "y_parallax_max_abs_px": _max(y.get("max_abs_px") for y in ys),
        "y_parallax_median_abs_m": {"median": _median(y.get("median_abs_m") for y in ys),
                                    "max": _max(y.get("median_abs_m") for y in ys)},
        "left_horizontal_pose_sigma_m": {"median": _median(a["pose_sigma"]["left_horizontal_m"] for a in pairs),
                                         "max": _max(a["pose_sigma"]["left_horizontal_m"] for a in pairs)},
        "pdop_median_by_range_m": pdop,
        "y_parallax_histogram": {"edges_px": HIST_EDGES_PX.tolist(), "counts": hist_counts.tolist(),
                                 "below": below, "above": above},
    }
    return {
        "drive": {"id": row["id"], "name": row["name"]},
        "thresholds": asdict(thresholds), "ranges_m": ranges, "sigma_px": float(sigma_px),
        "summary": summary, "failing_pairs": failing, "pairs": pairs,
        "resections": [dict(r, current=bool(r["current"])) for r in store.resection_poses(row["id"])],
        "ingest": {"runs": [{k: run[k] for k in ("id", "started_at", "finished_at", "stored", "skipped")}
                            for run in runs],
                   "skipped_by_reason": dict(sorted(skipped.items())),
                   "skipped_items": [item for run in runs for item in ((run.get("report") or {}).get("skipped_items")
                                                                       or [])]},
    }


def drive_names(store: Store) -> list[str]:
    """Names of every stored drive, in id order."""
    return store.drive_names()
