"""The real Karlsruhe drive: physical facts that no code here chose."""

import json

import numpy as np
import pytest
from conftest import FIXTURES, GEOID_GRID, shared
from pyproj import Geod

from mri3d.catalog import pair_json
from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.sources.karlsruhe import manifest_from_sequence, read_calib

SEQ = FIXTURES / "karlsruhe" / "2010_03_09_drive_0023"
INS = SEQ / "2010_03_09_drive_0023_Images" / "insdata.txt"
GEOD = Geod(ellps="WGS84")


def insdata():
    return np.loadtxt(INS)


def pairs(db_path):
    with Store(db_path) as store:
        return [pair_json(store, i) for i in range(1, 11)]


def test_baseline_is_the_calibrations(karlsruhe_db):
    # calib.txt's raw stereo extrinsic T (metres) is independent of the rectified P2_roi the manifest uses.
    T = read_calib(SEQ / "calib.txt")["T"]
    for p in pairs(karlsruhe_db):
        assert p["baseline_m"] == pytest.approx(np.linalg.norm(T), abs=2e-3)
        # the right camera is to the right: +x of the left camera
        assert p["T_left_from_right"][0][3] > 0.57


def test_distance_travelled_matches_the_gnss_track(karlsruhe_db):
    ps = pairs(karlsruhe_db)
    enu = np.array([p["left"]["position"]["enu_m"] for p in ps])
    stored = np.sum(np.linalg.norm(np.diff(enu[:, :2], axis=0), axis=1))
    rows = insdata()[:10]
    _, _, d = GEOD.inv(rows[:-1, 2], rows[:-1, 1], rows[1:, 2], rows[1:, 1])
    assert stored == pytest.approx(np.sum(d), rel=1e-4)
    # and the source's own local x/y columns (a Mercator projection) agree to 0.3 % (SOURCE.md: 0.1 %)
    xy = np.sum(np.linalg.norm(np.diff(rows[:, 4:6], axis=0), axis=1))
    assert stored == pytest.approx(xy, rel=3e-3)
    assert 11.0 < stored < 14.0  # ~1.3 m a frame at ~12 m/s


def test_heading_matches_the_ins_yaw_column(karlsruhe_db):
    """The INS yaw column (0 = east, CCW; SOURCE.md: matches the track to ~0.05 rad) vs the optical axis."""
    rows = insdata()[:10]
    for p, row in zip(pairs(karlsruhe_db), rows):
        R = np.array(p["left"]["R_enu_from_cam"])
        forward = R[:, 2]
        heading = np.arctan2(forward[1], forward[0])
        assert heading == pytest.approx(row[9], abs=0.05)
        assert p["left"]["attitude_deg"]["yaw"] == pytest.approx(np.degrees(heading), abs=1e-6)
        # the rig looks 5.07 deg down from the road (bench/karlsruhe_road_plane.py), the road climbs ~0.7 deg
        assert -np.sin(np.radians(6.0)) < forward[2] < -np.sin(np.radians(3.0))


def test_heights_are_ellipsoidal(karlsruhe_db):
    rows = insdata()[:10]
    for p, row in zip(pairs(karlsruhe_db), rows):
        # altitude above sea level + ~48.2 m of EGM96 undulation
        assert p["left"]["position"]["h_m"] - row[3] == pytest.approx(48.18, abs=0.02)


def test_reingest_adds_nothing(karlsruhe_db):
    with Store(karlsruhe_db) as store:
        before = store.counts()["pair"], store.counts()["image"], store.counts()["trajectory_sample"]
        report = ingest(store, load_manifest(FIXTURES / "karlsruhe" / "manifest.json"))
        after = store.counts()["pair"], store.counts()["image"], store.counts()["trajectory_sample"]
    assert report.stored == 0 and report.already_stored == 10
    assert before == after


@pytest.mark.shared_data
def test_full_40_pair_sequence_from_shared(tmp_path):
    seq = shared("karlsruhe_2010_03_09_drive_0023", "2010_03_09_drive_0023")
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps(manifest_from_sequence(seq, manifest, geoid_grid=GEOID_GRID)))
    with Store(tmp_path / "db.sqlite") as store:
        report = ingest(store, load_manifest(manifest))
        assert report.stored == 40, report.summary()
        first, last = pair_json(store, 1), pair_json(store, 40)
    d = np.linalg.norm(np.subtract(last["left"]["position"]["enu_m"], first["left"]["position"]["enu_m"]))
    rows = insdata()
    _, _, chord = GEOD.inv(rows[0, 2], rows[0, 1], rows[39, 2], rows[39, 1])
    # SOURCE.md says "roughly the first 25 m"; the GNSS says ~47 m for frames 0-39, and so must we
    assert d == pytest.approx(chord, rel=1e-3)


def test_each_pair_gets_its_own_features_when_the_next_is_prepared_ahead(karlsruhe_db):
    """Ingest computes the next exposures' features (two at once) while it writes this one: every stored image's
    keypoints are SIFT of its own file (first, a middle and the last pair), and the pairs are stored in the source's
    order."""
    import cv2

    from mri3d.vision.features import MAX_FEATURES, MAX_SIDE_PX, extract

    manifest = json.loads((FIXTURES / "karlsruhe" / "manifest.json").read_text())
    with Store(karlsruhe_db) as store:
        rows = [store.get_pair(i) for i in range(1, 11)]
        assert [r["t_s"] for r in rows] == sorted(r["t_s"] for r in rows)
        for pair_id in (1, 6, 10):
            row, entry = rows[pair_id - 1], manifest["pairs"][pair_id - 1]
            for side in ("left", "right"):
                gray = cv2.imread(str(FIXTURES / "karlsruhe" / entry[side]), cv2.IMREAD_GRAYSCALE)
                kp, desc = extract(gray, MAX_SIDE_PX, MAX_FEATURES)
                stored_kp, stored_desc = store.get_features(row[f"{side}_image_id"])
                assert np.array_equal(stored_kp, kp) and np.array_equal(stored_desc, desc), (pair_id, side)
