"""OpenBLAS's own threads against one thread per BLAS call, in mri3d's two CPU-heavy user paths; JSON out.

``import mri3d`` sets ``OPENBLAS_NUM_THREADS=1`` unless it is set (``mri3d.BLAS_THREADS_VARIABLE``). This bench
is why: in fresh child processes, alternating for ``--rounds`` rounds, with ``OPENBLAS_NUM_THREADS`` set to the
machine's CPU count (OpenBLAS's own default, what every mri3d process used before) and to 1:

- ``ingest``: ``ingest`` with features of the Karlsruhe pairs (40 from ../shared/data when present, else the 10
  in fixtures/), into a fresh SQLite database: wall and process CPU seconds per pair;
- ``relocalize``: bench/relocalize.py's 1,000-image database, one query photo (1280 x 960, its K given), one
  warm-up query then ``--queries`` timed ones: median wall and process CPU seconds per query.

Run from the repository root; writes bench/results/blas_threads.json:

    python bench/blas_threads.py [--rounds 3] [--queries 7] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]
from provenance import RESULTS, provenance, write_result  # noqa: E402

CHILD = """
import json, sys, tempfile, time
import mri3d
from mri3d.db.store import Store
mode = sys.argv[1]
if mode == "ingest":
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest
    source = load_manifest(sys.argv[2])
    with tempfile.TemporaryDirectory() as work:
        with Store(work + "/ingest.sqlite") as store:
            t, c = time.perf_counter(), time.process_time()
            report = ingest(store, source)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
    n = report.stored
    print(json.dumps({"pairs": n, "wall_s_per_pair": wall / n, "cpu_s_per_pair": cpu / n, "pairs_per_s": n / wall}))
else:
    import numpy as np
    from mri3d.relocalize.query import relocalize
    store = Store(sys.argv[2])
    png = open(sys.argv[3], "rb").read()
    camera = json.loads(sys.argv[4])
    relocalize(store, png, camera)
    walls, cpus = [], []
    for _ in range(int(sys.argv[5])):
        t, c = time.perf_counter(), time.process_time()
        relocalize(store, png, camera)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    print(json.dumps({"queries": len(walls), "wall_s_p50": float(np.median(walls)),
                      "cpu_s_p50": float(np.median(cpus))}))
"""


def child(threads: int, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": str(threads)}
    done = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, check=False, env=env)
    if done.returncode:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def summary(runs: list[dict], keys: list[str]) -> dict:
    return {key: float(np.median([r[key] for r in runs])) for key in keys}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--queries", type=int, default=7)
    parser.add_argument("--work")
    parser.add_argument("--out", default=str(RESULTS / "blas_threads.json"))
    args = parser.parse_args()
    from ingest import karlsruhe_manifest
    from relocalize import K, base_database, sized_database, true_place

    started = provenance()
    work = Path(args.work or tempfile.mkdtemp(prefix="mri3d-bench-blas-"))
    work.mkdir(parents=True, exist_ok=True)
    manifest, manifest_source = karlsruhe_manifest(work / "karlsruhe")
    views, queries = true_place(work, 1)
    print("[bench] blas_threads: the 1,000-image relocalisation database", file=sys.stderr)
    base, _ = base_database(work, views)
    store = sized_database(work, base, 1000)
    db = str(store.path)
    store.close()
    camera = json.dumps({"K": K.tolist(), "dist": [0, 0, 0, 0, 0], "size_px": [1280, 960]})
    cores = os.cpu_count() or 1
    settings = {"openblas_default": cores, "mri3d_default": 1}
    runs = {name: {"ingest": [], "relocalize": []} for name in settings}
    for k in range(args.rounds):
        for name, threads in (settings.items() if k % 2 == 0 else reversed(settings.items())):
            runs[name]["ingest"].append(child(threads, "ingest", str(manifest)))
            runs[name]["relocalize"].append(child(threads, "relocalize", db, str(queries[0][0]), camera,
                                                  str(args.queries)))
            print(f"[bench] round {k + 1} OPENBLAS_NUM_THREADS={threads}: ingest "
                  f"{runs[name]['ingest'][-1]['pairs_per_s']:.2f} pairs/s "
                  f"({runs[name]['ingest'][-1]['cpu_s_per_pair']:.3f} CPU-s a pair), relocalise "
                  f"{runs[name]['relocalize'][-1]['wall_s_p50']:.3f} s "
                  f"({runs[name]['relocalize'][-1]['cpu_s_p50']:.3f} CPU-s)", file=sys.stderr)
    result = {"benchmark": "blas_threads", **started, "rounds": args.rounds, "cpu_count": cores,
              "ingest_source": manifest_source, "relocalize_database_images": 1000, "settings": {}}
    for name, threads in settings.items():
        result["settings"][name] = {
            "OPENBLAS_NUM_THREADS": threads,
            "ingest": summary(runs[name]["ingest"], ["pairs_per_s", "wall_s_per_pair", "cpu_s_per_pair"]),
            "relocalize": summary(runs[name]["relocalize"], ["wall_s_p50", "cpu_s_p50"]),
            "runs": runs[name]}
    new, old = result["settings"]["mri3d_default"], result["settings"]["openblas_default"]
    result["ratios_one_thread_over_openblas_default"] = {
        "ingest_cpu": new["ingest"]["cpu_s_per_pair"] / old["ingest"]["cpu_s_per_pair"],
        "ingest_pairs_per_s": new["ingest"]["pairs_per_s"] / old["ingest"]["pairs_per_s"],
        "relocalize_wall": new["relocalize"]["wall_s_p50"] / old["relocalize"]["wall_s_p50"],
        "relocalize_cpu": new["relocalize"]["cpu_s_p50"] / old["relocalize"]["cpu_s_p50"]}
    write_result(args.out, result)
    print(json.dumps({name: {k: v for k, v in s.items() if k != "runs"} for name, s in result["settings"].items()},
                     indent=1))
    print(json.dumps(result["ratios_one_thread_over_openblas_default"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
