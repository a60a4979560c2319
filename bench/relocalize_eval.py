"""Relocalisation accuracy on real and synthetic data, with how well the covariance predicts the error.

Sections (each skipped, and said so, when its data is absent):

- synthetic: 8 stored 800x600 views of a textured scene (tests/synthetic), ``--synthetic N`` queries
  rendered from random new poses among them; truth exact.
- strecha: fountain-P11, all 11 photos in turn: the 10 others stored with their true cameras, the
  eleventh relocalised with its true K and again with its focal length estimated; truth mm-level.
- karlsruhe: the real drive (../shared's 40 pairs, else the 10 bundled); every fourth pair left out of the
  database, its left image relocalised with the rig's K; truth = its own GPS/INS pose (Liu Eq. 1-2),
  which shares the drive's slowly varying GNSS error with the stored poses.
- lund: OpenSfM's 29 phone photos; reference poses from bench/lund_reference.py (COLMAP SfM aligned to
  the 10-m EXIF GPS, so metres absolute, centimetres relative); every third photo left out and relocalised
  from its EXIF alone (focal length from EXIF as the start, estimated; EXIF GNSS as the prior).

Reported per section: fractions within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg); median errors;
refusals; NEES of the position (e' C^-1 e with the reported 3x3 ENU covariance; 3 on average when
the covariance is right) and the fraction inside its 99 % bound (11.34), for the whole covariance and
without its stored-poses part (the right one where the truth shares the stored poses' errors, as on
Karlsruhe). A picture: error against
the predicted sigma, docs/relocalize_eval.png.

Runs from a fresh clone: a section whose data (../shared, or the Lund reference that
bench/lund_reference.py makes) is absent says so and is skipped, a section that fails is reported
as failed (exit status 1) and the others' results are still written; the JSON holds this run's
results only (no merging with an earlier file).

    python bench/relocalize_eval.py [--sections synthetic,strecha,karlsruhe,lund] [--out bench/results/relocalize_eval.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "relocalize")]
SHARED = ROOT.parent / "shared" / "data"

from test_relocalize import K_SYN, SIZE, look, photo_set, read_strecha_camera, rotation_error_deg  # noqa: E402

from mri3d.db.store import Store  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.measure.rays import load_camera  # noqa: E402
from mri3d.relocalize.query import OBSERVATION_INFLATION, relocalize  # noqa: E402
from tests.synthetic.scene import build_scene  # noqa: E402

STRECHA_SIGMA_M, STRECHA_SIGMA_DEG = 1e-3, 1e-3   # assumed accuracy of the Strecha ground-truth cameras
THRESHOLDS = [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]
CHI2_3_99 = 11.345
CHI2_3_95 = 7.815


def outcome(r: dict | None, T_true: np.ndarray, seconds: float, label: str, error: str | None = None) -> dict:
    if r is None:
        print(f"  {label}: refused ({error}) {seconds:.2f} s", file=sys.stderr)
        return {"query": label, "refused": True, "reason": error, "seconds": seconds}
    e = np.array(r["position"]["enu_m"]) - T_true[:3, 3]
    C = np.array(r["covariance"]["matrix"])[:3, :3]
    C_obs = C - np.array(r["covariance_parts"]["stored_poses"])[:3, :3]   # the reported total less that part
    parts = r["covariance_parts"]
    C_unscaled = (np.array(parts["photo_keypoints"]) + np.array(parts["landmarks"]))[:3, :3]
    out = {"query": label, "refused": False, "position_error_m": float(np.linalg.norm(e)),
           "rotation_error_deg": rotation_error_deg(r["R_enu_from_cam"], T_true[:3, :3]),
           "predicted_sigma_m": float(np.sqrt(np.trace(C))), "nees_position": float(e @ np.linalg.solve(C, e)),
           "nees_position_without_stored_poses": float(e @ np.linalg.solve(C_obs, e)),
           "inliers": r["inliers"], "reprojection_rms_px": r["reprojection_rms_px"], "focal_px": r["focal_px"],
           "seconds": seconds, "error_enu_m": e.tolist(),
           # what a calibration of the observation factor needs: the parts before any factor (3x3 ENU, m^2)
           "cov_observations_unscaled": C_unscaled.tolist(),
           "cov_rest": (C - OBSERVATION_INFLATION ** 2 * C_unscaled).tolist()}
    print(f"  {label}: {out['position_error_m']:.4f} m, {out['rotation_error_deg']:.3f} deg, sigma "
          f"{out['predicted_sigma_m']:.4f} m, NEES {out['nees_position']:.2f} "
          f"({out['nees_position_without_stored_poses']:.2f} without the stored poses), {r['inliers']} inliers, "
          f"{seconds:.2f} s", file=sys.stderr)
    return out


def attempt(store, data: bytes, T_true, label, **kw) -> dict:
    t0 = time.perf_counter()
    try:
        r = relocalize(store, data, **kw)
        return outcome(r, T_true, time.perf_counter() - t0, label)
    except GeometryError as exc:
        return outcome(None, T_true, time.perf_counter() - t0, label, str(exc))


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if not r["refused"]]
    n = len(rows)
    s = {"queries": n, "refused": n - len(ok)}
    for t_m, t_deg in THRESHOLDS:
        s[f"within_{t_m}m_{t_deg:g}deg"] = sum(r["position_error_m"] < t_m and r["rotation_error_deg"] < t_deg
                                               for r in ok) / n if n else None
    if ok:
        s["median_position_error_m"] = float(np.median([r["position_error_m"] for r in ok]))
        s["median_rotation_error_deg"] = float(np.median([r["rotation_error_deg"] for r in ok]))
        nees = np.array([r["nees_position"] for r in ok])
        s["median_nees_position"] = float(np.median(nees))
        s["mean_nees_position"] = float(np.mean(nees))
        s["fraction_nees_inside_99"] = float(np.mean(nees < CHI2_3_99))
        s["fraction_nees_inside_95"] = float(np.mean(nees < CHI2_3_95))
        nees_obs = np.array([r["nees_position_without_stored_poses"] for r in ok])
        s["median_nees_without_stored_poses"] = float(np.median(nees_obs))
        s["fraction_nees_without_stored_poses_inside_99"] = float(np.mean(nees_obs < CHI2_3_99))
        s["median_seconds"] = float(np.median([r["seconds"] for r in ok]))
    return s


def synthetic(work: Path, n_queries: int) -> list[dict]:
    scene = build_scene(np.array([[-10.0, 0, 0], [40.0, 0, 0]]), ground_up=-1.6, seed=7)
    images = []
    for k in range(8):
        T = look([1.5 * k, -1.0 + 0.3 * k, 0.0], 36.0 - 3.5 * k, -12.0)
        path = work / f"view{k}.png"
        cv2.imwrite(str(path), scene.render(K_SYN, T, SIZE, gray=True))
        images.append((path, T))
    camera = {"K": K_SYN.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
    rng = np.random.default_rng(2027)  # not the seed the covariance factor was calibrated with (11)
    rows = []
    with Store(work / "db.sqlite") as store:
        # the stored poses are exact: declared 0.1 mm / 0.0001 deg so that the covariance check is of the rest
        ingest(store, load_manifest(photo_set(work, camera, images, sigma_position_m=1e-4, sigma_attitude_deg=1e-4)))
        for q in range(n_queries):
            T = look([rng.uniform(0.5, 10.0), rng.uniform(-1.2, 1.8), rng.uniform(-0.3, 0.5)],
                     rng.uniform(12.0, 34.0), rng.uniform(-14.0, -6.0))
            png = cv2.imencode(".png", scene.render(K_SYN, T, SIZE, gray=True))[1].tobytes()
            rows.append(attempt(store, png, T, f"synthetic {q}", camera={"K": K_SYN.tolist()}))
    return rows


def strecha(work: Path) -> tuple[list[dict], list[dict]]:
    base = SHARED / "strecha_fountain_P11"
    folder = next(base.rglob("0000.jpg")).parent
    cams = {k: read_strecha_camera(next(base.rglob(f"{k:04d}.jpg.camera"))) for k in range(11)}
    K, _, size = cams[0]
    camera = {"K": K.tolist(), "size_px": list(size), "dist": [0, 0, 0, 0, 0]}
    known, estimated = [], []
    for q in range(11):
        sub = work / f"q{q}"
        sub.mkdir()
        with Store(sub / "db.sqlite") as store:
            ingest(store, load_manifest(photo_set(sub, camera, [(folder / f"{k:04d}.jpg", cams[k][1])
                                                                for k in range(11) if k != q],
                                                  {"lat_deg": 46.519, "lon_deg": 6.566, "h_m": 400.0},
                                                  STRECHA_SIGMA_M, STRECHA_SIGMA_DEG)))
            data = (folder / f"{q:04d}.jpg").read_bytes()
            known.append(attempt(store, data, cams[q][1], f"fountain {q:04d} true K", camera={"K": K.tolist()}))
            estimated.append(attempt(store, data, cams[q][1], f"fountain {q:04d} focal estimated"))
    return known, estimated


def karlsruhe(work: Path) -> tuple[list[dict], str]:
    from bench.ingest import karlsruhe_manifest
    manifest, source = karlsruhe_manifest(work / "manifest")
    m = json.loads(manifest.read_text())
    base = manifest.parent.resolve()
    for p in m["pairs"]:                       # absolute paths, so the filtered copies can live elsewhere
        p["left"], p["right"] = str(base / p["left"]), str(base / p["right"])
    m["trajectory"]["path"] = str(base / m["trajectory"]["path"])
    if "geoid_grid" in m["trajectory"]:
        m["trajectory"]["geoid_grid"] = str((base / m["trajectory"]["geoid_grid"]).resolve())
    out_frames = [p["frame"] for k, p in enumerate(m["pairs"]) if k % 4 == 2]
    full, held = work / "full.json", work / "held.json"
    full.write_text(json.dumps(m))
    held.write_text(json.dumps({**m, "pairs": [p for p in m["pairs"] if p["frame"] not in out_frames]}))
    rows = []
    with Store(work / "truth.sqlite") as truth, Store(work / "db.sqlite") as store:
        ingest(truth, load_manifest(full), features=False)
        ingest(store, load_manifest(held))
        for frame in out_frames:
            pair_id = next(r["id"] for r in truth.pair_ids() if r["frame"] == frame)
            cam = load_camera(truth, truth.get_pair(pair_id)["left_image_id"])
            data = Path(cam.path).read_bytes()
            rows.append(attempt(store, data, cam.T_enu_from_cam, f"karlsruhe {frame}",
                                camera={"K": cam.K.tolist(), "dist": cam.dist.tolist()}))
    return rows, source


def _rigid(T) -> list:
    """The JSON's rotation (8 digits) projected back onto SO(3), as the manifest requires."""
    T = np.array(T, float)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    T[:3, :3] = U @ Vt
    return T


def lund(work: Path) -> list[dict]:
    ref = json.loads((ROOT / "bench" / "results" / "lund_reference.json").read_text())
    folder = SHARED / "opensfm_berlin_lund" / "data" / "lund" / "images"
    shots = [{**s, "T_enu_from_cam": _rigid(s["T_enu_from_cam"])} for s in ref["images"] if s["registered"]]
    camera = {**ref["camera"]}
    rows = []
    for k, q in enumerate(shots):
        if k % 3 != 1:
            continue
        sub = work / q["name"]
        sub.mkdir()
        images = [(folder / s["name"], s["T_enu_from_cam"]) for s in shots if s["name"] != q["name"]]
        with Store(sub / "db.sqlite") as store:
            ingest(store, load_manifest(photo_set(sub, camera, images, ref["origin"])))
            rows.append(attempt(store, (folder / q["name"]).read_bytes(), q["T_enu_from_cam"],
                                f"lund {q['name']}"))
    return rows


def picture(sections: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    for name, rows in sections.items():
        ok = [r for r in rows if not r["refused"]]
        if ok:
            ax.loglog([r["predicted_sigma_m"] for r in ok], [r["position_error_m"] for r in ok], "o", label=name, ms=4)
    lim = ax.get_xlim()
    ax.plot(lim, lim, "k--", lw=0.8, label="error = sigma")
    ax.set_xlabel("predicted position sigma sqrt(trace C) [m]")
    ax.set_ylabel("true position error [m]")
    ax.set_title("mri3d relocalisation: error against the reported uncertainty")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def nees_with_factor(rows: list[dict], factor: float) -> np.ndarray:
    """Position NEES of the answered rows had the observation parts been multiplied by factor^2."""
    out = []
    for r in rows:
        if not r["refused"]:
            e = np.array(r["error_enu_m"])
            C = factor ** 2 * np.array(r["cov_observations_unscaled"]) + np.array(r["cov_rest"])
            out.append(float(e @ np.linalg.solve(C, e)))
    return np.array(out)


def calibration(rows: list[dict], calibrate: list[int], report: list[int]) -> dict:
    """The observation factor that gives a mean position NEES of 3 on the rows ``calibrate`` (bisection on
    log f), and what it gives on the rows ``report``, which it never saw."""
    cal, rep = [rows[k] for k in calibrate], [rows[k] for k in report]
    lo, hi = 0.1, 20.0
    for _ in range(60):
        mid = np.sqrt(lo * hi)
        lo, hi = (mid, hi) if nees_with_factor(cal, mid).mean() > 3.0 else (lo, mid)
    f = float(np.sqrt(lo * hi))
    out = {"factor": f, "calibrated_on": [r["query"] for r in cal], "reported_on": [r["query"] for r in rep]}
    for name, subset in (("calibration", cal), ("report", rep)):
        for label, g in (("fitted", f), ("in_code", OBSERVATION_INFLATION)):
            v = nees_with_factor(subset, g)
            out[f"{name}_{label}"] = {"factor": g, "mean_nees": float(v.mean()), "median_nees": float(np.median(v)),
                                      "fraction_inside_95": float(np.mean(v < CHI2_3_95))}
    return out


LUND_REFERENCE = ROOT / "bench" / "results" / "lund_reference.json"


def run_section(name: str, work: Path, n_synthetic: int) -> tuple[dict, list[str]]:
    """{label: rows} of one section and notes; FileNotFoundError when its data is absent."""
    if name == "synthetic":
        return {"synthetic": synthetic(work, n_synthetic)}, []
    if name == "strecha":
        if not (SHARED / "strecha_fountain_P11").is_dir():
            raise FileNotFoundError("needs ../shared/data/strecha_fountain_P11")
        known, estimated = strecha(work)
        return {"strecha_true_K": known, "strecha_focal_estimated": estimated}, []
    if name == "karlsruhe":
        rows, source = karlsruhe(work)
        return {"karlsruhe": rows}, [f"karlsruhe from {source}"]
    if name == "lund":
        if not (SHARED / "opensfm_berlin_lund").is_dir():
            raise FileNotFoundError("needs ../shared/data/opensfm_berlin_lund")
        if not LUND_REFERENCE.is_file():
            raise FileNotFoundError(f"needs {LUND_REFERENCE.relative_to(ROOT)} (python bench/lund_reference.py, "
                                    "which needs ../shared and COLMAP)")
        return {"lund": lund(work)}, []
    raise ValueError(f"unknown section {name!r}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="synthetic,strecha,karlsruhe,lund")
    ap.add_argument("--synthetic", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "relocalize_eval.json"))
    ap.add_argument("--picture", default=str(ROOT / "docs" / "relocalize_eval.png"), help="'' for none")
    args = ap.parse_args()
    rows, notes, status = {}, [], {}
    t0 = time.perf_counter()
    for name in args.sections.split(","):
        print(f"{name}:", file=sys.stderr)
        with tempfile.TemporaryDirectory() as tmp:
            try:
                got, more = run_section(name, Path(tmp), args.synthetic)
                rows.update(got)
                notes += more
                status[name] = "ran"
            except FileNotFoundError as exc:       # data not in a fresh clone: said so, the others still run
                status[name] = f"skipped: {exc}"
            except Exception as exc:               # one section's failure keeps the others' results
                status[name] = f"failed: {type(exc).__name__}: {exc}"
                traceback.print_exc()
        print(f"  {status[name]}", file=sys.stderr)
    result = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                          "cpus": os.cpu_count()},
              "seconds_total": time.perf_counter() - t0, "sections": status, "notes": notes,
              "summary": {k: summary(v) for k, v in rows.items()}, "queries": rows}   # this run's results only
    if "strecha_true_K" in rows:   # the observation factor: fitted on the even photos, reported on the odd ones
        result["observation_factor"] = calibration(rows["strecha_true_K"], list(range(0, 11, 2)), list(range(1, 11, 2)))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    if args.picture and rows:
        picture(rows, Path(args.picture))
    print(json.dumps({"sections": status, "summary": result["summary"]}, indent=1))
    if any(v.startswith("failed") for v in status.values()):
        sys.exit(1)


if __name__ == "__main__":
    main()
