"""The manifest format: every bad field named, nothing stored on error, photo sets and NMEA trajectories."""

import json

import numpy as np
import pytest
from conftest import FIXTURES, KARLSRUHE_MANIFEST, absolute

from mri3d.catalog import image_json
from mri3d.db.store import Store
from mri3d.errors import InputError
from mri3d.frames.geodesy import LocalFrame
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.sources.nmea import read_nmea

BASE = KARLSRUHE_MANIFEST.parent


@pytest.fixture
def manifest():
    return absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))


def write(tmp_path, m, name="m.json"):
    path = tmp_path / name
    path.write_text(json.dumps(m))
    return path


@pytest.mark.parametrize("edit, field", [
    (lambda m: m.pop("format"), "format"),
    (lambda m: m.update(format="other/2"), "format"),
    (lambda m: m["rig"]["cameras"]["left"].update(K="wide"), "rig.cameras.left.K"),
    (lambda m: m["rig"]["cameras"]["left"].update(K=[[1, 0, 0], [0, 1, 0]]), "rig.cameras.left.K"),
    (lambda m: m["rig"]["cameras"]["left"].update(size_px=[1344, "372"]), "rig.cameras.left.size_px"),
    (lambda m: m["rig"]["cameras"]["right"].pop("T_left_from_cam"), "rig.cameras.right"),
    (lambda m: m["rig"]["cameras"]["right"].update(T_wheel_from_cam=np.eye(4).tolist()), "rig.cameras.right"),
    (lambda m: m["rig"]["cameras"]["left"].update(T_imu_from_cam=(2 * np.eye(4)).tolist()),
     "rig.cameras.left.T_imu_from_cam"),
    (lambda m: m["rig"].update(stereo=["left", "middle"]), "rig.stereo"),
    (lambda m: m["trajectory"].update(height_datum="sea"), "height_datum"),
    (lambda m: m["trajectory"].update(format="gpx"), "trajectory.format"),
    (lambda m: m["trajectory"]["columns"].update(lat_deg=42), "trajectory.columns.lat_deg"),
    (lambda m: m["pairs"][3].update(time_s="noon"), "pairs[3].time_s"),
    (lambda m: m["pairs"][0].pop("left"), "pairs[0].left"),
    (lambda m: m.update(pairs=[]), "pairs"),
])
def test_bad_fields_are_named(tmp_path, manifest, edit, field):
    edit(manifest)
    with pytest.raises(InputError) as err:
        load_manifest(write(tmp_path, manifest))
    assert field in str(err.value)


def test_not_json_and_missing_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_manifest(bad)
    with pytest.raises(InputError, match="does not exist"):
        load_manifest(tmp_path / "absent.json")


def test_nan_in_the_trajectory_is_named(tmp_path, manifest):
    lines = (BASE / "2010_03_09_drive_0023/2010_03_09_drive_0023_Images/insdata.txt").read_text().splitlines()
    fields = lines[5].split()
    fields[1] = "nan"
    lines[5] = " ".join(fields)
    (tmp_path / "ins.txt").write_text("\n".join(lines))
    manifest["trajectory"]["path"] = str(tmp_path / "ins.txt")
    with pytest.raises(InputError, match="lat_deg.*row 5"):
        load_manifest(write(tmp_path, manifest))


def test_bad_images_skip_their_pair_and_the_rest_is_stored(tmp_path, manifest):
    broken = tmp_path / "broken.png"
    good = (BASE / manifest["pairs"][2]["left"])
    broken.write_bytes(good.read_bytes()[:5000])  # a truncated PNG
    manifest["pairs"][2]["left"] = str(broken)
    manifest["pairs"][4]["right"] = str(tmp_path / "missing.png")
    wrong_size = tmp_path / "small.png"
    import cv2

    cv2.imwrite(str(wrong_size), np.zeros((10, 10), np.uint8))
    manifest["pairs"][6]["left"] = str(wrong_size)
    with Store(tmp_path / "db.sqlite") as store:
        report = ingest(store, load_manifest(write(tmp_path, manifest))).summary()
        assert report["stored"] == 7
        assert report["skipped_by_reason"] == {"image_size_mismatch": 1, "missing_image": 1, "unreadable_image": 1}
        assert {s["frame"] for s in report["skipped_items"]} == {"000002", "000004", "000006"}
        assert store.counts()["image"] == 14 and store.counts()["pair"] == 7
        # fixed input, rerun: the three come in, nothing is doubled
        fixed = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
        again = ingest(store, load_manifest(write(tmp_path, fixed, "fixed.json"))).summary()
        assert again["stored"] == 3 and again["already_stored"] == 7
        assert store.counts()["pair"] == 10


def test_a_changed_calibration_under_the_same_rig_name_is_refused(tmp_path, manifest):
    with Store(tmp_path / "db.sqlite") as store:
        ingest(store, load_manifest(write(tmp_path, manifest)))
        before = store.counts()
        manifest["rig"]["cameras"]["left"]["K"][0][0] += 1.0
        with pytest.raises(InputError, match="different calibration"):
            ingest(store, load_manifest(write(tmp_path, manifest, "changed.json")))
        assert store.counts() == before


def test_photo_set_with_known_poses(tmp_path):
    """Images that are not pairs, with their poses given: stored as 'imported' exactly as given."""
    img = (BASE / "2010_03_09_drive_0023/2010_03_09_drive_0023_Images/I1_000000.png").resolve()
    rng = np.random.default_rng(3)
    poses = []
    for k in range(3):
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()
        T[:3, 3] = rng.normal(0, 20, 3)
        poses.append(T)
    m = {"format": "mri3d-manifest/1", "name": "photos", "origin": {"lat_deg": 49.0, "lon_deg": 8.4, "h_m": 150.0},
         "rig": {"name": "phone", "cameras": {"phone": {"K": [[645.0, 0, 672.0], [0, 645.0, 186.0], [0, 0, 1]],
                                                         "size_px": [1344, 372], "dist": [0.01, -0.002, 0, 0],
                                                         "T_imu_from_cam": np.eye(4).tolist()}}},
         "images": [{"camera": "phone", "path": str(img), "T_enu_from_cam": T.tolist(), "frame": f"p{k}",
                     "sigma_position_m": 0.02, "sigma_attitude_deg": 0.05} for k, T in enumerate(poses)]}
    with Store(tmp_path / "db.sqlite") as store:
        report = ingest(store, load_manifest(write(tmp_path, m)))
        assert report.stored == 3 and store.counts()["pair"] == 0
        assert store.counts()["blob"] == 1  # the same file three times is stored once
        for k, T in enumerate(poses):
            j = image_json(store, k + 1)
            np.testing.assert_allclose(np.array(j["T_enu_from_cam"]), T, atol=1e-12)  # re-orthonormalised
            assert j["pose_source"] == "imported"
            np.testing.assert_allclose(j["sigma"]["enu_m"], 0.02)
            np.testing.assert_allclose(j["camera"]["dist"], [0.01, -0.002, 0, 0])


def test_nmea_trajectory_with_track_yaw(tmp_path):
    """A rig with GNSS only: position from GGA, height from GGA's own geoid separation, yaw from the track."""
    log = FIXTURES / "nmea" / "bt451.log"
    track = read_nmea(log)
    img = (BASE / "2010_03_09_drive_0023/2010_03_09_drive_0023_Images").resolve()
    t_mid = 0.5 * (track.t_s[1] + track.t_s[2])
    m = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    m["trajectory"] = {"format": "nmea", "path": str(log), "height_datum": "receiver",
                       "track": {"baseline_m": 5.0}}
    m["origin"] = {"lat_deg": float(track.lat_deg[0]), "lon_deg": float(track.lon_deg[0]), "h_m": 0.0}
    m["pairs"] = [{"time_s": t_mid, "left": str(img / "I1_000000.png"), "right": str(img / "I2_000000.png")}]
    with Store(tmp_path / "db.sqlite") as store:
        report = ingest(store, load_manifest(write(tmp_path, m)))
        assert report.stored == 1, report.summary()
        j = image_json(store, 1)
    frame = LocalFrame(track.lat_deg[0], track.lon_deg[0], 0.0)
    gga = frame.enu_from_geodetic(track.lat_deg[1:3], track.lon_deg[1:3], track.h_msl_m[1:3] + track.geoid_sep_m[1:3])
    np.testing.assert_allclose(j["position"]["enu_m"], gga.mean(axis=0), atol=1e-6)  # camera at the antenna here
    # yaw from the track agrees with the receiver's own course over ground (clockwise from north)
    yaw_from_course = 90.0 - track.course_deg[1]
    assert (j["attitude_deg"]["yaw"] - yaw_from_course + 180) % 360 - 180 == pytest.approx(0, abs=3.0)
