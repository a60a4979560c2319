"""Shared fixtures: paths to the bundled real data and a Karlsruhe database built once per session."""

import contextlib
import copy
import shutil
import sqlite3
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
SHARED = ROOT.parent / "shared" / "data"
GEOID_GRID = FIXTURES / "geoid" / "egm96_15_central_europe.gtx"
KARLSRUHE_MANIFEST = FIXTURES / "karlsruhe" / "manifest.json"


def absolute(manifest: dict) -> dict:
    """The Karlsruhe manifest with every path made absolute, so it can be written anywhere."""
    base = KARLSRUHE_MANIFEST.parent
    m = copy.deepcopy(manifest)
    m["trajectory"]["path"] = str((base / m["trajectory"]["path"]).resolve())
    m["trajectory"]["geoid_grid"] = str((base / m["trajectory"]["geoid_grid"]).resolve())
    for p in m["pairs"]:
        p["left"] = str((base / p["left"]).resolve())
        p["right"] = str((base / p["right"]).resolve())
    return m


@pytest.fixture(scope="session")
def karlsruhe_db(tmp_path_factory):
    """A database holding the 10 bundled Karlsruhe pairs (path)."""
    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest

    path = tmp_path_factory.mktemp("karlsruhe") / "k.sqlite"
    with Store(path) as store:
        report = ingest(store, load_manifest(KARLSRUHE_MANIFEST))
    assert report.stored == 10
    return path


@pytest.fixture(scope="session")
def karlsruhe_one_pair_db(tmp_path_factory):
    """A database holding the first bundled Karlsruhe pair only (path): small, for the API's input checks."""
    import json

    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest

    root = tmp_path_factory.mktemp("karlsruhe_one_pair")
    manifest = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    manifest["pairs"] = manifest["pairs"][:1]
    (root / "manifest.json").write_text(json.dumps(manifest))
    with Store(root / "one.sqlite") as store:
        assert ingest(store, load_manifest(root / "manifest.json")).stored == 1
    return root / "one.sqlite"


def copy_db(src: Path, dst: Path) -> Path:
    """A private copy of a database (SQLite's online backup: consistent even while a server has it open) and of
    its image folder; session fixtures are shared, so tests that write work on such a copy."""
    with contextlib.closing(sqlite3.connect(src)) as a, contextlib.closing(sqlite3.connect(dst)) as b:
        a.backup(b)
    images = src.with_name(src.name + ".images")
    if images.is_dir():
        shutil.copytree(images, dst.with_name(dst.name + ".images"))
    return dst


def shared(*parts) -> Path:
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"needs ../shared/data/{'/'.join(parts)}")
    return path


# ---- PostgreSQL/PostGIS (tests/pgcluster.py): one throwaway cluster per session, a fresh database per test ----

@pytest.fixture(scope="session")
def pg_cluster(tmp_path_factory):
    """URL of a PostgreSQL/PostGIS cluster started for this session (skips when not installed)."""
    from tests.pgcluster import start_postgres

    url, stop = start_postgres(tmp_path_factory.mktemp("pgcluster"))
    yield url
    stop()


_pg_databases = iter(range(1, 10**6))


@pytest.fixture
def pg_url(pg_cluster):
    """URL of a new, empty database on the session's cluster (dropped after the test)."""
    from mri3d.db.postgres import release
    from tests.pgcluster import create_database, drop_database

    name = f"t{next(_pg_databases)}"
    url = create_database(pg_cluster, name)
    yield url
    release(url)
    drop_database(pg_cluster, name)


@pytest.fixture(scope="session")
def pg_karlsruhe(pg_cluster, karlsruhe_db):
    """(URL, images_dir) of a PostgreSQL database holding the rows of :func:`karlsruhe_db` (the 10 bundled pairs,
    copied table by table: the same rows on both backends) with the SQLite file's image folder; a template for
    :func:`pg_copy`, so treat it as read-only."""
    from mri3d.db.postgres import PostgresStore, release
    from tests.pgcluster import copy_sqlite_to_postgres, create_database

    url = create_database(pg_cluster, "karlsruhe")
    with PostgresStore(url, karlsruhe_db.with_name(karlsruhe_db.name + ".images")):
        pass  # the schema
    release(url)  # a template database must have no sessions
    copied = copy_sqlite_to_postgres(karlsruhe_db, url)
    assert copied["pair"] == 10 and copied["image"] == 20
    return url, karlsruhe_db.with_name(karlsruhe_db.name + ".images")


@pytest.fixture
def pg_copy(pg_cluster, pg_karlsruhe):
    """(URL, images_dir) of a private copy of :func:`pg_karlsruhe` (CREATE DATABASE ... TEMPLATE)."""
    from mri3d.db.postgres import release
    from tests.pgcluster import create_database, drop_database

    name = f"k{next(_pg_databases)}"
    url = create_database(pg_cluster, name, template="karlsruhe")
    yield url, pg_karlsruhe[1]
    release(url)
    drop_database(pg_cluster, name)


@pytest.fixture(scope="session")
def karlsruhe_terrain_db(karlsruhe_db, tmp_path_factory):
    """The bundled drive with its own terrain map (0.25 m grid, ENU heights), recorded in a private copy."""
    from mri3d.db.store import Store
    from mri3d.terrain.maps import TerrainOptions, build_terrain, record_map

    root = tmp_path_factory.mktemp("monoplot-karlsruhe")
    path = copy_db(karlsruhe_db, root / "k.sqlite")
    with Store(path) as store:
        report = build_terrain(store, "2010_03_09_drive_0023", root / "map.ply",
                               TerrainOptions(camera_height_m=1.6, min_spacing_m=0.0), grid_cell_m=0.25,
                               grid_path=root / "grid.tif")
        record_map(store, report)
    return path
