"""Crash safety on PostgreSQL: an ingest into a ``postgresql://`` database killed with SIGKILL at any moment
leaves a consistent database (the twin of tests/ingest/test_crash_safety.py, which explains the method).

The CLI ingests the 30-pair Karlsruhe manifest into a database on the session's throwaway cluster
(tests/pgcluster.py) with its files under ``--images-dir``; it is killed at exact points inside a pair's
transaction and at seeded random moments placed by progress (named image files). The server rolls back the
transaction of a connection that died. After every kill: every pair whole, every row's file present
(:func:`check_consistent_pg`); a final uninterrupted run completes each database with each pair once.
"""

from __future__ import annotations

import json
import random
import signal
import sys
import time
from pathlib import Path

import pytest
from test_crash_safety import (CLI, FAULT_PRELUDE, N_PAIRS, SEED, Watched, image_files, karlsruhe_manifest, named_files,
                               run_watched)

from tests.db.pg_consistency import check_consistent_pg
from tests.pgcluster import create_database

pytestmark = pytest.mark.slow  # minutes of real processes: `make test-slow` and CI run it, `make test` does not
N_KILLS = 10


class Target:
    """One database on the cluster and its image folder, named ``<fake>.sqlite.images`` so that the SQLite
    test's progress watchers (which look at ``<db>.images``) watch it: ``db`` is never created."""

    def __init__(self, cluster: str, folder: Path, name: str):
        self.url = create_database(cluster, name)
        self.db = folder / "db.sqlite"
        self.images = folder / "db.sqlite.images"

    def cmd(self, manifest: Path) -> list[str]:
        return CLI + ["ingest", "manifest", str(manifest), "--db", self.url, "--images-dir", str(self.images),
                      "--json"]

    def check(self) -> dict:
        return check_consistent_pg(self.url, self.images)


# Runs the CLI with one function wrapped so that the process SIGKILLs itself at its n-th call.
FAULT = FAULT_PRELUDE + """
from mri3d.db import pg_records
real_replace = os.replace
if point == "file_renamed":  # a blob file has its name, its rows are not written
    os.replace = after(real_replace)
elif point == "left_image_inserted":  # inside a pair's transaction: left image, pose, blob rows
    pg_records._insert_image = after(pg_records._insert_image)
elif point == "pair_row_inserted":  # all rows of a pair written, before COMMIT
    pg_records.insert_pair = after(pg_records.insert_pair)
else:
    raise SystemExit(f"unknown fault point {point}")
from mri3d.cli import main

main()
"""


@pytest.mark.parametrize("point, nth, pairs_after", [
    ("file_renamed", 8, 3),  # pair 4's right file is named; its rows never come
    ("left_image_inserted", 7, 3),
    ("pair_row_inserted", 4, 3),
])
def test_sigkill_at_exact_points(pg_cluster, tmp_path, point, nth, pairs_after):
    manifest = karlsruhe_manifest(tmp_path / "input")
    t = Target(pg_cluster, tmp_path / "db", f"exact_{point}")
    proc = run_watched([sys.executable, "-c", FAULT, point, str(nth), *t.cmd(manifest)[3:]], t.db)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert t.check()["pairs"] == pairs_after
    result = run_watched(t.cmd(manifest), t.db)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert (report["stored"], report["already_stored"]) == (N_PAIRS - pairs_after, pairs_after)
    assert t.check() == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}


def test_sigkill_at_random_moments_never_leaves_half_a_pair(pg_cluster, tmp_path):
    manifest = karlsruhe_manifest(tmp_path / "input")
    # calibrate: when a run names its first image file, and how long one more file takes after that
    cal = Target(pg_cluster, tmp_path / "calibrate", "calibrate")
    child = Watched(cal.cmd(manifest), cal.db)
    child.wait_until(lambda: named_files(cal.db) >= 1)
    t_first = time.perf_counter() - child.started
    t0 = time.perf_counter()
    code, _, err = child.finish()
    assert code == 0, err
    per_file = (time.perf_counter() - t0) / (2 * N_PAIRS - 1)
    assert cal.check() == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}

    rng = random.Random(SEED)
    targets = [Target(pg_cluster, tmp_path / "g0", "g0")]
    log = []
    for _ in range(N_KILLS):
        t = targets[-1]
        before = named_files(t.db)
        target = before + rng.randrange(max(1, 2 * N_PAIRS - before))
        extra = rng.random() * (t_first if target == before else per_file)
        child = Watched(t.cmd(manifest), t.db)
        if child.wait_until(lambda: named_files(t.db) >= target):
            reached = time.perf_counter()
            child.wait_until(lambda: time.perf_counter() - reached >= extra)
        child.kill()
        finished = child.proc.returncode == 0
        assert child.proc.returncode in (0, -signal.SIGKILL), child.err.decode()
        counts = t.check()
        log.append((target, round(extra, 3), "finished" if finished else "killed", counts["pairs"]))
        if counts["pairs"] == N_PAIRS:  # nothing left to interrupt: the next kill gets a fresh database
            g = len(targets)
            targets.append(Target(pg_cluster, tmp_path / f"g{g}", f"g{g}"))
    print(f"calibration: first file at {t_first:.2f} s, then {per_file:.3f} s a file; "
          "(target file, extra s, outcome, pairs after):", log)
    killed_mid_ingest = [e for e in log if e[2] == "killed" and 0 < e[3] < N_PAIRS]
    assert len(killed_mid_ingest) >= N_KILLS // 2, f"too few kills landed inside the ingest: {log}"
    for t in targets:  # every database, however it was interrupted, completes on a rerun: each pair once
        result = run_watched(t.cmd(manifest), t.db)
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        assert report["stored"] + report["already_stored"] == N_PAIRS and report["skipped"] == 0, report
        assert t.check() == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}, log
        assert len(image_files(t.images)) == 2 * N_PAIRS
