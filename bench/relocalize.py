"""Relocalisation latency, memory and accuracy against the database size, with COLMAP side by side; JSON out.

The true place: 7 synthetic 1280x960 views (tests/synthetic, seed 7, K = 960 px) ingested normally through a
photo-set manifest; the queries: ``--queries`` new 1280x960 renders from poses between and off the stored
ones (known truth), relocalised with the true K. Distractors: a pool of 2 views of each of 40 synthetic
scenes of other seeds (other textures), 300 m to 12 km north, ingested in the same manifest (same project),
then REPLICATED by SQL copies of their rows (image, pose, image_rtree, feature, landmark shifted with the
pose, retrieval vector) under new poses 5 to 30 km away, until the database holds N images; for N smaller
than the ingested base the surplus pool images are deleted. Per N: query time median and p99 over
``--repeat`` runs of every query after one warm-up query (the first query, which builds the FAISS index, is
reported apart), errors, inliers, the retrieval index's memory, the database size per image.
The COLMAP peer (bench/colmap_peer.py) localises the same queries against the 7 true-place views only (no
distractors); both methods' covariances are checked by NEES (position, 3 dof: ~3 when honest). A Strecha
fountain-P11 leave-one-out (queries 0, 5, 10) runs both on real photos when the data set is present.

    python bench/relocalize.py [--sizes 10,100,1000,10000] [--repeat 5] [--queries 5] [--no-strecha]
                               [--no-colmap] [--work /tmp/bench_reloc] [--out bench/results/relocalize.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]
os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP's progress log

from db.store import Store  # noqa: E402
from mri3d import retrieval  # noqa: E402
from mri3d.catalog import project_frame  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest import ingest  # noqa: E402
from mri3d.manifest import load_manifest  # noqa: E402
from mri3d.relocalize import relocalize  # noqa: E402
from synthetic.scene import build_scene  # noqa: E402
from test_relocalize import look, photo_set, read_strecha_camera, rotation_error_deg  # noqa: E402

SIZE = (1280, 960)
K = np.array([[960.0, 0, 639.5], [0, 960.0, 479.5], [0, 0, 1]])
CAMERA = {"K": K.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
POOL_SCENES, POOL_VIEWS = 40, 2
STRECHA = Path("/work/shared/data/strecha_fountain_P11/Benchmarking_Camera_Calibration_2008/fountain-P11")
ORIGIN = {"lat_deg": 49.0, "lon_deg": 8.4, "h_m": 150.0}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def true_place(work: Path, n_queries: int):
    """The stored views [(path, T)] and the queries [(path, png bytes, T)] of the true place."""
    scene = build_scene(np.array([[-10.0, 0, 0], [40.0, 0, 0]]), ground_up=-1.6, seed=7)
    stored = [look([2.0 * k, -1.0 + 0.4 * k, 0.0], 35.0 - 4 * k, -12.0) for k in range(7)]
    queries = [look([1.1 + 2.4 * k, -0.7 + 0.45 * k + 0.3 * (-1) ** k, 0.25 * (k % 3 - 1)],
                    33.0 - 4.5 * k + 4.0 * (-1) ** k, -8.0 - 1.5 * k) for k in range(n_queries)]
    views, qs = [], []
    for k, T in enumerate(stored):
        path = work / f"true_{k}.png"
        cv2.imwrite(str(path), scene.render(K, T, SIZE, gray=True))
        views.append((path, T))
    for k, T in enumerate(queries):
        path = work / f"query_{k}.png"
        cv2.imwrite(str(path), scene.render(K, T, SIZE, gray=True))
        qs.append((path, path.read_bytes(), T))
    return views, qs


def base_database(work: Path, views) -> tuple[Path, int]:
    """The true place and the distractor pool, ingested normally (one manifest, one project)."""
    images = list(views)
    for j in range(POOL_SCENES):
        y0 = 300.0 * (j + 1)
        scene = build_scene(np.array([[-10.0, y0, 0], [40.0, y0, 0]]), ground_up=-1.6, seed=100 + j)
        for v in range(POOL_VIEWS):
            T = look([2.0 + 2.5 * v, y0 - 1.0 + 0.8 * v, 0.0], 35.0 - 7.0 * v - 3.0 * (j % 4), -12.0 + j % 3)
            path = work / f"pool_{j:02d}_{v}.png"
            cv2.imwrite(str(path), scene.render(K, T, SIZE, gray=True))
            images.append((path, T))
    path = work / "base.sqlite"
    t0 = time.perf_counter()
    with Store(path) as store:
        report = ingest(store, load_manifest(photo_set(work, CAMERA, images, ORIGIN)))
        assert report.stored == len(images), report.summary()
    return path, time.perf_counter() - t0


def sized_database(work: Path, base: Path, n: int) -> Store:
    """A copy of the base database holding exactly n images (surplus pool deleted, or pool replicated)."""
    path = work / f"db{n}.sqlite"
    for p in work.glob(f"db{n}.sqlite*"):
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    shutil.copyfile(base, path)
    os.symlink(base.with_name(base.name + ".images"), path.with_name(path.name + ".images"))
    store = Store(path)
    ids = [r["id"] for r in store.all("SELECT id FROM image ORDER BY id")]
    pool = [r["id"] for r in store.all("SELECT id FROM image WHERE source_path LIKE '%pool_%' ORDER BY id")]
    if n < len(ids):
        drop = ids[n:]
        assert not set(drop) - set(pool), "n is smaller than the true place"
        marks = ",".join("?" * len(drop))
        with store.write() as db:
            for table, col in (("feature", "image_id"), ("landmark", "image_id"), ("retrieval", "image_id"),
                               ("image_rtree", "id"), ("pose", "image_id"), ("image", "id")):
                db.execute(f"DELETE FROM {table} WHERE {col} IN ({marks})", drop)
        store.db.execute("VACUUM")
    elif n > len(ids):
        replicate(store, pool, n - len(ids))
    store.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return store


def replicate(store: Store, pool: list[int], count: int, batch: int = 2000) -> None:
    """``count`` copies of the pool images' rows under poses shifted by 5-30 km (one offset per pool copy)."""
    rows = {i: (store.one("SELECT * FROM image WHERE id = ?", [i]),
                store.one("SELECT pose.* FROM pose JOIN image ON image.pose_id = pose.id WHERE image.id = ?", [i]),
                store.one("SELECT * FROM landmark WHERE image_id = ?", [i])) for i in pool}
    frame = project_frame(store, store.one("SELECT project_id FROM drive")["project_id"])
    g = np.arange(count) // len(pool)
    offsets = np.column_stack([5000.0 + 2000.0 * (g % 12), -5000.0 - 2000.0 * (g // 12), np.zeros(count)])
    src = [pool[c % len(pool)] for c in range(count)]
    centres = np.array([np.array(json.loads(rows[s][1]["T_enu_from_cam"]))[:3, 3] for s in src]) + offsets
    geo = frame.geodetic_from_enu(centres)
    next_image = store.one("SELECT max(id) AS m FROM image")["m"] + 1
    next_pose = store.one("SELECT max(id) AS m FROM pose")["m"] + 1
    for start in range(0, count, batch):
        with store.write() as db:
            for c in range(start, min(count, start + batch)):
                img, pose, lm = rows[src[c]]
                new, pid = next_image + c, next_pose + c
                T = np.array(json.loads(pose["T_enu_from_cam"]))
                T[:3, 3] += offsets[c]
                lat, lon, h = geo[c]
                db.execute("INSERT INTO image (id, drive_id, camera_id, blob_sha256, t_s, source_time, source_path, "
                           "pose_id, lat_deg, lon_deg, h_m) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                           [new, img["drive_id"], img["camera_id"], img["blob_sha256"], 1e6 + new, img["source_time"],
                            f"replica of image {img['id']}", pid, lat, lon, h])
                db.execute("INSERT INTO pose (id, image_id, source, T_enu_from_cam, covariance, created_at, note) "
                           "VALUES (?,?,?,?,?,?,?)", [pid, new, pose["source"], json.dumps(T.tolist()),
                                                      pose["covariance"], pose["created_at"], "bench replica"])
                db.execute("INSERT INTO image_rtree VALUES (?, ?, ?, ?, ?)", [new, lat, lat, lon, lon])
                db.execute("INSERT INTO feature SELECT ?, count, keypoints, descriptors, max_side_px FROM feature "
                           "WHERE image_id = ?", [new, img["id"]])
                db.execute("INSERT INTO retrieval SELECT ?, vocabulary, dim, vector FROM retrieval WHERE image_id = ?",
                           [new, img["id"]])
                if lm is not None:
                    xyz = np.frombuffer(lm["xyz_enu"], "<f8").reshape(-1, 3) + offsets[c]
                    db.execute("INSERT INTO landmark VALUES (?,?,?,?,?)", [new, lm["count"], lm["keypoint_index"],
                                                                           xyz.astype("<f8").tobytes(), lm["covariance"]])


def nees(e, C) -> float:
    e = np.asarray(e, float)
    return float(e @ np.linalg.solve(np.asarray(C, float), e))


def mri3d_query(store: Store, png: bytes, T_true, K_true=K) -> dict:
    t0 = time.perf_counter()
    try:
        r = relocalize(store, png, camera={"K": np.asarray(K_true).tolist(), "dist": [0, 0, 0, 0, 0]})
    except GeometryError as exc:
        return {"seconds": time.perf_counter() - t0, "refused": str(exc)}
    dt = time.perf_counter() - t0
    e = np.array(r["position"]["enu_m"]) - T_true[:3, 3]
    return {"seconds": dt, "position_error_m": float(np.linalg.norm(e)),
            "rotation_error_deg": rotation_error_deg(r["R_enu_from_cam"], T_true[:3, :3]),
            "inliers": r["inliers"], "nees_position": nees(e, np.array(r["covariance"]["matrix"])[:3, :3]),
            "nees_position_without_stored_poses": nees(e, _without_stored_poses(r)),
            "sigma_enu_m": r["sigma"]["enu_m"], "matched_images": [m["image_id"] for m in r["matched_images"]]}


def _without_stored_poses(r: dict) -> np.ndarray:
    """The reported position covariance less its stored-poses part (the true place's poses are exact here)."""
    return (np.array(r["covariance"]["matrix"]) - np.array(r["covariance_parts"]["stored_poses"]))[:3, :3]


def bench_size(store: Store, n: int, queries, repeat: int) -> dict:
    rss0 = rss_mb()
    first = mri3d_query(store, queries[0][1], queries[0][2])
    index = retrieval.index_for(store)
    rss1 = rss_mb()
    assert index.size == n, f"retrieval index holds {index.size} images, not {n}"
    true_ids = {r["id"] for r in store.all("SELECT id FROM image WHERE source_path LIKE '%true_%'")}
    runs = [[mri3d_query(store, png, T) for _ in range(repeat)] for _, png, T in queries]
    times = [r["seconds"] for q in runs for r in q]
    ok = [r for q in runs for r in q if "refused" not in r]
    med = lambda key: float(np.median([r[key] for r in ok])) if ok else None  # noqa: E731
    size_b = store.path.stat().st_size
    fb = store.one("SELECT total(length(keypoints) + length(descriptors)) AS b FROM feature")["b"]
    lb = store.one("SELECT total(length(keypoint_index) + length(xyz_enu) + length(covariance)) AS b FROM landmark")["b"]
    return {"images": n, "query_s_p50": float(np.median(times)), "query_s_p99": float(np.percentile(times, 99)),
            "query_s_mean": float(np.mean(times)), "samples": len(times), "first_query_s": first["seconds"],
            "refusals": len(times) - len(ok), "position_error_m_median": med("position_error_m"),
            "position_error_m_max": max((r["position_error_m"] for r in ok), default=None),
            "rotation_error_deg_median": med("rotation_error_deg"), "inliers_median": med("inliers"),
            "nees_position_median": med("nees_position"),
            "nees_position_without_stored_poses_median": med("nees_position_without_stored_poses"),
            "index_memory_bytes": index.memory_bytes(), "index_mb_per_1000_images": index.memory_bytes() / n * 1000 / 2**20,
            "rss_growth_loading_index_mb": rss1 - rss0, "rss_mb": rss1, "db_bytes": size_b,
            "db_mb_per_image": size_b / n / 2**20, "feature_kb_per_image": fb / n / 1024,
            "landmark_kb_per_image": lb / n / 1024,
            "true_place_retrieved": float(np.mean([set(r["matched_images"]) <= true_ids for r in ok])) if ok else None,
            "per_query": [{"position_error_m": q[0].get("position_error_m"), "rotation_error_deg": q[0].get("rotation_error_deg"),
                           "inliers": q[0].get("inliers"), "refused": q[0].get("refused"),
                           "seconds": [r["seconds"] for r in q]} for q in runs]}


def colmap_centre_cov(T_world_from_cam, cov6, samples=2000, seed=0) -> np.ndarray:
    """Covariance of the camera centre C = -R' t from pycolmap's cam_from_world covariance [rot (left), t]."""
    R = np.asarray(T_world_from_cam)[:3, :3].T
    t = -R @ np.asarray(T_world_from_cam)[:3, 3]
    d = np.random.default_rng(seed).multivariate_normal(np.zeros(6), np.asarray(cov6), samples)
    C = np.array([-(cv2.Rodrigues(x[:3])[0] @ R).T @ (t + x[3:]) for x in d])
    return np.cov(C.T)


def colmap_run(work: Path, stored: list[dict], queries: list[dict], truths) -> dict:
    import colmap_peer
    t0 = time.perf_counter()
    model = colmap_peer.build_model(stored, work)
    setup = time.perf_counter() - t0
    out = []
    for q, T_true in zip(queries, truths):
        r = colmap_peer.localize(model, q)
        row = {"seconds": r["seconds"], "ok": r["ok"], "inliers": r["num_inliers"], "error": r["error"],
               "seconds_by_step": r["seconds_by_step"]}
        if r["ok"]:
            T = np.array(r["T_world_from_cam"])
            e = T[:3, 3] - T_true[:3, 3]
            row.update(position_error_m=float(np.linalg.norm(e)), rotation_error_deg=rotation_error_deg(T[:3, :3], T_true[:3, :3]))
            if r["covariance"] is not None:
                C = colmap_centre_cov(T, r["covariance"])
                row.update(nees_position=nees(e, C), sigma_centre_m=np.sqrt(np.diag(C)).tolist())
        out.append(row)
    return {"setup_s": setup, "setup_s_by_step": model.setup_s, "points3D": len(model.xyz), "queries": out}


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("position_error_m") is not None]
    pick = lambda k: [r[k] for r in ok if r.get(k) is not None]  # noqa: E731
    med = lambda k: float(np.median(pick(k))) if pick(k) else None  # noqa: E731
    return {"seconds_median": float(np.median([r["seconds"] for r in rows])), "ok": len(ok), "of": len(rows),
            "position_error_m_median": med("position_error_m"), "rotation_error_deg_median": med("rotation_error_deg"),
            "nees_position_median": med("nees_position")}


def strecha(work: Path) -> list[dict]:
    folder = STRECHA / "images"
    cams = {k: read_strecha_camera(STRECHA / "gt_dense_cameras" / f"{k:04d}.jpg.camera") for k in range(11)}
    Kq, _, size = cams[0]
    out = []
    for q in (0, 5, 10):
        others = [k for k in range(11) if k != q]
        d = work / f"strecha{q:02d}"
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
        t0 = time.perf_counter()
        with Store(d / "db.sqlite") as store:
            camera = {"K": Kq.tolist(), "size_px": list(size), "dist": [0, 0, 0, 0, 0]}
            ingest(store, load_manifest(photo_set(d, camera, [(folder / f"{k:04d}.jpg", cams[k][1]) for k in others],
                                                  {"lat_deg": 46.519, "lon_deg": 6.566, "h_m": 400.0})))
            ingest_s = time.perf_counter() - t0
            png = (folder / f"{q:04d}.jpg").read_bytes()
            first = mri3d_query(store, png, cams[q][1], cams[q][0])
            again = mri3d_query(store, png, cams[q][1], cams[q][0])
        peer = colmap_run(d / "colmap", [{"path": str(folder / f"{k:04d}.jpg"), "K": cams[k][0],
                                          "T_world_from_cam": cams[k][1]} for k in others],
                          [{"path": str(folder / f"{q:04d}.jpg"), "K": cams[q][0]}], [cams[q][1]])
        c = peer["queries"][0]
        row = {"query": f"{q:04d}.jpg", "mri3d": {**{k: v for k, v in again.items() if k != "matched_images"},
                                                  "first_query_s": first["seconds"], "ingest_s": ingest_s},
               "colmap": {**c, "setup_s": peer["setup_s"]}}
        out.append(row)
        log(f"[strecha {q:04d}] mri3d {again.get('position_error_m', float('nan')) * 100:.2f} cm "
            f"{again.get('rotation_error_deg', float('nan')):.3f} deg {again['seconds']:.2f} s NEES "
            f"{again.get('nees_position', float('nan')):.2f} | colmap {c.get('position_error_m', float('nan')) * 100:.2f} cm "
            f"{c.get('rotation_error_deg', float('nan')):.3f} deg {c['seconds']:.2f} s NEES {c.get('nees_position', float('nan')):.2f}")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,100,1000,10000")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--work", default="/tmp/bench_reloc")
    parser.add_argument("--no-colmap", action="store_true")
    parser.add_argument("--no-strecha", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "relocalize.json"))
    args = parser.parse_args()
    t_start = time.perf_counter()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    views, queries = true_place(work, args.queries)
    base, ingest_s = base_database(work, views)
    n_base = len(views) + POOL_SCENES * POOL_VIEWS
    log(f"[bench] base database: {n_base} images ingested in {ingest_s:.1f} s ({ingest_s / n_base:.2f} s/image)")
    log(f"{'N':>6} {'p50 s':>7} {'p99 s':>7} {'first s':>8} {'idx MB/1k':>9} {'RSS+ MB':>8} {'DB MB/img':>9} "
        f"{'pos cm':>7} {'rot deg':>8} {'inl':>5} {'NEES':>6} {'x N=10':>6}")
    rows = []
    for n in (int(s) for s in args.sizes.split(",")):
        t0 = time.perf_counter()
        store = sized_database(work, base, n)
        build_s = time.perf_counter() - t0
        row = {**bench_size(store, n, queries, args.repeat), "build_s": build_s}
        row["p50_ratio_to_first_size"] = row["query_s_p50"] / (rows[0] if rows else row)["query_s_p50"]
        rows.append(row)
        retrieval._cache.pop(str(store.path), None)  # free this size's index before the next
        store.close()
        fmt = lambda v, s=1.0, f="7.2f": format(v * s, f) if v is not None else "   n/a"  # noqa: E731
        log(f"{n:>6} {row['query_s_p50']:7.3f} {row['query_s_p99']:7.3f} {row['first_query_s']:8.3f} "
            f"{row['index_mb_per_1000_images']:9.1f} {row['rss_growth_loading_index_mb']:8.1f} {row['db_mb_per_image']:9.3f} "
            f"{fmt(row['position_error_m_median'], 100)} {fmt(row['rotation_error_deg_median'], 1, '8.4f')} "
            f"{fmt(row['inliers_median'], 1, '5.0f')} {fmt(row['nees_position_median'], 1, '6.2f')} "
            f"{row['p50_ratio_to_first_size']:6.2f}")
    result = {"benchmark": "mri3d relocalisation: latency, memory and accuracy against the database size; COLMAP peer",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
                          "processor": platform.processor()},
              "setup": {"query_size_px": list(SIZE), "K": K.tolist(), "true_place_views": len(views),
                        "queries": len(queries), "repeat": args.repeat, "distractor_pool": n_base - len(views),
                        "base_ingest_s": ingest_s, "query_truth_T_enu_from_cam": [q[2].tolist() for q in queries]},
              "sizes": rows}
    notes = [f"The true place is {len(views)} synthetic views; distractors are {n_base - len(views)} renders of "
             f"{POOL_SCENES} other-seed scenes ingested normally, then REPLICATED by SQL row copies (image, pose, "
             "image_rtree, feature, landmark shifted with the pose, retrieval vector) 5-30 km away to reach N; the "
             "copies share the originals' image files and VLAD vectors (identical descriptors); index_for(store).size "
             "== N is checked.",
             "Query times: median and p99 over repeat x queries runs after one warm-up query (first_query_s, which "
             "includes building the FAISS index); with few samples p99 is close to the maximum.",
             "index_memory_bytes is RetrievalIndex.memory_bytes(); rss_growth_loading_index_mb is the VmRSS growth over "
             "the first query (index build plus the query's own allocations; transient copies freed to the allocator "
             "may or may not show).",
             "db_mb_per_image is the SQLite file only (the image files are not counted).",
             "NEES = e' C^-1 e on the position (3 dof, ~3 when the covariance is honest); mri3d: ENU block of "
             "covariance.matrix (also without its stored-poses part); COLMAP: camera-centre covariance propagated from "
             "pycolmap's cam_from_world covariance by 2000 samples. The synthetic stored poses are exact while "
             "mri3d is told they have 1 cm / 0.01 deg sigma, so its full NEES is expected below 3."]
    if not args.no_colmap:
        log("[bench] COLMAP peer on the true-place views (no distractors)")
        peer = colmap_run(work / "colmap", [{"path": str(p), "K": K, "T_world_from_cam": T} for p, T in views],
                          [{"path": str(p), "K": K} for p, _, _ in queries], [q[2] for q in queries])
        s = summary(peer["queries"])
        ratios = {str(r["images"]): s["seconds_median"] / r["query_s_p50"] for r in rows}
        result["colmap"] = {**peer, "summary": s, "colmap_s_over_mri3d_p50_s": ratios,
                            "stored": f"the {len(views)} true-place views only (no distractors)"}
        log(f"[colmap] {s['seconds_median']:.2f} s/photo, {s['ok']}/{s['of']} ok, pos "
            f"{(s['position_error_m_median'] or float('nan')) * 100:.2f} cm, rot {s['rotation_error_deg_median'] or float('nan'):.4f} deg, "
            f"NEES {s['nees_position_median'] or float('nan'):.2f}; COLMAP s / mri3d p50 s by N: "
            + ", ".join(f"{k}: {v:.1f}" for k, v in ratios.items()))
        notes.append("COLMAP (pycolmap, bench/colmap_peer.py) stores only the true-place views, not the distractors; "
                     "one run per query (its query is a database insert: extraction, matching against every stored image, "
                     "absolute pose), seconds include everything done for that photo.")
    if not args.no_strecha and STRECHA.is_dir():
        log("[bench] Strecha fountain-P11 leave-one-out")
        result["strecha"] = strecha(work)
        notes.append("Strecha: ingest the 10 other photos (true cameras), relocalise the left-out one with its true K; "
                     "mri3d seconds are the second query (the first, with the index build, is first_query_s).")
    result["total_runtime_s"] = time.perf_counter() - t_start
    result["notes"] = notes
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    log(f"[bench] total {result['total_runtime_s']:.0f} s -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
