"""The bundle adjustment's cost against the drive's length: time, memory and factor counts.

Synthetic drives from ``tests/synthetic/bundle_scene.py`` (a stereo rig every 1.5 m along a path that
turns 90 degrees, 15 new landmarks per exposure each tracked over up to 6 exposures, GNSS/INS with a bias
and white noise, the mount 0.5 degrees off) are adjusted by ``mri3d.adjustment.bundle.adjust_drive``
with the navigation bias and the mount estimated, as ``mri3d adjust --calibrate boresight,lever-arm``
asks. For each size: the median wall and CPU time of ``--repeat`` runs with and without the landmark
covariances (Marginals), the peak traced Python memory, the number of factors, the iterations, and the
rotation error before and after (the accuracy the time buys). The baseline measured in the same run is
building the factor graph's inputs (the arrays' validation), so the ratio says what the solve costs.
Run from the repository root:

    python bench/adjust.py [--sizes 10,40,100,300] [--repeat 3] [--out bench/results/adjust.json]

(1,000 exposures did not finish in 12 minutes on 2026-12-17, so the default stops at 300.)

The target (issue 12): under 1 s per 100 pairs on 2 cores, growing no worse than linearly.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from provenance import provenance, write_result  # noqa: E402

from mri3d.adjustment.bundle import (  # noqa: E402
    BiasPrior,
    BundleOptions,
    MountPrior,
    Navigation,
    Observations,
    StereoRig,
    adjust_drive,
)
from tests.synthetic.bundle_scene import make_bundle_scene  # noqa: E402


def rotation_error_deg(T, T_true) -> np.ndarray:
    R = np.einsum("nij,nkj->nik", T[:, :3, :3], T_true[:, :3, :3])
    return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))


def inputs(scene):
    return (Navigation(scene.G_enu_from_left, scene.G_covariance, scene.T_imu_from_left_nominal),
            StereoRig(scene.K_left, scene.K_right, scene.T_left_from_right),
            Observations(scene.exposure, scene.camera, scene.landmark, scene.uv_px, scene.sigma_px))


def run_once(scene, landmark_covariances: bool) -> tuple[float, float, object]:
    nav, rig, obs = inputs(scene)
    t0, c0 = time.perf_counter(), time.process_time()
    result = adjust_drive(nav, rig, obs, bias=BiasPrior([0.3] * 3, np.radians([0.2] * 3)),
                          mount=MountPrior(scene.sigma_lever_arm_m, scene.sigma_boresight_rad),
                          options=BundleOptions(landmark_covariances=landmark_covariances))
    return time.perf_counter() - t0, time.process_time() - c0, result


def measure_size(n: int, repeat: int) -> dict:
    scene = make_bundle_scene(n, seed=n)
    t0 = time.perf_counter()
    for _ in range(repeat):
        inputs(scene)
    baseline_s = (time.perf_counter() - t0) / repeat
    rows = {}
    for marginals in (False, True):
        walls, cpus, result = [], [], None
        for _ in range(repeat):
            wall, cpu, result = run_once(scene, marginals)
            walls.append(wall)
            cpus.append(cpu)
        rows["with_landmark_covariances" if marginals else "poses_only"] = {
            "wall_s_median": statistics.median(walls), "cpu_s_median": statistics.median(cpus), "wall_s": walls,
            "iterations": result.iterations, "factor_counts": result.factor_counts}
    tracemalloc.start()
    run_once(scene, False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    before = rotation_error_deg(scene.G_enu_from_left, scene.T_enu_from_left)
    after = rotation_error_deg(result.T_enu_from_left, scene.T_enu_from_left)
    wall = rows["poses_only"]["wall_s_median"]
    return {"exposures": n, "landmarks": int(len(scene.landmarks_enu)), "observations": int(len(scene.uv_px)),
            **rows, "baseline_input_validation_s": baseline_s, "ratio_solve_to_baseline": wall / baseline_s,
            "seconds_per_100_exposures": 100 * wall / n, "peak_traced_python_mib": peak / 2**20,
            "rotation_error_deg_median_before": float(np.median(before)),
            "rotation_error_deg_median_after": float(np.median(after))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="10,40,100,300")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "adjust.json"))
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    results = []
    for n in sizes:
        repeat = args.repeat if n <= 100 else 1
        print(f"[bench] {n} exposures, {repeat} run(s) each ...", file=sys.stderr, flush=True)
        row = measure_size(n, repeat)
        results.append(row)
        p = row["poses_only"]
        print(f"[bench]   {row['observations']} observations, {p['factor_counts']}: {p['wall_s_median']:.2f} s "
              f"({row['seconds_per_100_exposures']:.2f} s per 100), with landmark covariances "
              f"{row['with_landmark_covariances']['wall_s_median']:.2f} s; rotation error "
              f"{row['rotation_error_deg_median_before']:.3f} -> {row['rotation_error_deg_median_after']:.3f} deg",
              file=sys.stderr, flush=True)
        write_result(args.out, {"benchmark": "adjust", **provenance(), "command": sys.argv,
                                "target": "under 1 s per 100 pairs on 2 cores, no worse than linear",
                                "sizes": results})
    if len(results) >= 2:
        a, b = results[0], results[-1]
        growth = (b["poses_only"]["wall_s_median"] / a["poses_only"]["wall_s_median"]) / (b["exposures"] / a["exposures"])
        print(f"[bench] time grows {growth:.2f} x linear from {a['exposures']} to {b['exposures']} exposures",
              file=sys.stderr)


if __name__ == "__main__":
    main()
