"""Tie points on the real Karlsruhe pairs: the audit's y-parallax and each pair's relative orientation.

For the 10 bundled pairs (fixtures/karlsruhe/manifest.json) and, when ../shared/data holds it, the
40-pair sequence: per pair the tie-point y-parallax statistics of the audit
(:func:`mri3d.quality.audit.audit_drive`) and the relative orientation
(:func:`mri3d.quality.relative_orientation.pair_relative_orientation`), with the drive medians and the
time the tie points take (``pair_tie_points``, median per pair). The bundled pairs are also ingested with
``features=False`` and audited again (the tie points then come from extracting the images anew). Run
from the repository root:

    python bench/tie_points.py [--sections fixture,fixture_no_features,shared40,ratio_sweep] [--out ...]

``ratio_sweep``: the tie points at the ratios of ``SWEEP`` (what chose ``RATIO``), on the bundled pairs
and on the 40 when present.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from provenance import provenance, shared_data, write_result  # noqa: E402

from mri3d.db.store import Store  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.quality.audit import audit_drive  # noqa: E402
from mri3d.quality.relative_orientation import pair_relative_orientation  # noqa: E402
from mri3d.quality.tie_points import pair_tie_points  # noqa: E402
from mri3d.sources.karlsruhe import manifest_from_sequence  # noqa: E402

FIXTURE_MANIFEST = ROOT / "fixtures" / "karlsruhe" / "manifest.json"
GEOID_GRID = ROOT / "fixtures" / "geoid" / "egm96_15_central_europe.gtx"
DRIVE = "2010_03_09_drive_0023"
SECTIONS = ("fixture", "fixture_no_features", "shared40", "ratio_sweep")
SWEEP = (0.7, 0.75, 0.8, 0.85)


def _ro_entry(r: dict) -> dict:
    return {k: r[k] for k in ("pair_id", "tie_points", "inliers", "sigma0_px", "calibration_ok",
                              "rotation_change_deg", "rotation_change_sigma_deg", "baseline_direction_change_deg")} | {
        "stored_median_abs_px": r["y_parallax_stored"]["median_abs_px"], "stored_rms_px": r["y_parallax_stored"]["rms_px"],
        "estimated_median_abs_px": r["y_parallax_estimated"]["median_abs_px"],
        "estimated_rms_px": r["y_parallax_estimated"]["rms_px"]}


def _range(values) -> list[float]:
    v = np.asarray(list(values), float)
    return [float(v.min()), float(np.median(v)), float(v.max())]


def measure(db_path: Path) -> dict:
    """Audit + relative orientation of every pair of the stored drive."""
    with Store(db_path, create=False) as store:
        ids = [r["id"] for r in store.pair_ids()]
        seconds = []
        for pid in ids:
            t0 = time.perf_counter()
            pair_tie_points(store, pid)
            seconds.append(time.perf_counter() - t0)
        audit = audit_drive(store, DRIVE)
        ros = [_ro_entry(pair_relative_orientation(store, pid)) for pid in ids]
    s = audit["summary"]
    per_pair = [{"pair_id": a["pair_id"], "frame": a["frame"], **a["y_parallax"]} for a in audit["pairs"]]
    return {
        "pairs": len(ids), "tie_points_seconds_median": float(np.median(seconds)),
        "audit_summary": {k: s[k] for k in ("pairs", "failing", "tie_points", "y_parallax_median_abs_px",
                                            "y_parallax_rms_px", "y_parallax_max_abs_px",
                                            "y_parallax_median_abs_m")},
        "failing_pairs": audit["failing_pairs"],
        "audit_pairs": per_pair,
        "relative_orientation": {
            "min_median_max": {
                "tie_points": _range(r["tie_points"] for r in ros),
                "inlier_fraction": _range(r["inliers"] / r["tie_points"] for r in ros),
                "stored_median_abs_px": _range(r["stored_median_abs_px"] for r in ros),
                "stored_rms_px": _range(r["stored_rms_px"] for r in ros),
                "estimated_rms_px": _range(r["estimated_rms_px"] for r in ros),
                "sigma0_px": _range(r["sigma0_px"] for r in ros),
                "rotation_change_x_deg": _range(r["rotation_change_deg"][0] for r in ros),
                "rotation_change_y_deg": _range(r["rotation_change_deg"][1] for r in ros),
                "rotation_change_z_deg": _range(r["rotation_change_deg"][2] for r in ros),
            },
            "calibration_ok": sum(r["calibration_ok"] for r in ros),
            "pairs": ros,
        },
    }


def ratio_sweep(db_path: Path) -> dict:
    """Tie points and y-parallax of the stored pairs at each ratio of ``SWEEP`` (stored features)."""
    out = {}
    with Store(db_path, create=False) as store:
        ids = [r["id"] for r in store.pair_ids()]
        for ratio in SWEEP:
            stats = [pair_tie_points(store, pid, ratio=ratio).statistics() for pid in ids]
            out[f"{ratio:g}"] = {
                "tie_points": int(sum(s["tie_points"] for s in stats)),
                "outliers": int(sum(s["outliers"] for s in stats)),
                "median_of_median_abs_px": float(np.median([s["median_abs_px"] for s in stats])),
                "median_of_rms_px": float(np.median([s["rms_px"] for s in stats])),
                "max_rms_px": float(np.max([s["rms_px"] for s in stats])),
                "pairs_over_1px_rms": int(sum(s["rms_px"] > 1.0 for s in stats))}
    return out


def ingest_fixture(path: Path, features: bool) -> Path:
    with Store(path) as store:
        report = ingest(store, load_manifest(FIXTURE_MANIFEST), features=features)
    assert report.stored == 10, report.summary()
    return path


def ingest_shared40(tmp: Path) -> Path | None:
    seq = shared_data("karlsruhe_2010_03_09_drive_0023", DRIVE)
    if seq is None:
        return None
    manifest = tmp / "m40.json"
    manifest.write_text(json.dumps(manifest_from_sequence(seq, manifest, geoid_grid=GEOID_GRID)))
    path = tmp / "k40.sqlite"
    with Store(path) as store:
        report = ingest(store, load_manifest(manifest))
    assert report.stored == 40, report.summary()
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sections", default=",".join(SECTIONS))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "tie_points.json"))
    args = ap.parse_args(argv)
    sections = [s for s in args.sections.split(",") if s]
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        ap.error(f"unknown sections {sorted(unknown)}")
    t_start = time.perf_counter()
    results: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in sections:
            t0 = time.perf_counter()
            if name == "fixture":
                db = ingest_fixture(tmp / "k10.sqlite", True)
            elif name == "ratio_sweep":
                results[name] = {"fixture": ratio_sweep(ingest_fixture(tmp / "k10_sweep.sqlite", True))}
                db40 = tmp / "k40.sqlite"
                if db40.exists() or ingest_shared40(tmp) is not None:
                    results[name]["shared40"] = ratio_sweep(db40)
                print(f"{name}: {json.dumps(results[name])}", file=sys.stderr)
                continue
            elif name == "fixture_no_features":
                db = ingest_fixture(tmp / "k10_nofeat.sqlite", False)
            else:
                db = ingest_shared40(tmp)
                if db is None:
                    results[name] = {"skipped": "needs ../shared/data/karlsruhe_2010_03_09_drive_0023"}
                    continue
            results[name] = measure(db) | {"seconds": time.perf_counter() - t0}
            s = results[name]["audit_summary"]
            print(f"{name}: median |y| {s['y_parallax_median_abs_px']['median']:.3f} px, RMS median "
                  f"{s['y_parallax_rms_px']['median']:.3f} px, {s['tie_points']} tie points, "
                  f"{s['failing']} failing", file=sys.stderr)
    write_result(args.out, {"benchmark": "tie_points", **provenance(),
                            "seconds_total": time.perf_counter() - t_start, "sections": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
