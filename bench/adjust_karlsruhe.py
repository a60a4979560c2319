"""Integrated sensor orientation of the 40-pair Karlsruhe drive: tie-point tracks across epochs
(``mri3d.adjust.problem.build_problem``) and the gtsam bundle (``mri3d.adjustment.bundle.adjust_drive``).

Needs ../shared/data/karlsruhe_2010_03_09_drive_0023 (ingested into a temporary database, or ``--db`` to
reuse one). Writes bench/results/adjust_karlsruhe.json: the problem's statistics, the time of
build_problem and of each adjustment, image residual RMS before and after, sigma0, and the boresight
estimate (IMU axes; the written mount already holds the road-plane pitch of 5.07 deg down, so a
consistent answer is a correction near 0).

    python bench/adjust_karlsruhe.py [--db k40.sqlite] [--window 3] [--out ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from provenance import provenance, write_result  # noqa: E402
from tie_points import DRIVE, ingest_shared40  # noqa: E402

from mri3d.adjust.problem import build_problem  # noqa: E402
from mri3d.adjustment.bundle import MOUNT_COMPONENTS, BundleOptions, adjust_drive  # noqa: E402
from mri3d.adjustment.intersection import intersect_two_views  # noqa: E402
from mri3d.db.store import Store  # noqa: E402

OPTIONS = BundleOptions(relative_error_tol=1e-5, max_iterations=300, landmark_covariances=False)


def _rms(r) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(r) ** 2, axis=1))))


def cross_epoch_disagreement(P, T_enu_from_left, T_enu_from_right, gap: int = 3) -> dict:
    """The same tie point intersected from exposure k's stereo pair alone and from exposure k+gap's alone:
    the distance between the two points (m), as the issue measured it (points 7-10 m from pair k's left
    camera), and over all ranges. ``T_enu_from_left``, ``T_enu_from_right`` (N, 4, 4): the poses to use (m)."""
    obs = P.observations
    where = {(int(e), int(c), int(j)): i for i, (e, c, j) in enumerate(zip(obs.exposure, obs.camera, obs.landmark))}
    d_all, rng_all = [], []
    for k in range(P.navigation.n_exposures - gap):
        lms = [j for (e, c, j) in where if e == k and c == 0 and (k, 1, j) in where and (k + gap, 0, j) in where
               and (k + gap, 1, j) in where]
        if not lms:
            continue
        def uv(e, c):
            return obs.uv_px[[where[(e, c, j)] for j in lms]]
        Xa = intersect_two_views(P.rig.K_left, T_enu_from_left[k], uv(k, 0), P.rig.K_right, T_enu_from_right[k],
                                 uv(k, 1))[0]
        Xb = intersect_two_views(P.rig.K_left, T_enu_from_left[k + gap], uv(k + gap, 0), P.rig.K_right,
                                 T_enu_from_right[k + gap],
                                 uv(k + gap, 1))[0]
        d_all += np.linalg.norm(Xa - Xb, axis=1).tolist()
        rng_all += np.linalg.norm(Xa - T_enu_from_left[k][:3, 3], axis=1).tolist()
    d, rng = np.array(d_all), np.array(rng_all)
    near = (rng >= 7) & (rng <= 10)
    return {"gap_exposures": gap, "points": int(len(d)), "median_m": float(np.median(d)) if len(d) else None,
            "points_7_10_m": int(near.sum()), "median_7_10_m": float(np.median(d[near])) if near.any() else None}


def run_case(P, name, bias, mount) -> dict:
    t0 = time.perf_counter()
    r = adjust_drive(P.navigation, P.rig, P.observations, landmarks_enu=P.landmarks_enu, bias=bias, mount=mount,
                     options=OPTIONS)
    out = {"case": name, "seconds": round(time.perf_counter() - t0, 2), "iterations": r.iterations,
           "rms_before_px": _rms(r.residuals_before_px), "rms_after_px": _rms(r.residuals_after_px),
           "median_after_px": float(np.median(np.linalg.norm(r.residuals_after_px, axis=1))),
           "sigma0": r.sigma0, "downweighted_share": float(np.mean(r.robust_weights < 1.0)),
           "pose_shift_m": np.linalg.norm(r.T_enu_from_left[:, :3, 3] - P.navigation.G_enu_from_left[:, :3, 3],
                                          axis=1).round(3).tolist(),
           "determined": list(r.determined), "undetermined": list(r.undetermined)}
    G = P.navigation.G_enu_from_left
    out["cross_epoch_before"] = cross_epoch_disagreement(P, G, G @ P.rig.T_left_from_right)
    out["cross_epoch_after"] = cross_epoch_disagreement(P, r.T_enu_from_left, r.T_enu_from_right)
    if r.mount is not None:
        sig = np.sqrt(np.diag(r.mount.covariance))
        out["mount"] = {"components": list(MOUNT_COMPONENTS),
                        "delta_lever_arm_m": r.mount.delta_lever_arm_m.tolist(),
                        "delta_boresight_deg": np.degrees(r.mount.delta_boresight_rad).tolist(),
                        "sigma_lever_arm_m": sig[:3].tolist(), "sigma_boresight_deg": np.degrees(sig[3:]).tolist(),
                        "sigma_geometry": [float(s) if np.isfinite(s) else None for s in r.mount.sigma_geometry]}
    if r.bias is not None:
        out["bias"] = {"t_enu_m": r.bias.t_enu_m.tolist(), "theta_enu_deg": np.degrees(r.bias.theta_enu_rad).tolist()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", type=Path, default=None, help="a database holding the 40 pairs (made when missing)")
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "adjust_karlsruhe.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        db = args.db
        if db is None or not db.exists():
            t0 = time.perf_counter()
            if db is not None:
                db.parent.mkdir(parents=True, exist_ok=True)
            made = ingest_shared40(Path(tmp) if db is None else db.parent)
            if made is None:
                print("SKIP adjust_karlsruhe: needs ../shared/data/karlsruhe_2010_03_09_drive_0023", flush=True)
                write_result(args.out, {"benchmark": "adjust_karlsruhe", **provenance(),
                                        "skipped": "needs ../shared/data/karlsruhe_2010_03_09_drive_0023"})
                return
            db = made
            print(f"ingested in {time.perf_counter() - t0:.1f} s", flush=True)
        with Store(db) as store:
            t0 = time.perf_counter()
            P = build_problem(store, DRIVE, window=args.window)
            t_build = time.perf_counter() - t0
        print(f"build_problem {t_build:.1f} s: {P.statistics['tracks']} tracks, {P.observations.count} observations",
              flush=True)
        cases = []
        for name, bias, mount in (("no bias, no mount", None, None), ("mount", None, P.mount_prior),
                                  ("bias and mount", P.bias_prior, P.mount_prior)):
            cases.append(run_case(P, name, bias, mount))
            print(cases[-1]["case"], cases[-1]["seconds"], "s", cases[-1]["rms_before_px"], "->",
                  cases[-1]["rms_after_px"], cases[-1].get("mount", {}).get("delta_boresight_deg"),
                  "cross-epoch", cases[-1]["cross_epoch_before"], "->", cases[-1]["cross_epoch_after"], flush=True)
    write_result(args.out, {"benchmark": "adjust_karlsruhe", **provenance(), "window": args.window,
                            "build_problem_s": round(t_build, 2), "statistics": P.statistics,
                            "options": {"huber_k": OPTIONS.huber_k, "relative_error_tol": OPTIONS.relative_error_tol},
                            "written_boresight_pitch_down_deg": 5.07, "cases": cases})


if __name__ == "__main__":
    main()
