"""A restarted process's first relocalisation: the retrieval index read from its saved copy against rebuilt
from the database (issue 16: the first query after a restart within a second).

The databases are bench/relocalize.py's (the true place and the distractor pool ingested normally, then
replicated by SQL copies to N images). For each N, in fresh child processes (a restart each), alternating
for ``--rounds`` rounds:

- ``rebuilt``: no saved copy: ``index_for`` decodes every vector from SQLite (what every start did before);
- ``saved``: the copy beside the image files is read (its first and last vectors checked);
- ``first_query_saved``: a restarted process's first relocalisation of a query photo end to end (index
  read + SIFT of the photo + matching + pose), against ``second_query``, the same process's next query.

Wall and CPU seconds of each, the saved file's size. Run from the repository root; writes
bench/results/retrieval_index.json:

    python bench/retrieval_index.py [--sizes 1000,10000] [--rounds 3] [--work DIR]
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
import json, sys, time
t0, c0 = time.perf_counter(), time.process_time()
from mri3d.db.store import Store
from mri3d.relocalize.retrieval import index_for
store = Store(sys.argv[1])
mode = sys.argv[2]
t1, c1 = time.perf_counter(), time.process_time()
out = {}
if mode == "index":
    index = index_for(store)
    out = {"images": index.size, "wall_s": time.perf_counter() - t1, "cpu_s": time.process_time() - c1}
else:
    from mri3d.relocalize.query import relocalize
    png = open(sys.argv[3], "rb").read()
    camera = json.loads(sys.argv[4])
    times = []
    for _ in range(2):
        t, c = time.perf_counter(), time.process_time()
        answer = relocalize(store, png, camera)
        times.append((time.perf_counter() - t, time.process_time() - c))
    out = {"first_wall_s": times[0][0], "first_cpu_s": times[0][1], "second_wall_s": times[1][0],
           "second_cpu_s": times[1][1], "import_and_open_s": t1 - t0}
print(json.dumps(out))
"""


def child(db: Path, *args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", CHILD, str(db), *args], capture_output=True, text=True,
                          check=False, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if done.returncode:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1000,10000")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--work")
    parser.add_argument("--out", default=str(RESULTS / "retrieval_index.json"))
    args = parser.parse_args()
    from relocalize import K, base_database, sized_database, true_place

    from mri3d.relocalize.retrieval import saved_paths

    started = provenance()
    work = Path(args.work or tempfile.mkdtemp(prefix="mri3d-bench-retrieval-"))
    work.mkdir(parents=True, exist_ok=True)
    views, queries = true_place(work, 1)
    print("[bench] retrieval_index: ingesting the base database", file=sys.stderr)
    base, _ = base_database(work, views)
    camera = json.dumps({"K": K.tolist(), "dist": [0, 0, 0, 0, 0], "size_px": [1280, 960]})
    sizes = []
    for n in (int(s) for s in args.sizes.split(",")):
        store = sized_database(work, base, n)
        index_path, meta_path = saved_paths(store)
        db = store.path
        store.close()
        runs: dict[str, list[dict]] = {"rebuilt": [], "saved": [], "query": []}
        for k in range(args.rounds):
            index_path.unlink(missing_ok=True)
            meta_path.unlink(missing_ok=True)
            runs["rebuilt"].append(child(db, "index"))        # also writes the copy
            runs["saved"].append(child(db, "index"))
            runs["query"].append(child(db, "query", str(queries[0][0]), camera))
            print(f"[bench] retrieval_index N={n} round {k + 1}: rebuilt {runs['rebuilt'][-1]['wall_s']:.2f} s, "
                  f"saved {runs['saved'][-1]['wall_s']:.2f} s, first query {runs['query'][-1]['first_wall_s']:.2f} "
                  f"s, second {runs['query'][-1]['second_wall_s']:.2f} s", file=sys.stderr)

        def med(kind, key):
            return float(np.median([r[key] for r in runs[kind]]))

        sizes.append({"images": n, "saved_file_mb": index_path.stat().st_size / 1e6,
                      "rebuilt_wall_s": med("rebuilt", "wall_s"), "rebuilt_cpu_s": med("rebuilt", "cpu_s"),
                      "saved_wall_s": med("saved", "wall_s"), "saved_cpu_s": med("saved", "cpu_s"),
                      "first_query_after_restart_wall_s": med("query", "first_wall_s"),
                      "first_query_after_restart_cpu_s": med("query", "first_cpu_s"),
                      "second_query_wall_s": med("query", "second_wall_s"),
                      "second_query_cpu_s": med("query", "second_cpu_s"),
                      "python_import_and_open_s": med("query", "import_and_open_s"),
                      "meets_first_query_within_1_s": med("query", "first_wall_s") <= 1.0, "runs": runs})
    write_result(args.out, {"benchmark": "retrieval_index", **started, "rounds": args.rounds, "sizes": sizes})
    for s in sizes:
        print(json.dumps({k: v for k, v in s.items() if k != "runs"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
