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
