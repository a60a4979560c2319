"""Relocalisation at 100,000 distinct places (issue 16): recall of the true place, the index's memory, search time,
and a restarted process's queries end to end; mri3d's one-byte index beside the exact float one; JSON out.

The true place and the query photos are bench/relocalize.py's: 7 synthetic 1280 x 960 views ingested normally
and 5 renders from new poses (known truth); its 80 distractor renders (40 other scenes) are ingested with them.
The other places are made at the descriptor level, so that 100,000 of them fit in a session (SIFT of 100,000
rendered images would take about 8 CPU-hours here): each is the VLAD vector of a new set of real SIFT
descriptors, 3 to 6 random tenths ("chunks") of the descriptors of each of 3 images drawn at random from a pool
(the 80 distractor renders and the 20 bundled Karlsruhe images). No two places are copies, and each vector is
made the way an image's is (``mri3d.relocalize.retrieval.vlad``: its chunks' residual sums, intra-normalised,
signed square root, L2), but a place has no pixels: it is stored as an image row with a pose 5-30 km away and
its vector, without features or landmarks, so a distractor the retrieval returns costs its lookup and is then
passed over (a real one would also be matched and fail its PnP check).

Per size N (distinct places added to the base database):

- ``index``: in-process, the 5 queries' vectors against the base vectors and the N places, in FAISS's exact
  ``IndexFlatIP`` (float32) and in mri3d's ``RetrievalIndex`` (one byte per component): memory per 10,000
  images, the search's median wall time per query, recall of the true place (a query's top 6 holds one of its 7
  views; also how many of the top 6 are true views) and whether both indexes return the same top 6;
- ``restart``: the database with the N places, its saved index written by ``index_for`` once; in fresh child
  processes (``--rounds``): a restarted process's first relocalisation of a query photo (the saved index read)
  and the median of its next ``--queries`` ones, wall and CPU seconds, and whether each answer came from the
  true place.

Run from the repository root; writes bench/results/retrieval_scale.json:

    python bench/retrieval_scale.py [--sizes 10000,100000] [--rounds 2] [--queries 5] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]
from provenance import RESULTS, provenance, write_result  # noqa: E402

import mri3d  # noqa: E402,F401  (mri3d's BLAS policy before the timings)

CHUNKS = 10          # tenths of each pool image's descriptors
TOP = 6              # retrieve: query.py's default number of candidates

CHILD = """
import json, sys, time
import numpy as np
from mri3d.db.store import Store
from mri3d.errors import GeometryError
from mri3d.relocalize.query import relocalize
store = Store(sys.argv[1])
camera = json.loads(sys.argv[2])
truth = json.loads(sys.argv[4])
photos = [open(p, "rb").read() for p in sys.argv[5:]]
runs = []
for k in range(int(sys.argv[3]) + 1):
    t, c = time.perf_counter(), time.process_time()
    try:
        answer = relocalize(store, photos[k % len(photos)], camera)
    except GeometryError as exc:
        answer = {"refused": str(exc)}
    run = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "photo": k % len(photos)}
    if "refused" in answer:
        run["refused"] = answer["refused"]
    else:
        run["image_ids"] = [m["image_id"] for m in answer["matched_images"] if m["verified_inliers"] > 0]
        run["position_error_m"] = float(np.linalg.norm(np.array(answer["position"]["enu_m"])
                                                       - np.array(truth[k % len(photos)])))
    runs.append(run)
print(json.dumps({"runs": runs}))
"""


def pool_chunks(store, pool_ids: list[int], rng: np.random.Generator) -> np.ndarray:
    """(n_images * CHUNKS, 8192) float32: each pool image's descriptors cut into CHUNKS random parts, each part's
    VLAD residual sums (not normalised); the rows of one image are consecutive."""
    import cv2

    from conftest import FIXTURES
    from mri3d.relocalize.retrieval import vocabulary
    from mri3d.vision.features import MAX_FEATURES, MAX_SIDE_PX, extract, root_sift

    descriptor_sets = [store.get_features(i)[1] for i in pool_ids]
    for path in sorted((FIXTURES / "karlsruhe").rglob("*.png")):
        descriptor_sets.append(extract(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), MAX_SIDE_PX, MAX_FEATURES)[1])
    C = vocabulary()
    chunks = []
    for desc in descriptor_sets:
        x = root_sift(desc)
        nearest = np.argmin((x * x).sum(1)[:, None] - 2.0 * x @ C.T + (C * C).sum(1)[None], axis=1)
        part = rng.integers(0, CHUNKS, len(x))
        for k in range(CHUNKS):
            block = np.zeros(C.shape, np.float32)
            sel = part == k
            np.add.at(block, nearest[sel], x[sel] - C[nearest[sel]])
            chunks.append(block.ravel())
    return np.array(chunks, np.float32)


def normalised(unnormalised: np.ndarray, k: int = 64) -> np.ndarray:
    """Rows of residual sums -> VLAD vectors: intra-normalisation per centre, signed square root, L2."""
    v = unnormalised.reshape(len(unnormalised), k, -1)
    norms = np.linalg.norm(v, axis=2, keepdims=True)
    v = np.divide(v, norms, out=np.zeros_like(v), where=norms > 0)
    v = (np.sign(v) * np.sqrt(np.abs(v))).reshape(len(unnormalised), -1)
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def distinct_places(chunks: np.ndarray, n: int, rng: np.random.Generator, batch: int = 2000) -> np.ndarray:
    """(n, 8192) float32 VLAD vectors, each of 3-6 chunks of each of 3 random pool images."""
    images = len(chunks) // CHUNKS
    out = np.empty((n, chunks.shape[1]), np.float32)
    for start in range(0, n, batch):
        m = min(batch, n - start)
        pick = np.zeros((m, len(chunks)), np.float32)
        for row in range(m):
            for image in rng.choice(images, 3, replace=False):
                parts = rng.choice(CHUNKS, rng.integers(3, 7), replace=False)
                pick[row, image * CHUNKS + parts] = 1.0
        out[start:start + m] = normalised(pick @ chunks)
    return out


def add_places(db_path: Path, store, vectors: np.ndarray, pool: list[int]) -> None:
    """Store the places as image rows (a pool image's camera and pose, moved 5-30 km) with their vectors."""
    from relocalize import _one, _raw, insert_moved_image

    from mri3d.catalog import project_frame
    from mri3d.relocalize.retrieval import VOCABULARY_NAME

    db = _raw(db_path)
    rows = {i: (_one(db, "SELECT * FROM image WHERE id = ?", [i]),
                _one(db, "SELECT pose.* FROM pose JOIN image ON image.pose_id = pose.id WHERE image.id = ?", [i]))
            for i in pool}
    frame = project_frame(store, _one(db, "SELECT project_id FROM drive")["project_id"])
    count = len(vectors)
    g = np.arange(count)
    offsets = np.column_stack([5000.0 + 25.0 * (g % 1000), -5000.0 - 25.0 * (g // 1000), np.zeros(count)])
    src = [pool[c % len(pool)] for c in range(count)]
    centres = np.array([np.array(json.loads(rows[s][1]["T_enu_from_cam"]))[:3, 3] for s in src]) + offsets
    geo = frame.geodetic_from_enu(centres)
    next_image = _one(db, "SELECT max(id) AS m FROM image")["m"] + 1
    next_pose = _one(db, "SELECT max(id) AS m FROM pose")["m"] + 1
    for start in range(0, count, 5000):
        with db.conn:
            for c in range(start, min(count, start + 5000)):
                img, pose = rows[src[c]]
                new = next_image + c
                insert_moved_image(db, img, pose, new, next_pose + c, offsets[c], geo[c], 2e6 + new,
                                   f"distinct place {c}", "bench place")
                db.execute("INSERT INTO retrieval (image_id, vocabulary, dim, vector) VALUES (?,?,?,?)",
                           [new, VOCABULARY_NAME, vectors.shape[1], vectors[c].astype("<f4").tobytes()])
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()


def index_study(base_ids, base_vectors, places, true_ids: set[int], query_vectors) -> dict:
    """Exact float index against mri3d's, on the base vectors plus the places (ids above the base's)."""
    import faiss

    from mri3d.relocalize.retrieval import RetrievalIndex

    first = int(base_ids.max()) + 1
    ids = np.concatenate([base_ids, np.arange(first, first + len(places))]).astype(np.int64)
    out = {}
    for name in ("exact_float32", "mri3d_one_byte"):
        t = time.perf_counter()
        if name == "exact_float32":
            index = faiss.IndexIDMap2(faiss.IndexFlatIP(places.shape[1]))
            index.add_with_ids(base_vectors, base_ids.astype(np.int64))
            index.add_with_ids(places, ids[len(base_ids):])
            memory = index.ntotal * (index.d * 4 + 8)

            def search(q, index=index):
                scores, found = index.search(q[None], TOP)
                return [int(i) for i in found[0]]
        else:
            index = RetrievalIndex(base_ids, base_vectors)
            index.add(ids[len(base_ids):], places)
            memory = index.memory_bytes()

            def search(q, index=index):
                return [i for i, _ in index.search(q, TOP)]
        build_s = time.perf_counter() - t
        tops, times = [], []
        for q in query_vectors:
            search(q)
            for _ in range(5):
                t = time.perf_counter()
                top = search(q)
                times.append(time.perf_counter() - t)
            tops.append(top)
        out[name] = {"memory_mb_per_10000_images": memory / len(ids) * 1e4 / 1e6, "build_s": build_s,
                     "search_s_p50": float(np.median(times)),
                     "recall_at_6": float(np.mean([bool(set(t) & true_ids) for t in tops])),
                     "true_views_in_top_6": [len(set(t) & true_ids) for t in tops], "top_6": tops}
        del index
    out["same_top_6"] = [set(a) == set(b) for a, b in zip(out["exact_float32"]["top_6"],
                                                             out["mri3d_one_byte"]["top_6"])]
    return out


def restart_runs(db: Path, camera: str, queries: int, photos: list[str], truth: str, rounds: int) -> list[dict]:
    runs = []
    for _ in range(rounds):
        done = subprocess.run([sys.executable, "-c", CHILD, str(db), camera, str(queries), truth, *photos],
                              capture_output=True, text=True, check=False, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if done.returncode:
            raise RuntimeError(done.stderr[-2000:])
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10000,100000")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--seed", type=int, default=16)
    parser.add_argument("--work")
    parser.add_argument("--out", default=str(RESULTS / "retrieval_scale.json"))
    args = parser.parse_args()
    import shutil

    from relocalize import K, base_database, true_place

    from mri3d.db.store import Store
    from mri3d.relocalize import retrieval
    from mri3d.relocalize.retrieval import VOCABULARY_NAME, index_for, saved_paths, vlad
    from mri3d.vision.features import extract

    started = provenance()
    work = Path(args.work or tempfile.mkdtemp(prefix="mri3d-bench-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    views, queries = true_place(work, 5)
    print("[bench] retrieval_scale: ingesting the true place and the 80 distractor renders", file=sys.stderr)
    base, _ = base_database(work, views)
    with Store(base) as store:
        pool = [int(r["id"]) for r in store._db.query(
            "SELECT id FROM image WHERE source_path LIKE '%pool_%' ORDER BY id")]
        true_ids = {int(r["id"]) for r in store._db.query(
            "SELECT id FROM image WHERE source_path LIKE '%true_%'")}
        base_ids, base_vectors = store.retrieval_vectors(VOCABULARY_NAME)
        chunks = pool_chunks(store, pool, rng)
    import cv2

    from mri3d.relocalize.query import QUERY_MAX_FEATURES, QUERY_MAX_SIDE_PX
    query_vectors = [vlad(extract(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), QUERY_MAX_SIDE_PX,
                                  QUERY_MAX_FEATURES)[1]) for p, _, _ in queries]
    camera = json.dumps({"K": K.tolist(), "dist": [0, 0, 0, 0, 0], "size_px": [1280, 960]})
    photos = [str(p) for p, _, _ in queries]
    truth = json.dumps([np.asarray(T)[:3, 3].tolist() for _, _, T in queries])
    sizes = []
    for n in (int(s) for s in args.sizes.split(",")):
        saved_files: list[Path] = []
        retrieval._cache.clear()          # the previous size's index
        t = time.perf_counter()
        places = distinct_places(chunks, n, rng)
        made_s = time.perf_counter() - t
        print(f"[bench] {n} distinct places made in {made_s:.0f} s", file=sys.stderr)
        study = index_study(base_ids, base_vectors, places, true_ids, query_vectors)
        print(f"[bench] N={n}: recall@6 exact {study['exact_float32']['recall_at_6']:.2f}, one-byte "
              f"{study['mri3d_one_byte']['recall_at_6']:.2f}; search {study['exact_float32']['search_s_p50']:.3f} / "
              f"{study['mri3d_one_byte']['search_s_p50']:.3f} s", file=sys.stderr)
        db = work / f"places{n}.sqlite"
        for p in work.glob(f"places{n}.sqlite*"):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        shutil.copyfile(base, db)
        os.symlink(base.with_name(base.name + ".images"), db.with_name(db.name + ".images"))
        with Store(db) as store:
            add_places(db, store, places, pool)
            del places
            t = time.perf_counter()
            index_for(store)                          # what `mri3d index` leaves: the saved copy
            saved_s = time.perf_counter() - t
            saved_mb = saved_paths(store)[0].stat().st_size / 1e6
            for p in saved_paths(store):
                saved_files.append(p)
        runs = restart_runs(db, camera, args.queries, photos, truth, args.rounds)
        later = [r for run in runs for r in run["runs"][1:]]
        first = [run["runs"][0] for run in runs]
        answers = [r for run in runs for r in run["runs"]]
        from_true_place = [bool(r.get("image_ids")) and set(r["image_ids"]) <= true_ids for r in answers]
        sizes.append({
            "distinct_places": n, "images": n + len(base_ids), "places_made_s": made_s, "index": study,
            "saved_index_mb": saved_mb, "index_built_and_saved_s": saved_s,
            "first_query_after_restart_wall_s": float(np.median([r["wall_s"] for r in first])),
            "first_query_after_restart_cpu_s": float(np.median([r["cpu_s"] for r in first])),
            "query_wall_s_p50": float(np.median([r["wall_s"] for r in later])),
            "query_cpu_s_p50": float(np.median([r["cpu_s"] for r in later])),
            "answers_only_from_the_true_place": float(np.mean(from_true_place)),
            "refused": sum("refused" in r for r in answers),
            "position_error_m_median": float(np.median([r["position_error_m"] for r in answers
                                                        if "position_error_m" in r] or [np.nan])),
            "targets": {"query_wall_s_p50_max": 0.5, "index_mb_per_10000_images_max": 300.0},
            "runs": runs})
        s = sizes[-1]
        print(f"[bench] N={n}: query p50 {s['query_wall_s_p50']:.3f} s ({s['query_cpu_s_p50']:.3f} CPU-s), first "
              f"after restart {s['first_query_after_restart_wall_s']:.2f} s, saved index {saved_mb:.0f} MB",
              file=sys.stderr)
        for p in [*saved_files, *work.glob(f"places{n}.sqlite*")]:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
    write_result(args.out, {"benchmark": "retrieval_scale", **started, "seed": args.seed, "work": str(work),
                            "sizes": sizes})
    for s in sizes:
        print(json.dumps({k: v for k, v in s.items() if k not in ("runs", "index")}))
        print(json.dumps({k: ({kk: vv for kk, vv in v.items() if kk != "top_6"} if isinstance(v, dict) else v)
                          for k, v in s["index"].items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
