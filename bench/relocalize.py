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
distractors), in two configurations, each labelled in the JSON and the printed table:

- ``colmap_same_budget``: COLMAP at mri3d's image size and feature budget (stored images SIFT at most
  mri3d.vision.features.MAX_SIDE_PX px with MAX_FEATURES, the query at most mri3d.relocalize.query.QUERY_MAX_SIDE_PX px
  with QUERY_MAX_FEATURES: 1600 / 4000 and 1024 / 4000 when this was written);
- ``colmap_best``: COLMAP at its best, as its users run it for accuracy: full-size images, 8,000 features.

Both use COLMAP's own matching (exhaustive verified matching among the stored images; the query matched
against every stored image with geometric verification). mri3d runs once, at its default (which is its
best). Both methods' covariances are checked by NEES (position, 3 dof: ~3 when honest). A Strecha
fountain-P11 leave-one-out (queries 0, 5, 10) runs all three on real photos when ../shared/data holds the
data set; otherwise that section says so and is skipped. Without pycolmap (``pip install -e '.[bench]'``)
the COLMAP part says so and is skipped. Each section that fails is recorded in the JSON with its error and
the others go on; the JSON is rewritten (never merged with an older run) after every section.

All sizes are built and their indexes loaded first; the timed runs then go round robin (each query at
every size, then COLMAP's), so a change of load on a shared machine touches every size and method alike;
each query's process CPU time (all threads) is recorded beside its wall time.

    python bench/relocalize.py [--sizes 10,100,1000,10000] [--repeat 5] [--queries 5] [--colmap-repeat 1]
                               [--pool-scenes 40] [--no-strecha] [--strecha-queries 0,5,10]
                               [--colmap-configs same_budget,best] [--no-colmap]
                               [--work /tmp/bench_reloc] [--out bench/results/relocalize.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time
import traceback
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "relocalize"), str(ROOT / "bench")]
os.environ.setdefault("GLOG_minloglevel", "2")  # COLMAP's progress log

from provenance import provenance, shared_data, write_result  # noqa: E402
from test_relocalize import look, photo_set, read_strecha_camera, rotation_error_deg  # noqa: E402

from mri3d.catalog import project_frame  # noqa: E402
from mri3d.db.store import Store  # noqa: E402
from mri3d.errors import GeometryError  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.relocalize import retrieval  # noqa: E402
from mri3d.relocalize.query import QUERY_MAX_FEATURES, QUERY_MAX_SIDE_PX, relocalize  # noqa: E402
from mri3d.vision.features import MAX_FEATURES as STORED_MAX_FEATURES  # noqa: E402
from mri3d.vision.features import MAX_SIDE_PX as STORED_MAX_SIDE_PX  # noqa: E402
from tests.synthetic.scene import build_scene  # noqa: E402

SIZE = (1280, 960)
K = np.array([[960.0, 0, 639.5], [0, 960.0, 479.5], [0, 0, 1]])
CAMERA = {"K": K.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
POOL_SCENES, POOL_VIEWS = 40, 2
STRECHA_PARTS = ("strecha_fountain_P11", "Benchmarking_Camera_Calibration_2008", "fountain-P11")
STRECHA_SIZE = (3072, 2048)
COLMAP_BEST_FEATURES = 8000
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


def base_database(work: Path, views, pool_scenes: int = POOL_SCENES) -> tuple[Path, int]:
    """The true place and the distractor pool, ingested normally (one manifest, one project)."""
    images = list(views)
    for j in range(pool_scenes):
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


def _raw(path: Path):
    """A direct sqlite-utils connection to a database file: the bench builds its sized copies by editing the
    SQLite storage itself (bulk deletes and row copies that mri3d's Store interface deliberately lacks)."""
    from sqlite_utils import Database

    return Database(path)


def _one(db, sql: str, params=()) -> dict | None:
    return next(iter(db.query(sql, params)), None)


def sized_database(work: Path, base: Path, n: int) -> Store:
    """A copy of the base database holding exactly n images (surplus pool deleted, or pool replicated)."""
    path = work / f"db{n}.sqlite"
    for p in work.glob(f"db{n}.sqlite*"):
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    shutil.copyfile(base, path)
    os.symlink(base.with_name(base.name + ".images"), path.with_name(path.name + ".images"))
    store = Store(path)  # opened (and migrated) first: the copy is edited below in the current schema
    db = _raw(path)
    ids = [r["id"] for r in db.query("SELECT id FROM image ORDER BY id")]
    pool = [r["id"] for r in db.query("SELECT id FROM image WHERE source_path LIKE '%pool_%' ORDER BY id")]
    if n < len(ids):
        drop = ids[n:]
        assert not set(drop) - set(pool), "n is smaller than the true place"
        marks = ",".join("?" * len(drop))
        with db.conn:
            for table, col in (("feature", "image_id"), ("landmark", "image_id"), ("retrieval", "image_id"),
                               ("image_rtree", "id"), ("pose", "image_id"), ("image", "id")):
                db.execute(f"DELETE FROM {table} WHERE {col} IN ({marks})", drop)
        db.execute("VACUUM")
    elif n > len(ids):
        replicate(db, store, pool, n - len(ids))
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    return store


def replicate(db, store: Store, pool: list[int], count: int, batch: int = 2000) -> None:
    """``count`` copies of the pool images' rows under poses shifted by 5-30 km (one offset per pool copy),
    written through ``db``, a direct connection to ``store``'s file."""
    rows = {i: (_one(db, "SELECT * FROM image WHERE id = ?", [i]),
                _one(db, "SELECT pose.* FROM pose JOIN image ON image.pose_id = pose.id WHERE image.id = ?", [i]),
                _one(db, "SELECT * FROM landmark WHERE image_id = ?", [i])) for i in pool}
    frame = project_frame(store, _one(db, "SELECT project_id FROM drive")["project_id"])
    g = np.arange(count) // len(pool)
    offsets = np.column_stack([5000.0 + 2000.0 * (g % 12), -5000.0 - 2000.0 * (g // 12), np.zeros(count)])
    src = [pool[c % len(pool)] for c in range(count)]
    centres = np.array([np.array(json.loads(rows[s][1]["T_enu_from_cam"]))[:3, 3] for s in src]) + offsets
    geo = frame.geodetic_from_enu(centres)
    next_image = _one(db, "SELECT max(id) AS m FROM image")["m"] + 1
    next_pose = _one(db, "SELECT max(id) AS m FROM pose")["m"] + 1
    for start in range(0, count, batch):
        with db.conn:
            for c in range(start, min(count, start + batch)):
                img, pose, lm = rows[src[c]]
                new = next_image + c
                insert_moved_image(db, img, pose, new, next_pose + c, offsets[c], geo[c], 1e6 + new,
                                   f"replica of image {img['id']}", "bench replica")
                db.execute("INSERT INTO feature SELECT ?, count, keypoints, descriptors, max_side_px FROM feature "
                           "WHERE image_id = ?", [new, img["id"]])
                db.execute("INSERT INTO retrieval SELECT ?, vocabulary, dim, vector FROM retrieval WHERE image_id = ?",
                           [new, img["id"]])
                if lm is not None:
                    xyz = np.frombuffer(lm["xyz_enu"], "<f8").reshape(-1, 3) + offsets[c]
                    db.execute("INSERT INTO landmark VALUES (?,?,?,?,?)", [new, lm["count"], lm["keypoint_index"],
                                                                           xyz.astype("<f8").tobytes(), lm["covariance"]])


def insert_moved_image(db, img: dict, pose: dict, image_id: int, pose_id: int, offset_enu, geo, t_s: float,
                       source_path: str, note: str) -> None:
    """A copy of the image row ``img`` as ``image_id``, with a copy of its pose row ``pose`` as ``pose_id`` moved
    by ``offset_enu`` (m; ``geo`` its new lat, lon, h) and its R*Tree entry; no features, landmarks or vector."""
    T = np.array(json.loads(pose["T_enu_from_cam"]))
    T[:3, 3] += offset_enu
    lat, lon, h = geo
    db.execute("INSERT INTO image (id, drive_id, camera_id, blob_sha256, t_s, source_time, source_path, "
               "pose_id, lat_deg, lon_deg, h_m) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
               [image_id, img["drive_id"], img["camera_id"], img["blob_sha256"], t_s, img["source_time"],
                source_path, pose_id, lat, lon, h])
    db.execute("INSERT INTO pose (id, image_id, source, T_enu_from_cam, covariance, created_at, note) "
               "VALUES (?,?,?,?,?,?,?)", [pose_id, image_id, pose["source"], json.dumps(T.tolist()),
                                          pose["covariance"], pose["created_at"], note])
    db.execute("INSERT INTO image_rtree VALUES (?, ?, ?, ?, ?)", [image_id, lat, lat, lon, lon])


def nees(e, C) -> float:
    e = np.asarray(e, float)
    return float(e @ np.linalg.solve(np.asarray(C, float), e))


def mri3d_query(store: Store, png: bytes, T_true, K_true=K) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        r = relocalize(store, png, camera={"K": np.asarray(K_true).tolist(), "dist": [0, 0, 0, 0, 0]})
    except GeometryError as exc:
        return {"seconds": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, "refused": str(exc)}
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    e = np.array(r["position"]["enu_m"]) - T_true[:3, 3]
    return {"seconds": dt, "cpu_s": cpu, "position_error_m": float(np.linalg.norm(e)),
            "rotation_error_deg": rotation_error_deg(r["R_enu_from_cam"], T_true[:3, :3]),
            "inliers": r["inliers"], "nees_position": nees(e, np.array(r["covariance"]["matrix"])[:3, :3]),
            "nees_position_without_stored_poses": nees(e, _without_stored_poses(r)),
            "sigma_enu_m": r["sigma"]["enu_m"], "matched_images": [m["image_id"] for m in r["matched_images"]]}


def _without_stored_poses(r: dict) -> np.ndarray:
    """The reported position covariance less its stored-poses part (the true place's poses are exact here)."""
    return (np.array(r["covariance"]["matrix"]) - np.array(r["covariance_parts"]["stored_poses"]))[:3, :3]


def warm_up(store: Store, n: int, queries) -> dict:
    """The first query of a size (it builds the FAISS index from SQLite), the index's memory, RSS growth."""
    rss0 = rss_mb()
    first = mri3d_query(store, queries[0][1], queries[0][2])
    index = retrieval.index_for(store)
    rss1 = rss_mb()
    assert index.size == n, f"retrieval index holds {index.size} images, not {n}"
    return {"first_query_s": first["seconds"], "index_memory_bytes": index.memory_bytes(),
            "index_mb_per_1000_images": index.memory_bytes() / n * 1000 / 2**20,
            "rss_growth_loading_index_mb": rss1 - rss0, "rss_mb": rss1}


def size_stats(store: Store, n: int, runs: list[list[dict]], warm: dict) -> dict:
    """runs[q] = that query's timed runs at this size."""
    db = _raw(store.path)
    true_ids = {r["id"] for r in db.query("SELECT id FROM image WHERE source_path LIKE '%true_%'")}
    times = [r["seconds"] for q in runs for r in q]
    cpu = [r["cpu_s"] for q in runs for r in q]
    ok = [r for q in runs for r in q if "refused" not in r]
    med = lambda key: float(np.median([r[key] for r in ok])) if ok else None  # noqa: E731
    size_b = store.path.stat().st_size
    fb = _one(db, "SELECT total(length(keypoints) + length(descriptors)) AS b FROM feature")["b"]
    lb = _one(db, "SELECT total(length(keypoint_index) + length(xyz_enu) + length(covariance)) AS b FROM landmark")["b"]
    db.close()
    return {"images": n, "query_s_p50": float(np.median(times)), "query_s_p99": float(np.percentile(times, 99)),
            "query_s_mean": float(np.mean(times)), "query_cpu_s_p50": float(np.median(cpu)), "samples": len(times),
            **warm, "refusals": len(times) - len(ok), "position_error_m_median": med("position_error_m"),
            "position_error_m_max": max((r["position_error_m"] for r in ok), default=None),
            "rotation_error_deg_median": med("rotation_error_deg"), "inliers_median": med("inliers"),
            "nees_position_median": med("nees_position"),
            "nees_position_without_stored_poses_median": med("nees_position_without_stored_poses"),
            "db_bytes": size_b, "db_mb_per_image": size_b / n / 2**20, "feature_kb_per_image": fb / n / 1024,
            "landmark_kb_per_image": lb / n / 1024,
            "true_place_retrieved": float(np.mean([set(r["matched_images"]) <= true_ids for r in ok])) if ok else None,
            "per_query": [{"position_error_m": q[0].get("position_error_m"), "rotation_error_deg": q[0].get("rotation_error_deg"),
                           "inliers": q[0].get("inliers"), "refused": q[0].get("refused"),
                           "seconds": [r["seconds"] for r in q], "cpu_s": [r["cpu_s"] for r in q]} for q in runs]}


def colmap_centre_cov(T_world_from_cam, cov6, samples=2000, seed=0) -> np.ndarray:
    """Covariance of the camera centre C = -R' t from pycolmap's cam_from_world covariance [rot (left), t]."""
    R = np.asarray(T_world_from_cam)[:3, :3].T
    t = -R @ np.asarray(T_world_from_cam)[:3, 3]
    d = np.random.default_rng(seed).multivariate_normal(np.zeros(6), np.asarray(cov6), samples)
    C = np.array([-(cv2.Rodrigues(x[:3])[0] @ R).T @ (t + x[3:]) for x in d])
    return np.cov(C.T)


def colmap_available() -> str | None:
    """pycolmap's version, or None when it is not installed (the COLMAP part is then skipped)."""
    if importlib.util.find_spec("pycolmap") is None:
        return None
    import pycolmap

    return getattr(pycolmap, "__version__", "unknown")


def mri3d_budget() -> dict:
    return {"stored_max_side_px": STORED_MAX_SIDE_PX, "stored_max_features": STORED_MAX_FEATURES,
            "query_max_side_px": QUERY_MAX_SIDE_PX, "query_max_features": QUERY_MAX_FEATURES,
            "matching": "VLAD retrieval (FAISS), RootSIFT ratio + mutual matches against the landmarks of at most "
                        "6 retrieved stored poses (early stop after 3), PnP RANSAC per candidate, resection"}


def colmap_configs(longest_side_px: int, which: list[str]) -> dict[str, dict]:
    """The COLMAP configurations: at mri3d's budget, and at COLMAP's best (full size, 8,000 features)."""
    all_configs = {
        "same_budget": {
            "label": "COLMAP, same image size and feature budget as mri3d",
            "max_image_size": STORED_MAX_SIDE_PX, "max_num_features": STORED_MAX_FEATURES,
            "query_max_image_size": QUERY_MAX_SIDE_PX, "query_max_num_features": QUERY_MAX_FEATURES},
        "best": {
            "label": "COLMAP at its best (full-size images, 8,000 features)",
            "max_image_size": int(longest_side_px), "max_num_features": COLMAP_BEST_FEATURES,
            "query_max_image_size": int(longest_side_px), "query_max_num_features": COLMAP_BEST_FEATURES},
    }
    for cfg in all_configs.values():
        cfg["matching"] = ("exhaustive matching + two-view geometric verification among the stored images; the "
                           "query matched against EVERY stored image, verified; estimate_and_refine_absolute_pose")
    return {k: all_configs[k] for k in which}


def colmap_build(work: Path, stored: list[dict], config: dict):
    import colmap_peer

    t0 = time.perf_counter()
    model = colmap_peer.build_model(stored, work, max_image_size=config["max_image_size"],
                                    max_num_features=config["max_num_features"],
                                    query_max_image_size=config["query_max_image_size"],
                                    query_max_num_features=config["query_max_num_features"])
    return model, time.perf_counter() - t0


def colmap_query(model, q: dict, T_true) -> dict:
    import colmap_peer

    c0 = time.process_time()
    r = colmap_peer.localize(model, q)
    row = {"seconds": r["seconds"], "cpu_s": time.process_time() - c0, "ok": r["ok"], "inliers": r["num_inliers"],
           "error": r["error"], "seconds_by_step": r["seconds_by_step"]}
    if r["ok"]:
        T = np.array(r["T_world_from_cam"])
        e = T[:3, 3] - T_true[:3, 3]
        row.update(position_error_m=float(np.linalg.norm(e)), rotation_error_deg=rotation_error_deg(T[:3, :3], T_true[:3, :3]))
        if r["covariance"] is not None:
            C = colmap_centre_cov(T, r["covariance"])
            row.update(nees_position=nees(e, C), sigma_centre_m=np.sqrt(np.diag(C)).tolist())
    return row


def colmap_model_info(model, setup_s: float, config: dict) -> dict:
    return {"config": config, "setup_s": setup_s, "setup_s_by_step": model.setup_s, "points3D": len(model.xyz)}


def summary(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("position_error_m") is not None]
    pick = lambda k: [r[k] for r in ok if r.get(k) is not None]  # noqa: E731
    med = lambda k: float(np.median(pick(k))) if pick(k) else None  # noqa: E731
    return {"seconds_median": float(np.median([r["seconds"] for r in rows])),
            "cpu_s_median": float(np.median([r["cpu_s"] for r in rows])) if all("cpu_s" in r for r in rows) else None,
            "ok": len(ok), "of": len(rows),
            "position_error_m_median": med("position_error_m"), "rotation_error_deg_median": med("rotation_error_deg"),
            "nees_position_median": med("nees_position")}


def strecha(work: Path, root: Path, query_ids: list[int], configs: dict[str, dict]) -> list[dict]:
    folder = root / "images"
    cams = {k: read_strecha_camera(root / "gt_dense_cameras" / f"{k:04d}.jpg.camera") for k in range(11)}
    Kq, _, size = cams[0]
    out = []
    for q in query_ids:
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
        row = {"query": f"{q:04d}.jpg",
               "mri3d": {**{k: v for k, v in again.items() if k != "matched_images"},
                         "first_query_s": first["seconds"], "ingest_s": ingest_s, "budget": mri3d_budget()},
               "colmap": {}}
        msg = (f"[strecha {q:04d}] mri3d default: {again.get('position_error_m', float('nan')) * 1e3:.1f} mm "
               f"{again.get('rotation_error_deg', float('nan')):.3f} deg {again['seconds']:.2f} s "
               f"NEES {again.get('nees_position', float('nan')):.2f}")
        for key, cfg in configs.items():
            model, setup_s = colmap_build(d / f"colmap_{key}", [{"path": str(folder / f"{k:04d}.jpg"), "K": cams[k][0],
                                                                "T_world_from_cam": cams[k][1]} for k in others], cfg)
            c = colmap_query(model, {"path": str(folder / f"{q:04d}.jpg"), "K": cams[q][0]}, cams[q][1])
            row["colmap"][key] = {**c, **colmap_model_info(model, setup_s, cfg)}
            msg += (f" | {key}: {c.get('position_error_m', float('nan')) * 1e3:.1f} mm "
                    f"{c.get('rotation_error_deg', float('nan')):.3f} deg {c['seconds']:.2f} s "
                    f"NEES {c.get('nees_position', float('nan')):.2f}")
        out.append(row)
        log(msg)
    return out


def comparison_rows(result: dict) -> list[dict]:
    """One row per (case, method): which configuration it is, its budget, time per photo and errors."""
    rows = []
    b = mri3d_budget()

    def mri3d_row(case, seconds, cpu, pos, rot, nees_, ok, of, longest, note):
        rows.append({"case": case, "method": "mri3d", "configuration": "mri3d default (its best)",
                     "stored_px": min(b["stored_max_side_px"], longest), "stored_features": b["stored_max_features"],
                     "query_px": min(b["query_max_side_px"], longest), "query_features": b["query_max_features"],
                     "seconds_per_photo_median": seconds, "cpu_s_per_photo_median": cpu, "position_error_m_median": pos,
                     "rotation_error_deg_median": rot, "nees_position_median": nees_, "ok": ok, "of": of,
                     "note": note})

    def colmap_row(case, key, cfg, s, longest, note):
        rows.append({"case": case, "method": "COLMAP", "configuration": cfg["label"], "config_key": key,
                     "stored_px": min(cfg["max_image_size"], longest), "stored_features": cfg["max_num_features"],
                     "query_px": min(cfg["query_max_image_size"], longest),
                     "query_features": cfg["query_max_num_features"],
                     "seconds_per_photo_median": s["seconds_median"], "cpu_s_per_photo_median": s.get("cpu_s_median"),
                     "position_error_m_median": s["position_error_m_median"],
                     "rotation_error_deg_median": s["rotation_error_deg_median"],
                     "nees_position_median": s["nees_position_median"], "ok": s["ok"], "of": s["of"], "note": note})

    longest = max(SIZE)
    sizes = result.get("sizes") or []
    if sizes:
        for r in (sizes[0], sizes[-1]) if len(sizes) > 1 else (sizes[0],):
            mri3d_row(f"synthetic 1280x960, {r['images']} stored images", r["query_s_p50"], r.get("query_cpu_s_p50"),
                      r["position_error_m_median"], r["rotation_error_deg_median"], r["nees_position_median"],
                      r["samples"] - r["refusals"], r["samples"], longest,
                      "p50 of repeat x queries; stored poses declared 1 cm / 0.01 deg (exact in truth), so NEES < 3")
    for key, run in ((result.get("colmap") or {}).get("configs") or {}).items():
        colmap_row("synthetic 1280x960, the 7 true-place views", key, run["config"], run["summary"], longest,
                   "one run per query")
    for row in result.get("strecha") or []:
        m = row["mri3d"]
        ok = "position_error_m" in m
        mri3d_row(f"Strecha {row['query']}", m["seconds"], m.get("cpu_s"), m.get("position_error_m"),
                  m.get("rotation_error_deg"),
                  m.get("nees_position"), int(ok), 1, max(STRECHA_SIZE), "second query (first builds the index)")
        for key, c in row["colmap"].items():
            colmap_row(f"Strecha {row['query']}", key, c["config"], summary([c]), max(STRECHA_SIZE), "one run")
    return rows


def print_comparison(rows: list[dict]) -> None:
    fmt = lambda v, s=1.0, f=".2f": format(v * s, f) if v is not None else "n/a"  # noqa: E731
    log("")
    log(f"{'case':<44} {'method / configuration':<66} {'stored px/feat':>14} {'query px/feat':>13} "
        f"{'s/photo':>8} {'cpu s':>7} {'pos mm':>8} {'rot deg':>8} {'NEES':>7}")
    for r in rows:
        log(f"{r['case']:<44} {(r['method'] + ': ' + r['configuration'])[:66]:<66} "
            f"{str(r['stored_px']) + '/' + str(r['stored_features']):>14} "
            f"{str(r['query_px']) + '/' + str(r['query_features']):>13} {fmt(r['seconds_per_photo_median']):>8} {fmt(r['cpu_s_per_photo_median']):>7} "
            f"{fmt(r['position_error_m_median'], 1e3, '.2f'):>8} {fmt(r['rotation_error_deg_median'], 1, '.4f'):>8} "
            f"{fmt(r['nees_position_median']):>7}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="10,100,1000,10000", help="database sizes (images), comma-separated")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs of every mri3d query at every size")
    parser.add_argument("--colmap-repeat", type=int, default=1, help="timed runs of every COLMAP query")
    parser.add_argument("--pool-scenes", type=int, default=POOL_SCENES,
                        help=f"distractor scenes ingested ({POOL_VIEWS} views each) before replication (default "
                             f"{POOL_SCENES}; fewer for a quick run)")
    parser.add_argument("--queries", type=int, default=5)
    parser.add_argument("--work", default="/tmp/bench_reloc")
    parser.add_argument("--no-colmap", action="store_true")
    parser.add_argument("--colmap-configs", default="same_budget,best",
                        help="which COLMAP configurations: same_budget (mri3d's image size and feature budget), "
                             "best (full size, 8,000 features)")
    parser.add_argument("--no-strecha", action="store_true")
    parser.add_argument("--strecha-queries", default="0,5,10", help="Strecha photos left out, comma-separated")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "relocalize.json"))
    args = parser.parse_args()
    which = [c.strip() for c in args.colmap_configs.split(",") if c.strip()]
    if set(which) - {"same_budget", "best"}:
        parser.error("--colmap-configs takes same_budget and/or best")
    t_start = time.perf_counter()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    result = {"benchmark": "mri3d relocalisation: latency, memory and accuracy against the database size; COLMAP peer",
              **provenance(), "complete": False, "sections": {}, "mri3d_budget": mri3d_budget()}
    failed = []

    def save():
        result["total_runtime_s"] = time.perf_counter() - t_start
        write_result(args.out, result)

    def section(name, fn):
        t0 = time.perf_counter()
        try:
            fn()
            result["sections"].setdefault(name, {"status": "ran"})
        except Exception as exc:  # noqa: BLE001 - one failing section must not lose the others
            traceback.print_exc()
            log(f"[bench] section {name} FAILED: {type(exc).__name__}: {exc}; going on with the others")
            result["sections"][name] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
            failed.append(name)
        result["sections"][name]["seconds"] = time.perf_counter() - t0
        save()

    def skip(name, why):
        log(f"[bench] SKIP {name}: {why}")
        result["sections"][name] = {"status": "skipped", "reason": why}
        save()

    notes = ["Timed rounds interleave every size and both COLMAP configurations query by query, so a load "
             "change on the shared machine touches them alike; cpu_s is the process CPU time (all threads) of a "
             "query, less sensitive to other processes than the wall time.",
             f"The true place is 7 synthetic views; distractors are {args.pool_scenes * POOL_VIEWS} renders of "
             f"{args.pool_scenes} other-seed scenes ingested normally, then REPLICATED by SQL row copies (image, pose, "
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
             "mri3d is told they have 1 cm / 0.01 deg sigma, so its full NEES is expected below 3.",
             "mri3d runs once, at its default (which is also its best); COLMAP twice: 'same_budget' = mri3d's image "
             "size and feature budget (stored images at most mri3d.vision.features.MAX_SIDE_PX px with MAX_FEATURES, the "
             "query at most mri3d.relocalize.query.QUERY_MAX_SIDE_PX with QUERY_MAX_FEATURES), 'best' = full-size images "
             "with 8,000 features. Both COLMAP configurations use COLMAP's own exhaustive verified matching among "
             "the stored images and match the query against every stored image; mri3d matches at most 6 retrieved "
             "candidates. A px figure larger than the image means the full image."]
    state = {"stores": {}, "warm": {}, "models": {}}
    sizes = [int(v) for v in args.sizes.split(",")]
    version = None if args.no_colmap else colmap_available()
    configs = colmap_configs(max(SIZE), which)

    def setup_section():
        views, queries = true_place(work, args.queries)
        state["views"], state["queries"] = views, queries
        base, ingest_s = base_database(work, views, args.pool_scenes)
        n_base = len(views) + args.pool_scenes * POOL_VIEWS
        log(f"[bench] base database: {n_base} images ingested in {ingest_s:.1f} s ({ingest_s / n_base:.2f} s/image)")
        result["setup"] = {"query_size_px": list(SIZE), "K": K.tolist(), "true_place_views": len(views),
                           "queries": len(queries), "repeat": args.repeat, "colmap_repeat": args.colmap_repeat,
                           "distractor_pool": n_base - len(views), "base_ingest_s": ingest_s, "build_s": {},
                           "query_truth_T_enu_from_cam": [q[2].tolist() for q in queries]}
        for n in sizes:  # every size built and its index loaded first: the timed rounds below interleave them
            t0 = time.perf_counter()
            state["stores"][n] = sized_database(work, base, n)
            result["setup"]["build_s"][str(n)] = time.perf_counter() - t0
            state["warm"][n] = warm_up(state["stores"][n], n, queries)
            log(f"[bench] {n} images: built in {result['setup']['build_s'][str(n)]:.1f} s, first query "
                f"{state['warm'][n]['first_query_s']:.2f} s, index {state['warm'][n]['index_mb_per_1000_images']:.1f} "
                f"MB/1000 images, RSS +{state['warm'][n]['rss_growth_loading_index_mb']:.0f} MB")

    section("synthetic_setup", setup_section)
    if args.no_colmap:
        skip("colmap_synthetic", "--no-colmap")
    elif version is None:
        skip("colmap_synthetic", "pycolmap is not installed (pip install -e '.[bench]'); the COLMAP part is skipped")
    elif "views" not in state:
        skip("colmap_synthetic", "the synthetic setup did not produce its views")
    else:
        def colmap_setup():
            views = state["views"]
            result["colmap"] = {"pycolmap": version, "stored": f"the {len(views)} true-place views only (no distractors)",
                                "configs": {}}
            for key, cfg in configs.items():
                log(f"[bench] COLMAP model ({cfg['label']}) of the true-place views (no distractors)")
                model, setup_s = colmap_build(work / f"colmap_{key}",
                                              [{"path": str(p), "K": K, "T_world_from_cam": T} for p, T in views], cfg)
                state["models"][key] = model
                result["colmap"]["configs"][key] = colmap_model_info(model, setup_s, cfg)

        section("colmap_synthetic", colmap_setup)

    def timed_section():
        """Rounds of every query at every size, and COLMAP's, interleaved: a load change on the shared machine
        touches every size and method alike, so their ratios hold."""
        queries, stores, models = state["queries"], state["stores"], state["models"]
        runs = {n: [[] for _ in queries] for n in sizes}
        peer = {key: [] for key in models}
        for rep in range(max(args.repeat, args.colmap_repeat if models else 0)):
            for qi, (path, png, T) in enumerate(queries):
                if rep < args.repeat:
                    for n in sizes:
                        runs[n][qi].append(mri3d_query(stores[n], png, T))
                if rep < args.colmap_repeat:
                    for key, model in models.items():
                        peer[key].append(colmap_query(model, {"path": str(path), "K": K}, T))
            log(f"[bench] round {rep + 1}: " + ", ".join(
                f"N={n} {np.median([r['seconds'] for q in runs[n] for r in q]):.2f} s" for n in sizes if runs[n][0])
                + "".join(f", COLMAP {k} {np.median([r['seconds'] for r in v]):.2f} s" for k, v in peer.items() if v))
        result["sizes"] = rows = []
        log(f"{'N':>6} {'p50 s':>7} {'p99 s':>7} {'cpu s':>6} {'first s':>8} {'idx MB/1k':>9} {'RSS+ MB':>8} "
            f"{'DB MB/img':>9} {'pos cm':>7} {'rot deg':>8} {'inl':>5} {'NEES':>6} {'x N=10':>6}")
        for n in sizes:
            row = {**size_stats(stores[n], n, runs[n], state["warm"][n]), "build_s": result["setup"]["build_s"][str(n)]}
            row["p50_ratio_to_first_size"] = row["query_s_p50"] / (rows[0] if rows else row)["query_s_p50"]
            row["cpu_p50_ratio_to_first_size"] = row["query_cpu_s_p50"] / (rows[0] if rows else row)["query_cpu_s_p50"]
            rows.append(row)
            fmt = lambda v, s=1.0, f="7.2f": format(v * s, f) if v is not None else "   n/a"  # noqa: E731
            log(f"{n:>6} {row['query_s_p50']:7.3f} {row['query_s_p99']:7.3f} {row['query_cpu_s_p50']:6.2f} "
                f"{row['first_query_s']:8.3f} {row['index_mb_per_1000_images']:9.1f} "
                f"{row['rss_growth_loading_index_mb']:8.1f} {row['db_mb_per_image']:9.3f} "
                f"{fmt(row['position_error_m_median'], 100)} {fmt(row['rotation_error_deg_median'], 1, '8.4f')} "
                f"{fmt(row['inliers_median'], 1, '5.0f')} {fmt(row['nees_position_median'], 1, '6.2f')} "
                f"{row['p50_ratio_to_first_size']:6.2f}")
        for key, rows_k in peer.items():
            s = summary(rows_k)
            info = result["colmap"]["configs"][key]
            info.update(queries=rows_k, summary=s,
                        colmap_s_over_mri3d_p50_s={str(r["images"]): s["seconds_median"] / r["query_s_p50"] for r in rows},
                        colmap_cpu_s_over_mri3d_cpu_s_p50={str(r["images"]): s["cpu_s_median"] / r["query_cpu_s_p50"]
                                                           for r in rows})
            log(f"[colmap {key}] {s['seconds_median']:.2f} s/photo (cpu {s['cpu_s_median']:.2f} s), {s['ok']}/{s['of']} "
                f"ok, pos {(s['position_error_m_median'] or float('nan')) * 100:.2f} cm, rot "
                f"{s['rotation_error_deg_median'] or float('nan'):.4f} deg, NEES {s['nees_position_median'] or float('nan'):.2f}"
                "; COLMAP s / mri3d p50 s by N: "
                + ", ".join(f"{k}: {v:.1f}" for k, v in info["colmap_s_over_mri3d_p50_s"].items()))

    if "queries" in state and len(state["stores"]) == len(sizes):
        section("synthetic_timed", timed_section)
    else:
        skip("synthetic_timed", "the synthetic setup failed")
    for n, store in state["stores"].items():
        retrieval._cache.pop(str(store.path), None)
        store.close()
        for f in work.glob(f"db{n}.sqlite*"):  # the 10,000-image copy is gigabytes: drop it once measured
            f.unlink() if f.is_symlink() or not f.is_dir() else shutil.rmtree(f)
    strecha_root = shared_data(*STRECHA_PARTS)
    if args.no_strecha:
        skip("strecha", "--no-strecha")
    elif strecha_root is None:
        skip("strecha", f"needs ../shared/data/{'/'.join(STRECHA_PARTS)} (not in a fresh clone)")
    else:
        def strecha_section():
            log("[bench] Strecha fountain-P11 leave-one-out")
            result["strecha"] = []
            cfgs = {} if (args.no_colmap or version is None) else colmap_configs(max(STRECHA_SIZE), which)
            result["strecha"] = strecha(work, strecha_root, [int(v) for v in args.strecha_queries.split(",")], cfgs)

        section("strecha", strecha_section)
        notes.append("Strecha: ingest the 10 other photos (true cameras), relocalise the left-out one with its true K; "
                     "mri3d seconds are the second query (the first, with the index build, is first_query_s); "
                     "COLMAP one run per configuration.")
    result["comparison"] = comparison_rows(result)
    print_comparison(result["comparison"])
    result["notes"] = notes
    result["complete"] = True
    result["failed_sections"] = failed
    save()
    log(f"[bench] total {result['total_runtime_s']:.0f} s -> {args.out}"
        + (f"; FAILED sections: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
