#!/usr/bin/env python
"""Ingest throughput, in stereo pairs per second, against the cost of just touching the same files.

Run from the repository root:  python bench/ingest.py [--pairs 60] [--repeat 3] [--out bench/results/ingest.json]

Datasets:
  kitti_size_synthetic  N pairs of 1242x375 colour PNGs (random texture at several scales plus pixel
                        noise: ~1 MB each, somewhat heavier than real KITTI colour frames), a
                        straight-line 10 Hz CSV trajectory with roll/pitch/yaw columns, KITTI-like rig.
  karlsruhe_real        the real Karlsruhe pairs (1344x372 gray): 40 from ../shared/data when
                        present, else the 10 bundled in fixtures/.

For each dataset and each of K repetitions (fresh database each time, in-process,
``load_manifest`` + ``ingest``, no progress bar):

  ingest_s             wall time of the ingest
  baseline_s           read + decode (cv2.imdecode) + sha256 of the same PNGs: the least any ingest does
  files_s              baseline plus writing each file into a content-addressed folder with
                       Store.put_file (temp file, fsync, rename, directory fsync): all but the SQL

Reported: medians, pairs/s, ingest/baseline ratio, the database's cost beyond the files per pair,
and one end-to-end CLI run (``mri3d ingest manifest``, includes interpreter start and imports).
Progress goes to stderr, the JSON to stdout and to --out.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import shutil
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from provenance import provenance, write_result  # noqa: E402

from mri3d.db.store import Store  # noqa: E402
from mri3d.ingest.drive import ingest  # noqa: E402
from mri3d.ingest.manifest import load_manifest  # noqa: E402

FIXTURES = ROOT / "fixtures"
KARLSRUHE_MANIFEST = FIXTURES / "karlsruhe" / "manifest.json"
SHARED_KARLSRUHE = ROOT.parent / "shared" / "data" / "karlsruhe_2010_03_09_drive_0023" / "2010_03_09_drive_0023"
GEOID_GRID = FIXTURES / "geoid" / "egm96_15_central_europe.gtx"
TARGET_PAIRS_PER_S = 10.0
KITTI_SIZE = (1242, 375)
# KITTI raw 2011_09_26 colour camera 02 (rectified P_rect_02), baseline ~0.54 m between cameras 02 and 03.
KITTI_K = [[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]]
KITTI_BASELINE_M = 0.5327
T_IMU_FROM_FORWARD_CAM = [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0, 0, 0, 1]]


def log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


# ---- inputs -------------------------------------------------------------------------


def texture(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """A (h, w, 3) uint8 random texture: blobs at several scales plus pixel noise."""
    w, h = size
    img = np.zeros((h, w, 3), np.float32)
    for scale, weight in ((32, 60.0), (8, 40.0), (2, 20.0)):
        small = rng.normal(0, 1, (h // scale + 1, w // scale + 1, 3)).astype(np.float32)
        img += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 6, img.shape).astype(np.float32)
    return np.clip(img + 128, 0, 255).astype(np.uint8)


def synthetic_manifest(folder: Path, n_pairs: int, seed: int = 1242) -> Path:
    """N KITTI-sized colour pairs at 10 Hz on a straight eastward line at 10 m/s, and their manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    t0 = 1317046800  # 2011-09-26, whole seconds (unix_utc)
    lat0, lon0, h0 = 49.0113, 8.4183, 160.0
    m_per_deg_lon = 111_320.0 * np.cos(np.radians(lat0))
    n_samples = n_pairs + 2  # samples at 0.0, 0.1, ... ; exposures half-way between them
    with open(folder / "trajectory.csv", "w") as fh:
        fh.write("time,lat,lon,h,roll,pitch,yaw\n")
        for k in range(n_samples):
            ns = k * 100_000_000
            fh.write(f"{t0 + ns // 10**9}.{ns % 10**9:09d},{lat0:.9f},{lon0 + 1.0 * k / m_per_deg_lon:.10f},"
                     f"{h0:.3f},0.0,0.0,0.0\n")
    pairs = []
    for k in range(n_pairs):
        names = []
        for side in ("left", "right"):
            path = folder / f"{side}_{k:04d}.png"
            if not path.exists():
                cv2.imwrite(str(path), texture(rng, KITTI_SIZE))
            names.append(path.name)
        ns = (k * 100_000_000) + 50_000_000
        pairs.append({"frame": f"{k:06d}", "time_s": f"{t0 + ns // 10**9}.{ns % 10**9:09d}",
                      "left": names[0], "right": names[1]})
        if k % 20 == 19:
            log(f"  wrote {k + 1}/{n_pairs} synthetic pairs")
    camera = {"size_px": list(KITTI_SIZE), "K": KITTI_K, "dist": [0, 0, 0, 0, 0], "rectified": True}
    manifest = {
        "format": "mri3d-manifest/1", "name": "bench_kitti_size", "time_scale": "unix_utc",
        "notes": ["Synthetic benchmark drive: random textures, straight line at 10 m/s."],
        "rig": {"name": "bench-kitti-like", "stereo": ["left", "right"], "cameras": {
            "left": {**camera, "T_imu_from_cam": T_IMU_FROM_FORWARD_CAM,
                     "sigma_lever_arm_m": [0.01, 0.01, 0.01], "sigma_boresight_deg": [0.05, 0.05, 0.05]},
            "right": {**camera, "T_left_from_cam": [[1, 0, 0, KITTI_BASELINE_M], [0, 1, 0, 0], [0, 0, 1, 0],
                                                    [0, 0, 0, 1]]}}},
        "trajectory": {"format": "csv", "path": "trajectory.csv", "delimiter": ",", "header": True,
                       "columns": {"time": "time", "lat_deg": "lat", "lon_deg": "lon", "h_m": "h",
                                   "roll_deg": "roll", "pitch_deg": "pitch", "yaw_deg": "yaw"},
                       "time_unit": "s", "height_datum": "ellipsoidal", "attitude": "columns",
                       "sigma_position_m": [0.05, 0.05, 0.1], "sigma_attitude_deg": [0.03, 0.03, 0.1]},
        "pairs": pairs,
    }
    path = folder / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1))
    return path


def karlsruhe_manifest(folder: Path) -> tuple[Path, str]:
    """The real Karlsruhe drive: the 40 pairs of ../shared when present, else the 10 bundled ones."""
    folder.mkdir(parents=True, exist_ok=True)
    if (SHARED_KARLSRUHE / "2010_03_09_drive_0023_Images").is_dir():
        from mri3d.sources.karlsruhe import manifest_from_sequence

        path = folder / "karlsruhe.json"
        path.write_text(json.dumps(manifest_from_sequence(SHARED_KARLSRUHE, path, geoid_grid=GEOID_GRID)))
        return path, "../shared/data/karlsruhe_2010_03_09_drive_0023"
    log("../shared/data/karlsruhe_2010_03_09_drive_0023 is not there (a fresh clone): karlsruhe_real uses the "
        "10 pairs bundled in fixtures/karlsruhe instead of the 40")
    return KARLSRUHE_MANIFEST, "fixtures/karlsruhe"


def image_files(manifest: Path) -> list[Path]:
    m = json.loads(manifest.read_text())
    base = manifest.parent.resolve()
    return [base / p[side] for p in m["pairs"] for side in ("left", "right")]


# ---- measurements -------------------------------------------------------------------


def touch_files(files: list[Path], store: Store | None = None) -> float:
    """Seconds to read, decode and hash every file (and, with a store, to write it into its folder)."""
    t0 = time.perf_counter()
    for f in files:
        data = f.read_bytes()
        pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert pixels is not None, f
        hashlib.sha256(data).hexdigest()
        if store is not None:
            store.put_file(data, f.suffix.lower())
    return time.perf_counter() - t0


def timed_ingest(manifest: Path, db: Path, n_expected: int, features: bool = True) -> float:
    t0 = time.perf_counter()
    with Store(db) as store:
        report = ingest(store, load_manifest(manifest), features=features)
    elapsed = time.perf_counter() - t0
    if report.stored != n_expected:
        raise SystemExit(f"ingest of {manifest} stored {report.stored} of {n_expected}: {report.summary()}")
    return elapsed


def clocked(fn, *args, **kwargs) -> tuple[float, float]:
    """(wall seconds, process CPU seconds of all threads) of one call. The CPU time depends much less on
    what else a shared machine is doing than the wall time."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn(*args, **kwargs)
    return time.perf_counter() - t0, time.process_time() - c0


def cli_run(manifest: Path, db: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "from mri3d.cli import main; main()", "ingest", "manifest",
                    str(manifest), "--db", str(db), "--json"], check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    return time.perf_counter() - t0


def bench_dataset(name: str, manifest: Path, work: Path, repeat: int, source: str) -> dict:
    files = image_files(manifest)
    n_pairs = len(files) // 2
    sizes = [f.stat().st_size for f in files]
    first = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
    log(f"{name}: {n_pairs} pairs, {first.shape[1]}x{first.shape[0]}"
        f"{'x' + str(first.shape[2]) if first.ndim == 3 else ' gray'}, {sum(sizes) / 2**20:.1f} MiB of PNG")
    touch_files(files)  # warm the page cache, so every measurement below starts alike
    ingest_s, baseline_s, files_s, plain_s = [], [], [], []
    cpu = {"ingest": [], "without_features": [], "baseline": [], "files_only": []}

    def measure(key, runs, fn, *args, **kwargs):
        wall, c = clocked(fn, *args, **kwargs)
        runs.append(wall)
        cpu[key].append(c)

    for r in range(repeat):
        measure("baseline", baseline_s, touch_files, files)
        with Store(work / f"{name}-files-{r}.sqlite") as store:
            measure("files_only", files_s, touch_files, files, store)
        measure("without_features", plain_s, timed_ingest, manifest, work / f"{name}-plain-{r}.sqlite", n_pairs,
                features=False)
        measure("ingest", ingest_s, timed_ingest, manifest, work / f"{name}-{r}.sqlite", n_pairs)
        log(f"  rep {r + 1}/{repeat}: ingest {ingest_s[-1]:.3f} s ({n_pairs / ingest_s[-1]:.1f} pairs/s), "
            f"without features {plain_s[-1]:.3f} s ({n_pairs / plain_s[-1]:.1f} pairs/s), "
            f"files only {files_s[-1]:.3f} s, baseline {baseline_s[-1]:.3f} s")
        for p in work.glob(f"{name}-*"):  # fresh database and image folder next time
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    cli_s = cli_run(manifest, work / f"{name}-cli.sqlite")
    log(f"  CLI end to end: {cli_s:.3f} s")
    med_i, med_b, med_f, med_p = (statistics.median(v) for v in (ingest_s, baseline_s, files_s, plain_s))
    cpu_med = {k: statistics.median(v) for k, v in cpu.items()}
    return {
        "source": source,
        "pairs": n_pairs,
        "image_size_px": [int(first.shape[1]), int(first.shape[0])],
        "channels": 1 if first.ndim == 2 else int(first.shape[2]),
        "mean_png_bytes": int(statistics.mean(sizes)),
        "repeat": repeat,
        "ingest_s": {"median": med_i, "runs": ingest_s},
        "baseline_read_decode_sha256_s": {"median": med_b, "runs": baseline_s},
        "files_only_s": {"median": med_f, "runs": files_s,
                         "what": "baseline + Store.put_file (write, fsync, rename, dir fsync) of every file"},
        "pairs_per_s": n_pairs / med_i,
        "without_features_s": {"median": med_p, "runs": plain_s,
                               "what": "ingest(features=False): the pair and its poses only (issue 2's target)"},
        "pairs_per_s_without_features": n_pairs / med_p,
        "feature_cost_ms_per_pair": 1e3 * (med_i - med_p) / n_pairs,
        "baseline_pairs_per_s": n_pairs / med_b,
        "ratio_ingest_to_baseline": med_i / med_b,
        "ratio_without_features_to_baseline": med_p / med_b,
        "db_cost_beyond_baseline_ms_per_pair": 1e3 * (med_p - med_b) / n_pairs,
        "sql_cost_beyond_file_writes_ms_per_pair": 1e3 * (med_p - med_f) / n_pairs,
        "costs_what": "db_cost_beyond_baseline and sql_cost_beyond_file_writes are of the ingest WITHOUT features "
                      "(the features are feature_cost_ms_per_pair): storing beyond touching the files, and the "
                      "rows and transactions beyond writing the files",
        "cpu_s": {"median": cpu_med, "runs": cpu,
                  "what": "process CPU time (all threads) of the same calls: less sensitive to the machine's load"},
        "cpu_ratio_ingest_to_baseline": cpu_med["ingest"] / cpu_med["baseline"],
        "cpu_ratio_without_features_to_baseline": cpu_med["without_features"] / cpu_med["baseline"],
        "cpu_feature_cost_ms_per_pair": 1e3 * (cpu_med["ingest"] - cpu_med["without_features"]) / n_pairs,
        "cli_end_to_end_s": cli_s,
        "cli_pairs_per_s": n_pairs / cli_s,
    }


def filesystem_of(path: Path) -> str | None:
    """The mount's file system type holding ``path`` (Linux /proc/mounts), e.g. ext4, overlay, tmpfs."""
    try:
        mounts = [line.split() for line in Path("/proc/mounts").read_text().splitlines()]
    except OSError:
        return None
    path = str(path.resolve())
    best = max((m for m in mounts if path == m[1] or path.startswith(m[1].rstrip("/") + "/")),
               key=lambda m: len(m[1]), default=None)
    return best[2] if best else None


def machine_info(work: Path, machine: dict) -> dict:
    """The common machine record (bench/provenance.py) plus what fsync cost depends on: the work directory's
    file system."""
    return {**machine, "machine": platform.machine(), "sqlite": sqlite3.sqlite_version, "opencv": cv2.__version__,
            "numpy": np.__version__, "workdir": str(work), "workdir_filesystem": filesystem_of(work)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=60, help="synthetic 1242x375 colour pairs (default 60)")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions per dataset, fresh DB each (default 3)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "ingest.json")
    ap.add_argument("--workdir", type=Path, default=None, help="where inputs and databases go (default: a temp dir)")
    ap.add_argument("--keep", action="store_true", help="keep the work directory")
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.repeat < 1:
        ap.error("--pairs and --repeat must be at least 1")
    meta = provenance()  # before the run: the load average it started under
    work = Path(tempfile.mkdtemp(prefix="mri3d-bench-", dir=args.workdir))
    log(f"work directory {work}")
    try:
        log(f"writing {args.pairs} synthetic {KITTI_SIZE[0]}x{KITTI_SIZE[1]} colour pairs")
        synth = synthetic_manifest(work / "synthetic", args.pairs)
        kar, kar_source = karlsruhe_manifest(work / "karlsruhe")
        results = {
            "kitti_size_synthetic": bench_dataset("kitti_size_synthetic", synth, work, args.repeat,
                                                  "synthetic, bench/ingest.py"),
            "karlsruhe_real": bench_dataset("karlsruhe_real", kar, work, args.repeat, kar_source),
        }
        pps = results["kitti_size_synthetic"]["pairs_per_s_without_features"]
        out = {
            "benchmark": "mri3d ingest throughput",
            **meta,
            "machine": machine_info(work, meta["machine"]),
            "options": {"pairs": args.pairs, "repeat": args.repeat},
            "method": ("in-process load_manifest + ingest into a fresh SQLite database per repetition; "
                       "median of the repetitions; baseline = read + cv2.imdecode + sha256 of the same files "
                       "in the same run; files_only adds Store.put_file of every file (no SQL)"),
            "target": {"pairs_per_s_min": TARGET_PAIRS_PER_S,
                       "applies_to": "kitti_size_synthetic (1242x375 colour), before feature extraction "
                                     "(ingest --no-features); with features SIFT and matching dominate",
                       "measured_pairs_per_s": pps, "met": pps >= TARGET_PAIRS_PER_S},
            "datasets": results,
        }
        print(json.dumps(out, indent=2))
        write_result(args.out, out)  # overwritten whole, never merged with an older run
        log(f"wrote {args.out}; {pps:.1f} pairs/s for 1242x375 colour pairs without features "
            f"(target >= {TARGET_PAIRS_PER_S:g}: {'met' if pps >= TARGET_PAIRS_PER_S else 'NOT met'})")
    finally:
        if args.keep:
            log(f"kept {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
