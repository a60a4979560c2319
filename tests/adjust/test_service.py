"""The drive adjustment service (``mri3d.adjust.service``), ``mri3d adjust`` and the audit's ``adjustment``, on
copies of the bundled Karlsruhe database.

The drive's problem is built once by the real ``build_problem`` (stored SIFT features, tracks, direct poses),
limited to its 400 longest tracks (``max_tracks``) so that every adjustment here takes about a second; the
service's ``build_problem`` is replaced by one that hands out that problem. What is checked: after applying,
every image's current pose is 'adjusted' (HTTP and ``mri3d image`` say so, ``load_camera`` returns it), the
direct pose stays in the history, the shift equals the report's, the right camera is rigidly tied to the left
(pose and covariance), each image's landmark row holds the multi-view landmarks, which reproject onto its
stored keypoints; the run is recorded and the audit shows it; ``--no-apply``, a refused calibration and an
unknown drive change nothing. A synthetic drive (tests/synthetic/bundle_scene.py) with a 90 degree turn checks
that an estimated mount is stored with the run. The migration 0005 is applied to an old database.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import copy_db
from synthetic.bundle_scene import make_bundle_scene

from mri3d.adjust import service
from mri3d.adjustment.bundle_inputs import BiasPrior, ControlPoints, MountPrior, Navigation, Observations, StereoRig
from mri3d.api.app import create_app
from mri3d.cli import main
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.measure.rays import load_camera, rig_jacobian

DRIVE = "2010_03_09_drive_0023"
MAX_TRACKS = 400


@pytest.fixture(scope="module")
def problem(karlsruhe_db, tmp_path_factory):
    from mri3d.adjust.problem import build_problem

    path = copy_db(karlsruhe_db, tmp_path_factory.mktemp("problem") / "p.sqlite")
    with Store(path, create=False) as store:
        return build_problem(store, DRIVE, max_tracks=MAX_TRACKS)


@pytest.fixture
def use_problem(problem, monkeypatch):
    calls = []

    def fake(store, drive, **kwargs):
        calls.append((drive, kwargs))
        if str(drive) != DRIVE:
            raise NotFoundError(f"no drive {drive!r}", "drive")
        return problem

    monkeypatch.setattr(service, "build_problem", fake)
    return calls


def snapshot(store: Store) -> dict:
    """Everything an adjustment may write: current poses, pose histories, landmark rows, runs."""
    drive = store.find_drive(DRIVE)
    out = {"runs": store.adjustment_runs(drive["id"])}
    for r in store.image_ids(drive["id"]):
        img = store.get_image(r["id"])
        lm = store.get_landmarks(r["id"])
        out[r["id"]] = (img["pose_source"], img["T_enu_from_cam"], len(store.pose_history(r["id"])),
                        [a.tolist() for a in lm] if lm is not None else None)
    return out


@pytest.fixture(scope="module")
def adjusted(karlsruhe_db, problem, tmp_path_factory):
    """A copy adjusted once through ``mri3d adjust`` (JSON report to --out): (path, report, direct poses)."""
    path = copy_db(karlsruhe_db, tmp_path_factory.mktemp("adjusted") / "a.sqlite")
    with Store(path, create=False) as store:
        direct = {r["id"]: store.get_image(r["id"]) for r in store.image_ids()}
        old_landmarks = {i: store.get_landmarks(i) for i in direct}
    mp = pytest.MonkeyPatch()
    mp.setattr(service, "build_problem", lambda store, drive, **kw: problem)
    out = tmp_path_factory.mktemp("out")
    try:
        result = CliRunner().invoke(main, ["adjust", "--db", str(path), "--out", str(out)])
    finally:
        mp.undo()
    assert result.exit_code == 0, result.output
    assert "image residual RMS" in result.output and "applied: 20 images" in result.output
    report = json.loads((out / "adjustment.json").read_text())
    return path, report, direct, old_landmarks


def test_apply_stores_adjusted_poses_and_keeps_the_direct_ones(adjusted, problem):
    path, report, direct, _ = adjusted
    assert report["applied"] and report["exposures"] == 10 and report["images"] == 20
    assert report["observations"] == problem.observations.count and report["run_id"] == 1
    r = report["image_residuals_px"]
    assert r["after"]["rms"] < r["before"]["rms"] and r["after"]["median"] < r["before"]["median"]
    assert report["y_parallax_px"]["after"]["count"] > 100
    assert report["bias"] is not None and report["mount"] is None and report["refused"] is None
    assert set(report["timings_s"]) == {"build_problem", "adjust", "store"}
    by_left = {e["left_image_id"]: e for e in report["pose_corrections"]["exposures"]}
    T_lr = problem.rig.T_left_from_right
    with Store(path, create=False) as store:
        for left_id, right_id in problem.image_ids:
            left, right = load_camera(store, int(left_id)), load_camera(store, int(right_id))
            for cam in (left, right):
                img = store.get_image(cam.image_id)
                assert img["pose_source"] == "adjusted"
                history = store.pose_history(cam.image_id)
                assert [h["source"] for h in history] == ["direct", "adjusted"] and history[1]["current"] == 1
                assert np.allclose(cam.T_enu_from_cam, img["T_enu_from_cam"])  # measurement reads the adjusted pose
                assert not np.allclose(cam.T_enu_from_cam, direct[cam.image_id]["T_enu_from_cam"], atol=1e-6)
            shift = left.T_enu_from_cam[:3, 3] - np.array(direct[int(left_id)]["T_enu_from_cam"])[:3, 3]
            assert np.allclose(shift, by_left[int(left_id)]["shift_enu_m"], atol=1e-9)
            assert np.allclose(right.T_enu_from_cam, left.T_enu_from_cam @ T_lr, atol=1e-9)
            J = rig_jacobian(left.T_enu_from_cam[:3, 3], right.T_enu_from_cam[:3, 3])
            assert np.allclose(right.covariance, J @ left.covariance @ J.T, rtol=1e-9, atol=1e-15)
            assert np.all(np.linalg.eigvalsh(left.covariance) > 0)
            assert store.get_image(int(left_id))["lat_deg"] != direct[int(left_id)]["lat_deg"]  # position moved too
            for cam in (left, right):  # what a second adjustment starts from: the direct pose, not the current one
                d = store.direct_pose(cam.image_id)
                assert d["T_enu_from_cam"] == direct[cam.image_id]["T_enu_from_cam"]
                assert d["covariance"] == direct[cam.image_id]["pose_covariance"]


def test_landmarks_are_the_multi_view_ones_and_reproject(adjusted, problem):
    path, _, _, old = adjusted
    with Store(path, create=False) as store:
        for image_id in problem.image_ids.ravel():
            image_id = int(image_id)
            idx, xyz, cov = store.get_landmarks(image_id)
            assert len(idx) > 50 and len(np.unique(idx)) == len(idx)
            assert not (len(idx) == len(old[image_id][0]) and np.array_equal(idx, old[image_id][0]))
            assert np.all(np.linalg.eigvalsh(cov) > 0) and np.all(np.isfinite(xyz))
            cam = load_camera(store, image_id)
            kp, _ = store.get_features(image_id)
            T = cam.T_enu_from_cam
            x = (xyz - T[:3, 3]) @ T[:3, :3]
            assert np.all(x[:, 2] > 0)
            uv = x[:, :2] / x[:, 2:] * np.diag(cam.K)[:2] + cam.K[:2, 2]
            err = np.linalg.norm(uv - kp[idx], axis=1)  # the Karlsruhe images are rectified: no distortion
            assert np.median(err) < 1.0 and np.percentile(err, 95) < 3.0, (image_id, np.median(err))


def test_a_second_adjustment_starts_again_from_the_direct_poses(adjusted, problem, tmp_path):
    """The real build_problem on an adjusted drive reads the direct poses (Store.direct_pose), not the current
    ones; the second run adds one more 'adjusted' pose to each history and lands where the first did."""
    path, report, _, _ = adjusted
    again = copy_db(path, tmp_path / "again.sqlite")
    with Store(again, create=False) as store:
        second = service.adjust_stored_drive(store, DRIVE, max_tracks=MAX_TRACKS)
        assert second["run_id"] == 2 and len(store.adjustment_runs(store.find_drive(DRIVE)["id"])) == 2
        for left_id, _ in problem.image_ids:
            assert [h["source"] for h in store.pose_history(int(left_id))] == ["direct", "adjusted", "adjusted"]
        # shift = adjusted minus the problem's navigation pose: equal shifts mean it started from the direct poses
        first = {e["left_image_id"]: e["shift_enu_m"] for e in report["pose_corrections"]["exposures"]}
        for e in second["pose_corrections"]["exposures"]:
            assert np.allclose(e["shift_enu_m"], first[e["left_image_id"]], atol=1e-6)


def test_relocalisation_uses_the_adjusted_poses_and_landmarks(adjusted):
    """A stored left image sent as a photo comes back at its adjusted pose, not at its direct one."""
    from mri3d.relocalize.query import relocalize

    path, _, direct, _ = adjusted
    with Store(path, create=False) as store:
        img = store.get_image(3)
        out = relocalize(store, Path(img["source_path"]).read_bytes(), camera={"K": img["K"], "dist": img["dist"]},
                         use_exif=False)
    T = np.array(out["T_enu_from_cam"])
    to_adjusted = np.linalg.norm(T[:3, 3] - np.array(img["T_enu_from_cam"])[:3, 3])
    to_direct = np.linalg.norm(T[:3, 3] - np.array(direct[3]["T_enu_from_cam"])[:3, 3])
    assert to_adjusted < 0.05 and to_adjusted < to_direct / 3, (to_adjusted, to_direct)


def test_the_run_is_recorded_and_the_audit_and_image_json_show_it(adjusted):
    path, report, _, _ = adjusted
    with Store(path, create=False) as store:
        drive = store.find_drive(DRIVE)
        runs = store.adjustment_runs(drive["id"])
        assert len(runs) == 1 and runs[0]["applied"] is True and runs[0]["rig_id"] == drive["rig_id"]
        assert runs[0]["options"]["calibrate"] == [] and runs[0]["delta_boresight_rad"] is None
        assert runs[0]["report"]["sigma0"] == report["sigma0"]
        assert store.latest_adjustment(drive["id"])["id"] == runs[0]["id"]
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    r = client.get("/api/v1/images/1")
    assert r.status_code == 200 and r.get_json()["pose_source"] == "adjusted"
    assert [p["source"] for p in r.get_json()["pose_history"]] == ["direct", "adjusted"]
    r = client.get(f"/api/v1/audit/drives/{DRIVE}")
    assert r.status_code == 200
    adj = r.get_json()["adjustment"]
    assert adj["run_id"] == 1 and adj["applied"] is True
    assert adj["report"]["image_residuals_px"]["after"]["rms"] == report["image_residuals_px"]["after"]["rms"]
    assert "exposures" not in adj["report"]["pose_corrections"]
    spec = client.get("/api/v1/openapi.json").get_json()
    assert "adjustment" in spec["paths"]["/api/v1/audit/drives/{drive}"]["get"]["description"]
    result = CliRunner().invoke(main, ["image", "2", "--db", str(path)])
    assert result.exit_code == 0 and json.loads(result.output)["pose_source"] == "adjusted"


def test_the_audit_report_has_the_adjustment_section_and_plot(adjusted, tmp_path):
    path, report, _, _ = adjusted
    out = tmp_path / "audit"
    result = CliRunner().invoke(main, ["audit", "--db", str(path), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    audit = json.loads((out / "audit.json").read_text())
    adj = audit["adjustment"]
    assert adj["run_id"] == report["run_id"] and len(adj["report"]["pose_corrections"]["exposures"]) == 10
    assert (out / "adjustment_track.png").stat().st_size > 10_000
    html_text = (out / "report.html").read_text()
    section = html_text[html_text.index("<h2>Adjustment</h2>"):html_text.index("<h2>Plots</h2>")]
    rms = report["image_residuals_px"]
    assert f"{rms['before']['rms']:.3f} &rarr; {rms['after']['rms']:.3f}" in section
    assert f"run</th><td>{report['run_id']} " in section and "applied" in section
    assert 'data-file="adjustment_track.png"' in html_text
    for name in ("bias.t_e", "bias.theta_u"):
        assert f"<td>{name}</td>" in section


def test_the_audit_report_of_a_drive_never_adjusted_says_so(karlsruhe_db, tmp_path):
    out = tmp_path / "audit"
    result = CliRunner().invoke(main, ["audit", "--db", str(karlsruhe_db), "--out", str(out), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "audit.json").read_text())["adjustment"] is None
    assert "has not been adjusted" in (out / "report.html").read_text()
    assert not (out / "adjustment_track.png").exists()


def test_no_apply_changes_nothing(karlsruhe_db, tmp_path, use_problem):
    path = copy_db(karlsruhe_db, tmp_path / "n.sqlite")
    with Store(path, create=False) as store:
        before = snapshot(store)
    result = CliRunner().invoke(main, ["adjust", "--db", str(path), "--drive", DRIVE, "--no-apply", "--json",
                                       "--window", "2", "--out", str(tmp_path / "o")])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["applied"] is False and report["run_id"] is None
    assert json.loads((tmp_path / "o" / "adjustment.json").read_text())["sigma0"] == report["sigma0"]
    assert use_problem[0][1]["window"] == 2
    with Store(path, create=False) as store:
        assert snapshot(store) == before


def test_a_refused_calibration_changes_nothing(karlsruhe_db, tmp_path, use_problem):
    """Ten pairs on a nearly straight road determine no mount component: asking for them is refused."""
    path = copy_db(karlsruhe_db, tmp_path / "r.sqlite")
    with Store(path, create=False) as store:
        before = snapshot(store)
        with pytest.raises(GeometryError, match="mount.lever_arm_x") as err:
            service.adjust_stored_drive(store, DRIVE, calibrate=("lever-arm",))
        assert err.value.field == "calibrate" and "mount.boresight" not in str(err.value)
        report = service.adjust_stored_drive(store, DRIVE, calibrate="boresight,lever-arm", apply=False)
        assert report["mount"]["requested"] == ["boresight", "lever-arm"]
        assert set(report["refused"]["components"]) <= {f"mount.{c}_{a}" for c in ("lever_arm", "boresight")
                                                        for a in "xyz"}
        assert "mount.lever_arm_x" in report["refused"]["components"]
        assert set(report["mount"]["determined"]) == {f"mount.{c}_{a}" for c in ("lever_arm", "boresight")
                                                      for a in "xyz"}
        assert snapshot(store) == before
    result = CliRunner().invoke(main, ["adjust", "--db", str(path), "--calibrate", "lever-arm"])
    assert result.exit_code == 1 and "does not determine" in result.output
    with Store(path, create=False) as store:
        assert snapshot(store) == before


def test_bad_input_and_unknown_drive(karlsruhe_db, tmp_path, use_problem):
    path = copy_db(karlsruhe_db, tmp_path / "u.sqlite")
    with Store(path, create=False) as store:
        before = snapshot(store)
        with pytest.raises(NotFoundError):
            service.adjust_stored_drive(store, "no such drive")
        with pytest.raises(InputError, match="calibrate"):
            service.adjust_stored_drive(store, DRIVE, calibrate=("intrinsics",))
        with pytest.raises(InputError, match="IMU axes"):
            service.adjust_stored_drive(store, DRIVE, calibrate="boresight-w")
    for args in (["--drive", "nope"], ["--calibrate", "focal"], ["--window", "0"], ["--max-tracks", "5"]):
        result = CliRunner().invoke(main, ["adjust", "--db", str(path), *args])
        assert result.exit_code == 2, (args, result.output)
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    r = client.get("/api/v1/audit/drives/nope")
    assert r.status_code == 404 and r.mimetype == "application/problem+json"
    assert use_problem == []  # nothing got as far as building a problem
    with Store(path, create=False) as store:
        assert snapshot(store) == before
        assert service.adjustment_summary(store, store.find_drive(DRIVE)["id"]) is None


def _synthetic_problem(problem, bias: bool, heading_sigma_deg: float = 0.1):
    """The 10 Karlsruhe exposures' ids on a synthetic drive with a 90 degree turn, a 0.5 deg boresight error and
    control points (1 cm) on landmarks along it; with or without the drive-wide navigation bias (prior 0.3 m,
    0.1 deg in roll and pitch, ``heading_sigma_deg`` in heading)."""
    s = make_bundle_scene(n_exposures=len(problem.pair_ids), spacing_m=3.0, turn_deg=90.0, seed=3,
                          bias_t_enu_m=np.zeros(3), bias_theta_enu_rad=np.zeros(3),
                          sigma_lever_arm_m=(0.01, 0.01, 0.01), landmarks_per_exposure=40)
    obs = Observations(s.exposure, s.camera, s.landmark, s.uv_px, s.sigma_px)
    gcp = np.unique([s.landmark[np.flatnonzero(s.exposure == i)[0]] for i in (0, 3, 6, 9)])
    control = ControlPoints(gcp, s.landmarks_enu[gcp], np.repeat(1e-4 * np.eye(3)[None], len(gcp), axis=0))
    return dataclasses.replace(
        problem, navigation=Navigation(s.G_enu_from_left, s.G_covariance, s.T_imu_from_left_nominal),
        rig=StereoRig(s.K_left, s.K_right, s.T_left_from_right), observations=obs,
        keypoint_index=np.arange(obs.count), landmarks_enu=None, control=control, check=None,
        control_names=[f"gcp{k}" for k in range(len(gcp))], check_names=[],
        bias_prior=BiasPrior([0.3, 0.3, 0.3], np.radians([0.1, 0.1, heading_sigma_deg])) if bias else None,
        mount_prior=MountPrior(s.sigma_lever_arm_m, s.sigma_boresight_rad),
        statistics={"synthetic": True}, direct_covariance=None), s


def test_boresight_yaw_is_known_to_the_heading_bias_prior_on_level_ground(karlsruhe_db, tmp_path, problem,
                                                                         monkeypatch):
    """With the drive-wide bias estimated, even control points see only boresight yaw minus heading bias: the
    yaw is known to about the INS heading-bias prior, and the two are all but fully correlated. A 0.1 deg
    heading prior (a fifth of the 0.5 deg boresight prior) determines it; a 1 deg one does not, and then
    ``calibrate=boresight`` is refused on the yaw alone while ``boresight-x,boresight-y`` is applied."""
    tight, scene = _synthetic_problem(problem, bias=True, heading_sigma_deg=0.1)
    monkeypatch.setattr(service, "build_problem", lambda store, drive, **kw: tight)
    path = copy_db(karlsruhe_db, tmp_path / "y.sqlite")
    with Store(path, create=False) as store:
        before = snapshot(store)
        report = service.adjust_stored_drive(store, DRIVE, calibrate=["boresight"], apply=False)
        m = report["mount"]
        assert all(m["determined"][f"mount.boresight_{a}"] for a in "xyz"), m["determined"]
        assert report["refused"] is None
        sigma_z = m["sigma_boresight_deg"][2]
        assert 0.5 * 0.1 < sigma_z < 1.05 * 0.1, sigma_z              # the heading prior, not the images
        corr = np.array(m["correlation_with_bias"]["matrix"])
        assert m["correlation_with_bias"]["columns"][5] == "bias.theta_u"
        assert abs(corr[5, 5]) > 0.9, corr[5, 5]
        err = np.array(m["boresight_deg"]) - np.degrees(scene.boresight_error_rad)
        assert np.all(np.abs(err) < 3 * np.array(m["sigma_boresight_deg"])), (err, m["sigma_boresight_deg"])

        wide, _ = _synthetic_problem(problem, bias=True, heading_sigma_deg=1.0)
        monkeypatch.setattr(service, "build_problem", lambda store, drive, **kw: wide)
        report = service.adjust_stored_drive(store, DRIVE, calibrate=["boresight"], apply=False)
        det = report["mount"]["determined"]
        assert det["mount.boresight_x"] and det["mount.boresight_y"] and not det["mount.boresight_z"], det
        assert report["refused"]["components"] == ["mount.boresight_z"]
        assert "heading-bias prior" in report["refused"]["reason"]
        with pytest.raises(GeometryError, match="mount.boresight_z"):
            service.adjust_stored_drive(store, DRIVE, calibrate=["boresight"])
        assert snapshot(store) == before
        report = service.adjust_stored_drive(store, DRIVE, calibrate="boresight-x,boresight-y")
        assert report["applied"] and report["refused"] is None
        assert report["options"]["calibrate"] == ["boresight-x", "boresight-y"]
        assert store.latest_adjustment(store.find_drive(DRIVE)["id"])["id"] == report["run_id"]


def test_an_estimated_mount_is_stored_with_the_run(karlsruhe_db, tmp_path, problem, monkeypatch):
    synthetic, scene = _synthetic_problem(problem, bias=False)
    monkeypatch.setattr(service, "build_problem", lambda store, drive, **kw: synthetic)
    path = copy_db(karlsruhe_db, tmp_path / "m.sqlite")
    with Store(path, create=False) as store:
        report = service.adjust_stored_drive(store, DRIVE, calibrate=["boresight"])
        det = report["mount"]["determined"]
        assert det["mount.boresight_x"] and det["mount.boresight_y"] and det["mount.boresight_z"], det
        assert report["bias"] is None
        run = store.latest_adjustment(store.find_drive(DRIVE)["id"])
        assert run["applied"] and run["options"]["calibrate"] == ["boresight"] and run["id"] == report["run_id"]
        assert np.allclose(np.degrees(run["delta_boresight_rad"]), report["mount"]["boresight_deg"])
        sigma = np.radians(report["mount"]["sigma_boresight_deg"])
        assert np.all(np.abs(np.array(run["delta_boresight_rad"]) - scene.boresight_error_rad) < 4 * sigma)
        assert np.array(run["mount_covariance"]).shape == (6, 6) and len(run["mount_determined"]) == 6
        assert np.array(run["T_imu_from_left"]).shape == (4, 4)
        assert store.get_image(1)["pose_source"] == "adjusted"
        assert report["control"]["count"] == len(synthetic.control.index) and report["control"]["rms_m"] < 0.05
    # stored with the rig: every image of the rig shows its camera's calibrated mount beside the written one
    client = create_app({"DB_PATH": str(path), "TESTING": True}).test_client()
    pair = client.get("/api/v1/pairs/1").get_json()
    left, right = pair["left"]["camera"], pair["right"]["camera"]
    cal_l, cal_r = left["mount_calibration"], right["mount_calibration"]
    assert cal_l["run_id"] == cal_r["run_id"] == report["run_id"] and cal_l["calibrate"] == ["boresight"]
    np.testing.assert_allclose(cal_l["delta_boresight_deg"], report["mount"]["boresight_deg"], atol=1e-12)
    np.testing.assert_allclose(cal_l["sigma_boresight_deg"], report["mount"]["sigma_boresight_deg"], rtol=1e-9)
    # the rig is rigid: the run's correction of the left camera's written mount (the problem's nominal, the
    # synthetic drive's here), delta = T_cal inv(T_written), is carried to each camera's written mount
    delta = np.array(run["T_imu_from_left"]) @ np.linalg.inv(synthetic.navigation.T_imu_from_left)
    for cam in (left, right):
        np.testing.assert_allclose(cam["mount_calibration"]["T_imu_from_cam"], delta @ np.array(cam["T_imu_from_cam"]),
                                   atol=1e-9)
    angle = np.degrees(np.arccos((np.trace(delta[:3, :3]) - 1) / 2))
    assert np.isclose(angle, np.linalg.norm(report["mount"]["boresight_deg"]), rtol=1e-6)
    untouched = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()
    assert untouched.get("/api/v1/images/1").get_json()["camera"]["mount_calibration"] is None


def test_migration_0005_on_an_old_database(tmp_path):
    from sqlite_utils import Database

    from mri3d.db.schema import migrations

    conn = sqlite3.connect(tmp_path / "old.sqlite", isolation_level=None)
    migrations.apply(Database(conn), stop_before="0005_adjustment")
    with pytest.raises(sqlite3.IntegrityError, match="pose.source"):  # the old trigger: no 'adjusted' then
        conn.execute("INSERT INTO pose (image_id, source, T_enu_from_cam, covariance, created_at) "
                     "VALUES (1, 'adjusted', '[]', '[]', 'then')")
    conn.execute("INSERT INTO project (name, origin_lat_deg, origin_lon_deg, origin_h_m, created_at) "
                 "VALUES ('p', 49, 8, 100, 'then')")
    conn.close()
    with Store(tmp_path / "old.sqlite") as store:
        assert store.get_project(1)["name"] == "p" and store.adjustment_runs(1) == []
    db = Database(tmp_path / "old.sqlite")
    try:
        names = [m["name"] for m in db.query("SELECT name FROM _sqlite_migrations")]
        assert "0005_adjustment" in names and not migrations.pending(db)
        assert db["adjustment_run"].exists()
        db.execute("PRAGMA foreign_keys=OFF")
        db.execute("INSERT INTO pose (image_id, source, T_enu_from_cam, covariance, created_at) "
                   "VALUES (1, 'adjusted', '[]', '[]', 'now')")
        with pytest.raises(sqlite3.IntegrityError, match="adjusted"):
            db.execute("INSERT INTO pose (image_id, source, T_enu_from_cam, covariance, created_at) "
                       "VALUES (1, 'guessed', '[]', '[]', 'now')")
    finally:
        db.close()
