"""Point measurement on real pairs: answered fraction, refusal reasons, latency; Middlebury check points.

Karlsruhe: for each bundled pair, N random left pixels (seeded); times `measure_in_pair` (image
decoding, rectification, NCC matching along the epipolar line, intersection with covariance) and, as
the baseline measured in the same run, the same points with the right pixel given (no matching, no
image decoding). Reports the answered fraction, the refusal reasons, medians, p90 and their ratio.

Middlebury Motorcycle check points (the `mri3d accuracy` path, as tests/measure/test_accuracy.py builds them):
``--checkpoints`` random textured non-occluded left pixels per seed, their true 3D points from the
GT disparity; per seed the answered count, mean/median NEES, the fraction under the 99 % chi-square(3)
bound (11.34) and the blunders (3D error > 0.1 m).

HTTP (``--sections http``): the server started as a user starts it (``mri3d serve --workers 2`` on a free
port, access log on) on the demo data, SQLite and PostgreSQL (a throwaway cluster, tests/pgcluster.py;
skipped when the binaries are missing), measured in ONE run per backend: ``/health`` p50 with one client
(one kept-alive connection, sequential), ``/measure/point`` with automatic matching p50 with one client over
a fixed seeded set of pixels on the stored pairs (after a warm-up: the workers' caches filled), then
requests/s with 8 clients for both (wrk with a Lua script when installed, else Python keep-alive threads;
the JSON says which), in ``--rounds`` alternating rounds (latencies pooled, requests/s the rounds' median: the
machines are shared, and a noisy spell then hits health and measure alike). Targets (issue 14): measure p50 /
health p50 <= 2, measure requests/s with 8 clients on 2 workers >= 500. The http section writes its own file
(``--http-out``, measure_http.json). Run from the repository root:

    python bench/measure.py [--sections karlsruhe,middlebury,http] [--points 40] [--out bench/results/measure.json]
                            [--http-out bench/results/measure_http.json] [--backends sqlite,postgresql]
                            [--workers 2] [--threads 4] [--rounds 3]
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

from bench.http_server import (  # noqa: E402
    Server,
    backend,
    measure_calls,
    percentiles_ms,
    provenance,
    python_throughput,
    request,
    sequential,
    throughput,
    warm_up,
)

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


HEALTH = ("GET", "/api/v1/health", None)
TARGET_P50_RATIO = 2.0
TARGET_MEASURE_RPS = 500.0


def outcome_kinds(server: Server, calls: list[tuple[str, str, bytes]]) -> list[str]:
    """Each call's outcome once: "answered", or its refusal's short reason (:func:`reason_key`)."""
    conn = server.connect()
    kinds = []
    for method, path, body in calls:
        status, data, _ = request(conn, method, path, body)
        kinds.append("answered" if status == 200 else reason_key(json.loads(data).get("detail", str(status))))
    conn.close()
    return kinds


def by_outcome(times: list[float], kinds: list[str], p50: float) -> dict:
    """Single-client latencies (cycled through the calls in order) grouped by outcome: n, p50 (ms) and how many of
    them are at most the overall p50 ``p50`` (s): which refusals the median request is made of."""
    groups: dict[str, list[float]] = {}
    for k, t in enumerate(times):
        groups.setdefault(kinds[k % len(kinds)], []).append(t)
    return {kind: {"n": len(v), "p50_ms": float(np.median(v)) * 1e3,
                   "at_most_overall_p50": int(sum(t <= p50 for t in v))}
            for kind, v in sorted(groups.items(), key=lambda kv: float(np.median(kv[1])))}


def http_section(work: Path, backend_name: str, workers: int, threads: int, single: int, duration_s: float,
                 rounds: int) -> dict:
    """/health and /measure/point over HTTP on one server: p50 with one client, requests/s with 8 clients.

    ``rounds`` alternating rounds (health then measure, one client then 8), so that a noisy spell of the shared
    machine hits both: the latencies are pooled over the rounds, the requests/s are the rounds' medians."""
    with backend(backend_name, work) as (db, images_dir):
        if db is None:
            return {"skipped": images_dir}
        server = Server(db, images_dir, workers=workers, threads=threads, log=work / f"serve-{backend_name}.log")
        try:
            calls = measure_calls()
            warm_up(server, calls, workers)  # both workers decode and rectify every pair and make its sums
            python_throughput(server, calls, 8, 2.0)  # and run every path once
            kinds = outcome_kinds(server, calls)
            h_times, m_times, m_status, h_tps, m_tps = [], [], [], [], []
            for k in range(rounds):
                h_times += sequential(server, [HEALTH] * max(single // rounds, 1))[0]
                target = len(m_times) + max(single // rounds, 1)
                while len(m_times) < target:
                    t, st = sequential(server, calls)
                    m_times += t
                    m_status += st
                h_tps.append(throughput(server, [HEALTH], 8, duration_s))
                m_tps.append(throughput(server, calls, 8, duration_s))
                print(f"[bench] HTTP {backend_name} round {k + 1}: 8 clients health "
                      f"{h_tps[-1]['requests_per_s']:.0f}/s, measure {m_tps[-1]['requests_per_s']:.0f}/s",
                      file=sys.stderr)
        finally:
            server.stop()
    h50, m50 = float(np.median(h_times)), float(np.median(m_times))
    answered = [t for t, st in zip(m_times, m_status) if st == 200]
    h_rps = float(np.median([r["requests_per_s"] for r in h_tps]))
    m_rps = float(np.median([r["requests_per_s"] for r in m_tps]))
    out = {
        "backend": backend_name, "workers": workers, "threads": threads, "rounds": rounds,
        "measure_requests": f"{len(calls)} seeded left pixels (10 pairs x 20, u 40-1300, v 40-330), automatic "
                            "matching; cycled",
        "single_client": {"health_ms": percentiles_ms(h_times), "measure_ms": percentiles_ms(m_times),
                          "measure_answered_200_ms": percentiles_ms(answered),
                          "measure_statuses": {str(k): m_status.count(k) for k in sorted(set(m_status))}},
        "clients_8": {"health": h_tps[len(h_tps) // 2] if rounds % 2 else h_tps[0],
                      "measure": m_tps[len(m_tps) // 2] if rounds % 2 else m_tps[0],
                      "health_requests_per_s_by_round": [r["requests_per_s"] for r in h_tps],
                      "measure_requests_per_s_by_round": [r["requests_per_s"] for r in m_tps],
                      "health_requests_per_s_median": h_rps, "measure_requests_per_s_median": m_rps},
        "measure_p50_ms_by_outcome": by_outcome(m_times, kinds, m50),
        "ratio_measure_p50_over_health_p50": m50 / h50,
        "ratio_measure_answered_p50_over_health_p50": float(np.median(answered)) / h50 if answered else None,
        "measure_requests_per_s_8_clients": m_rps,
        "targets": {"p50_ratio_max": TARGET_P50_RATIO, "measure_requests_per_s_min": TARGET_MEASURE_RPS},
    }
    out["meets_p50_ratio"] = out["ratio_measure_p50_over_health_p50"] <= TARGET_P50_RATIO
    out["meets_requests_per_s"] = m_rps >= TARGET_MEASURE_RPS
    print(f"[bench] HTTP {backend_name}: health p50 {h50 * 1e3:.2f} ms, measure p50 {m50 * 1e3:.2f} ms "
          f"(ratio {m50 / h50:.2f}); 8 clients (median of {rounds} rounds): health {h_rps:.0f}/s, measure "
          f"{m_rps:.0f}/s ({m_tps[0]['tool']})", file=sys.stderr)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=40, help="Karlsruhe points per pair")
    parser.add_argument("--checkpoints", type=int, default=200, help="Middlebury check points per seed")
    parser.add_argument("--seeds", default="1,2,3,4", help="Middlebury check-point seeds")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "measure.json"),
                        help="the karlsruhe and middlebury sections' file")
    parser.add_argument("--http-out", default=str(ROOT / "bench" / "results" / "measure_http.json"),
                        help="the http section's file")
    parser.add_argument("--sections", default="karlsruhe,middlebury,http",
                        help="comma-separated: karlsruhe, middlebury, http")
    parser.add_argument("--backends", default="sqlite,postgresql", help="HTTP section: sqlite, postgresql")
    parser.add_argument("--workers", type=int, default=2, help="HTTP section: mri3d serve --workers")
    parser.add_argument("--threads", type=int, default=4, help="HTTP section: mri3d serve --threads (its default)")
    parser.add_argument("--rounds", type=int, default=3, help="HTTP section: alternating rounds")
    parser.add_argument("--single", type=int, default=400, help="HTTP section: sequential requests per endpoint")
    parser.add_argument("--duration", type=float, default=10.0, help="HTTP section: seconds per 8-client run")
    args = parser.parse_args()
    sections = set(args.sections.split(","))
    work = Path(tempfile.mkdtemp(prefix="mri3d-bench-measure-"))

    def header() -> dict:
        result = provenance()
        result["machine"] = {**result["machine"], "cpu_count": os.cpu_count(), "python": platform.python_version()}
        result["stereo_match_sha256"] = hashlib.sha256(
            (ROOT / "mri3d" / "vision" / "stereo_match.py").read_bytes()).hexdigest()
        return result

    outputs = []
    if sections & {"karlsruhe", "middlebury"}:  # each file is written whole by the run that makes it
        result = header()
        if "karlsruhe" in sections:
            result["karlsruhe"] = karlsruhe(work, args.points)
        if "middlebury" in sections:
            result["middlebury_checkpoints"] = middlebury(work, args.checkpoints,
                                                          [int(s) for s in args.seeds.split(",")])
        outputs.append((Path(args.out), result))
    if "http" in sections:
        result = header()
        result["http"] = {name: http_section(work, name, args.workers, args.threads, args.single, args.duration,
                                           args.rounds)
                          for name in args.backends.split(",")}
        outputs.append((Path(args.http_out), result))
    for path, result in outputs:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, path)
        print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
