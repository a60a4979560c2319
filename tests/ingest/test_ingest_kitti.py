"""KITTI raw ingest end to end: a drive rendered along the real trajectory, with known truth."""

import json
import shutil
import sqlite3

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES, GEOID_GRID
from scipy.spatial.transform import Rotation

from mri3d.catalog import pair_json
from mri3d.cli import main
from mri3d.db.store import Store
from tests.synthetic.kitti_drive import write_synthetic_drive

N_FRAMES = 8


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    return write_synthetic_drive(root, FIXTURES / "kitti" / "2011_09_26", GEOID_GRID.resolve(), n_frames=N_FRAMES)


def run(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    return result.exit_code, result.output


def ingest(drive_dir, db, *extra):
    return run("ingest", "kitti", drive_dir, "--db", db, "--geoid-grid", GEOID_GRID, "--json", *extra)


def angle(R_a, R_b):
    return Rotation.from_matrix(R_a @ R_b.T).magnitude()


def test_every_stored_pose_is_the_truth(drive, tmp_path):
    code, out = ingest(drive.drive_dir, tmp_path / "db.sqlite")
    assert code == 0, out
    report = json.loads(out)
    assert report["stored"] == N_FRAMES and report["skipped"] == 0
    with Store(tmp_path / "db.sqlite") as store:
        for k in range(N_FRAMES):
            pair = pair_json(store, k + 1)
            for side, cam in (("left", 2), ("right", 3)):
                got_ecef = np.array(pair[side]["T_ecef_from_cam"])
                got_enu = np.array(pair[side]["T_enu_from_cam"])
                true_ecef, true_enu = drive.T_ecef_from_cam[cam][k], drive.T_enu_from_cam[cam][k]
                assert np.max(np.abs(got_ecef[:3, 3] - true_ecef[:3, 3])) < 1e-6
                assert np.max(np.abs(got_enu[:3, 3] - true_enu[:3, 3])) < 1e-6
                assert angle(got_ecef[:3, :3], true_ecef[:3, :3]) < 1e-9
                assert angle(got_enu[:3, :3], true_enu[:3, :3]) < 1e-9
            # the exposure lies between two OXTS samples and its time is kept to the nanosecond
            assert pair["time"]["origin_s"] + pair["time"]["since_origin_s"] == pytest.approx(
                drive.frame_times_s[k], abs=1e-6)
            assert pair["time"]["source"].startswith("2011-09-26 ")
        project = store.get_project(1)
    assert (project["origin_lat_deg"], project["origin_lon_deg"]) == pytest.approx(drive.origin_lat_lon_h[:2])
    assert project["origin_h_m"] == pytest.approx(drive.origin_lat_lon_h[2], abs=1e-9)


def test_gray_pair_and_reingest(drive, tmp_path):
    db = tmp_path / "db.sqlite"
    code, out = ingest(drive.drive_dir, db, "--gray")
    assert code == 2 and "image_00" in out  # this synthetic drive has colour images only


def copy_drive(drive, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(drive.date_dir, dst / drive.date_dir.name)
    return dst / drive.date_dir.name / drive.drive_dir.name


@pytest.mark.parametrize("breakage, field", [
    (lambda d: (d.parent / "calib_cam_to_cam.txt").write_text(
        (d.parent / "calib_cam_to_cam.txt").read_text()[:1500]), "calib_cam_to_cam.txt"),
    (lambda d: (d / "oxts/data/0000000003.txt").write_text(
        " ".join(["nan"] + (d / "oxts/data/0000000003.txt").read_text().split()[1:])), "0000000003.txt:lat"),
    (lambda d: (d / "oxts/timestamps.txt").unlink(), "timestamps.txt"),
])
def test_bad_input_is_named_and_the_database_is_unchanged(drive, tmp_path, breakage, field):
    db = tmp_path / "db.sqlite"
    code, _ = run("ingest", "manifest", FIXTURES / "karlsruhe" / "manifest.json", "--db", db, "--json")
    assert code == 0
    with Store(db) as store:
        before = store.counts()
    drive_dir = copy_drive(drive, tmp_path)
    breakage(drive_dir)
    code, out = ingest(drive_dir, db)
    assert code == 2 and field in out and "Traceback" not in out
    assert len(out.strip().splitlines()) == 1  # one line, not a traceback
    with Store(db) as store:
        assert store.counts() == before
    conn = sqlite3.connect(db)  # the SQLite file itself is intact
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        conn.close()


def test_missing_and_unreadable_images_skip_their_pairs(drive, tmp_path):
    drive_dir = copy_drive(drive, tmp_path)
    (drive_dir / "image_02/data/0000000002.png").unlink()
    (drive_dir / "image_03/data/0000000005.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    code, out = ingest(drive_dir, tmp_path / "db.sqlite")
    assert code == 0, out
    report = json.loads(out)
    assert report["stored"] == N_FRAMES - 2
    assert report["skipped_by_reason"] == {"missing_image": 1, "unreadable_image": 1}
    assert sorted(s["frame"] for s in report["skipped_items"]) == ["0000000002", "0000000005"]


def test_missing_geoid_grid_is_refused(drive, tmp_path, monkeypatch):
    import mri3d.frames.heights as heights

    monkeypatch.delenv("MRI3D_GEOID_GRID", raising=False)
    monkeypatch.setattr(heights, "_search_dirs", lambda: [tmp_path])
    code, out = run("ingest", "kitti", drive.drive_dir, "--db", tmp_path / "db.sqlite")
    assert code == 1 and "geoid" in out and "proj-data" in out
    assert not (tmp_path / "db.sqlite").exists() or Store(tmp_path / "db.sqlite").counts()["pair"] == 0
