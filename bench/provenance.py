"""What every benchmark JSON in bench/results/ carries: the machine, the date and the git commit it ran on.

    from provenance import provenance, write_result, shared_data
    write_result(path, {"benchmark": ..., **provenance(), ...})

``write_result`` OVERWRITES the file (temp file + rename): a result never merges with an older run's.
``shared_data(*parts)`` is ../shared/data/... beside the repository, or None when it is absent (a fresh
clone), so a section that needs it can say so and skip.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import sqlite3
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SHARED_DATA = ROOT.parent / "shared" / "data"
LIBRARIES = ("numpy", "opencv-python-headless", "opencv-python", "opencv-contrib-python-headless", "scipy",
             "faiss-cpu", "pyproj", "sqlite-utils", "gtsam", "laspy", "pycolmap", "mri3d")


def shared_data(*parts: str) -> Path | None:
    """../shared/data/<parts> if it exists, else None."""
    path = SHARED_DATA.joinpath(*parts)
    return path if path.exists() else None


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_info() -> dict:
    """The commit the benchmark ran on, and whether the work tree had uncommitted changes to tracked files."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"commit": _git("rev-parse", "HEAD"), "describe": _git("describe", "--always", "--dirty"),
            "dirty": None if status is None else bool(status)}


def machine() -> dict:
    versions = {}
    for name in LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    versions["sqlite"] = sqlite3.sqlite_version
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu_model": _cpu_model(), "cpu_count": os.cpu_count(),
            "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "python": platform.python_version(), "implementation": platform.python_implementation(),
            "platform": platform.platform(), "libraries": versions, "load_average_at_start": load}


def provenance() -> dict:
    """{"date": ISO UTC, "git": {...}, "machine": {...}, "command": argv} for the top of a result file."""
    return {"date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "git": git_info(),
            "machine": machine(), "command": [Path(sys.argv[0]).name, *sys.argv[1:]]}


def write_result(path: str | os.PathLike, result: dict) -> Path:
    """Write ``result`` as JSON to ``path``, replacing any older file whole (never merged)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(result, indent=1, default=_jsonable) + "\n")
    os.replace(tmp, path)
    return path


def _jsonable(value):
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:
        pass
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
