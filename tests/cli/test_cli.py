"""The command line: one-line errors with exit codes, --db defaults, listings."""

import json

from click.testing import CliRunner
from conftest import KARLSRUHE_MANIFEST

from mri3d.cli import main


def run(*args, env=None):
    result = CliRunner().invoke(main, [str(a) for a in args], env=env)
    return result.exit_code, result.output


def test_reading_a_missing_database_is_refused_not_created(tmp_path):
    code, out = run("pairs", "--db", tmp_path / "typo.sqlite")
    assert code == 1 and "no database at" in out and len(out.strip().splitlines()) == 1
    assert not (tmp_path / "typo.sqlite").exists()


def test_db_defaults_to_the_environment_variable(tmp_path):
    db = tmp_path / "env.sqlite"
    code, out = run("ingest", "manifest", KARLSRUHE_MANIFEST, "--json", env={"MRI3D_DB": str(db)})
    assert code == 0 and json.loads(out)["stored"] == 10 and db.exists()
    code, out = run("info", env={"MRI3D_DB": str(db)})
    assert code == 0 and json.loads(out)["pair"] == 10


def test_listing_and_pair_output(karlsruhe_db):
    code, out = run("pairs", "--db", karlsruhe_db, "--near", "49.0113716292,8.3642036401", "--radius-m", "2", "--json")
    assert code == 0
    listing = json.loads(out)
    assert [i["id"] for i in listing["items"]] == [1, 2]  # nearest first
    code, out = run("pair", "2", "--db", karlsruhe_db)
    assert code == 0 and "baseline 0.5707 m" in out and "left  image 3" in out
    code, out = run("images", "--db", karlsruhe_db, "--limit", "2")
    assert code == 0 and "20 images" in out


def test_bad_arguments_give_one_line_and_exit_2(karlsruhe_db):
    for args in (["pairs", "--near", "49.0"], ["pairs", "--near", "49,8"], ["pairs", "--bbox", "9,49,8,50"],
                 ["pair", "999"], ["pair", "1", "--crs", "EPSG:0"]):
        code, out = run(*args, "--db", karlsruhe_db)
        assert code == 2, (args, out)
        assert out.startswith("mri3d: error: ") and len(out.strip().splitlines()) == 1


def test_map_writes_a_png_of_the_drive(karlsruhe_db, tmp_path):
    import cv2

    code, out = run("map", "--db", karlsruhe_db, "--out", tmp_path / "track.png")
    assert code == 0, out
    picture = cv2.imread(str(tmp_path / "track.png"))
    assert picture is not None and picture.shape[0] > 300 and picture.shape[1] > 500
    assert picture.std() > 5  # not a blank canvas
    code, out = run("map", "--db", karlsruhe_db, "--out", tmp_path / "none.png", "--drive", "nope")
    assert code == 2 and "drive" in out
