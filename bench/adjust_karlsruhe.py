"""Integrated sensor orientation of the 40-pair Karlsruhe drive: tie-point tracks across epochs
(``mri3d.adjust.problem.build_problem``) and the gtsam bundle (``mri3d.adjustment.bundle.adjust_drive``).

Needs ../shared/data/karlsruhe_2010_03_09_drive_0023 (ingested into a temporary database, or ``--db`` to
reuse one). Writes bench/results/adjust_karlsruhe.json: the problem's statistics, the time of
build_problem and of each adjustment, image residual RMS before and after, sigma0, and the boresight
estimate (IMU axes; the written mount already holds the road-plane pitch of 5.07 deg down, so a
consistent answer is a correction near 0).

Section ``relocalize_held_back`` (``--sections``): the drive ingested WITHOUT every 5th pair (frames 2, 7, ...,
37), each held-back LEFT image relocalised as a photo with its known camera (``mri3d.relocalize.query.relocalize``)
once on the database as ingested (direct poses, two-view landmarks) and once after
``mri3d.adjust.service.adjust_stored_drive(..., apply=True)`` (adjusted poses, multi-view landmarks); the answers
against the frame's own direct GNSS/INS pose (which shares the GNSS/INS errors of the stored poses) and against
the adjusted pose of the same frame in a second database holding ALL 40 pairs, adjusted the same way (a reference
independent of the query's relocalisation). Draws bench/adjust_karlsruhe_relocalize.png.

Section ``calibrate_boresight``: ``adjust_stored_drive(calibrate="boresight", apply=False)`` on the 40 pairs:
the boresight correction, its sigmas with and without the mount prior, what is refused, and the optical axis's
pitch below the IMU x-y plane it implies, against the written 5.07 deg.

    python bench/adjust_karlsruhe.py [--db k40.sqlite] [--window 3] [--work DIR] [--sections ...] [--out ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from provenance import provenance, shared_data, write_result  # noqa: E402
from tie_points import DRIVE, GEOID_GRID, ingest_shared40  # noqa: E402

from mri3d.adjust.problem import build_problem, split_navigation_covariance  # noqa: E402
from mri3d.adjust.service import DEFAULT_MAX_TRACKS, adjust_stored_drive  # noqa: E402
from mri3d.adjustment.bundle import MOUNT_COMPONENTS, BundleOptions, Navigation, adjust_drive  # noqa: E402
from mri3d.adjustment.intersection import intersect_two_views  # noqa: E402
from mri3d.catalog import project_frame  # noqa: E402
from mri3d.db.store import Store  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.measure.rays import load_camera  # noqa: E402
from mri3d.relocalize.query import OBSERVATION_INFLATION, relocalize  # noqa: E402
from mri3d.sources.karlsruhe import BORESIGHT_PITCH_DOWN_DEG, manifest_from_sequence  # noqa: E402

SECTIONS = ("bundle", "relocalize_held_back", "calibrate_boresight")
HOLD_BACK_EVERY, HOLD_BACK_OFFSET = 5, 2      # frames 2, 7, ..., 37 are held back
CHI2_3_95 = 7.815
FIGURE = ROOT / "bench" / "adjust_karlsruhe_relocalize.png"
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
                        # the sigmas from the data alone (the mount prior out, the bias prior kept); None: none
                        "sigma_geometry_lever_arm_m": [float(s) if np.isfinite(s) else None
                                                       for s in r.mount.sigma_geometry[:3]],
                        "sigma_geometry_boresight_deg": [float(np.degrees(s)) if np.isfinite(s) else None
                                                         for s in r.mount.sigma_geometry[3:]]}
    if r.bias is not None:
        out["bias"] = {"t_enu_m": r.bias.t_enu_m.tolist(), "theta_enu_deg": np.degrees(r.bias.theta_enu_rad).tolist(),
                       "sigma_theta_enu_deg": np.degrees(np.sqrt(np.diag(r.bias.covariance)[3:])).tolist()}
    out["track_length_m"] = track_length(r.T_enu_from_left)
    out["track_length_ratio_to_gnss"] = out["track_length_m"] / track_length(P.navigation.G_enu_from_left)
    out["heading_vs_direct_deg"] = rotation_in_imu_axes(P, r.T_enu_from_left)
    return out


def track_length(T) -> float:
    """Length of the polyline of the left camera centres (m)."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(T)[:, :3, 3], axis=0), axis=1)))


def rotation_in_imu_axes(P, T) -> dict:
    """Median rotation of the adjusted left cameras against their direct poses, as a rotation vector in IMU axes
    (x forward, y left, z up; deg): z is a heading change, y a pitch (+: nose down), x a roll."""
    import cv2

    G = P.navigation.G_enu_from_left
    M = P.navigation.T_imu_from_left[:3, :3]
    v = np.array([M @ cv2.Rodrigues(G[k, :3, :3].T @ T[k, :3, :3])[0].ravel() for k in range(len(G))])
    return {"median_imu_xyz_deg": np.degrees(np.median(v, axis=0)).tolist(),
            "min_imu_xyz_deg": np.degrees(v.min(axis=0)).tolist(), "max_imu_xyz_deg": np.degrees(v.max(axis=0)).tolist()}


def stereo_odometry_scale(P, max_range_m: float = 15.0) -> dict:
    """The drive's length from the stereo pairs alone against the GNSS track (no pose enters): for each exposure
    k and k+1, the tie points both pairs see in both cameras (2 m to ``max_range_m``) intersected from each pair
    alone in its own left camera frame, a rigid 3D-3D fit (three passes dropping points off by more than 0.15 m
    or three times the median) gives the camera's motion; summed over the drive against the GNSS steps. Also
    per step against the stated time step (the source's time stamps alternate between ~0.103 s and ~0.108 s)."""
    obs = P.observations
    K0, K1, S = P.rig.K_left, P.rig.K_right, P.rig.T_left_from_right
    where = {(int(e), int(c), int(j)): i for i, (e, c, j) in enumerate(zip(obs.exposure, obs.camera, obs.landmark))}
    G = P.navigation.G_enu_from_left

    def points(k, lms):
        return intersect_two_views(K0, np.eye(4), obs.uv_px[[where[(k, 0, j)] for j in lms]], K1, S,
                                   obs.uv_px[[where[(k, 1, j)] for j in lms]])[0]

    def rigid(A, B):
        ca, cb = A.mean(0), B.mean(0)
        U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        return R, cb - R @ ca

    vo, gnss, used = [], [], []
    for k in range(P.navigation.n_exposures - 1):
        lms = [j for (e, c, j) in where if e == k and c == 0 and (k, 1, j) in where and (k + 1, 0, j) in where
               and (k + 1, 1, j) in where]
        if len(lms) < 10:
            continue
        A, B = points(k, lms), points(k + 1, lms)
        ok = (A[:, 2] > 2) & (A[:, 2] < max_range_m) & (B[:, 2] > 2) & (B[:, 2] < max_range_m)
        A, B = A[ok], B[ok]
        if len(A) < 10:
            continue
        keep = np.ones(len(A), bool)
        for _ in range(3):
            R, t = rigid(A[keep], B[keep])
            d = np.linalg.norm(A @ R.T + t - B, axis=1)
            keep = d < max(0.15, 3 * np.median(d))
        vo.append(float(np.linalg.norm(R.T @ t)))
        gnss.append(float(np.linalg.norm(G[k + 1, :3, 3] - G[k, :3, 3])))
        used.append(int(keep.sum()))
    vo, gnss = np.array(vo), np.array(gnss)
    return {"steps": int(len(vo)), "max_range_m": max_range_m, "median_points": float(np.median(used)),
            "stereo_length_m": float(vo.sum()), "gnss_length_m": float(gnss.sum()), "ratio": float(vo.sum() / gnss.sum()),
            "median_abs_step_change_m": {"stereo": float(np.median(np.abs(np.diff(vo)))),
                                         "gnss": float(np.median(np.abs(np.diff(gnss))))},
            "steps_m": {"stereo": vo.round(4).tolist(), "gnss": gnss.round(4).tolist()}}


# ---------- relocalisation of held-back frames ---------------------------------------------------

def ingest_frames(folder: Path, frames: list[int]) -> Path:
    """The 40-pair sequence's ``frames`` ingested (features, landmarks, retrieval vectors) into folder/db.sqlite."""
    seq = shared_data("karlsruhe_2010_03_09_drive_0023", DRIVE)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / "manifest.json"
    manifest.write_text(json.dumps(manifest_from_sequence(seq, manifest, frames=frames, geoid_grid=GEOID_GRID)))
    path = folder / "db.sqlite"
    with Store(path) as store:
        report = ingest(store, load_manifest(manifest))
    assert report.stored == len(frames), report.summary()
    return path


def copy_db(src: Path, dst: Path) -> Path:
    """A copy of a database and its image folder (sqlite backup)."""
    for p in (dst, dst.with_name(dst.name + ".images")):
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    a, b = sqlite3.connect(src), sqlite3.connect(dst)
    a.backup(b)
    a.close()
    b.close()
    shutil.copytree(src.with_name(src.name + ".images"), dst.with_name(dst.name + ".images"))
    return dst


def _adjust(path: Path, max_tracks, **kw) -> dict:
    t0 = time.perf_counter()
    with Store(path, create=False) as store:
        rep = adjust_stored_drive(store, DRIVE, max_tracks=max_tracks, **kw)
    keep = ("exposures", "observations", "inlier_observations", "landmarks", "iterations", "sigma0", "timings_s",
            "run_id", "refused", "determined", "undetermined")
    out = {k: rep.get(k) for k in keep}
    out["image_residuals_rms_px"] = [rep["image_residuals_px"]["before"]["rms"], rep["image_residuals_px"]["after"]["rms"]]
    out["pose_corrections_position_m"] = rep["pose_corrections"]["position_m"]
    out["seconds"] = round(time.perf_counter() - t0, 2)
    out["report"] = rep
    return out


def _left_images(store) -> dict[str, int]:
    """frame -> left image id of the stored drive."""
    return {p["frame"]: store.get_pair(int(p["id"]))["left_image_id"] for p in store.pair_ids()}


def _ecef(frame, T_enu) -> np.ndarray:
    return frame.T_ecef_from_enu @ np.asarray(T_enu, float)


def _rotation_deg(R_a, R_b) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(R_a) @ np.asarray(R_b).T) - 1) / 2, -1, 1))))


def _compare(r: dict, frame_q, T_ref_ecef: np.ndarray) -> dict:
    """Error of a relocalisation answer (ENU of the query database) against a reference pose (ECEF)."""
    T_ref = frame_q.T_enu_from_ecef @ T_ref_ecef
    e = np.array(r["position"]["enu_m"]) - T_ref[:3, 3]
    C = np.array(r["covariance"]["matrix"])[:3, :3]
    parts = {k: np.array(v)[:3, :3] for k, v in r["covariance_parts"].items()}
    # what a reference sharing the stored poses' GNSS position error still sees (query.py's docstring)
    C_rel = (OBSERVATION_INFLATION ** 2 * (parts["photo_keypoints"] + parts["landmarks"])
             + np.array(r["covariance_subparts"]["stored_poses_attitude"])[:3, :3] + parts.get("principal_point", 0.0))
    nees, nees_rel = float(e @ np.linalg.solve(C, e)), float(e @ np.linalg.solve(C_rel, e))
    return {"position_error_m": float(np.linalg.norm(e)), "error_enu_m": e.tolist(),
            "rotation_error_deg": _rotation_deg(r["R_enu_from_cam"], T_ref[:3, :3]),
            "nees": nees, "inside_95": nees < CHI2_3_95,
            "nees_shared_gnss": nees_rel, "inside_95_shared_gnss": nees_rel < CHI2_3_95}


def _query(store, frame_q, data: bytes, K, refs: dict) -> dict:
    t0 = time.perf_counter()
    try:
        r = relocalize(store, data, camera={"K": np.asarray(K).tolist(), "dist": [0, 0, 0, 0, 0]})
    except GeometryError as exc:
        return {"refused": True, "reason": str(exc), "seconds": round(time.perf_counter() - t0, 2)}
    C = np.array(r["covariance"]["matrix"])
    out = {"refused": False, "seconds": round(time.perf_counter() - t0, 2), "inliers": r["inliers"],
           "correspondences": r["correspondences"], "reprojection_rms_px": r["reprojection_rms_px"],
           "sigma_enu_m": np.sqrt(np.diag(C)[:3]).tolist(), "sigma_m": float(np.sqrt(np.trace(C[:3, :3]))),
           "sigma_attitude_deg": np.degrees(np.sqrt(np.diag(C)[3:])).tolist(),
           "sigma_shared_gnss_m": float(np.sqrt(np.trace(
               OBSERVATION_INFLATION ** 2 * (np.array(r["covariance_parts"]["photo_keypoints"])
                                             + np.array(r["covariance_parts"]["landmarks"]))[:3, :3]
               + np.array(r["covariance_subparts"]["stored_poses_attitude"])[:3, :3]))),
           "agreeing_images": len(r["agreeing_images"])}
    for name, T_ref_ecef in refs.items():
        out[f"vs_{name}"] = _compare(r, frame_q, T_ref_ecef)
    return out


def _summary(rows: list[dict], state: str, refs) -> dict:
    ok = [r[state] for r in rows if not r[state]["refused"]]
    s = {"queries": len(rows), "refused": len(rows) - len(ok)}
    if not ok:
        return s
    s["median_inliers"] = float(np.median([r["inliers"] for r in ok]))
    s["median_sigma_m"] = float(np.median([r["sigma_m"] for r in ok]))
    s["median_sigma_shared_gnss_m"] = float(np.median([r["sigma_shared_gnss_m"] for r in ok]))
    for name in refs:
        v = [r[f"vs_{name}"] for r in ok]
        s[f"vs_{name}"] = {
            "median_position_error_m": float(np.median([x["position_error_m"] for x in v])),
            "max_position_error_m": float(np.max([x["position_error_m"] for x in v])),
            "median_rotation_error_deg": float(np.median([x["rotation_error_deg"] for x in v])),
            "median_nees": float(np.median([x["nees"] for x in v])),
            "inside_95": int(sum(x["inside_95"] for x in v)),
            "median_nees_shared_gnss": float(np.median([x["nees_shared_gnss"] for x in v])),
            "inside_95_shared_gnss": int(sum(x["inside_95_shared_gnss"] for x in v))}
    return s


def relocalize_held_back(work: Path, max_tracks) -> dict:
    """The section ``relocalize_held_back`` (module docstring); databases under ``work`` (reused when there)."""
    held = [f for f in range(40) if f % HOLD_BACK_EVERY == HOLD_BACK_OFFSET]
    kept = [f for f in range(40) if f not in held]
    out = {"held_back_frames": held, "stored_frames": len(kept), "max_tracks": max_tracks, "timings_s": {}}
    t0 = time.perf_counter()
    full = work / "full" / "db.sqlite"
    sub = work / "sub" / "db.sqlite"
    if not full.exists():
        ingest_frames(full.parent, list(range(40)))
    if not sub.exists():
        ingest_frames(sub.parent, kept)
    out["timings_s"]["ingest"] = round(time.perf_counter() - t0, 1)
    full_adj = copy_db(full, work / "full" / "adjusted.sqlite")
    sub_adj = copy_db(sub, work / "sub" / "adjusted.sqlite")
    adj_full = _adjust(full_adj, max_tracks)
    adj_sub = _adjust(sub_adj, max_tracks)
    print(f"adjusted all 40 in {adj_full['seconds']} s, the {len(kept)} stored in {adj_sub['seconds']} s", flush=True)
    out["adjustment_all_40"] = {k: v for k, v in adj_full.items() if k != "report"}
    out["adjustment_stored"] = {k: v for k, v in adj_sub.items() if k != "report"}
    refs = {}
    with Store(full, create=False) as s_full, Store(full_adj, create=False) as s_fadj:
        frame_full = project_frame(s_full, load_camera(s_full, 1).project_id)
        lefts_full, lefts_adj = _left_images(s_full), _left_images(s_fadj)
        for f in held:
            name = f"{f:06d}"
            direct = np.array(s_full.direct_pose(lefts_full[name])["T_enu_from_cam"], float)
            cam = load_camera(s_fadj, lefts_adj[name])
            refs[name] = {"direct": _ecef(frame_full, direct), "adjusted_all_40": _ecef(frame_full, cam.T_enu_from_cam),
                          "file": cam.path, "K": cam.K,
                          "adjusted_sigma_m": float(np.sqrt(np.trace(cam.covariance[:3, :3])))}
    rows = []
    for state, path in (("before", sub), ("after", sub_adj)):
        t0 = time.perf_counter()
        with Store(path, create=False) as store:
            frame_q = project_frame(store, load_camera(store, 1).project_id)
            for k, f in enumerate(held):
                name = f"{f:06d}"
                if state == "before":
                    rows.append({"frame": name, "reference_adjusted_sigma_m": refs[name]["adjusted_sigma_m"],
                                 "direct_vs_adjusted_all_40_m": float(np.linalg.norm(
                                     refs[name]["direct"][:3, 3] - refs[name]["adjusted_all_40"][:3, 3]))})
                ref = {k2: refs[name][k2] for k2 in ("direct", "adjusted_all_40")}
                rows[k][state] = _query(store, frame_q, Path(refs[name]["file"]).read_bytes(), refs[name]["K"], ref)
                q = rows[k][state]
                print(f"  {state} {name}: " + ("refused: " + q["reason"] if q["refused"] else
                      f"{q['inliers']} inliers, sigma {q['sigma_m']:.3f} m, vs direct "
                      f"{q['vs_direct']['position_error_m']:.3f} m {q['vs_direct']['rotation_error_deg']:.3f} deg, "
                      f"vs adjusted {q['vs_adjusted_all_40']['position_error_m']:.3f} m "
                      f"{q['vs_adjusted_all_40']['rotation_error_deg']:.3f} deg"), flush=True)
        out["timings_s"][f"relocalize_{state}"] = round(time.perf_counter() - t0, 1)
    out["queries"] = rows
    out["summary"] = {state: _summary(rows, state, ("direct", "adjusted_all_40")) for state in ("before", "after")}
    return out


def draw_relocalisation(section: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = section["queries"]
    x = [int(r["frame"]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4), sharex=True)
    for ax, ref, title in ((axes[0], "direct", "against the frame's direct GNSS/INS pose"),
                           (axes[1], "adjusted_all_40", "against its adjusted pose (all 40 pairs adjusted)")):
        for state, colour in (("before", "tab:red"), ("after", "tab:blue")):
            y = [r[state][f"vs_{ref}"]["position_error_m"] if not r[state]["refused"] else np.nan for r in rows]
            s = [r[state]["sigma_m"] if not r[state]["refused"] else np.nan for r in rows]
            label = {"before": "before (direct poses, two-view landmarks)",
                     "after": "after adjust (adjusted poses, multi-view landmarks)"}[state]
            ax.plot(x, y, "o-", color=colour, label=label)
            ax.plot(x, s, ":", color=colour, alpha=0.6, label=f"{state}: stated 1-sigma (sqrt trace)")
        if ref == "direct":
            ax.plot(x, [r["direct_vs_adjusted_all_40_m"] for r in rows], "--", color="grey",
                    label="adjusted (all 40) minus direct pose of the frame")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("held-back frame")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("position error of the relocalised left image (m)")
    fig.suptitle("Karlsruhe 40 pairs: held-back frames relocalised before / after mri3d adjust", fontsize=10)
    fig.tight_layout(rect=(0, 0.17, 1, 1))
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------- --calibrate boresight -----------------------------------------------------------------

def calibrate_boresight(work: Path, max_tracks) -> dict:
    """The section ``calibrate_boresight`` (module docstring): the service's report, nothing applied."""
    full = work / "full" / "db.sqlite"
    if not full.exists():
        ingest_frames(full.parent, list(range(40)))
    with Store(full, create=False) as store:
        left = store.get_image(int(store.get_pair(int(store.pair_ids()[0]["id"]))["left_image_id"]))
        cam = store.get_camera(int(left["camera_id"]))
        T_nominal = np.array(left["T_imu_from_cam"], float)
    a = _adjust(full, max_tracks, calibrate="boresight", apply=False)
    m = a["report"]["mount"]
    T = np.array(m["T_imu_from_left"], float)

    def pitch_down(T_imu_from_left):       # the left optical axis below the IMU x-y plane (x fwd, y left, z up)
        return float(np.degrees(np.arcsin(-(T_imu_from_left[:3, :3] @ np.array([0.0, 0.0, 1.0]))[2])))

    corrected = pitch_down(T)
    out = {"max_tracks": max_tracks, "seconds": a["seconds"], "refused": a["refused"],
           "determined": a["determined"], "undetermined": a["undetermined"],
           "boresight_correction_deg": m["boresight_deg"], "sigma_boresight_deg": m["sigma_boresight_deg"],
           "sigma_geometry_boresight_deg": m["sigma_geometry"]["boresight_deg"],
           "prior_sigma_boresight_deg": np.degrees(np.array(cam["sigma_boresight_rad"], float)).tolist(),
           "mount_determined": m["determined"],
           "lever_arm_correction_m": m["lever_arm_m"], "sigma_lever_arm_m": m["sigma_lever_arm_m"],
           "written_pitch_down_deg": BORESIGHT_PITCH_DOWN_DEG, "nominal_pitch_down_deg": pitch_down(T_nominal),
           "estimated_pitch_down_deg": corrected,
           "bias": a["report"]["bias"], "sigma0": a["sigma0"], "iterations": a["iterations"],
           "image_residuals_rms_px": a["image_residuals_rms_px"]}
    det = m["determined"]
    geo = m["sigma_geometry"]["boresight_deg"]
    out["pitch_determined"] = bool(det["mount.boresight_y"])
    out["statement"] = (
        f"--calibrate boresight on the 40 pairs: pitch correction {m['boresight_deg'][1]:+.3f} +- "
        f"{m['sigma_boresight_deg'][1]:.3f} deg (prior {out['prior_sigma_boresight_deg'][1]:.2f} deg; the data alone "
        + (f"{geo[1]:.2f} deg" if geo[1] is not None else "nothing") + "), so the optical axis "
        f"{corrected:.3f} deg below the IMU x-y plane against the written {BORESIGHT_PITCH_DOWN_DEG} deg: "
        + ("the tie points determine the pitch" if out["pitch_determined"] else
           "the tie points do NOT determine the pitch, the estimate is the prior, not a test of the road plane's pitch")
        + f"; yaw {m['boresight_deg'][2]:+.3f} +- {m['sigma_boresight_deg'][2]:.3f} deg (data alone "
        + (f"{geo[2]:.2f} deg" if geo[2] is not None else "nothing") + "); refused: "
        + (", ".join(a["refused"]["components"]) if a["refused"] else "nothing") + ".")
    print(f"calibrate boresight: correction {np.round(m['boresight_deg'], 3)} +- {np.round(m['sigma_boresight_deg'], 3)} "
          f"deg (data alone {m['sigma_geometry']['boresight_deg']}), pitch down {corrected:.3f} deg against 5.07; "
          f"refused {a['refused'] and a['refused']['components']}", flush=True)
    return out


def scale_study(P, cases) -> dict:
    """Why the adjusted track is longer than the GNSS track: the cases' lengths, the stereo-only odometry, and the
    case without bias and mount again with the GNSS/INS covariance split otherwise (``bias_share`` 0 and 0.9: the
    white position sigma per epoch from 1 m to 0.32 m horizontal)."""
    G = P.navigation.G_enu_from_left
    out = {"gnss_length_m": track_length(G),
           "adjusted_length_ratio": {c["case"]: c["track_length_ratio_to_gnss"] for c in cases},
           "stereo_odometry": stereo_odometry_scale(P), "bias_share_sweep": []}
    sig = P.mount_prior.sigma
    for share in (0.0, 0.9):       # the drive's own split (bias_share of the problem) is the case "no bias, no mount"
        white, _, _ = split_navigation_covariance(G, P.direct_covariance, P.navigation.T_imu_from_left, sig[:3],
                                                  sig[3:], share)
        nav = Navigation(G, white, P.navigation.T_imu_from_left)
        t0 = time.perf_counter()
        r = adjust_drive(nav, P.rig, P.observations, landmarks_enu=P.landmarks_enu, options=OPTIONS)
        out["bias_share_sweep"].append({
            "bias_share": share, "white_sigma_enu_m": np.sqrt(np.mean(np.diagonal(white, axis1=1, axis2=2), 0)[:3]).tolist(),
            "track_length_ratio_to_gnss": track_length(r.T_enu_from_left) / track_length(G),
            "seconds": round(time.perf_counter() - t0, 1)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", type=Path, default=None, help="a database holding the 40 pairs (made when missing)")
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--work", type=Path, default=None,
                    help="folder for the relocalisation and calibration databases (kept and reused; default a temporary one)")
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {', '.join(SECTIONS)}")
    ap.add_argument("--service-max-tracks", type=int, default=DEFAULT_MAX_TRACKS,
                    help="max_tracks of adjust_stored_drive in the relocalisation and calibration sections (0: all)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "adjust_karlsruhe.json")
    ap.add_argument("--merge", action="store_true",
                    help="keep the other sections of an existing --out; the sections run now get their own provenance")
    args = ap.parse_args()
    sections = [x for x in args.sections.split(",") if x]
    if set(sections) - set(SECTIONS):
        ap.error(f"unknown sections {sorted(set(sections) - set(SECTIONS))}")
    service_max_tracks = args.service_max_tracks or None
    if shared_data("karlsruhe_2010_03_09_drive_0023", DRIVE) is None:
        print("SKIP adjust_karlsruhe: needs ../shared/data/karlsruhe_2010_03_09_drive_0023", flush=True)
        write_result(args.out, {"benchmark": "adjust_karlsruhe", **provenance(),
                                "skipped": "needs ../shared/data/karlsruhe_2010_03_09_drive_0023"})
        return
    result = {"benchmark": "adjust_karlsruhe", **provenance(), "sections": sections, "window": args.window}
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work if args.work is not None else Path(tmp)
        if "bundle" in sections:
            db = args.db
            if db is None or not db.exists():
                t0 = time.perf_counter()
                if db is not None:
                    db.parent.mkdir(parents=True, exist_ok=True)
                db = ingest_shared40(Path(tmp) if db is None else db.parent)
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
            result["scale"] = scale_study(P, cases)
            print("scale", {k: v for k, v in result["scale"].items() if k != "stereo_odometry"},
                  result["scale"]["stereo_odometry"]["ratio"], flush=True)
            result.update({"build_problem_s": round(t_build, 2), "statistics": P.statistics,
                           "options": {"huber_k": OPTIONS.huber_k, "relative_error_tol": OPTIONS.relative_error_tol},
                           "written_boresight_pitch_down_deg": BORESIGHT_PITCH_DOWN_DEG, "cases": cases})
        if "calibrate_boresight" in sections:
            result["calibrate_boresight"] = calibrate_boresight(work, service_max_tracks)
        if "relocalize_held_back" in sections:
            # the service's default max_tracks: the section and the figure; another: a section of its own name
            key = "relocalize_held_back" if args.service_max_tracks == DEFAULT_MAX_TRACKS else \
                f"relocalize_held_back_max_tracks_{service_max_tracks or 'all'}"
            result[key] = relocalize_held_back(work, service_max_tracks)
            if key == "relocalize_held_back":
                draw_relocalisation(result[key], FIGURE)
                result[key]["figure"] = str(FIGURE.relative_to(ROOT))
    if args.merge and args.out.exists():
        merged = json.loads(args.out.read_text())
        run = {k: result[k] for k in ("date", "git", "machine", "command") if k in result}
        for name in sections:
            keys = ("build_problem_s", "statistics", "options", "written_boresight_pitch_down_deg", "cases", "window",
                    "scale") if name == "bundle" else [k for k in result if k.startswith(name)]
            for k in keys:
                if k in result:
                    merged[k] = result[k]
            for k in keys if name != "bundle" else [name]:
                merged.setdefault("merged_runs", {})[k] = run
        merged["sections"] = sorted(set(merged.get("sections", [])) | set(sections))
        result = merged
    write_result(args.out, result)


if __name__ == "__main__":
    main()
