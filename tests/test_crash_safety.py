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
import time
import zlib
from pathlib import Path

import pytest

from conftest import FIXTURES, KARLSRUHE_MANIFEST
from test_manifest import absolute

INSDATA = FIXTURES / "karlsruhe" / "2010_03_09_drive_0023" / "2010_03_09_drive_0023_Images" / "insdata.txt"
SUFFIXES = {"image/png": ".png", "image/jpeg": ".jpg", "image/tiff": ".tif"}
CLI = [sys.executable, "-c", "from mri3d.cli import main; main()"]
N_PAIRS = 30
N_KILLS = 16
SEED = 20240613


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


def timed_run(manifest: Path, db: Path) -> tuple[float, float]:
    """(seconds until the database file appears, seconds until the run ends) of one uninterrupted ingest."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(ingest_cmd(manifest, db), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t_open = None
    while proc.poll() is None:
        if t_open is None and db.exists():
            t_open = time.perf_counter() - t0
        time.sleep(0.002)
    t_end = time.perf_counter() - t0
    out, err = proc.communicate()
    assert proc.returncode == 0, err.decode()
    assert json.loads(out)["stored"] == N_PAIRS
    return (t_open if t_open is not None else 0.0), t_end


# Runs the CLI with one function wrapped so that the process SIGKILLs itself at its n-th call.
FAULT = """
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

from db import records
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
    proc = subprocess.run([sys.executable, "-c", FAULT, point, str(nth), *ingest_cmd(manifest, db)[3:]],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    counts = check_consistent(db)
    if pairs_after is not None:
        assert counts["pairs"] == pairs_after
    assert 0 < counts["pairs"] < N_PAIRS
    result = subprocess.run(ingest_cmd(manifest, db), capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert (report["stored"], report["already_stored"]) == (N_PAIRS - counts["pairs"], counts["pairs"])
    assert check_consistent(db) == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}


def test_sigkill_at_random_moments_never_leaves_half_a_pair(tmp_path):
    manifest = karlsruhe_manifest(tmp_path / "input")
    # calibrate: how long a run takes here, and when it starts touching the database
    t_open, t_end = timed_run(manifest, tmp_path / "calibrate" / "db.sqlite")
    check_consistent(tmp_path / "calibrate" / "db.sqlite")
    rng = random.Random(SEED)
    # mostly inside the write phase, some during start-up and migration
    delays = sorted(rng.uniform(0.8 * t_open, 1.05 * t_end) for _ in range(N_KILLS))
    rng.shuffle(delays)
    generation, db = 0, tmp_path / "g0" / "db.sqlite"
    log = []
    for delay in delays:
        proc = subprocess.Popen(ingest_cmd(manifest, db), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        err = proc.stderr.read().decode()
        proc.stderr.close()
        finished = proc.returncode == 0  # it may have ended just before the signal
        assert proc.returncode in (0, -signal.SIGKILL), err
        counts = check_consistent(db)
        log.append((round(delay, 3), "finished" if finished else "killed", counts["pairs"]))
        if counts["pairs"] == N_PAIRS:  # nothing left to interrupt here: the next kill gets a fresh database
            generation += 1
            db = tmp_path / f"g{generation}" / "db.sqlite"
    print(f"calibration: db at {t_open:.2f} s, done at {t_end:.2f} s; (delay, outcome, pairs after):", log)
    killed_mid_ingest = [e for e in log if e[1] == "killed" and 0 < e[2] < N_PAIRS]
    assert len(killed_mid_ingest) >= N_KILLS // 3, f"too few kills landed inside the ingest: {log}"
    # every database, however it was interrupted, completes on an uninterrupted rerun: each pair exactly once
    for g in range(generation + 1):
        db = tmp_path / f"g{g}" / "db.sqlite"
        result = subprocess.run(ingest_cmd(manifest, db), capture_output=True, text=True, timeout=120)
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
        # left-over temporary files of killed writes are allowed, but nothing else besides the 60 blobs
        images_dir = db.with_name(db.name + ".images")
        named = [p for p in images_dir.rglob("*") if p.is_file() and not p.name.startswith(".tmp-")]
        assert len(named) == 2 * N_PAIRS
