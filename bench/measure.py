"""Point measurement on real pairs: answered fraction, refusal reasons, latency; Middlebury check points.

Karlsruhe: for each bundled pair, N random left pixels (seeded); times `measure_in_pair` (image
decoding, rectification, NCC matching along the epipolar line, intersection with covariance) and, as
the baseline measured in the same run, the same points with the right pixel given (no matching, no
image decoding). Reports the answered fraction, the refusal reasons, medians, p90 and their ratio.

Middlebury Motorcycle check points (the `mri3d accuracy` path, as tests/measure/test_accuracy.py builds them):
``--checkpoints`` random textured non-occluded left pixels per seed, their true 3D points from the
GT disparity; per seed the answered count, mean/median NEES, the fraction under the 99 % chi-square(3)
bound (11.34) and the blunders (3D error > 0.1 m). Run from the repository root:

    python bench/measure.py [--points 40] [--out bench/results/measure.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mri3d.db.store import Store  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.measure import rays  # noqa: E402
from mri3d.measure.accuracy import accuracy_table, checkpoints_from  # noqa: E402
from mri3d.sources.middlebury import checkpoints_from_ground_truth, manifest_from_pair  # noqa: E402

MOTORCYCLE = ROOT / "fixtures" / "middlebury" / "motorcycle"
CHI2_3_99 = 11.34
REASONS = ("near a depth edge", "left-right inconsistent", "window sizes disagree", "ambiguous", "weak match",
           "too little texture", "edge of the search range",
           "edge of the +-", "not a 2D maximum", "does not converge", "not inside")


def reason_key(reason: str) -> str:
    """A short category for a refusal reason (the first known phrase in it)."""
    for key in REASONS:
        if key in reason:
            return key
    return reason.split(":")[-1].strip()[:40]


def karlsruhe(work: Path, points: int) -> dict:
    store = Store(work / "karlsruhe.sqlite")
    ingest(store, load_manifest(ROOT / "fixtures" / "karlsruhe" / "manifest.json"))
    rng = np.random.default_rng(0)
    matched, given, reasons, scores, sigmas = [], [], Counter(), [], []
    for pair_id in range(1, 11):
        for _ in range(points):
            uv = [float(rng.uniform(40, 1300)), float(rng.uniform(40, 330))]
            t0 = time.perf_counter()
            try:
                p = rays.measure_in_pair(store, pair_id, uv)
            except GeometryError as exc:
                reasons[reason_key(exc.reason)] += 1
                continue
            matched.append(time.perf_counter() - t0)
            scores.append(p.extra["match_score"])
            sigmas.append(p.extra["match_sigma_px"])
            t0 = time.perf_counter()
            rays.measure_in_pair(store, pair_id, uv, p.extra["right_px"], p.extra["sigma_px"])
            given.append(time.perf_counter() - t0)
        print(f"[bench] pair {pair_id}: {len(matched)} matched, {sum(reasons.values())} refused so far",
              file=sys.stderr)
    store.close()
    m, g = np.array(matched) * 1e3, np.array(given) * 1e3
    tried = 10 * points
    return {
        "benchmark": "mri3d point measurement (Karlsruhe 1344x372 pairs, random pixels u 40-1300, v 40-330)",
        "points_tried": tried, "matched": len(m), "refused": tried - len(m),
        "answered_fraction": len(m) / tried,
        "refusal_reasons": dict(reasons.most_common()),
        "matched_ms": {"median": float(np.median(m)), "p90": float(np.percentile(m, 90))},
        "right_px_given_ms": {"median": float(np.median(g)), "p90": float(np.percentile(g, 90))},
        "ratio_median": float(np.median(m) / np.median(g)),
        "median_match_score": float(np.median(scores)),
        "median_sigma_px": float(np.median(sigmas)),
    }


def middlebury(work: Path, n: int, seeds: list[int]) -> dict:
    manifest = work / "middlebury.json"
    manifest.write_text(json.dumps(manifest_from_pair(MOTORCYCLE, manifest)))
    store = Store(work / "middlebury.sqlite")
    ingest(store, load_manifest(manifest))
    runs = []
    for seed in seeds:
        table = accuracy_table(store, checkpoints_from(checkpoints_from_ground_truth(MOTORCYCLE, n, seed), store))
        nees = np.array([p["nees"] for p in table["points"]])
        err = np.array([p["error_3d_m"] for p in table["points"]])
        runs.append({"seed": seed, "tried": n, "answered": len(nees),
                     "refusal_reasons": dict(Counter(reason_key(r["reason"]) for r in table["summary"]["refused"])),
                     "mean_nees": float(nees.mean()), "median_nees": float(np.median(nees)),
                     "fraction_nees_under_99pct_bound": float(np.mean(nees < CHI2_3_99)),
                     "blunders_over_0.1m": int(np.sum(err > 0.1)), "median_error_3d_m": float(np.median(err)),
                     "max_error_3d_m": float(err.max())})
        print(f"[bench] Middlebury seed {seed}: {runs[-1]}", file=sys.stderr)
    store.close()
    return {"benchmark": f"Middlebury Motorcycle check points ({n} random textured non-occluded pixels per seed, "
                         "mri3d.measure.accuracy.accuracy_table; NEES of the 3D error, 99 % chi-square(3) bound 11.34)",
            "runs": runs}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40, help="Karlsruhe points per pair")
    parser.add_argument("--checkpoints", type=int, default=200, help="Middlebury check points per seed")
    parser.add_argument("--seeds", default="1,2,3,4", help="Middlebury check-point seeds")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "measure.json"))
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="mri3d-bench-measure-"))
    result = {
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "stereo_match_sha256": hashlib.sha256((ROOT / "mri3d" / "vision" / "stereo_match.py").read_bytes()).hexdigest(),
        "karlsruhe": karlsruhe(work, args.points),
        "middlebury_checkpoints": middlebury(work, args.checkpoints, [int(s) for s in args.seeds.split(",")]),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
