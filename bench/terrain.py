"""Terrain map build: pairs per second and accuracy against known surfaces, JSON out.

1. The 10 bundled real Karlsruhe pairs (1344x372): `build_terrain` time per pair (median of 5 runs) against
   the baseline of the dense disparity alone on the same pairs, measured in the same run.
2. The dense-matching floor (issue 16): build_terrain's CPU seconds against plain OpenCV StereoSGBM with
   its left-right check on the same pairs (``sgbm_floor_pair``), alternating, on the 10 bundled pairs and,
   when ../shared is there, the 40-pair drive; target <= 1.3x.
3. A synthetic KITTI-layout drive (tests/synthetic, 1242x375, real trajectory and calibration): point-to-surface
   distance of the map against the scene's true planes, median and 90th percentile by range.

Both use only files in the repository (no ../shared). A section that fails is recorded in the JSON with its
error and the other still runs (exit status 1 then); the JSON is overwritten whole, never merged.

    python bench/terrain.py [--out bench/results/terrain.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]

from provenance import provenance, write_result  # noqa: E402

from mri3d.db.store import Store  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.kitti import kitti_source  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402
from mri3d.sources.karlsruhe import CAMERA_HEIGHT_ABOVE_ROAD_M  # noqa: E402
from mri3d.terrain.maps import TerrainOptions, ValidityBox, build_terrain, pair_points, select_pairs  # noqa: E402
from mri3d.terrain.writers import read_ply  # noqa: E402


def karlsruhe(work: Path) -> dict:
    store = Store(work / "k.sqlite")
    ingest(store, load_manifest(ROOT / "fixtures" / "karlsruhe" / "manifest.json"))
    options = TerrainOptions(camera_height_m=CAMERA_HEIGHT_ABOVE_ROAD_M, min_spacing_m=0.0)
    runs, dense_only, runs_cpu, dense_cpu = [], [], [], []
    for k in range(5):  # alternating, so a change of load on the shared machine touches both alike
        t0, c0 = time.perf_counter(), time.process_time()
        report = build_terrain(store, "2010_03_09_drive_0023", work / f"k{k}.ply", options)
        runs.append(time.perf_counter() - t0)
        runs_cpu.append(time.process_time() - c0)
        used, _ = select_pairs(store, 1, 0.0)
        t0, c0 = time.perf_counter(), time.process_time()
        for pair in used:
            pair_points(store, pair, options)
        dense_only.append(time.perf_counter() - t0)
        dense_cpu.append(time.process_time() - c0)
    n = report["pairs_used"]
    return {"pairs": n, "points": report["points_written"], "dropped_by_box": report["points_dropped_by_box"],
            "repeat": len(runs), "build_s_median": float(np.median(runs)), "pairs_per_s": n / float(np.median(runs)),
            "dense_and_georeference_only_s_median": float(np.median(dense_only)),
            "ratio_build_to_dense": float(np.median(runs) / np.median(dense_only)),
            "build_cpu_s_median": float(np.median(runs_cpu)), "dense_cpu_s_median": float(np.median(dense_cpu)),
            "cpu_ratio_build_to_dense": float(np.median(runs_cpu) / np.median(dense_cpu)),
            "runs": {"build_s": runs, "dense_s": dense_only, "build_cpu_s": runs_cpu, "dense_cpu_s": dense_cpu},
            "what": "cpu = process CPU time of all threads; it depends much less than wall time on the machine's load"}


def sgbm_floor_pair(left_path: str, right_path: str, num_disparities: int = 128, block_size: int = 5) -> int:
    """Plain OpenCV on one stored (already rectified) pair: decode both images grey, StereoSGBM with the
    parameters of mri3d.vision.dense_stereo (3-way, P1 8 bs^2, P2 32 bs^2, uniqueness 10, speckle window 100
    and range 2 px inside the matcher), the right view's disparity by createRightMatcher, and the left-right
    check (|d_L(u) - d_R(u - d_L)| <= 1 px) in numpy; no padding, no points. Returns the valid count."""
    import cv2

    left, right = cv2.imread(left_path, cv2.IMREAD_GRAYSCALE), cv2.imread(right_path, cv2.IMREAD_GRAYSCALE)
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                    P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=-1,
                                    preFilterCap=63, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    d_left = matcher.compute(left, right).astype(np.float32) / 16.0
    d_right = -cv2.ximgproc.createRightMatcher(matcher).compute(right, left).astype(np.float32) / 16.0
    u = np.arange(left.shape[1], dtype=np.float32)[None, :]
    u_right = np.rint(u - d_left).astype(np.int64)
    inside = (d_left >= 0) & (u_right >= 0)
    back = np.take_along_axis(d_right, np.clip(u_right, 0, left.shape[1] - 1), axis=1)
    return int((inside & (back >= 0) & (np.abs(d_left - back) <= 1.0)).sum())


def sgbm_floor(work: Path, rounds: int = 5) -> dict:
    """build_terrain of the 10 bundled Karlsruhe pairs against the dense-matching floor (sgbm_floor_pair) of
    the same pairs, alternating, CPU seconds of all threads (issue 16: target <= 1.3x); and the 40-pair
    drive of ../shared when it is there."""
    from bench.ingest import karlsruhe_manifest
    from mri3d.terrain.maps import load_camera

    out = {}
    sets = [("bundled_10", ROOT / "fixtures" / "karlsruhe" / "manifest.json")]
    manifest, source = karlsruhe_manifest(work / "k40")
    if source == "../shared/data/karlsruhe_2010_03_09_drive_0023":
        sets.append(("shared_40", manifest))
    else:
        out["shared_40"] = {"skipped": "../shared/data/karlsruhe_2010_03_09_drive_0023 is not there"}
    for name, path in sets:
        store = Store(work / f"floor_{name}.sqlite")
        ingest(store, load_manifest(path), features=False)
        options = TerrainOptions(camera_height_m=CAMERA_HEIGHT_ABOVE_ROAD_M, min_spacing_m=0.0)
        used, _ = select_pairs(store, 1, 0.0)
        files = [(load_camera(store, p["left_image_id"]).path, load_camera(store, p["right_image_id"]).path)
                 for p in used]
        build_cpu, floor_cpu, build_wall, floor_wall = [], [], [], []
        for k in range(rounds):
            t0, c0 = time.perf_counter(), time.process_time()
            report = build_terrain(store, "2010_03_09_drive_0023", work / f"floor_{name}.ply", options)
            build_wall.append(time.perf_counter() - t0)
            build_cpu.append(time.process_time() - c0)
            t0, c0 = time.perf_counter(), time.process_time()
            floor_valid = sum(sgbm_floor_pair(a, b) for a, b in files)
            floor_wall.append(time.perf_counter() - t0)
            floor_cpu.append(time.process_time() - c0)
            print(f"[bench] terrain floor {name} round {k + 1}/{rounds}: build {build_cpu[-1]:.2f} CPU-s, "
                  f"floor {floor_cpu[-1]:.2f}", file=sys.stderr)
        valid = sum(r["valid"] for r in report["per_pair"])
        out[name] = {"pairs": len(used), "rounds": rounds, "points_written": report["points_written"],
                     "build_valid_disparities": valid, "floor_valid_disparities": floor_valid,
                     "build_cpu_s_median": float(np.median(build_cpu)),
                     "floor_cpu_s_median": float(np.median(floor_cpu)),
                     "cpu_ratio_build_to_floor": float(np.median(build_cpu) / np.median(floor_cpu)),
                     "build_wall_s_median": float(np.median(build_wall)),
                     "floor_wall_s_median": float(np.median(floor_wall)),
                     "runs": {"build_cpu_s": build_cpu, "floor_cpu_s": floor_cpu},
                     "meets_target_1_3": bool(np.median(build_cpu) / np.median(floor_cpu) <= 1.3)}
        store.close()
    return out


def synthetic(work: Path) -> dict:
    from conftest import GEOID_GRID

    from tests.synthetic.kitti_drive import write_synthetic_drive

    drive = write_synthetic_drive(work / "synth", ROOT / "fixtures" / "kitti" / "2011_09_26", GEOID_GRID.resolve(),
                                  n_frames=4)
    store = Store(work / "s.sqlite")
    ingest(store, kitti_source(drive.drive_dir, geoid_grid=GEOID_GRID))
    options = TerrainOptions(camera_height_m=1.65, box=ValidityBox(x_max_m=30.0, z_max_m=8.0), min_spacing_m=0.0)
    build_terrain(store, drive.drive_dir.name, work / "s.ply", options)
    _, body = read_ply(work / "s.ply")
    P = np.column_stack([body["x"], body["y"], body["z"]])
    d = np.stack([np.abs((P - s.origin) @ s.normal) for s in drive.scene.surfaces], axis=1).min(axis=1)
    centres = np.array([drive.T_enu_from_cam[2][k][:3, 3] for k in range(4)])
    rng = np.min(np.linalg.norm(P[:, None, :] - centres[None], axis=2), axis=1)
    rows = []
    for lo, hi in ((0, 5), (5, 10), (10, 15), (15, 20), (20, 30)):
        m = (rng >= lo) & (rng < hi)
        if m.sum():
            rows.append({"range_m": [lo, hi], "points": int(m.sum()), "median_m": float(np.median(d[m])),
                         "p90_m": float(np.percentile(d[m], 90))})
    return {"points": int(len(P)), "point_to_surface_by_range": rows}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "terrain.json"))
    args = parser.parse_args()
    result = {"benchmark": "mri3d terrain map build", **provenance(),
              "method": "karlsruhe_real: median of 5 build_terrain runs of the 10 bundled pairs (stride 2, no spacing "
                        "gate) against the dense disparity + georeferencing of the same pairs in the same run; "
                        "synthetic_truth: distance of every map point to the nearest true plane of the scene"}
    work = Path(tempfile.mkdtemp(prefix="mri3d-bench-terrain-"))
    failed = []
    try:
        for name, fn in (("sgbm_floor", sgbm_floor), ("karlsruhe_real", karlsruhe), ("synthetic_truth", synthetic)):
            try:
                result[name] = fn(work)
            except Exception as exc:  # noqa: BLE001 - one failing section must not lose the other
                traceback.print_exc()
                print(f"[bench] section {name} FAILED: {type(exc).__name__}: {exc}", file=sys.stderr)
                result[name] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
                failed.append(name)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    write_result(args.out, result)
    print(json.dumps(result, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
