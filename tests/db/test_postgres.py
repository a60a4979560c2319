"""The PostgreSQL/PostGIS store against a real server (tests/pgcluster.py; skipped when not installed).

The store-level suite of tests/db/test_repository.py runs on both backends; here is what is particular to
PostgreSQL: the same interface (names and signatures), locations refused clearly, the PostGIS box filter
answering as SQLite's R*Tree on the same rows, writers serialised across processes (every pair whole and once),
a failed transaction leaving nothing, migrations applied once even when raced, the CLI end to end on a URL, and
relocalisation (with its per-process retrieval index) on a PostgreSQL store.
"""

from __future__ import annotations

import inspect
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psycopg
import pytest
from click.testing import CliRunner

from mri3d.cli import main
from mri3d.db.common import DatabaseError
from mri3d.db.pg_schema import MIGRATIONS
from mri3d.db.postgres import PostgresStore, PostgresTransaction, redact, release
from mri3d.db.store import Store, Transaction
from mri3d.errors import StorageError
from mri3d.storage import open_store
from tests.conftest import KARLSRUHE_MANIFEST
from tests.db.pg_consistency import check_consistent_pg


def public_methods(cls) -> dict[str, inspect.Signature]:
    return {n: inspect.signature(getattr(cls, n)) for n in dir(cls)
            if not n.startswith("_") and callable(getattr(cls, n))}


def same_parameters(a: inspect.Signature, b: inspect.Signature) -> bool:
    return [(p.name, p.kind, p.default) for p in a.parameters.values()] == \
        [(p.name, p.kind, p.default) for p in b.parameters.values()]


@pytest.mark.parametrize("sqlite_cls, pg_cls", [(Store, PostgresStore), (Transaction, PostgresTransaction)])
def test_the_interface_is_the_same(sqlite_cls, pg_cls):
    """Every public method of the SQLite class exists on the PostgreSQL one with the same parameters."""
    ours, theirs = public_methods(pg_cls), public_methods(sqlite_cls)
    assert set(ours) == set(theirs)
    different = [n for n in theirs if not same_parameters(ours[n], theirs[n])]
    assert not different, different


# ---- locations -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("location, message", [
    ("mysql://user@host/db", "unsupported database URL mysql://"),
    ("sqlite:///tmp/x.sqlite", "unsupported database URL sqlite://"),
    ("", "no database given"),
    ("   ", "no database given"),
])
def test_unsupported_locations_are_refused(tmp_path, monkeypatch, location, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StorageError, match=message):
        open_store(location, images_dir=tmp_path)
    result = CliRunner().invoke(main, ["info", "--db", location])
    assert result.exit_code == 2 and message in result.output and len(result.output.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # no folder called 'mysql:' or the like


def test_a_url_is_never_an_sqlite_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(DatabaseError, match="server URL, not an SQLite file"):
        Store("postgresql://postgres@127.0.0.1/x")
    assert list(tmp_path.iterdir()) == []


def test_a_url_needs_an_images_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MRI3D_IMAGES_DIR", raising=False)
    with pytest.raises(StorageError, match="--images-dir.*MRI3D_IMAGES_DIR"):
        open_store("postgresql://postgres@127.0.0.1:1/x")
    result = CliRunner().invoke(main, ["pairs", "--db", "postgresql://postgres@127.0.0.1:1/x"])
    assert result.exit_code == 2 and "--images-dir" in result.output
    assert list(tmp_path.iterdir()) == []


def test_an_unreachable_server_is_one_clear_error_without_the_password(tmp_path):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"postgresql://mri3d:s3cret@127.0.0.1:{port}/nothing"
    t0 = time.monotonic()
    with pytest.raises(StorageError, match=f"cannot open database postgresql://mri3d@127.0.0.1:{port}/nothing") as e:
        open_store(url, images_dir=tmp_path)
    assert "s3cret" not in str(e.value) and time.monotonic() - t0 < 15
    assert redact(url) == f"postgresql://mri3d@127.0.0.1:{port}/nothing" and redact("postgres://h/d") == "postgres://h/d"


def test_an_empty_database_is_refused_for_reading_and_created_for_ingest(pg_url, tmp_path):
    with pytest.raises(StorageError, match="no mri3d database at"):
        open_store(pg_url, create=False, images_dir=tmp_path)
    with open_store(pg_url, create=True, images_dir=tmp_path) as store:
        assert store.counts() == {"project": 0, "drive": 0, "trajectory_sample": 0, "image": 0, "pair": 0, "blob": 0}
        assert store.location == pg_url and store.images_dir == tmp_path.resolve()
    with open_store(pg_url, create=False, images_dir=tmp_path) as store:  # now it is one
        assert store.drive_names() == []


# ---- schema ----------------------------------------------------------------------------------------------------

def _migrations(url: str) -> list[str]:
    with psycopg.connect(url) as conn:
        return [r[0] for r in conn.execute("SELECT name FROM migrations ORDER BY name")]


def test_migrations_are_idempotent(pg_url, tmp_path):
    for _ in range(3):
        with PostgresStore(pg_url, tmp_path):
            pass
        release(pg_url)  # a new pool: it checks the schema again
    assert _migrations(pg_url) == [name for name, _ in MIGRATIONS]
    with psycopg.connect(pg_url) as conn:
        assert conn.execute("SELECT count(*) FROM pg_extension WHERE extname = 'postgis'").fetchone() == (1,)
        kinds = dict(conn.execute("SELECT column_name, udt_name FROM information_schema.columns "
                                  "WHERE table_name = 'image'").fetchall())
        assert kinds["id"] == "int8" and kinds["lat_deg"] == "float8" and kinds["geom"] == "geometry"
        assert conn.execute("SELECT indexdef FROM pg_indexes WHERE indexname = 'image_geom_gist'").fetchone()[0] \
            .endswith("USING gist (geom)")


FIRST_OPEN = """
import os, sys, time
from mri3d.storage import open_store
go, url, images = sys.argv[1:4]
open(f"{go}.ready.{os.getpid()}", "w").close()
while not os.path.exists(go):
    time.sleep(0.0002)
with open_store(url, images_dir=images) as store:
    print(store.counts()["pair"])
"""


def release_when_ready(go: Path, n: int, timeout: float = 60) -> None:
    """Wait until ``n`` processes have imported everything (their ready files), then let them all go."""
    deadline = time.monotonic() + timeout
    while len(list(go.parent.glob(go.name + ".ready.*"))) < n:
        assert time.monotonic() < deadline, "processes did not get ready"
        time.sleep(0.005)
    go.touch()


def test_first_opens_raced_by_four_processes_migrate_once(pg_url, tmp_path):
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", FIRST_OPEN, str(go), pg_url, str(tmp_path / "img")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    release_when_ready(go, len(procs))
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        assert out.split() == ["0"]
    assert _migrations(pg_url) == [name for name, _ in MIGRATIONS]  # each once


# ---- spatial ---------------------------------------------------------------------------------------------------

def test_the_box_filter_answers_as_sqlite_on_the_same_rows(karlsruhe_db, pg_copy):
    """Seeded random boxes around and across the drive's track: PostGIS (geometry && envelope, GiST) and the
    R*Tree give the same pairs and images; then one image moved by set_current_pose is found at its new place
    (and no longer at its old one) on both."""
    url, images = pg_copy
    with Store(karlsruhe_db, create=False) as lite, PostgresStore(url, images, create=False) as pg:
        located = lite.image_ids()
        assert located == pg.image_ids() and lite.pair_ids() == pg.pair_ids()
        lats = np.array([r["lat_deg"] for r in located])
        lons = np.array([r["lon_deg"] for r in located])
        rng = random.Random(14)
        nonempty = 0
        for _ in range(60):
            la = sorted(rng.uniform(lats.min() - 2e-4, lats.max() + 2e-4) for _ in range(2))
            lo = sorted(rng.uniform(lons.min() - 2e-4, lons.max() + 2e-4) for _ in range(2))
            box = (la[0], lo[0], la[1], lo[1])
            want_pairs, want_images = lite.pair_ids(None, box), lite.image_ids(None, box)
            assert pg.pair_ids(None, box) == want_pairs and pg.image_ids(None, box) == want_images, box
            assert pg.pair_ids(1, box) == lite.pair_ids(1, box) and pg.pair_ids(2, box) == []
            nonempty += bool(want_images)
            inside = {r["id"] for r in located if la[0] <= r["lat_deg"] <= la[1] and lo[0] <= r["lon_deg"] <= lo[1]}
            assert {r["id"] for r in want_images} == inside  # and both are right (no point near an edge here)
        assert 10 < nonempty < 60  # the boxes cut the track, not all or nothing
        image = pg.get_image(3)
        with pg.write() as tx:
            tx.set_current_pose(3, "resection", image["T_enu_from_cam"], np.eye(6), "moved", 10.0, 20.0, 5.0)
        assert [r["id"] for r in pg.image_ids(None, (9.9, 19.9, 10.1, 20.1))] == [3]
        old = (image["lat_deg"] - 1e-9, image["lon_deg"] - 1e-9, image["lat_deg"] + 1e-9, image["lon_deg"] + 1e-9)
        assert 3 not in [r["id"] for r in pg.image_ids(None, old)]


# ---- transactions ----------------------------------------------------------------------------------------------

def test_a_pair_that_fails_half_way_leaves_nothing(pg_copy):
    url, images = pg_copy
    with PostgresStore(url, images, create=False) as store:
        before = store.counts()
        left = store.get_image(1)
        drive_id = left["drive_id"]
        image = {"camera_id": left["camera_id"], "t_s": 9999.0, "source_time": None, "source_path": None,
                 "lat_deg": 49.0, "lon_deg": 8.4, "h_m": 100.0,
                 "blob": {"sha256": "f" * 64, "size_bytes": 1, "media_type": "image/png"},
                 "pose": {"source": "direct", "T_enu_from_cam": np.eye(4), "covariance": np.eye(6)}}
        broken = dict(image, camera_id=10**6, blob={**image["blob"], "sha256": "e" * 64})  # no such camera
        with pytest.raises(DatabaseError, match="camera"):
            with store.write() as tx:
                tx.insert_pair(drive_id, 9999.0, "late", image, broken)
        assert store.counts() == before and store.stored_at("image", drive_id, 9999.0) is None
        with store.write() as tx:  # the connection is usable again, and the pair goes in whole
            pair_id, created = tx.insert_pair(drive_id, 9999.0, "late", image, dict(image, camera_id=store.get_image(2)["camera_id"]))
        assert created and store.get_pair(pair_id)["frame"] == "late"
        assert store.counts()["image"] == before["image"] + 2


def test_readers_do_not_wait_for_a_writer(pg_copy):
    """A write transaction holds the lock; another store reads meanwhile and sees only committed rows."""
    url, images = pg_copy
    with PostgresStore(url, images) as writer, PostgresStore(url, images) as reader:
        with writer.write() as tx:
            tx.ensure_project("pending", 1.0, 2.0, 3.0)
            t0 = time.monotonic()
            assert reader.counts()["project"] == 1 and time.monotonic() - t0 < 5
        assert reader.counts()["project"] == 2


CLI = [sys.executable, "-c", "from mri3d.cli import main; main()"]


def test_concurrent_ingests_from_several_processes(pg_url, tmp_path):
    """Three CLI ingests at once (two of the same drive, one of another drive sharing the image files) into one
    new database: no error, each pair exactly once and whole, every row's file there."""
    from tests.ingest.test_crash_safety import karlsruhe_manifest

    n = 8
    inputs = tmp_path / "input"
    a = karlsruhe_manifest(inputs, n, name="drive_a")
    b = karlsruhe_manifest(inputs, n, name="drive_b")
    images = tmp_path / "images"
    go = tmp_path / "go"
    synced = ("import os, sys, time\nfrom mri3d.cli import main\nimport mri3d.ingest.drive, mri3d.ingest.manifest\n"
              "go = sys.argv.pop(1)\nopen(f'{go}.ready.{os.getpid()}', 'w').close()\n"
              "while not os.path.exists(go):\n    time.sleep(0.0005)\nmain()\n")
    procs = [subprocess.Popen([sys.executable, "-c", synced, str(go), "ingest", "manifest", str(m), "--db", pg_url,
                               "--images-dir", str(images), "--json", "--no-features"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for m in (a, a, b)]
    release_when_ready(go, len(procs))
    reports = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        reports.append(json.loads(out))
    assert sum(r["stored"] for r in reports[:2]) == n and reports[2]["stored"] == n
    assert all(r["stored"] + r["already_stored"] == n and r["skipped"] == 0 for r in reports)
    assert check_consistent_pg(pg_url, images) == {"pairs": 2 * n, "images": 4 * n, "blobs": 2 * n}
    with PostgresStore(pg_url, images, create=False) as store:
        assert sorted(store.drive_names()) == ["drive_a", "drive_b"] and store.counts()["project"] == 1


# ---- the CLI and relocalisation on a URL -------------------------------------------------------------------------

def test_the_cli_end_to_end_on_a_url(pg_url, karlsruhe_db, tmp_path, monkeypatch):
    monkeypatch.delenv("MRI3D_IMAGES_DIR", raising=False)
    images = tmp_path / "images"
    runner = CliRunner()
    result = runner.invoke(main, ["ingest", "manifest", str(KARLSRUHE_MANIFEST), "--db", pg_url,
                                  "--images-dir", str(images), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["stored"] == 10
    assert len(list(images.glob("*/*.png"))) == 20  # content-addressed as beside an SQLite file
    on_pg = runner.invoke(main, ["pairs", "--db", pg_url, "--images-dir", str(images), "--json", "--limit", "100"])
    on_lite = runner.invoke(main, ["pairs", "--db", str(karlsruhe_db), "--json", "--limit", "100"])
    assert on_pg.exit_code == 0 and on_lite.exit_code == 0, on_pg.output
    assert json.loads(on_pg.output) == json.loads(on_lite.output) and json.loads(on_pg.output)["total"] == 10
    monkeypatch.setenv("MRI3D_IMAGES_DIR", str(images))  # the variable instead of the option
    info = runner.invoke(main, ["info", "--db", pg_url])
    assert info.exit_code == 0 and json.loads(info.output)["db"] == pg_url
    near = runner.invoke(main, ["pairs", "--db", pg_url, "--json", "--bbox", "49.0113,8.3641,49.0115,8.3643"])
    near_lite = runner.invoke(main, ["pairs", "--db", str(karlsruhe_db), "--json", "--bbox",
                                     "49.0113,8.3641,49.0115,8.3643"])
    assert json.loads(near.output) == json.loads(near_lite.output)
    shown = runner.invoke(main, ["pair", "1", "--db", pg_url, "--json"])
    assert shown.exit_code == 0, shown.output


@pytest.mark.slow  # SIFT on six synthetic views and a relocalisation: ~10 s
def test_relocalisation_on_postgres_and_its_index_refresh(pg_url, tmp_path):
    """The synthetic relocalisation scene of tests/relocalize stored in PostgreSQL: the photo is found within
    5 cm / 0.2 deg as on SQLite; the process's retrieval index is built from the database at first use and
    rebuilt when retrieval_generation changes."""
    import cv2

    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest
    from mri3d.relocalize.query import relocalize
    from mri3d.relocalize.retrieval import VOCABULARY_NAME, index_for
    from tests.relocalize.test_relocalize import K_SYN, SIZE, photo_set, rotation_error_deg
    from tests.synthetic.scene import build_scene, look

    scene = build_scene(np.array([[-10.0, 0, 0], [40.0, 0, 0]]), ground_up=-1.6, seed=7)
    images = []
    for k in range(6):
        T = look([2.0 * k, -1.0 + 0.4 * k, 0.0], 35.0 - 4 * k, -12.0)
        path = tmp_path / f"view{k}.png"
        cv2.imwrite(str(path), scene.render(K_SYN, T, SIZE, gray=True))
        images.append((path, T))
    camera = {"K": K_SYN.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
    with open_store(pg_url, images_dir=tmp_path / "images") as store:
        assert ingest(store, load_manifest(photo_set(tmp_path, camera, images))).stored == 6
        T_new = look([5.1, 0.35, 0.25], 24.0, -8.0)
        ok, png = cv2.imencode(".png", scene.render(K_SYN, T_new, SIZE, gray=True))
        r = relocalize(store, png.tobytes(), camera={"K": K_SYN.tolist(), "dist": [0, 0, 0, 0, 0]})
        assert np.linalg.norm(np.array(r["position"]["enu_m"]) - T_new[:3, 3]) < 0.05
        assert rotation_error_deg(r["R_enu_from_cam"], T_new[:3, :3]) < 0.2
        index = index_for(store)
        assert index.size == 6 and index_for(store) is index  # cached while nothing changes
        ids, vecs = store.retrieval_vectors(VOCABULARY_NAME)
        with psycopg.connect(pg_url) as conn:  # a vector removed behind this process's back (another worker)
            conn.execute("DELETE FROM retrieval WHERE image_id = %s", [int(ids[-1])])
        smaller = index_for(store)
        assert smaller is not index and smaller.size == 5
        with store.write() as tx:  # and stored again
            tx.put_vector(int(ids[-1]), VOCABULARY_NAME, vecs[-1])
        again = index_for(store)
        assert again.size == 6 and again.search(vecs[-1], 1)[0][0] == int(ids[-1])


def test_a_forked_worker_gets_its_own_pool(pg_copy):
    """As gunicorn forks workers after the master opened the store: the child opens its own connections (the pool
    is per process id) and the parent's connection still works after the child has exited."""
    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        before = store.counts()
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report what it reads, then leave without running the parent's cleanup
        code = 1
        try:
            with open_store(url, images_dir=images) as store:
                os.write(write, json.dumps(store.counts()).encode())
            code = 0
        finally:
            os._exit(code)
    os.close(write)
    with os.fdopen(read) as fh:
        child = json.loads(fh.read() or "null")
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0 and child == before
    with open_store(url, images_dir=images) as store:  # the parent's pooled connection was not disturbed
        assert store.counts() == before


# ---- pair rows kept per process (mri3d serve's workers: MRI3D_PG_PAIR_ROWS=1) -----------------------------------

NEW_POSE = """
import sys
import numpy as np
from mri3d.storage import open_store
url, images, image_id = sys.argv[1], sys.argv[2], int(sys.argv[3])
with open_store(url, images_dir=images) as store:
    image = store.get_image(image_id)
    T = np.array(image["T_enu_from_cam"], float)
    T[:3, 3] += (0.01, 0.0, 0.0)
    with store.write() as tx:
        pose_id = tx.set_current_pose(image_id, "imported", T, np.array(image["pose_covariance"], float), "moved",
                                      image["lat_deg"], image["lon_deg"], image["h_m"])
print(pose_id)
"""

NEW_PAIR = """
import sys
import numpy as np
from mri3d.storage import open_store
url, images = sys.argv[1], sys.argv[2]
with open_store(url, images_dir=images) as store:
    left, right = store.get_image(1), store.get_image(2)
    def image(row, sha):
        return {"camera_id": row["camera_id"], "t_s": 9999.0, "source_time": None, "source_path": None,
                "lat_deg": 49.0, "lon_deg": 8.4, "h_m": 100.0,
                "blob": {"sha256": sha, "size_bytes": 1, "media_type": "image/png"},
                "pose": {"source": "direct", "T_enu_from_cam": np.eye(4), "covariance": np.eye(6)}}
    with store.write() as tx:
        pair_id, _ = tx.insert_pair(left["drive_id"], 9999.0, "late", image(left, "a" * 64), image(right, "b" * 64))
print(pair_id)
"""


@pytest.fixture
def kept_rows(monkeypatch):
    monkeypatch.setenv("MRI3D_PG_PAIR_ROWS", "1")


def _run(script: str, *args) -> int:
    env = {k: v for k, v in os.environ.items() if k != "MRI3D_PG_PAIR_ROWS"}   # a CLI-like process
    done = subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True,
                          check=True, timeout=120, env=env)
    return int(done.stdout.strip().splitlines()[-1])


def _borrowed(store: PostgresStore) -> bool:
    return store._PostgresStore__conn is not None


def _left_pose_once_changed(url: str, images, old_pose_id: int, deadline_s: float = 30.0) -> int:
    """The pair's left pose id as this process reads it, polled until it is not ``old_pose_id`` (a notification
    is delivered asynchronously) or the deadline passes."""
    t_end = time.monotonic() + deadline_s
    while True:
        with open_store(url, images_dir=images) as store:
            pose_id = store.get_pair(1)["left_pose_id"]
        if pose_id != old_pose_id or time.monotonic() > t_end:
            return pose_id
        time.sleep(0.01)


def test_a_kept_pair_row_costs_no_connection_and_a_change_from_another_process_reaches_it(pg_copy, kept_rows):
    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        first = store.get_pair(1)
    with open_store(url, images_dir=images) as store:
        again = store.get_pair(1)
        assert again == first and not _borrowed(store)      # kept: no pool connection, no round trip
        again["frame"] = "changed by a caller"               # a caller's copy
        assert store.get_pair(1)["frame"] == first["frame"]
        assert store.get_pair(10**9) is None and _borrowed(store)   # an unknown id is read, and never kept
    new_pose = _run(NEW_POSE, url, images, first["left_image_id"])
    assert new_pose != first["left_pose_id"]
    assert _left_pose_once_changed(url, images, first["left_pose_id"]) == new_pose


def test_a_new_pair_elsewhere_leaves_the_kept_rows_alone(pg_copy, kept_rows):
    """Ingest gives each new image its first pose by an UPDATE: that must not notify (no kept row can name an
    image without a pose). Notifications arrive in commit order, so every one the insert caused has arrived
    once a marker sent after it has."""
    from mri3d.db.postgres import _pool_for

    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        store.get_pair(1)
    pairs = _pool_for(url).pairs
    new_pair = _run(NEW_PAIR, url, images)
    with psycopg.connect(url, autocommit=True) as other:
        other.execute("SELECT pg_notify('mri3d_rows_changed', 'marker')")
    seen, t_end = [], time.monotonic() + 30
    with pairs._lock:
        pg = pairs._listener.pgconn
        while "marker" not in seen and time.monotonic() < t_end:
            pg.consume_input()
            while (note := pg.notifies()) is not None:
                seen.append(note.extra.decode())
            time.sleep(0.005)
    assert seen == ["marker"]
    with open_store(url, images_dir=images) as store:
        assert store.get_pair(1)["id"] == 1 and not _borrowed(store)   # still kept
        assert store.get_pair(new_pair)["frame"] == "late"


def test_this_process_sees_its_own_write_at_once(pg_copy, kept_rows, monkeypatch):
    """Without waiting for the notification: here notifications are not even read."""
    from mri3d.db.postgres import _PairRows

    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        store.get_pair(1)                                    # the listener is made (its probe needs reading)
    monkeypatch.setattr(_PairRows, "_take_notifications", lambda self: True)
    with open_store(url, images_dir=images) as store:
        row = store.get_pair(1)
        image = store.get_image(row["left_image_id"])
        with store.write() as tx:
            pose_id = tx.set_current_pose(image["id"], "imported", np.array(image["T_enu_from_cam"], float),
                                          np.array(image["pose_covariance"], float), "again", image["lat_deg"],
                                          image["lon_deg"], image["h_m"])
        assert store.get_pair(1)["left_pose_id"] == pose_id  # no waiting for the notification


def test_a_row_read_inside_a_write_is_never_kept(pg_copy, kept_rows):
    """Read through the store (not the transaction) inside a write block: it sees the uncommitted pose, but no
    other request may be given it, and after the rollback nobody sees it."""
    url, images = pg_copy
    with open_store(url, images_dir=images) as store, open_store(url, images_dir=images) as other:
        first = store.get_pair(1)
        image = store.get_image(first["left_image_id"])
        with pytest.raises(RuntimeError, match="abandoned"):
            with store.write() as tx:
                tx.set_current_pose(image["id"], "imported", np.array(image["T_enu_from_cam"], float),
                                    np.array(image["pose_covariance"], float), "never", image["lat_deg"],
                                    image["lon_deg"], image["h_m"])
                assert store.get_pair(1)["left_pose_id"] != first["left_pose_id"]   # its own uncommitted row
                assert other.get_pair(1)["left_pose_id"] == first["left_pose_id"]   # not kept for others
                raise RuntimeError("abandoned")
        assert store.get_pair(1)["left_pose_id"] == first["left_pose_id"]
        assert other.get_pair(1)["left_pose_id"] == first["left_pose_id"]


def test_without_its_listener_a_process_keeps_nothing_and_reads_every_change(pg_copy, kept_rows, monkeypatch):
    """The listener's session is ended by the server; a change made while it is gone is read, not missed; once a
    new listener is connected (retried at most every RETRY_S) rows are kept again."""
    from mri3d.db.postgres import _PairRows, _pool_for

    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        first = store.get_pair(1)
    pairs = _pool_for(url).pairs
    listener_pid = pairs._listener.pgconn.backend_pid
    with psycopg.connect(url, autocommit=True) as admin:
        admin.execute("SELECT pg_terminate_backend(%s)", [listener_pid])
        t_end = time.monotonic() + 30
        while admin.execute("SELECT count(*) FROM pg_stat_activity WHERE pid = %s", [listener_pid]).fetchone()[0]:
            assert time.monotonic() < t_end, "the listener's session did not end"
            time.sleep(0.01)
    monkeypatch.setattr(_PairRows, "RETRY_S", 3600.0)        # no new listener for now
    new_pose = _run(NEW_POSE, url, images, first["left_image_id"])
    with open_store(url, images_dir=images) as store:
        assert store.get_pair(1)["left_pose_id"] == new_pose and _borrowed(store)
        assert pairs._listener is None
        assert store.get_pair(1)["left_pose_id"] == new_pose   # read again: nothing is kept without a listener
    monkeypatch.setattr(_PairRows, "RETRY_S", 0.0)
    pairs._next_try = 0.0
    with open_store(url, images_dir=images) as store:
        store.get_pair(1)                                      # connects a new listener, then keeps the row
    assert pairs._listener is not None
    with open_store(url, images_dir=images) as store:
        assert store.get_pair(1)["left_pose_id"] == new_pose and not _borrowed(store)


def test_a_listener_that_never_hears_its_probe_is_not_used(pg_copy, kept_rows, monkeypatch):
    """As behind a pooler that drops notifications, or a read connection on another server: the probe sent
    through the store's connection does not come back, so nothing is kept."""
    from mri3d.db.postgres import PostgresStore as Pg
    from mri3d.db.postgres import _PairRows, _pool_for

    url, images = pg_copy
    monkeypatch.setattr(_PairRows, "PROBE_TIMEOUT_S", 0.2)
    monkeypatch.setattr(Pg, "_notify", lambda self, channel, payload: None)   # the probe is lost
    for _ in range(2):
        with open_store(url, images_dir=images) as store:
            assert store.get_pair(1)["id"] == 1 and _borrowed(store)
    assert _pool_for(url).pairs._listener is None


def test_a_row_read_while_a_change_arrives_is_not_kept(pg_copy, kept_rows):
    from mri3d.db.postgres import _pool_for

    url, images = pg_copy
    with open_store(url, images_dir=images) as store:
        store.get_pair(1)
        pairs = _pool_for(url).pairs

        def read_while_changed():
            pairs.forget()   # as a notification taken by another thread during the read
            return {"id": 7, "seen": "before the change"}

        assert pairs.get(7, read_while_changed, store._notify)["seen"] == "before the change"
        assert pairs.get(7, lambda: {"id": 7, "seen": "after"}, store._notify)["seen"] == "after"  # read again
        assert pairs.get(7, lambda: {"id": 7, "seen": "not read"}, store._notify)["seen"] == "after"  # now kept


@pytest.mark.parametrize("setting", [None, "0"])
def test_only_servers_keep_pair_rows(pg_copy, monkeypatch, setting):
    """Kept rows are on with MRI3D_PG_PAIR_ROWS=1 (mri3d serve sets it for its workers), off otherwise: a CLI run
    or a heavy process opens no listener session."""
    from mri3d.db.postgres import _pool_for

    url, images = pg_copy
    if setting is None:
        monkeypatch.delenv("MRI3D_PG_PAIR_ROWS", raising=False)
    else:
        monkeypatch.setenv("MRI3D_PG_PAIR_ROWS", setting)
    with open_store(url, images_dir=images) as store:
        store.get_pair(1)
    with open_store(url, images_dir=images) as store:
        assert store.get_pair(1)["id"] == 1 and _borrowed(store)
    assert _pool_for(url).pairs is None


def test_the_notifying_tables_are_those_of_the_pair_row():
    import re

    from mri3d.db.pg_schema import CHANGE_TABLES
    from mri3d.db.records import PAIR_SQL

    tables = set(re.findall(r"(?:FROM|JOIN)\s+(\w+)", PAIR_SQL))
    assert tables == set(CHANGE_TABLES)


def test_a_migration_applied_notifies(pg_url, tmp_path):
    from mri3d.db import pg_schema

    from psycopg.rows import dict_row

    with psycopg.connect(pg_url, autocommit=True) as listener, \
            psycopg.connect(pg_url, autocommit=True, row_factory=dict_row) as conn:
        listener.execute(f"LISTEN {pg_schema.CHANGE_CHANNEL}")
        assert pg_schema.migrate(conn, "2026-12-22T00:00:00Z")
        assert [n.payload for n in listener.notifies(timeout=10, stop_after=1)] == ["migration"]


def test_serve_workers_keep_pair_rows_and_each_sees_a_pose_changed_elsewhere(pg_copy, tmp_path, monkeypatch):
    """``mri3d serve --workers 2`` on PostgreSQL as a user runs it: each worker keeps pair rows (its own
    listener session), and after another process moves the left camera every answer, whichever worker gives
    it, uses the new pose (polled to a deadline, then 30 more requests on fresh connections)."""
    import http.client

    from tests.api.test_serve_workers import free_port, start_serve, stop_serve, wait_for

    url, images = pg_copy
    body = json.dumps({"pair_id": 1, "left_px": [420.0, 270.0], "right_px": [368.9065, 270.3104]})

    def measured_enu() -> tuple:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        try:
            conn.request("POST", "/api/v1/measure/point", body=body,
                         headers={"Content-Type": "application/json", "Connection": "close"})
            resp = conn.getresponse()
            answer = json.loads(resp.read())
        finally:
            conn.close()
        assert resp.status == 200, answer
        return tuple(round(v, 6) for v in answer["position"]["enu_m"])

    def listeners() -> int:
        with psycopg.connect(url, autocommit=True) as admin:
            return admin.execute("SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
                                 "AND query LIKE 'LISTEN %%'").fetchone()[0]

    port = free_port()
    monkeypatch.setenv("MRI3D_IMAGES_DIR", str(images))
    monkeypatch.delenv("MRI3D_PG_PAIR_ROWS", raising=False)   # serve turns it on for its workers
    proc = start_serve(["--db", url, "--workers", "2", "--threads", "2", "--heavy-processes", "0"], port,
                       tmp_path / "serve.log")
    try:
        before = {measured_enu() for _ in range(30)}
        assert len(before) == 1
        wait_for(lambda: listeners() == 2, "a listener session in each worker")
        with open_store(url, images_dir=images) as store:
            left_image = store.get_pair(1)["left_image_id"]
        _run(NEW_POSE, url, images, left_image)                 # the left camera moves 1 cm east
        wait_for(lambda: measured_enu() != next(iter(before)), "a worker to use the new pose")
        after = {measured_enu() for _ in range(30)}
        assert len(after) == 1 and after != before
    finally:
        stop_serve(proc)
