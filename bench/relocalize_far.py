"""Photos of places the database covers only from afar: is each answer refused, or covered by its covariance?

Sections (each runs on its own; one that fails or lacks its data says so and the others' results are kept):

- synthetic: a stereo drive (tests/synthetic/far_drive.py, 0.57 m baseline, stored poses exact) and photos
  taken inside it and 5-40 m beyond its last pair; truth exact, so the NEES is of the whole covariance.
- karlsruhe (needs ../shared/data/karlsruhe_2010_03_09_drive_0023): the first ``--karlsruhe-stored`` of the
  40 real pairs stored, the later frames' left images relocalised with the rig's K ("beyond", 1-16 m past
  the last stored pair: the 40 frames span 44 m); and the stored frames with every fourth left out and
  relocalised ("inside"). The reference is the query frame's own GPS/INS pose, which shares the GNSS error
  of the stored poses; so the NEES is computed with the covariance WITHOUT its stored-pose part
  (photo keypoints + landmarks), and also with only the stored poses' ATTITUDE part added (a stored
  camera turned by d_theta moves a photo d metres away by d_theta x d, which the reference does not share),
  and also with the track's relative position noise (the manifest's sigma_relative_m, 5 cm, for the
  stored frame and again for the query frame: 2 sigma_rel^2 I), the part of the GNSS error the
  reference does not share.

Per query: error (ENU and camera axes: x right, y down, z along the optical axis), sigma, NEES
e' C^-1 e of the position (3 on average when the covariance is honest; chi2_3 95 % = 7.81), refused or
answered with the reason. Summary per section: answers, refusals, wrong answers (NEES above 3 sigma's
chi2_3 bound, 14.16, i.e. outside the 3-sigma ellipsoid), median / mean NEES, fraction within the 95 %
ellipsoid.

    python bench/relocalize_far.py [--sections synthetic,karlsruhe] [--out bench/results/relocalize_far.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]
SHARED = ROOT.parent / "shared" / "data"
SHARED_KARLSRUHE = SHARED / "karlsruhe_2010_03_09_drive_0023" / "2010_03_09_drive_0023"

from mri3d.db.store import Store  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.measure.rays import load_camera  # noqa: E402
from mri3d.relocalize.query import relocalize  # noqa: E402
from tests.synthetic import far_drive  # noqa: E402

CHI2_3_95 = 7.815
CHI2_3_3SIGMA = 14.16     # chi2_3 at the probability of a 1-D 3-sigma interval (99.73 %)
SYN_SIZE = (960, 360)
SYN_FOCAL_PX = 560.0


def nees(e: np.ndarray, C: np.ndarray) -> float:
    return float(e @ np.linalg.solve(C, e))


def outcome(r: dict | None, T_true: np.ndarray, label: str, extra: dict, seconds: float,
            error: str | None = None) -> dict:
    """One query's row: refused with the reason, or the errors, sigmas and NEES of the answer."""
    row = {"query": label, **extra, "seconds": round(seconds, 3)}
    if r is None:
        print(f"  {label}: refused ({error})", file=sys.stderr)
        return {**row, "refused": True, "reason": error}
    R_enu_from_cam = T_true[:3, :3]
    e = np.array(r["position"]["enu_m"]) - T_true[:3, 3]
    parts = {k: np.array(v)[:3, :3] for k, v in r["covariance_parts"].items()}
    C = np.array(r["covariance"]["matrix"])[:3, :3]
    C_obs = C - parts.get("stored_poses", 0.0)
    variants = {"total": C, "without_stored_poses": C_obs}
    sub = r.get("covariance_subparts", {})
    if "stored_poses_attitude" in sub:
        variants["without_stored_positions"] = C_obs + np.array(sub["stored_poses_attitude"])[:3, :3]
    row.update({"refused": False, "position_error_m": float(np.linalg.norm(e)), "error_enu_m": e.round(4).tolist(),
                "error_cam_m": (R_enu_from_cam.T @ e).round(4).tolist(),
                "inliers": r["inliers"], "reprojection_rms_px": round(r["reprojection_rms_px"], 3)})
    for name, Cv in variants.items():
        row[f"sigma_cam_m_{name}"] = np.sqrt(np.diag(R_enu_from_cam.T @ Cv @ R_enu_from_cam)).round(4).tolist()
        row[f"nees_{name}"] = round(nees(e, Cv), 3)
    row["cov_enu_m2_without_stored_positions"] = variants.get("without_stored_positions", C_obs).tolist()
    if "photo_keypoints" in parts and "landmarks" in parts:   # before any factor: what a calibration needs
        row["nees_observations_unscaled"] = round(nees(e, parts["photo_keypoints"] + parts["landmarks"]), 3)
    shown = "without_stored_poses"
    print(f"  {label}: {row['position_error_m']:.3f} m, err cam {row['error_cam_m']}, sigma cam "
          f"{row['sigma_cam_m_' + shown]}, NEES {row['nees_' + shown]:.2f} (total {row['nees_total']:.2f}), "
          f"{r['inliers']} inliers", file=sys.stderr)
    return row


def attempt(store: Store, data: bytes, T_true, label: str, extra: dict, **kw) -> dict:
    t0 = time.perf_counter()
    try:
        r = relocalize(store, data, **kw)
    except GeometryError as exc:
        return outcome(None, T_true, label, extra, time.perf_counter() - t0, str(exc))
    return outcome(r, T_true, label, extra, time.perf_counter() - t0)


def summary(rows: list[dict], nees_key: str) -> dict:
    """Answers, refusals, wrong answers (outside the 3-sigma ellipsoid), NEES statistics of one variant."""
    ok = [r for r in rows if not r["refused"]]
    s = {"queries": len(rows), "answered": len(ok), "refused": len(rows) - len(ok), "nees": nees_key}
    if ok:
        v = np.array([r[nees_key] for r in ok])
        s.update({"wrong_beyond_3_sigma": int(np.sum(v > CHI2_3_3SIGMA)),
                  "median_nees": float(np.median(v)), "mean_nees": float(np.mean(v)),
                  "fraction_within_95": float(np.mean(v < CHI2_3_95)),
                  "median_position_error_m": float(np.median([r["position_error_m"] for r in ok]))})
    return s


# ---- synthetic -----------------------------------------------------------------------------------------------

def synthetic(work: Path, seed: int, pairs: int, step_m: float, inside: int, beyond: int) -> dict:
    rng, noise = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    scene = far_drive.street(seed)
    K = far_drive.camera(*SYN_SIZE, SYN_FOCAL_PX)
    stored = []
    for k, (T_left, T_right) in enumerate(far_drive.stereo_drive(pairs, step_m, rng)):
        paths = [work / f"{side}_{k:03d}.png" for side in ("left", "right")]
        for path, T in zip(paths, (T_left, T_right)):
            cv2.imwrite(str(path), far_drive.photo(scene, K, T, SYN_SIZE, noise))
        stored.append((*paths, T_left))
    (work / "manifest.json").write_text(json.dumps(far_drive.manifest("far-synthetic", K, SYN_SIZE, stored)))
    rows = []
    with Store(work / "db.sqlite") as store:
        ingest(store, load_manifest(work / "manifest.json"))
        for q, (kind, past_m, T) in enumerate(far_drive.queries((pairs - 1) * step_m, rng, inside, beyond)):
            png = cv2.imencode(".png", far_drive.photo(scene, K, T, SYN_SIZE, noise))[1].tobytes()
            rows.append(attempt(store, png, T, f"synthetic {kind} {q}", {"kind": kind, "past_last_pair_m": past_m},
                                camera={"K": K.tolist()}))
    return {"rows": rows, "summary": {kind: summary([r for r in rows if r["kind"] == kind], "nees_total")
                                      for kind in ("inside", "beyond")}}


# ---- Karlsruhe -----------------------------------------------------------------------------------------------

def _karlsruhe_manifest(work: Path) -> dict:
    from mri3d.sources.karlsruhe import manifest_from_sequence
    path = work / "karlsruhe.json"
    grid = ROOT / "fixtures" / "geoid" / "egm96_15_central_europe.gtx"
    return manifest_from_sequence(SHARED_KARLSRUHE, path, geoid_grid=grid)


def _ingest(work: Path, m: dict, name: str, frames: list[str], features: bool) -> Store:
    path = work / f"{name}.json"
    path.write_text(json.dumps({**m, "pairs": [p for p in m["pairs"] if p["frame"] in frames]}))
    store = Store(work / f"{name}.sqlite")
    ingest(store, load_manifest(path), features=features)
    return store


def left_image_of_frame(store: Store, frame: str) -> int:
    """The left image id of the stored pair recorded as ``frame``."""
    return store.get_pair(next(r["id"] for r in store.pair_ids() if r["frame"] == frame))["left_image_id"]


def _query_frames(store: Store, truth: Store, frames: list[str], kind: str, last_stored) -> list[dict]:
    rows = []
    for frame in frames:
        cam = load_camera(truth, left_image_of_frame(truth, frame))
        past = float(np.linalg.norm(cam.T_enu_from_cam[:3, 3] - last_stored)) if kind == "beyond" else 0.0
        rows.append(attempt(store, Path(cam.path).read_bytes(), cam.T_enu_from_cam, f"karlsruhe {kind} {frame}",
                            {"kind": kind, "frame": frame, "past_last_pair_m": round(past, 2)},
                            camera={"K": cam.K.tolist(), "dist": cam.dist.tolist()}))
    return rows


def karlsruhe(work: Path, n_stored: int) -> dict:
    if not (SHARED_KARLSRUHE / "2010_03_09_drive_0023_Images").is_dir():
        raise FileNotFoundError(f"{SHARED_KARLSRUHE} is absent (../shared is not part of a fresh clone)")
    m = _karlsruhe_manifest(work)
    frames = [p["frame"] for p in m["pairs"]]
    stored, later = frames[:n_stored], frames[n_stored:]
    left_out = [f for k, f in enumerate(stored) if k % 4 == 2]
    with Store(work / "truth.sqlite") as truth:
        ingest(truth, load_manifest(_write(work / "full.json", m)), features=False)
        with _ingest(work, m, "head", stored, True) as store:
            last = load_camera(store, left_image_of_frame(store, stored[-1])).T_enu_from_cam[:3, 3]
            rows = _query_frames(store, truth, later, "beyond", last)
        with _ingest(work, m, "inside", [f for f in stored if f not in left_out], True) as store:
            rows += _query_frames(store, truth, left_out, "inside", None)
    sigma_rel = m["trajectory"]["track"]["sigma_relative_m"]
    for r in rows:
        if not r["refused"]:   # + the track's relative noise, the manifest's own figure, for the stored and the query frame
            C = np.array(r["cov_enu_m2_without_stored_positions"]) + 2 * sigma_rel ** 2 * np.eye(3)
            r["nees_with_track_noise"] = round(nees(np.array(r["error_enu_m"]), C), 3)
    keys = ["nees_without_stored_poses"] + (["nees_without_stored_positions", "nees_with_track_noise"]
                                            if any("nees_without_stored_positions" in r for r in rows) else [])
    return {"rows": rows, "stored_frames": [stored[0], stored[-1]],
            "summary": {f"{kind} ({key})": summary([r for r in rows if r["kind"] == kind], key)
                        for kind in ("beyond", "inside") for key in keys}}


def _write(path: Path, obj: dict) -> Path:
    path.write_text(json.dumps(obj))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="synthetic,karlsruhe")
    ap.add_argument("--seed", type=int, default=2031, help="synthetic scene and poses (not the fixture's seed)")
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--step", type=float, default=1.5, help="metres between stored pairs")
    ap.add_argument("--inside", type=int, default=6)
    ap.add_argument("--beyond", type=int, default=12)
    ap.add_argument("--karlsruhe-stored", type=int, default=25)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "relocalize_far.json"))
    args = ap.parse_args()
    sections, t0 = {}, time.perf_counter()
    for name in args.sections.split(","):
        print(f"{name}:", file=sys.stderr)
        with tempfile.TemporaryDirectory() as tmp:
            try:
                if name == "synthetic":
                    sections[name] = synthetic(Path(tmp), args.seed, args.pairs, args.step, args.inside, args.beyond)
                elif name == "karlsruhe":
                    sections[name] = karlsruhe(Path(tmp), args.karlsruhe_stored)
                else:
                    sections[name] = {"skipped": f"unknown section {name!r}"}
            except FileNotFoundError as exc:
                sections[name] = {"skipped": str(exc)}
                print(f"  skipped: {exc}", file=sys.stderr)
            except Exception as exc:   # one section's failure keeps the others' results
                sections[name] = {"failed": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
                print(f"  FAILED: {exc}", file=sys.stderr)
    result = {"machine": {"platform": platform.platform(), "python": platform.python_version()},
              "arguments": vars(args), "seconds_total": round(time.perf_counter() - t0, 1), "sections": sections}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v.get("summary", v) for k, v in sections.items()}, indent=1))


if __name__ == "__main__":
    main()
