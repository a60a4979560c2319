"""How long a command-line call takes from the shell prompt to its answer (issue 16: under 0.5 s).

Each command runs as a user runs it (the installed ``mri3d`` script, a fresh interpreter every time) on the
10-pair demo database; the calls go round-robin (``--repeat`` rounds) so that a busy spell of the shared
machine hits every command alike. Reported per command: median and p90 wall seconds, median CPU seconds
(user + system of the child), and the ratio of the median wall to the bare interpreter's (``python -c pass``)
and to ``python -c "import numpy"`` measured in the same rounds. Target: ``mri3d --version`` and
``mri3d pairs`` under 0.5 s wall (median).

Run from the repository root; writes bench/results/cli_startup.json:

    python bench/cli_startup.py [--repeat 15] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.http_server import MRI3D, ingest_demo  # noqa: E402
from bench.provenance import RESULTS, provenance, write_result  # noqa: E402

TARGET_S = 0.5
TARGETED = ("mri3d --version", "mri3d pairs")


def commands(db: str, missing: str) -> dict[str, list[str]]:
    return {
        "python -c pass": [sys.executable, "-c", "pass"],
        "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
        "mri3d --version": [MRI3D, "--version"],
        "mri3d --help": [MRI3D, "--help"],
        "mri3d pairs": [MRI3D, "pairs", "--db", db],
        "mri3d images --json": [MRI3D, "images", "--db", db, "--json"],
        "mri3d pair 1": [MRI3D, "pair", "1", "--db", db],
        "mri3d pairs --db <typo>": [MRI3D, "pairs", "--db", missing],
    }


def timed(cmd: list[str]) -> tuple[float, float, int]:
    """(wall s, CPU s of the child, exit code) of one run."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    code = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False).returncode
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), code


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15, help="rounds over every command")
    parser.add_argument("--out", default=str(RESULTS / "cli_startup.json"))
    args = parser.parse_args()
    started = provenance()
    with tempfile.TemporaryDirectory(prefix="mri3d-cli-") as work:
        db = os.path.join(work, "demo.sqlite")
        print("cli_startup: ingesting the 10-pair demo", file=sys.stderr)
        ingest_demo(db)
        calls = commands(db, os.path.join(work, "no-such.sqlite"))
        samples: dict[str, list[tuple[float, float, int]]] = {name: [] for name in calls}
        for name, cmd in calls.items():  # one warm-up run each: the page cache, .pyc files
            timed(cmd)
        for k in range(args.repeat):
            for name, cmd in calls.items():
                samples[name].append(timed(cmd))
            print(f"cli_startup: round {k + 1}/{args.repeat}", file=sys.stderr)
    bare = float(np.median([s[0] for s in samples["python -c pass"]]))
    numpy_only = float(np.median([s[0] for s in samples["python -c 'import numpy'"]]))
    results = {}
    for name, runs in samples.items():
        wall = np.array([r[0] for r in runs])
        results[name] = {"runs": len(runs), "wall_s_p50": float(np.median(wall)),
                         "wall_s_p90": float(np.percentile(wall, 90)),
                         "cpu_s_p50": float(np.median([r[1] for r in runs])),
                         "exit_codes": sorted({r[2] for r in runs}),
                         "ratio_to_bare_python": float(np.median(wall)) / bare,
                         "ratio_to_python_import_numpy": float(np.median(wall)) / numpy_only}
    meets = {name: results[name]["wall_s_p50"] < TARGET_S for name in TARGETED}
    out = {"benchmark": "cli_startup", **started, "repeat": args.repeat, "target_wall_s_p50": TARGET_S,
           "commands": results, "meets_target": meets}
    write_result(args.out, out)
    for name, r in results.items():
        print(f"{name:28s} {r['wall_s_p50']:.3f} s wall (p90 {r['wall_s_p90']:.3f}), {r['cpu_s_p50']:.3f} CPU-s, "
              f"{r['ratio_to_bare_python']:.1f}x bare python, exit {r['exit_codes']}")
    print(f"targets (< {TARGET_S} s): {meets}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
