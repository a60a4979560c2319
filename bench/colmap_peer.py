"""COLMAP (through pycolmap 4.x) as the peer of mri3d's relocalisation: localise new photos against stored
images whose poses are KNOWN, the way COLMAP users do it.

Setup (``build_model``, once per set of stored images):

1. A COLMAP database with the stored images: ``pycolmap.extract_features`` is run once per distinct K with
   ``CameraMode.SINGLE``, ``ImageReaderOptions(camera_model="PINHOLE", camera_params="fx,fy,cx+0.5,cy+0.5")``
   (so one COLMAP camera, with a trivial rig, per distinct K; COLMAP's reader writes cameras, rigs, frames
   and images) and SIFT options ``max_image_size`` / ``sift.max_num_features`` / ``num_threads``.
   COLMAP rescales the keypoints back to full-resolution pixel coordinates.
2. ``pycolmap.match_exhaustive`` among the stored images (SIFT brute force, ratio 0.8, cross check, then
   two-view geometric verification: the inlier matches go to the ``two_view_geometries`` table).
3. A ``pycolmap.Reconstruction`` with the database's cameras (``add_camera_with_trivial_rig``) and every
   stored image registered with its known pose (``add_image_with_trivial_frame(image, cam_from_world)``,
   with the image's database keypoints as its points2D), then ``pycolmap.triangulate_points`` (COLMAP's
   ``point_triangulator``: triangulation from the verified matches, track merging/completion and a bundle
   adjustment of the points only: poses and intrinsics stay fixed, ``refine_intrinsics=False``).

Per query (``localize``; ``seconds`` covers all of it):

1. The photo is added to the same database (unique name ``qNNNN_<name>``) with its own PINHOLE camera and
   its SIFT features extracted by ``pycolmap.extract_features(image_names=[name])`` (same options).
2. It is matched against ALL stored images (``pycolmap.match_image_pairs`` with a pairs file listing
   (query, stored) for every stored image; same matcher and geometric verification as the setup).
   The verified inlier matches (``Database.read_two_view_geometry(query, stored).inlier_matches``) are
   used, as COLMAP's own image registration does.
3. 2D-3D correspondences: for each verified match (query keypoint i, stored keypoint j) whose stored
   keypoint j belongs to a triangulated 3D point, (keypoint i, that point's xyz); duplicates of the same
   (i, point3D_id) pair from several stored images are kept once (as COLMAP's registration does).
4. ``pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, estimation_options,
   refinement_options, return_covariance=True)`` with the query's camera (P3P LO-RANSAC, max_error
   12 px = pycolmap's default; refinement with ``refine_focal_length=False``, ``refine_extra_params=False``).

Conventions:

- Pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), our K (OpenCV) at (0, 0). The COLMAP
  PINHOLE camera therefore gets cx + 0.5, cy + 0.5; COLMAP keypoints are used as they are with that camera
  (keypoints - 0.5 would be OpenCV pixels).
- Poses: COLMAP stores ``cam_from_world`` (Rigid3d, x_cam = R x_world + t); we take and return
  ``T_world_from_cam`` (4x4, camera = OpenCV axes x right, y down, z forward, the same as COLMAP's), so
  cam_from_world = inverse(T_world_from_cam) and T_world_from_cam = inverse(cam_from_world).
- ``covariance`` is returned exactly as pycolmap returns it: the 6x6 covariance of ``cam_from_world``
  (NOT of T_world_from_cam) in Ceres' tangent space, parameter order [rotation (axis-angle, rad, a
  left-multiplied perturbation: R_cam_from_world <- Exp(d) R, i.e. in the camera frame), translation
  (cam_from_world.translation, metres)]; the camera parameters (not refined) are not in it.

Leave-one-out test on Strecha fountain-P11 (store the other images, localise the left-out one):

    python bench/colmap_peer.py [--strecha DIR] [--queries 0,5,10] [--out bench/results/colmap_peer.json]

(a diagnostic of the peer alone; ``make bench`` runs it through bench/relocalize.py). Without pycolmap, or
without the Strecha data (../shared/data), it says so and exits 0.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

try:
    import pycolmap
except ImportError:  # optional (the `bench` extra): main() says so; relocalize.py checks before importing us
    pycolmap = None

ROOT = Path(__file__).resolve().parents[1]
STRECHA_DEFAULT = (ROOT.parent / "shared" / "data" / "strecha_fountain_P11" / "Benchmarking_Camera_Calibration_2008"
                   / "fountain-P11")


def _colmap_params(K) -> list[float]:
    K = np.asarray(K, dtype=float)
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5]


def _reader_options(K) -> pycolmap.ImageReaderOptions:
    opts = pycolmap.ImageReaderOptions()
    opts.camera_model = "PINHOLE"
    opts.camera_params = ",".join(repr(v) for v in _colmap_params(K))
    return opts


def _extraction_options(max_image_size: int, max_num_features: int, num_threads: int):
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = int(max_image_size)
    opts.sift.max_num_features = int(max_num_features)
    opts.num_threads = int(num_threads)
    opts.use_gpu = False
    return opts


def _matching_options(num_threads: int) -> pycolmap.FeatureMatchingOptions:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = int(num_threads)
    opts.use_gpu = False
    return opts


def _cam_from_world(T_world_from_cam) -> pycolmap.Rigid3d:
    T = np.asarray(T_world_from_cam, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    # project to SO(3): a rotation that is orthonormal only to ~1e-6 would be rejected or distorted
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R.T), -R.T @ t)


def _T_world_from_cam(cam_from_world: pycolmap.Rigid3d) -> np.ndarray:
    T = np.eye(4)
    T[:3, :4] = cam_from_world.inverse().matrix()
    return T


def _link(src: str | Path, dst: Path) -> None:
    if dst.exists() or dst.is_symlink():
        dst.unlink()
    try:
        os.symlink(os.path.abspath(src), dst)
    except OSError:
        shutil.copyfile(src, dst)


class ColmapModel:
    """The stored side: database, triangulated reconstruction and, per stored image, keypoint -> 3D point."""

    def __init__(self, work_dir: Path, db_path: Path, image_dir: Path, reconstruction, stored_ids: list[int],
                 point3D_of_kp: dict[int, np.ndarray], xyz: np.ndarray, options: dict, setup_s: dict):
        self.work_dir, self.db_path, self.image_dir = work_dir, db_path, image_dir
        self.reconstruction = reconstruction
        self.stored_ids = stored_ids          # database image ids of the stored images
        self.point3D_of_kp = point3D_of_kp    # image_id -> int64 array (row into xyz, -1 if none) per keypoint
        self.xyz = xyz                        # (P, 3) world coordinates of the 3D points
        self.options = options
        self.setup_s = setup_s
        self.num_queries = 0


def build_model(stored: list[dict], work_dir: str | Path, max_image_size: int = 1600,
                max_num_features: int = 8000, num_threads: int = 2, query_max_image_size: int | None = None,
                query_max_num_features: int | None = None) -> ColmapModel:
    """The stored side, SIFT at ``max_image_size`` / ``max_num_features``; the queries later use
    ``query_max_image_size`` / ``query_max_num_features`` (default: the same as the stored images)."""
    work_dir = Path(work_dir)
    if work_dir.exists():
        shutil.rmtree(work_dir)
    image_dir = work_dir / "images"
    image_dir.mkdir(parents=True)
    db_path = work_dir / "database.db"
    names = [f"s{i:04d}_{Path(s['path']).name}" for i, s in enumerate(stored)]
    for s, name in zip(stored, names):
        _link(s["path"], image_dir / name)
    extraction = _extraction_options(max_image_size, max_num_features, num_threads)

    # 1. extraction: one COLMAP camera per distinct K
    t0 = time.perf_counter()
    groups: dict[tuple, list[str]] = {}
    for s, name in zip(stored, names):
        groups.setdefault(tuple(np.round(_colmap_params(s["K"]), 9)), []).append(name)
    for group_names in groups.values():
        K = stored[names.index(group_names[0])]["K"]
        pycolmap.extract_features(db_path, image_dir, image_names=group_names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=_reader_options(K), extraction_options=extraction,
                                  device=pycolmap.Device.cpu)
    t1 = time.perf_counter()

    # 2. exhaustive matching + geometric verification among the stored images
    pycolmap.match_exhaustive(db_path, matching_options=_matching_options(num_threads), device=pycolmap.Device.cpu)
    t2 = time.perf_counter()

    # 3. reconstruction with the known poses, then triangulation
    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(db_path) as db:
        for cam in db.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        by_name = {im.name: im for im in db.read_all_images()}
        stored_ids = []
        for s, name in zip(stored, names):
            im_db = by_name[name]
            kps = db.read_keypoints(im_db.image_id)[:, :2].astype(np.float64)
            image = pycolmap.Image(name=name, keypoints=kps, camera_id=im_db.camera_id, image_id=im_db.image_id)
            rec.add_image_with_trivial_frame(image, _cam_from_world(s["T_world_from_cam"]))
            stored_ids.append(im_db.image_id)
    tri_options = pycolmap.IncrementalPipelineOptions()
    tri_options.num_threads = int(num_threads)
    rec = pycolmap.triangulate_points(rec, db_path, image_dir, work_dir / "sparse", clear_points=True,
                                      options=tri_options, refine_intrinsics=False)
    t3 = time.perf_counter()

    ids = sorted(rec.points3D.keys())
    row_of = {pid: r for r, pid in enumerate(ids)}
    xyz = np.array([rec.points3D[pid].xyz for pid in ids], dtype=np.float64).reshape(-1, 3)
    point3D_of_kp = {}
    for image_id in stored_ids:
        pts = rec.image(image_id).points2D
        point3D_of_kp[image_id] = np.array(
            [row_of[p.point3D_id] if p.has_point3D() else -1 for p in pts], dtype=np.int64)
    options = {"max_image_size": max_image_size, "max_num_features": max_num_features, "num_threads": num_threads,
               "query_max_image_size": int(query_max_image_size or max_image_size),
               "query_max_num_features": int(query_max_num_features or max_num_features)}
    setup_s = {"extract": t1 - t0, "match": t2 - t1, "triangulate": t3 - t2}
    return ColmapModel(work_dir, db_path, image_dir, rec, stored_ids, point3D_of_kp, xyz, options, setup_s)


def localize(model: ColmapModel, query: dict) -> dict:
    """Localise one photo {"path", "K"} against the stored model; see the module docstring for the steps."""
    out = {"path": str(query["path"]), "ok": False, "T_world_from_cam": None, "seconds": 0.0, "num_inliers": 0,
           "num_correspondences": 0, "covariance": None, "error": None, "seconds_by_step": {}}
    steps = out["seconds_by_step"]
    t0 = time.perf_counter()
    try:
        model.num_queries += 1
        name = f"q{model.num_queries:04d}_{Path(query['path']).name}"
        _link(query["path"], model.image_dir / name)
        opts = model.options
        pycolmap.extract_features(
            model.db_path, model.image_dir, image_names=[name], camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=_reader_options(query["K"]),
            extraction_options=_extraction_options(opts["query_max_image_size"], opts["query_max_num_features"],
                                                   opts["num_threads"]),
            device=pycolmap.Device.cpu)
        steps["extract"] = time.perf_counter() - t0
        with pycolmap.Database.open(model.db_path) as db:
            q = db.read_image_with_name(name)
            if q is None:
                raise RuntimeError("feature extraction did not add the query image")
            stored_names = [db.read_image(i).name for i in model.stored_ids]
        pairs_path = model.work_dir / f"pairs_{name}.txt"
        pairs_path.write_text("".join(f"{name} {s}\n" for s in stored_names))
        pycolmap.match_image_pairs(model.db_path, matching_options=_matching_options(opts["num_threads"]),
                                   pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
                                   device=pycolmap.Device.cpu)
        steps["match"] = time.perf_counter() - t0 - steps["extract"]
        t_gather = time.perf_counter()
        q_kp_idx, rows = [], []
        with pycolmap.Database.open(model.db_path) as db:
            camera = db.read_camera(q.camera_id)
            q_kps = db.read_keypoints(q.image_id)[:, :2].astype(np.float64)
            for sid in model.stored_ids:
                if not db.exists_two_view_geometry(q.image_id, sid):
                    continue
                m = np.asarray(db.read_two_view_geometry(q.image_id, sid).inlier_matches).reshape(-1, 2)
                if len(m) == 0:
                    continue
                r = model.point3D_of_kp[sid][m[:, 1]]
                keep = r >= 0
                q_kp_idx.append(m[keep, 0].astype(np.int64))
                rows.append(r[keep])
        if q_kp_idx:
            pairs = np.unique(np.stack([np.concatenate(q_kp_idx), np.concatenate(rows)], axis=1), axis=0)
        else:
            pairs = np.zeros((0, 2), dtype=np.int64)
        out["num_correspondences"] = len(pairs)
        if len(pairs) < 4:
            raise RuntimeError(f"only {len(pairs)} 2D-3D correspondences")
        points2D, points3D = q_kps[pairs[:, 0]], model.xyz[pairs[:, 1]]
        steps["gather"] = time.perf_counter() - t_gather
        t_pose = time.perf_counter()
        est = pycolmap.AbsolutePoseEstimationOptions()
        est.estimate_focal_length = False
        ref = pycolmap.AbsolutePoseRefinementOptions()
        ref.refine_focal_length = False
        ref.refine_extra_params = False
        res = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, est, ref, return_covariance=True)
        if res is None:
            raise RuntimeError("estimate_and_refine_absolute_pose failed")
        steps["pose"] = time.perf_counter() - t_pose
        out.update(ok=True, T_world_from_cam=_T_world_from_cam(res["cam_from_world"]).tolist(),
                   num_inliers=int(res["num_inliers"]),
                   covariance=None if res.get("covariance") is None else np.asarray(res["covariance"]).tolist())
    except Exception as exc:  # noqa: BLE001 - a failed query is a result, not a crash
        out["error"] = f"{type(exc).__name__}: {exc}"
    out["seconds"] = time.perf_counter() - t0
    return out


def colmap_relocalize(stored: list[dict], queries: list[dict], work_dir: str | Path, max_image_size: int = 1600,
                      max_num_features: int = 8000) -> dict:
    """stored: [{"path": str, "K": 3x3, "T_world_from_cam": 4x4}] (pinhole, no distortion);
    queries: [{"path": str, "K": 3x3}].
    Returns {"setup_s": {"extract": s, "match": s, "triangulate": s}, "points3D": int,
             "queries": [{"path":..., "ok": bool, "T_world_from_cam": 4x4 list or None, "seconds": float (everything
              done for this photo: its feature extraction, its matching against the stored images, 2D-3D gathering,
              estimate_and_refine_absolute_pose), "num_inliers": int, "covariance": 6x6 list or None (as pycolmap
              returns it, see the module docstring for its parameter order), "error": str or None}]}
    Each query also carries "num_correspondences" (2D-3D pairs given to RANSAC) and "seconds_by_step"
    ({"extract", "match", "gather", "pose"}: the parts of "seconds")."""
    model = build_model(stored, work_dir, max_image_size=max_image_size, max_num_features=max_num_features)
    return {"setup_s": dict(model.setup_s), "points3D": len(model.xyz),
            "queries": [localize(model, q) for q in queries]}


# ---------------------------------------------------------------------------------------------------------------
# Strecha fountain-P11 leave-one-out


def read_strecha_camera(path: str | Path) -> dict:
    rows = [[float(v) for v in line.split()] for line in Path(path).read_text().splitlines() if line.strip()]
    K = np.array(rows[0:3])
    R = np.array(rows[4:7])  # camera-to-world rotation
    U, _, Vt = np.linalg.svd(R)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    C = np.array(rows[7])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, C
    return {"K": K, "T_world_from_cam": T, "size": (int(rows[8][0]), int(rows[8][1])), "dist": rows[3]}


def pose_errors(T_est, T_gt) -> tuple[float, float]:
    T_est, T_gt = np.asarray(T_est), np.asarray(T_gt)
    dpos = float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))
    c = (np.trace(T_est[:3, :3].T @ T_gt[:3, :3]) - 1.0) / 2.0
    return dpos, float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--strecha", default=str(STRECHA_DEFAULT))
    parser.add_argument("--queries", default="0,5,10")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "colmap_peer.json"))
    parser.add_argument("--work", default="/tmp/colmap_peer/work")
    parser.add_argument("--max-image-size", type=int, default=1600)
    parser.add_argument("--max-num-features", type=int, default=8000)
    parser.add_argument("--no-half-pixel", action="store_true",
                        help="diagnostic: give COLMAP cx, cy WITHOUT the +0.5 shift, to see what the convention costs")
    args = parser.parse_args()
    if pycolmap is None:
        print("[bench] SKIP colmap_peer: pycolmap is not installed (pip install -e '.[bench]')", file=sys.stderr)
        return 0
    if not (Path(args.strecha) / "images").is_dir():
        print(f"[bench] SKIP colmap_peer: no Strecha fountain-P11 at {args.strecha} (needs ../shared/data)",
              file=sys.stderr)
        return 0
    if args.no_half_pixel:
        global _colmap_params
        _with_shift = _colmap_params
        _colmap_params = lambda K: [v - d for v, d in zip(_with_shift(K), (0.0, 0.0, 0.5, 0.5))]
    root = Path(args.strecha)
    images = sorted((root / "images").glob("*.jpg"))
    cams = [read_strecha_camera(root / "gt_dense_cameras" / f"{p.name}.camera") for p in images]
    results = []
    for q in [int(v) for v in args.queries.split(",")]:
        stored = [{"path": str(p), "K": c["K"], "T_world_from_cam": c["T_world_from_cam"]}
                  for i, (p, c) in enumerate(zip(images, cams)) if i != q]
        run = colmap_relocalize(stored, [{"path": str(images[q]), "K": cams[q]["K"]}], Path(args.work) / f"loo{q:02d}",
                                max_image_size=args.max_image_size, max_num_features=args.max_num_features)
        r = run["queries"][0]
        dpos = drot = None
        if r["ok"]:
            dpos, drot = pose_errors(r["T_world_from_cam"], cams[q]["T_world_from_cam"])
        print(f"query {images[q].name}: ok={r['ok']} pos_err={dpos} m rot_err={drot} deg inliers={r['num_inliers']}"
              f"/{r.get('num_correspondences')} seconds={r['seconds']:.2f} "
              f"({', '.join(f'{k}={v:.2f}' for k, v in r['seconds_by_step'].items())}) setup={run['setup_s']} "
              f"points3D={run['points3D']} error={r['error']}", file=sys.stderr)
        results.append({"query": images[q].name, "position_error_m": dpos, "rotation_error_deg": drot, **run})
    sys.path.insert(0, str(ROOT / "bench"))
    from provenance import provenance, write_result

    write_result(args.out, {"benchmark": "COLMAP peer alone: Strecha fountain-P11 leave-one-out", **provenance(),
                            "pycolmap": pycolmap.__version__, "options": vars(args), "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
