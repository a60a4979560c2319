"""Crash safety: an ingest killed with SIGKILL at any moment leaves a consistent database.

The CLI runs as a subprocess on a manifest of 30 distinct pairs (the 10 real
Karlsruhe pairs, each repeated under three times of the real trajectory, with
a per-pair tEXt chunk so every pair has its own image files and the store
really writes, fsyncs and renames files). It is killed at seeded random
moments inside the write phase; after every kill the database must be whole
(DESIGN.md "Storage": a pair is stored whole or not at all, rows never name a
missing file). A kill that comes after the run has finished starts a fresh
database, so the kills keep landing in ingests at every stage, also resumed
ones. A final uninterrupted run completes the drive with each pair once.

No step waits on a fixed clock: a child process is waited for as long as it shows progress (its output
grows, the database or its WAL changes, image files appear), and only STALL_S without any sign of life
fails the test. The random kills are placed by progress too (after a seeded random number of the run's
image files, plus a seeded fraction of the time one file takes), so under any load they land inside the
ingest.
"""

from __future__ import annotations

import hashlib
import json
import random
import signal
import sqlite3
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import pytest
from conftest import FIXTURES, KARLSRUHE_MANIFEST, absolute

INSDATA = FIXTURES / "karlsruhe" / "2010_03_09_drive_0023" / "2010_03_09_drive_0023_Images" / "insdata.txt"
SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif"}
pytestmark = pytest.mark.slow  # minutes of real processes: `make test-slow` and CI run it, `make test` does not
CLI = [sys.executable, "-c", "from mri3d.cli import main; main()"]
N_PAIRS = 30
N_KILLS = 16
SEED = 20240613
STALL_S = 600.0  # a child showing no progress at all for this long has hung: only then does the test fail


def png_with_text(data: bytes, text: str) -> bytes:
    """The same PNG with a tEXt chunk before IEND: same pixels, other bytes (and sha256)."""
    assert data[-12:-8] == b"\x00\x00\x00\x00" and data[-8:-4] == b"IEND"
    body = b"Comment\x00" + text.encode()
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body))
    return data[:-12] + chunk + data[-12:]


def karlsruhe_manifest(folder: Path, n_pairs: int = N_PAIRS, name: str | None = None,
                       distinct_files: bool = True) -> Path:
    """A manifest (absolute paths) of ``n_pairs`` pairs at the times of the first ``n_pairs`` INS rows.

    Pair k shows the real pair k % 10; with ``distinct_files`` its PNGs carry a
    tEXt chunk naming k, so no two pairs share a file.
    """
    m = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    rows = [line.split() for line in INSDATA.read_text().splitlines() if line.strip()]
    assert n_pairs <= len(rows)
    real = m["pairs"]
    folder.mkdir(parents=True, exist_ok=True)
    pairs = []
    for k in range(n_pairs):
        left, right = real[k % 10]["left"], real[k % 10]["right"]
        if distinct_files:
            paths = []
            for side, src in (("L", left), ("R", right)):
                dst = folder / f"{side}_{k:03d}.png"
                if not dst.exists():
                    dst.write_bytes(png_with_text(Path(src).read_bytes(), f"mri3d test pair {k} {side}"))
                paths.append(str(dst))
            left, right = paths
        ns = rows[k][0]  # exact: the decimal string of the INS row's nanoseconds
        pairs.append({"frame": f"{k:06d}", "time_s": f"{ns[:-9]}.{ns[-9:]}", "source_time": ns,
                      "left": left, "right": right})
    m["pairs"] = pairs
    if name is not None:
        m["name"] = name
    path = folder / f"manifest-{m['name']}-{n_pairs}.json"
    path.write_text(json.dumps(m))
    return path


def ingest_cmd(manifest: Path, db: Path) -> list[str]:
    return CLI + ["ingest", "manifest", str(manifest), "--db", str(db), "--json"]


def check_consistent(db: Path, stereo: bool = True) -> dict:
    """Every invariant a crash must not break; returns counts. Opens the file like any later reader would."""
    if not db.exists():
        return {"pairs": 0, "images": 0, "blobs": 0}  # killed before the database was created
    conn = sqlite3.connect(db, timeout=30)
    try:
        conn.row_factory = sqlite3.Row
        q = lambda sql, *p: conn.execute(sql, p).fetchall()  # noqa: E731
        assert [r[0] for r in q("PRAGMA integrity_check")] == ["ok"]
        if not q("SELECT name FROM sqlite_master WHERE type='table' AND name='pair'"):
            return {"pairs": 0, "images": 0, "blobs": 0}  # killed before the schema was committed
        assert [tuple(r) for r in q("PRAGMA foreign_key_check")] == []
        # every pair has both images, of its own drive, at its own time
        bad = q("""SELECT pair.id FROM pair LEFT JOIN image l ON l.id = pair.left_image_id
                   LEFT JOIN image r ON r.id = pair.right_image_id
                   WHERE l.id IS NULL OR r.id IS NULL OR l.drive_id != pair.drive_id OR r.drive_id != pair.drive_id
                      OR l.t_s != pair.t_s OR r.t_s != pair.t_s OR l.camera_id = r.camera_id""")
        assert not bad, f"pairs without both images: {[r[0] for r in bad]}"
        # every image has its pose (pointing back at it), its blob row and its R*Tree entry
        bad = q("""SELECT image.id FROM image LEFT JOIN pose ON pose.id = image.pose_id
                   LEFT JOIN blob ON blob.sha256 = image.blob_sha256 LEFT JOIN image_rtree t ON t.id = image.id
                   WHERE pose.id IS NULL OR pose.image_id != image.id OR blob.sha256 IS NULL OR t.id IS NULL""")
        assert not bad, f"images without pose, blob or index entry: {[r[0] for r in bad]}"
        assert q("SELECT id FROM pose WHERE image_id NOT IN (SELECT id FROM image)") == []
        assert q("SELECT id FROM image_rtree WHERE id NOT IN (SELECT id FROM image)") == []
        if stereo:
            orphans = q("""SELECT id FROM image WHERE id NOT IN (SELECT left_image_id FROM pair)
                           AND id NOT IN (SELECT right_image_id FROM pair)""")
            assert not orphans, f"images without their pair: {[r[0] for r in orphans]}"
        assert q("SELECT drive_id, t_s FROM pair GROUP BY drive_id, t_s HAVING count(*) > 1") == []
        # features, landmarks and retrieval vectors are written in the pair's transaction: all or none
        # (when the ingest stores them at all: `--no-features` leaves every image without)
        if q("SELECT name FROM sqlite_master WHERE type='table' AND name='retrieval'") and \
                q("SELECT image_id FROM feature LIMIT 1"):
            for table in ("feature", "landmark", "retrieval"):
                missing = q(f"SELECT id FROM image WHERE id NOT IN (SELECT image_id FROM {table})")
                assert not missing, f"images stored without their {table} row: {[r[0] for r in missing]}"
        # a drive row never exists without its trajectory (they are one transaction)
        assert q("""SELECT id FROM drive WHERE id NOT IN (SELECT drive_id FROM trajectory_sample)""") == []
        # every blob row's file is there, whole, under its own hash
        images_dir = db.with_name(db.name + ".images")
        blobs = q("SELECT sha256, size_bytes, media_type FROM blob")
        for b in blobs:
            f = images_dir / b["sha256"][:2] / f"{b['sha256']}{SUFFIXES[b['media_type']]}"
            assert f.is_file(), f"blob {b['sha256']} has no file"
            data = f.read_bytes()
            assert len(data) == b["size_bytes"], f"{f} is {len(data)} bytes, the row says {b['size_bytes']}"
            assert hashlib.sha256(data).hexdigest() == b["sha256"], f"{f} does not hash to its name"
        return {"pairs": q("SELECT count(*) FROM pair")[0][0], "images": q("SELECT count(*) FROM image")[0][0],
                "blobs": len(blobs)}
    finally:
        conn.close()


def image_files(folder: Path) -> list[Path]:
    """The files of an image folder that have their final name, but for the relocalisation index saved in its
    ``retrieval/`` folder (mri3d.relocalize.retrieval), which may hold only that index's two files."""
    saved = [p for p in (folder / "retrieval").glob("*") if not p.name.startswith(".tmp-")]
    assert sorted(p.suffix for p in saved) in ([], [".faiss", ".json"]), saved
    return [p for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".tmp-")
            and (folder / "retrieval") not in p.parents]


def named_files(db: Path) -> int:
    """Image files the store has given their final (hash) name so far; temporary files are not counted."""
    folder = db.with_name(db.name + ".images")
    try:
        return len(image_files(folder))
    except FileNotFoundError:
        return 0


def _disk_state(db: Path) -> tuple:
    """What changes on disk while an ingest makes progress: the database and WAL files, the image folder."""
    state = []
    for p in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-journal")):
        try:
            st = p.stat()
            state.append((st.st_size, st.st_mtime_ns))
        except FileNotFoundError:
            state.append(None)
    folder = db.with_name(db.name + ".images")
    try:
        state.append(sum(1 for _ in folder.rglob("*")))
    except FileNotFoundError:
        state.append(None)
    return tuple(state)


class Watched:
    """A child process whose progress is watched: its output (drained by threads) and the database on disk.

    ``wait_until(condition)`` returns when the condition holds or the child has ended; it fails the test
    only when nothing at all has changed for ``stall_s``: waiting is on progress, never on a fixed clock.
    """

    def __init__(self, cmd: list[str], db: Path, stall_s: float = STALL_S):
        self.db, self.stall_s = db, stall_s
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.out, self.err = bytearray(), bytearray()
        self._threads = [threading.Thread(target=self._drain, args=(pipe, buf), daemon=True)
                         for pipe, buf in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()
        self.started = time.perf_counter()

    @staticmethod
    def _drain(pipe, buf: bytearray) -> None:
        for chunk in iter(lambda: pipe.read1(65536), b""):
            buf.extend(chunk)
        pipe.close()

    def _state(self) -> tuple:
        return len(self.out), len(self.err), _disk_state(self.db)

    def wait_until(self, condition=lambda: False, poll_s: float = 0.01) -> bool:
        """True if ``condition()`` came true, False if the child ended first."""
        last, since = self._state(), time.perf_counter()
        while True:
            if condition():
                return True
            if self.proc.poll() is not None:
                return False
            now = self._state()
            if now != last:
                last, since = now, time.perf_counter()
            elif time.perf_counter() - since > self.stall_s:
                self.kill()
                pytest.fail(f"{self.proc.args[3:5]} showed no progress for {self.stall_s:.0f} s; stderr: "
                            f"{self.err.decode(errors='replace')[-2000:]}")
            time.sleep(poll_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.finish()

    def finish(self) -> tuple[int, str, str]:
        """(return code, stdout, stderr) once the child has ended; waits on its progress, not on a clock."""
        self.wait_until()
        self.proc.wait()
        for t in self._threads:
            t.join()
        return self.proc.returncode, self.out.decode(errors="replace"), self.err.decode(errors="replace")


def run_watched(cmd: list[str], db: Path) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, capture_output=True, text=True)``, waiting as long as the child makes progress."""
    code, out, err = Watched(cmd, db).finish()
    return subprocess.CompletedProcess(cmd, code, out, err)


def timed_run(manifest: Path, db: Path) -> tuple[float, float]:
    """(seconds until the first image file is named, seconds per named file after it) of one uninterrupted ingest."""
    child = Watched(ingest_cmd(manifest, db), db)
    child.wait_until(lambda: named_files(db) >= 1)
    t_first = time.perf_counter()
    code, out, err = child.finish()
    t_end = time.perf_counter()
    assert code == 0, err
    assert json.loads(out)["stored"] == N_PAIRS
    return t_first - child.started, (t_end - t_first) / (2 * N_PAIRS - 1)


# Runs the CLI with one function wrapped so that the process SIGKILLs itself at its n-th call.
FAULT_PRELUDE = """
import os, signal, sys
point, nth = sys.argv[1], int(sys.argv[2])
del sys.argv[1:3]
calls = [0]

def die_on_nth():
    calls[0] += 1
    if calls[0] == nth:
        os.kill(os.getpid(), signal.SIGKILL)

def after(fn):
    def wrapped(*a, **k):
        result = fn(*a, **k)
        die_on_nth()
        return result
    return wrapped
"""
"""The start of every FAULT script: die_on_nth() SIGKILLs the process at its nth call; after(fn) calls it after fn."""

FAULT = FAULT_PRELUDE + """
from mri3d.db import records
from sqlite_utils import Database
real_replace, real_execute = os.replace, Database.execute

def replace_dying_first(*a, **k):
    die_on_nth()
    return real_replace(*a, **k)

def execute(self, sql, *a, **k):
    result = real_execute(self, sql, *a, **k)
    if sql == "COMMIT":
        die_on_nth()
    return result

if point == "file_written":  # temp file written and fsynced, not yet renamed to its hash
    os.replace = replace_dying_first
elif point == "file_renamed":  # a blob file has its name, its rows are not written
    os.replace = after(real_replace)
elif point == "left_image_inserted":  # inside a pair's transaction: left image, pose, blob rows
    records._insert_image = after(records._insert_image)
elif point == "pair_row_inserted":  # all rows of a pair written, before COMMIT
    records.insert_pair = after(records.insert_pair)
elif point == "committed":  # right after a COMMIT
    Database.execute = execute
else:
    raise SystemExit(f"unknown fault point {point}")
from mri3d.cli import main

main()
"""


@pytest.mark.parametrize("point, nth, pairs_after", [
    ("file_written", 7, 3),  # the 7th file is pair 4's left image
    ("file_renamed", 8, 3),  # pair 4's right file is named; its rows never come
    ("left_image_inserted", 7, 3),
    ("pair_row_inserted", 4, 3),
    ("committed", 6, None),
])
def test_sigkill_at_exact_points(tmp_path, point, nth, pairs_after):
    """Deterministic kills at the points between which a pair could be torn, then a rerun completes it."""
    manifest = karlsruhe_manifest(tmp_path / "input")
    db = tmp_path / "db.sqlite"
    proc = run_watched([sys.executable, "-c", FAULT, point, str(nth), *ingest_cmd(manifest, db)[3:]], db)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    counts = check_consistent(db)
    if pairs_after is not None:
        assert counts["pairs"] == pairs_after
    assert 0 < counts["pairs"] < N_PAIRS
    result = run_watched(ingest_cmd(manifest, db), db)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert (report["stored"], report["already_stored"]) == (N_PAIRS - counts["pairs"], counts["pairs"])
    assert check_consistent(db) == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}


def test_sigkill_at_random_moments_never_leaves_half_a_pair(tmp_path):
    manifest = karlsruhe_manifest(tmp_path / "input")
    # calibrate: when a run names its first image file here, and how long one more file takes after that
    t_first, per_file = timed_run(manifest, tmp_path / "calibrate" / "db.sqlite")
    check_consistent(tmp_path / "calibrate" / "db.sqlite")
    rng = random.Random(SEED)
    generation, db = 0, tmp_path / "g0" / "db.sqlite"
    log = []
    for _ in range(N_KILLS):
        # a seeded random moment, placed by progress: after the target-th image file of this run is named
        # (0: during start-up, migration or the first pair's features), a seeded fraction of a file's time later
        before = named_files(db)
        # (every file may be named already when the last kill came after the last file but before its pair's
        # commit: then the next kill lands in the start-up or the remaining commit)
        target = before + rng.randrange(max(1, 2 * N_PAIRS - before))
        extra = rng.random() * (t_first if target == before else per_file)
        child = Watched(ingest_cmd(manifest, db), db)
        if child.wait_until(lambda: named_files(db) >= target and (target > before or db.exists())):
            reached = time.perf_counter()
            child.wait_until(lambda: time.perf_counter() - reached >= extra)
        child.kill()  # a no-op when it has already ended
        finished = child.proc.returncode == 0  # it may have ended just before the signal
        assert child.proc.returncode in (0, -signal.SIGKILL), child.err.decode()
        counts = check_consistent(db)
        log.append((target, round(extra, 3), "finished" if finished else "killed", counts["pairs"]))
        if counts["pairs"] == N_PAIRS:  # nothing left to interrupt here: the next kill gets a fresh database
            generation += 1
            db = tmp_path / f"g{generation}" / "db.sqlite"
    print(f"calibration: first file at {t_first:.2f} s, then {per_file:.3f} s a file; "
          "(target file, extra s, outcome, pairs after):", log)
    killed_mid_ingest = [e for e in log if e[2] == "killed" and 0 < e[3] < N_PAIRS]
    assert len(killed_mid_ingest) >= N_KILLS // 2, f"too few kills landed inside the ingest: {log}"
    # every database, however it was interrupted, completes on an uninterrupted rerun: each pair exactly once
    for g in range(generation + 1):
        db = tmp_path / f"g{g}" / "db.sqlite"
        result = run_watched(ingest_cmd(manifest, db), db)
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout)
        assert report["stored"] + report["already_stored"] == N_PAIRS and report["skipped"] == 0, report
        counts = check_consistent(db)
        assert counts == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}, (g, log)
        conn = sqlite3.connect(db)
        try:
            assert conn.execute("SELECT count(*) FROM drive").fetchone()[0] == 1
            assert conn.execute("SELECT count(DISTINCT t_s) FROM pair").fetchone()[0] == N_PAIRS
            assert conn.execute("SELECT count(DISTINCT blob_sha256) FROM image").fetchone()[0] == 2 * N_PAIRS
        finally:
            conn.close()
        # left-over temporary files of killed writes are allowed, but nothing else besides the 60 blobs (and
        # the saved relocalisation index)
        assert len(image_files(db.with_name(db.name + ".images"))) == 2 * N_PAIRS
