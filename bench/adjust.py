"""The bundle adjustment's cost against the drive's length: time, memory and factor counts.

Synthetic drives from ``tests/synthetic/bundle_scene.py`` (a stereo rig every 1.5 m along a path that
turns 90 degrees, 15 new landmarks per exposure each tracked over up to 6 exposures, GNSS/INS with a bias
and white noise, the mount 0.5 degrees off) are adjusted by ``mri3d.adjustment.bundle.adjust_drive``
with the navigation bias and the mount estimated, as ``mri3d adjust --calibrate boresight,lever-arm``
asks. For each size: the median wall and CPU time of ``--repeat`` runs (1 above 100 exposures) with and
without the landmark covariances (Marginals), seconds per 100 pairs and the growth against the previous
size (time ratio over size ratio: 1 is linear), the load average around the runs (the machine may be
shared: CPU seconds are the steadier measure), the peak traced Python memory and the process's peak
RSS (gtsam's C++ memory included, and the scene generator's: 1.4 GB of it at 1000 exposures; cumulative
over the sizes run so far), the number of factors, the
iterations, the rotation error before and after (the accuracy the time buys), and how far the default
stopping rule leaves the solution from a solve at ``relative_error_tol=1e-8`` (the old default), in
units of each result's own sigma. The baseline measured in the same run is building the factor
graph's inputs (the arrays' validation), so the ratio says what the solve costs. Run from the
repository root:

    python bench/adjust.py [--sizes 10,40,100,300,1000] [--repeat 3] [--out bench/results/adjust.json]

The target (issue 12): under 1 s per 100 pairs on 2 cores, growing no worse than linearly.
Where it stands (2026-12-17, bench/results/adjust.json at load ~2, and a run at load 12-15 whose CPU
seconds agree within the run-to-run noise of +-40 %): 0.5-1.2 s per 100 pairs from 10 to 1000 exposures
without the landmark covariances and 0.7-1.3 s with them, with no trend in size beyond that noise;
1000 exposures in 8 s (12 s with the landmark covariances). Before: 3.7 s per 100 pairs at 100 exposures,
6.9 s at 300, 1000 not done in 12 minutes (gtsam's optimizer copied the whole Values into every Python
navigation callback; see ``bundle._levenberg_marquardt``). Not done: the 1 s per 100 pairs with the
landmark covariances (one ``marginalCovariance`` call per landmark, 0.2 ms each) and reliably without
them; the LM's linear solve is now about half of each iteration.
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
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


def run_once(scene, landmark_covariances: bool, **options) -> tuple[float, float, object]:
    nav, rig, obs = inputs(scene)
    t0, c0 = time.perf_counter(), time.process_time()
    result = adjust_drive(nav, rig, obs, bias=BiasPrior([0.3] * 3, np.radians([0.2] * 3)),
                          mount=MountPrior(scene.sigma_lever_arm_m, scene.sigma_boresight_rad),
                          options=BundleOptions(landmark_covariances=landmark_covariances, **options))
    return time.perf_counter() - t0, time.process_time() - c0, result


def _sigmas(cov) -> np.ndarray:
    return np.sqrt(np.einsum("...ii->...i", cov))


def change_in_sigmas(r, ref) -> dict:
    """Max |r - ref| over each result's components in units of ref's sigma, and the largest relative
    change of a sigma. Poses (e, n, u, theta_e, theta_n, theta_u) as mri3d's covariance has them."""
    dtheta = rotation_vectors(np.einsum("nij,nkj->nik", r.T_enu_from_left[:, :3, :3], ref.T_enu_from_left[:, :3, :3]))
    d_pose = np.concatenate([r.T_enu_from_left[:, :3, 3] - ref.T_enu_from_left[:, :3, 3], dtheta], axis=1)
    out = {"relative_error_tol_reference": 1e-8, "iterations_reference": ref.iterations,
           "pose_max_change_sigma": float(np.abs(d_pose / _sigmas(ref.covariance)).max()),
           "pose_max_position_change_mm": float(1e3 * np.abs(d_pose[:, :3]).max()),
           "pose_sigma_max_relative_change": float(np.abs(_sigmas(r.covariance) / _sigmas(ref.covariance) - 1).max())}
    if ref.landmark_covariance is not None and r.landmark_covariance is not None:
        sl = _sigmas(ref.landmark_covariance)
        out["landmark_max_change_sigma"] = float(np.abs((r.landmarks_enu - ref.landmarks_enu) / sl).max())
        out["landmark_sigma_max_relative_change"] = float(np.abs(_sigmas(r.landmark_covariance) / sl - 1).max())
    for name, a, b in (("bias", r.bias, ref.bias), ("mount", r.mount, ref.mount)):
        va = np.r_[a.t_enu_m, a.theta_enu_rad] if name == "bias" else np.r_[a.delta_lever_arm_m, a.delta_boresight_rad]
        vb = np.r_[b.t_enu_m, b.theta_enu_rad] if name == "bias" else np.r_[b.delta_lever_arm_m, b.delta_boresight_rad]
        out[f"{name}_max_change_sigma"] = float(np.abs((va - vb) / np.sqrt(np.diag(b.covariance))).max())
    out["determined_same"] = r.determined == ref.determined
    return out


def rotation_vectors(R) -> np.ndarray:
    """(n, 3) axis-angle vectors of small rotations (n, 3, 3)."""
    v = 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.linalg.norm(v, axis=1, keepdims=True)
    c = 0.5 * (np.trace(R, axis1=1, axis2=2)[:, None] - 1)
    a = np.arctan2(s, c)
    return v * np.where(s > 0, a / np.maximum(s, 1e-300), 1.0)


def measure_size(n: int, repeat: int) -> dict:
    scene = make_bundle_scene(n, seed=n)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    for _ in range(repeat):
        inputs(scene)
    baseline_s = (time.perf_counter() - t0) / repeat
    rows, results = {}, {}
    for marginals in (False, True):
        walls, cpus, result = [], [], None
        for _ in range(repeat):
            wall, cpu, result = run_once(scene, marginals)
            walls.append(wall)
            cpus.append(cpu)
        key = "with_landmark_covariances" if marginals else "poses_only"
        results[key] = result
        rows[key] = {
            "wall_s_median": statistics.median(walls), "cpu_s_median": statistics.median(cpus), "wall_s": walls,
            "cpu_s": cpus, "seconds_per_100_pairs_wall": 100 * statistics.median(walls) / n,
            "seconds_per_100_pairs_cpu": 100 * statistics.median(cpus) / n,
            "iterations": result.iterations, "factor_counts": result.factor_counts}
    load_after = os.getloadavg()
    ref_wall, ref_cpu, ref = run_once(scene, True, relative_error_tol=1e-8)
    change = change_in_sigmas(results["with_landmark_covariances"], ref)
    change.update({"reference_wall_s": ref_wall, "reference_cpu_s": ref_cpu})
    tracemalloc.start()
    run_once(scene, False)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    result = results["poses_only"]
    before = rotation_error_deg(scene.G_enu_from_left, scene.T_enu_from_left)
    after = rotation_error_deg(result.T_enu_from_left, scene.T_enu_from_left)
    wall = rows["poses_only"]["wall_s_median"]
    return {"exposures": n, "landmarks": int(len(scene.landmarks_enu)), "observations": int(len(scene.uv_px)),
            **rows, "load_average_before": list(load_before), "load_average_after": list(load_after),
            "baseline_input_validation_s": baseline_s, "ratio_solve_to_baseline": wall / baseline_s,
            "seconds_per_100_exposures": 100 * wall / n, "peak_traced_python_mib": peak / 2**20,
            "peak_rss_mib_so_far": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rotation_error_deg_median_before": float(np.median(before)),
            "rotation_error_deg_median_after": float(np.median(after)),
            "change_vs_relative_error_tol_1e-8": change}


def add_growth(results: list) -> None:
    """Per size: time ratio to the previous size over the size ratio (1.0 = linear), wall and CPU."""
    for prev, row in itertools.pairwise(results):
        k = row["exposures"] / prev["exposures"]
        for mode in ("poses_only", "with_landmark_covariances"):
            for clock in ("wall", "cpu"):
                row[mode][f"growth_vs_{prev['exposures']}_{clock}"] = (
                    row[mode][f"{clock}_s_median"] / prev[mode][f"{clock}_s_median"] / k)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="10,40,100,300,1000")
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
        add_growth(results)
        p, q = row["poses_only"], row["with_landmark_covariances"]
        c = row["change_vs_relative_error_tol_1e-8"]
        print(f"[bench]   {row['observations']} observations, {p['factor_counts']}, {p['iterations']} iterations: "
              f"{p['wall_s_median']:.2f} s wall, {p['cpu_s_median']:.2f} s CPU ({p['seconds_per_100_pairs_cpu']:.2f} "
              f"CPU s per 100), with landmark covariances {q['wall_s_median']:.2f} s wall, {q['cpu_s_median']:.2f} s "
              f"CPU; load {row['load_average_before'][0]:.1f}; vs 1e-8: poses {c['pose_max_change_sigma']:.1e}, "
              f"landmarks {c.get('landmark_max_change_sigma', float('nan')):.1e} sigma; rotation error "
              f"{row['rotation_error_deg_median_before']:.3f} -> {row['rotation_error_deg_median_after']:.3f} deg",
              file=sys.stderr, flush=True)
        write_result(args.out, {"benchmark": "adjust", **provenance(), "command": sys.argv,
                                "target": "under 1 s per 100 pairs on 2 cores, no worse than linear",
                                "cpu_count": os.cpu_count(),
                                "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                                "sizes": results})
    if len(results) >= 2:
        a, b = results[0], results[-1]
        for clock in ("wall", "cpu"):
            growth = (b["poses_only"][f"{clock}_s_median"] / a["poses_only"][f"{clock}_s_median"]) / (b["exposures"] / a["exposures"])
            print(f"[bench] {clock} time grows {growth:.2f} x linear from {a['exposures']} to {b['exposures']} exposures",
                  file=sys.stderr)


if __name__ == "__main__":
    main()
