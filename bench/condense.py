"""The voxel condense of a large coloured cloud against Open3D's ``voxel_down_sample`` on the same points.

Issue 16's target: mri3d's ``VoxelGrid`` at most 0.2x Open3D's CPU seconds on 10 M coloured points at 10 cm,
with at most 1.5 GB of memory above the input, chunked. Each measurement is a child process (the same
interpreter for mri3d; a Python with Open3D for the peer) that loads the points from .npy files, then
reports its CPU seconds (user + system of its own thread pool), its wall seconds, the voxel count and its
peak resident memory above what it held once the input was loaded. The two run alternately for
``--rounds`` rounds and the medians are compared: the machine is shared, so only same-run ratios count. Both
children of a round are pinned to the same core, the core alternating between rounds, and the medians per
core are reported too: on this VM a process on core 0 spends up to 0.3 CPU-s more in the kernel on the same
page faults than on core 1 (measured with ``taskset``), which made unpinned runs bimodal.

Inputs (seeded, written to a temporary folder):
- ``drive``: 10 M points arriving pair by pair along a 400 m track (each pair sees 3-25 m ahead and +-12 m
  across, a gently rolling surface with 2 cm noise, random colours), in ENU metres near a frame origin;
- ``shuffled``: the same points in a random order (every chunk then spans the whole drive: the worst case
  for mri3d's chunking, which reduces each 2**20-point chunk on arrival);
- ``plane``: 2 M points on a flat plane (1 cm noise) at up = 0.00 m and at up = 0.05 m, to show where the
  two voxel counts part: mri3d's voxel edges are multiples of the voxel from the frame origin, Open3D's start
  half a voxel below each cloud's minimum.

Open3D: taken from this interpreter if it imports, else from ``--open3d-python``, else a virtual environment
``bench/.open3d-venv`` is made with ``pip install open3d-cpu plotly dash`` (its import needs the last two;
the project's own environment is not touched). Without it the peer is skipped and said so.

    python bench/condense.py [--points 10000000] [--rounds 4] [--voxel-m 0.1] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.provenance import RESULTS, provenance, write_result  # noqa: E402

TARGET_CPU_RATIO = 0.2
TARGET_MEMORY_GB = 1.5
OPEN3D_VENV = ROOT / "bench" / ".open3d-venv"


# ---- inputs -------------------------------------------------------------------------------


def drive_points(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pairs = 400
    per = n // pairs
    parts = []
    for k in range(pairs):
        ahead, across = rng.uniform(3, 25, per), rng.uniform(-12, 12, per)
        e = k * 1.0 + ahead
        up = 0.3 * np.sin(e / 7) + 0.2 * np.cos(across / 3) + rng.normal(0, 0.02, per) - 1.6
        parts.append(np.column_stack([e - 200.0, across + 3.0, up]))
    p = np.concatenate(parts)
    return p, rng.integers(0, 256, (len(p), 3), dtype=np.uint8)


def plane_points(n: int, up_m: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 200, n), rng.uniform(-10, 10, n), up_m + rng.normal(0, 0.01, n)])


# ---- children -----------------------------------------------------------------------------


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def child(kind: str, points: str, colours: str | None, voxel_m: float) -> dict:
    """Run in a child process: load, condense, report (the same JSON for both kinds)."""
    p = np.load(points)
    c = np.load(colours) if colours else np.zeros((len(p), 3), np.uint8)
    loaded = _rss_bytes()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    if kind == "mri3d":
        from mri3d.terrain.grid import VoxelGrid

        grid = VoxelGrid(voxel_m)
        grid.add(p, c)
        pos, rgb, count = grid.points()
        voxels, convert_s = len(count), 0.0
    else:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        cloud.colors = o3d.utility.Vector3dVector(c / 255.0)
        convert_s = time.process_time() - cpu0
        voxels = len(cloud.voxel_down_sample(voxel_m).points)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"kind": kind, "points": len(p), "voxels": int(voxels), "cpu_s": cpu, "wall_s": wall,
            "cpu_s_without_conversion": cpu - convert_s, "conversion_cpu_s": convert_s,
            "input_gb": (p.nbytes + c.nbytes) / 1e9, "peak_above_input_gb": (peak - loaded) / 1e9}


def run_child(python: str, kind: str, points: Path, colours: Path | None, voxel_m: float, core: int) -> dict:
    """The child's report, the child pinned to ``core``."""
    cmd = [python, str(Path(__file__).resolve()), "--child", kind, "--child-points", str(points),
           "--voxel-m", str(voxel_m)]
    if colours is not None:
        cmd += ["--child-colours", str(colours)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env,
                          preexec_fn=lambda: os.sched_setaffinity(0, {core}))
    if done.returncode:
        raise RuntimeError(f"{kind} child failed: {done.stderr[-2000:]}")
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "core": core}


# ---- Open3D --------------------------------------------------------------------------------


def open3d_python(given: str | None) -> tuple[str | None, str]:
    """(a Python that imports open3d, how it was found) or (None, why not)."""
    probe = "import open3d; print(open3d.__version__)"
    for python, how in ((given, "--open3d-python"), (sys.executable, "this interpreter"),
                        (str(OPEN3D_VENV / "bin" / "python"), str(OPEN3D_VENV.relative_to(ROOT)))):
        if python and Path(python).exists():
            done = subprocess.run([python, "-c", probe], capture_output=True, text=True, check=False)
            if done.returncode == 0:
                return python, f"{how}: open3d {done.stdout.strip()}"
    print(f"condense: making {OPEN3D_VENV} with open3d-cpu (once)", file=sys.stderr)
    made = subprocess.run([sys.executable, "-m", "venv", str(OPEN3D_VENV)], check=False)
    pip = [str(OPEN3D_VENV / "bin" / "python"), "-m", "pip", "install", "--quiet", "open3d-cpu", "plotly", "dash"]
    if made.returncode or subprocess.run(pip, check=False).returncode:
        return None, "open3d-cpu could not be installed"
    python = str(OPEN3D_VENV / "bin" / "python")
    done = subprocess.run([python, "-c", probe], capture_output=True, text=True, check=False)
    if done.returncode:
        return None, f"open3d does not import: {done.stderr[-300:]}"
    return python, f"{OPEN3D_VENV.relative_to(ROOT)}: open3d {done.stdout.strip()}"


# ---- the comparison ------------------------------------------------------------------------


def median_of(runs: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in runs]))


def compare(name: str, points: Path, colours: Path | None, voxel_m: float, rounds: int, peer: str | None) -> dict:
    runs: dict[str, list[dict]] = {"mri3d": [], "open3d": []}
    cores = sorted(os.sched_getaffinity(0))
    for k in range(rounds):
        core = cores[k % len(cores)]
        runs["mri3d"].append(run_child(sys.executable, "mri3d", points, colours, voxel_m, core))
        if peer:
            runs["open3d"].append(run_child(peer, "open3d", points, colours, voxel_m, core))
        print(f"condense {name}: round {k + 1}/{rounds} on core {core}: mri3d {runs['mri3d'][-1]['cpu_s']:.2f} CPU-s"
              + (f", open3d {runs['open3d'][-1]['cpu_s_without_conversion']:.2f}" if peer else ""), file=sys.stderr)
    out = {"points": runs["mri3d"][0]["points"], "voxel_m": voxel_m, "rounds": rounds,
           "input_gb": runs["mri3d"][0]["input_gb"],
           "mri3d": {"cpu_s_p50": median_of(runs["mri3d"], "cpu_s"), "wall_s_p50": median_of(runs["mri3d"], "wall_s"),
                     "peak_above_input_gb_max": max(r["peak_above_input_gb"] for r in runs["mri3d"]),
                     "voxels": runs["mri3d"][0]["voxels"], "cpu_s_runs": [r["cpu_s"] for r in runs["mri3d"]]}}
    if peer:
        o3d = runs["open3d"]
        out["open3d"] = {"voxel_down_sample_cpu_s_p50": median_of(o3d, "cpu_s_without_conversion"),
                         "with_numpy_conversion_cpu_s_p50": median_of(o3d, "cpu_s"),
                         "wall_s_p50": median_of(o3d, "wall_s"),
                         "peak_above_input_gb_max": max(r["peak_above_input_gb"] for r in o3d),
                         "voxels": o3d[0]["voxels"],
                         "cpu_s_runs": [r["cpu_s_without_conversion"] for r in o3d]}
        out["cpu_ratio_mri3d_over_open3d_voxel_down_sample"] = (out["mri3d"]["cpu_s_p50"]
                                                               / out["open3d"]["voxel_down_sample_cpu_s_p50"])
        out["cpu_ratio_mri3d_over_open3d_with_conversion"] = (out["mri3d"]["cpu_s_p50"]
                                                             / out["open3d"]["with_numpy_conversion_cpu_s_p50"])
        out["by_core"] = {}
        for core in sorted({r["core"] for r in runs["mri3d"]}):
            mine = [r for r in runs["mri3d"] if r["core"] == core]
            theirs = [r for r in o3d if r["core"] == core]
            out["by_core"][str(core)] = {
                "rounds": len(mine), "mri3d_cpu_s_p50": median_of(mine, "cpu_s"),
                "open3d_voxel_down_sample_cpu_s_p50": median_of(theirs, "cpu_s_without_conversion"),
                "cpu_ratio_mri3d_over_open3d_voxel_down_sample": (median_of(mine, "cpu_s")
                                                                  / median_of(theirs, "cpu_s_without_conversion"))}
    out["mri3d"]["cores"] = [r["core"] for r in runs["mri3d"]]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=10_000_000)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--voxel-m", type=float, default=0.1)
    parser.add_argument("--open3d-python", help="a Python with open3d (default: see the module docstring)")
    parser.add_argument("--sections", default="drive,shuffled,plane")
    parser.add_argument("--out", default=str(RESULTS / "condense.json"))
    parser.add_argument("--child", choices=["mri3d", "open3d"], help=argparse.SUPPRESS)
    parser.add_argument("--child-points", help=argparse.SUPPRESS)
    parser.add_argument("--child-colours", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.child_points, args.child_colours, args.voxel_m)))
        return 0
    started = provenance()
    peer, peer_how = open3d_python(args.open3d_python)
    if peer is None:
        print(f"SKIP open3d: {peer_how}", file=sys.stderr)
    sections = set(args.sections.split(","))
    result: dict = {"benchmark": "condense", **started, "open3d": peer_how,
                    "targets": {"cpu_ratio_max": TARGET_CPU_RATIO, "peak_above_input_gb_max": TARGET_MEMORY_GB}}
    with tempfile.TemporaryDirectory(prefix="mri3d-condense-") as work:
        work = Path(work)
        p, c = drive_points(args.points)
        np.save(work / "drive.npy", p)
        np.save(work / "drive_rgb.npy", c)
        if "shuffled" in sections:
            order = np.random.default_rng(2).permutation(len(p))
            np.save(work / "shuffled.npy", p[order])
            np.save(work / "shuffled_rgb.npy", c[order])
        del p, c
        for name in ("drive", "shuffled"):
            if name in sections:
                result[name] = compare(name, work / f"{name}.npy", work / f"{name}_rgb.npy", args.voxel_m,
                                       args.rounds, peer)
        if "plane" in sections:
            result["plane"] = {}
            for up in (0.0, 0.05):
                np.save(work / "plane.npy", plane_points(2_000_000, up))
                core = min(os.sched_getaffinity(0))
                mine = run_child(sys.executable, "mri3d", work / "plane.npy", None, args.voxel_m, core)
                theirs = run_child(peer, "open3d", work / "plane.npy", None, args.voxel_m, core) if peer else None
                result["plane"][f"up_{up:.2f}_m"] = {"points": mine["points"], "mri3d_voxels": mine["voxels"],
                                                     "open3d_voxels": theirs["voxels"] if theirs else None,
                                                     "columns_of_the_plane": round(200 * 20 / args.voxel_m ** 2)}
    drive = result.get("drive", {})
    if "cpu_ratio_mri3d_over_open3d_voxel_down_sample" in drive:
        result["meets_cpu_ratio"] = drive["cpu_ratio_mri3d_over_open3d_voxel_down_sample"] <= TARGET_CPU_RATIO
    if drive:
        result["meets_memory"] = drive["mri3d"]["peak_above_input_gb_max"] <= TARGET_MEMORY_GB
    write_result(args.out, result)
    print(json.dumps({k: v for k, v in result.items() if k not in ("machine", "git")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
