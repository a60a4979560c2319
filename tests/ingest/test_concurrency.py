"""Concurrency: ingests and readers started together on one new database file never fail.

Each process imports everything first and then waits for a "go" file, so the
processes really open (create, migrate) the same new database within about a
millisecond of each other. SQLite's busy timeout and ``BEGIN IMMEDIATE`` must
serialize them: no "database is locked", no error, every pair exactly once.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlite_utils import Database
from test_crash_safety import check_consistent, karlsruhe_manifest

from mri3d.db.schema import migrations

N_MIGRATIONS = len(migrations.pending(Database(memory=True)))  # every migration applied exactly once

N_PAIRS = 30
ROUNDS = 3

# Import first, then start on a signal: the CLI's own code path, started at the same moment.
SYNCED = """
import os, sys, time
from mri3d.cli import main
import mri3d.ingest.drive, mri3d.ingest.manifest, mri3d.catalog  # what the commands import lazily
go = sys.argv.pop(1)
open(f"{go}.ready.{os.getpid()}", "w").close()
while not os.path.exists(go):
    time.sleep(0.0005)
main()
"""

# Lists pairs through the CLI in a loop until told to stop; one JSON result (or error) per line.
READER = """
import contextlib, io, json, os, sys, time
from mri3d.cli import main
import mri3d.catalog
go, stop, db, out = sys.argv[1:5]
open(f"{go}.ready.{os.getpid()}", "w").close()
while not os.path.exists(go):
    time.sleep(0.0005)
with open(out, "w") as fh:
    while True:
        last = os.path.exists(stop)  # one more read after the writers are done
        buf, err = io.StringIO(), io.StringIO()
        code = 0
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
            try:
                main(["pairs", "--db", db, "--json", "--limit", "1000"], standalone_mode=False)
            except SystemExit as exc:
                code = exc.code
            except Exception as exc:
                code, err = 99, io.StringIO(repr(exc))
        fh.write(json.dumps({"code": code, "out": buf.getvalue(), "err": err.getvalue()}) + "\\n")
        if last:
            break
"""


def start_synced(args: list[str], go: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", SYNCED, str(go), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def ingest_args(manifest: Path, db: Path) -> list[str]:
    # locking is what is tested here: without the SIFT work (tests/ingest/test_crash_safety.py ingests with it)
    return ["ingest", "manifest", str(manifest), "--db", str(db), "--json", "--no-features"]


def release_when_ready(go: Path, n: int, timeout: float = 60) -> None:
    """Wait until ``n`` processes have finished importing (their ready files), then let them all go."""
    deadline = time.monotonic() + timeout
    while len(list(go.parent.glob(go.name + ".ready.*"))) < n:
        assert time.monotonic() < deadline, "processes did not get ready"
        time.sleep(0.005)
    go.touch()


def run_together(arg_lists: list[list[str]], go: Path, timeout: float = 120, extra_ready: int = 0,
                 parse=json.loads) -> list:
    """Start all processes, wait until they have imported, release them at once; each must exit 0."""
    procs = [start_synced(a, go) for a in arg_lists]
    release_when_ready(go, len(procs) + extra_ready)
    results = []
    for p in procs:
        out, err = p.communicate(timeout=timeout)
        assert "locked" not in err.lower() and "busy" not in err.lower(), err
        assert p.returncode == 0, err
        results.append(parse(out))
    return results


# Opens the store (creating and migrating a new file) on the signal; lighter than the CLI, so many can race.
FIRST_OPEN = """
import os, sqlite3, sys, time
from mri3d.db.store import Store
go, db = sys.argv[1:3]
open(f"{go}.ready.{os.getpid()}", "w").close()
while not os.path.exists(go):
    time.sleep(0.0002)
with Store(db) as store:
    conn = sqlite3.connect(db)  # the journal mode the store left on the file
    print(conn.execute("PRAGMA journal_mode").fetchone()[0], store.counts()["pair"])
    conn.close()
"""


@pytest.mark.parametrize("round_", range(8))
def test_many_first_opens_of_a_new_database_at_once(tmp_path, round_):
    """Creating the file, switching it to WAL and migrating it, raced by twelve processes.

    Regression: ``PRAGMA journal_mode=WAL`` on a new file answered "database is
    locked" at once (SQLite does not wait in the busy handler there) when
    another connection was switching it at the same moment.
    """
    db, go = tmp_path / "db.sqlite", tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", FIRST_OPEN, str(go), str(db)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(12)]
    release_when_ready(go, len(procs))
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        assert out.split() == ["wal", "0"]
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("SELECT count(*) FROM _sqlite_migrations").fetchone()[0] == N_MIGRATIONS
        assert conn.execute("SELECT count(*) FROM sqlite_master WHERE name = 'pair'").fetchone()[0] == 1
    finally:
        conn.close()


def test_cli_first_opens_at_once(tmp_path):
    """The same race through the CLI: four `mri3d info` on a new, still empty database file.

    (Read commands refuse a file that does not exist; an empty one they migrate, all four at once.)"""
    (tmp_path / "db.sqlite").touch()
    infos = run_together([["info", "--db", str(tmp_path / "db.sqlite")]] * 4, tmp_path / "go")
    assert all(i["pair"] == 0 and i["project"] == 0 for i in infos)


def pair_counts(db: Path) -> dict[str, int]:
    conn = sqlite3.connect(db)
    try:
        return dict(conn.execute("SELECT drive.name, count(pair.id) FROM drive LEFT JOIN pair "
                                 "ON pair.drive_id = drive.id GROUP BY drive.id").fetchall())
    finally:
        conn.close()


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("concurrency-input")
    return {name: karlsruhe_manifest(folder, N_PAIRS, name=name) for name in ("drive_a", "drive_b", "drive_c")}


@pytest.mark.parametrize("round_", range(ROUNDS))
def test_different_drives_at_once_on_a_new_database(tmp_path, inputs, round_):
    # three drives of one rig whose pairs share the same image files: rig, project and blobs are contended too
    db = tmp_path / "db.sqlite"
    reports = run_together([ingest_args(m, db) for m in inputs.values()], tmp_path / "go")
    for r in reports:
        assert (r["stored"], r["already_stored"], r["skipped"]) == (N_PAIRS, 0, 0), r
    assert pair_counts(db) == {name: N_PAIRS for name in inputs}
    counts = check_consistent(db)
    assert counts == {"pairs": 3 * N_PAIRS, "images": 6 * N_PAIRS, "blobs": 2 * N_PAIRS}
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("SELECT count(*) FROM project").fetchone()[0] == 1
        assert conn.execute("SELECT count(*) FROM rig").fetchone()[0] == 1
        assert conn.execute("SELECT count(*) FROM camera").fetchone()[0] == 2
        assert conn.execute("SELECT count(*) FROM _sqlite_migrations").fetchone()[0] == N_MIGRATIONS
        # each drive's trajectory once
        per_drive = conn.execute("SELECT count(*) FROM trajectory_sample GROUP BY drive_id").fetchall()
        assert len(per_drive) == 3 and len({n for (n,) in per_drive}) == 1
    finally:
        conn.close()


@pytest.mark.parametrize("round_", range(ROUNDS))
def test_the_same_drive_three_times_at_once(tmp_path, inputs, round_):
    db = tmp_path / "db.sqlite"
    manifest = inputs["drive_a"]
    reports = run_together([ingest_args(manifest, db)] * 3, tmp_path / "go")
    for r in reports:
        assert r["stored"] + r["already_stored"] == N_PAIRS and r["skipped"] == 0, r
    assert sum(r["stored"] for r in reports) == N_PAIRS  # each pair stored by exactly one of them
    assert len({r["drive_id"] for r in reports}) == 1
    assert pair_counts(db) == {"drive_a": N_PAIRS}
    assert check_consistent(db) == {"pairs": N_PAIRS, "images": 2 * N_PAIRS, "blobs": 2 * N_PAIRS}
    conn = sqlite3.connect(db)
    try:
        assert conn.execute("SELECT count(*) FROM drive").fetchone()[0] == 1
        assert conn.execute("SELECT count(*) FROM ingest_run").fetchone()[0] == 3
    finally:
        conn.close()


def test_a_reader_while_writers_ingest(tmp_path, inputs):
    """A reader listing pairs from the first moment (refused until the file exists) through two ingests."""
    db, go, stop, out = tmp_path / "db.sqlite", tmp_path / "go", tmp_path / "stop", tmp_path / "reads.jsonl"
    reader = subprocess.Popen([sys.executable, "-c", READER, str(go), str(stop), str(db), str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        run_together([ingest_args(inputs["drive_a"], db)], go, extra_ready=1)
        # a second writer, while the same reader goes on, plus a separate `mri3d pairs` process alongside
        writer = start_synced(ingest_args(inputs["drive_b"], db), go)
        cli_reads = []
        while writer.poll() is None:
            r = subprocess.run([sys.executable, "-c", "from mri3d.cli import main; main()", "pairs", "--db", str(db),
                                "--json", "--limit", "1000"], capture_output=True, text=True, timeout=60)
            cli_reads.append(r)
        w_out, w_err = writer.communicate()
        assert writer.returncode == 0, w_err
        assert json.loads(w_out)["stored"] == N_PAIRS
    finally:
        stop.touch()
        r_out, r_err = reader.communicate(timeout=60)
    assert reader.returncode == 0, r_err
    reads = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(reads) >= 5, f"the reader ran only {len(reads)} times"
    while reads and reads[0]["code"] == 1 and "no database at" in reads[0]["err"]:
        reads.pop(0)  # the reader started before the first writer created the file: refused, as it should be
    assert len(reads) >= 5, f"the reader ran only {len(reads)} times on an existing database"
    totals = []
    for read in reads:
        assert read["code"] == 0 and read["err"] == "", read
        result = json.loads(read["out"])
        ids = [item["id"] for item in result["items"]]
        assert len(ids) == result["total"] == len(set(ids))  # one consistent snapshot, each pair once
        totals.append(result["total"])
    assert totals == sorted(totals), "a later read saw fewer pairs"
    assert totals[-1] == 2 * N_PAIRS
    assert any(0 < t < 2 * N_PAIRS for t in totals), f"no read happened during an ingest: {totals}"
    for r in cli_reads:
        assert r.returncode == 0 and "locked" not in r.stderr, r.stderr
        assert len(json.loads(r.stdout)["items"]) == json.loads(r.stdout)["total"]
    check_consistent(db)
