"""Issue 12's proof end to end: a rendered KITTI drive with known GNSS/INS errors and a rig half a degree off its
calibration, through ``mri3d ingest kitti`` and ``mri3d adjust --calibrate boresight`` (CLI), against the truth.

The drive (``tests/synthetic/biased_drive.py``): 40 exposures 2 m apart round a 90 degree corner on level ground,
with roll / pitch sway; images rendered from the TRUE camera poses (true mount = the calibration files' mount
turned by 0.5 deg * (0.48, 0.6, 0.64) in IMU axes); OXTS packets written with a constant position bias and white
position and attitude noise. The errors agree with the covariance mri3d states for them, so the NEES means
something:

- ``mri3d ingest kitti`` states sigma (acc, acc, 2 acc) m for the position (``pos_accuracy`` = ``POS_ACCURACY_M``)
  and ``SIGMA_RPY_DEG`` (0.03, 0.03, 0.1 deg) for roll, pitch, heading; ``build_problem`` puts ``bias_share`` =
  0.5 of that variance into one drive-wide bias and 0.5 into white noise per exposure. So: white noise drawn
  from sqrt(0.5) of the stated sigmas, and a position bias of one bias-prior sigma on each axis (signs + - +);
  no attitude bias (the issue's drive has "noise in attitude"; zero is a fair draw of a 0.07 deg prior).
- the mount: stated with a boresight sigma of 0.5 deg (``SIGMA_BORESIGHT_DEG``), an honest prior for a rig that
  is half a degree off (``mri3d ingest kitti``'s default, 0.1 deg, is five times too tight for this error, and
  with it ``mri3d adjust`` refuses boresight z because the heading-bias prior, 0.07 deg, is above half that
  prior); the drive is therefore ingested with ``--sigma-boresight-deg 0.5``. The lever arm
  is right (error 0, stated 2 cm, the default of ``--sigma-lever-arm-m``).
- exposures at the packet times (no interpolation between noisy packets).

Checks, on the poses a user reads back (``mri3d pair ID --json``), the direct (before) and adjusted (after) left
cameras against the truth: RMS rotation error after < 0.1 x before; RMS error of consecutive position
differences after < 0.2 x before; every boresight component within 3 of the report's sigmas; the NEES of the
adjusted 6-dof poses with their stored covariance (see ``test_nees_of_the_adjusted_poses``); with 4 control
points (``--gcp``, left and right images, pixels projected from the truth, coordinates and pixels perturbed) the
absolute position error drops to the control points' level, without them it stays at the GNSS bias.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES, GEOID_GRID, copy_db
from scipy.spatial.transform import Rotation

from mri3d.adjust.problem import DEFAULT_CONTROL_SIGMA_M
from mri3d.cli import main
from mri3d.ingest.kitti import SIGMA_RPY_DEG
from tests.synthetic.biased_drive import write_biased_drive

pytestmark = pytest.mark.slow

N_FRAMES = 40
POS_ACCURACY_M = 0.03                       # pos_accuracy of every packet (the real drive_0001 has 0.028)
BIAS_SHARE = 0.5                            # build_problem's default, read back from the report
STATED_SIGMA_ENU_M = POS_ACCURACY_M * np.array([1.0, 1.0, 2.0])
BIAS_ENU_M = np.sqrt(BIAS_SHARE) * STATED_SIGMA_ENU_M * np.array([1.0, -1.0, 1.0])
WHITE_SIGMA_ENU_M = np.sqrt(1.0 - BIAS_SHARE) * STATED_SIGMA_ENU_M
WHITE_SIGMA_RPY_RAD = np.sqrt(1.0 - BIAS_SHARE) * np.radians(SIGMA_RPY_DEG)
BORESIGHT_ERROR_RAD = np.radians(0.5) * np.array([0.48, 0.6, 0.64])
SIGMA_BORESIGHT_DEG = 0.5
CONTROL_PIXEL_SIGMA_PX = 0.5
CHI2_6_95 = 12.592


def run(*args):
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result.exit_code, result.output


def ingest(drive_dir: Path, db: Path) -> dict:
    code, out = run("ingest", "kitti", drive_dir, "--db", db, "--geoid-grid", GEOID_GRID,
                    "--sigma-boresight-deg", SIGMA_BORESIGHT_DEG, "--json")
    assert code == 0, out
    from mri3d.db.store import Store

    with Store(db, create=False) as store:               # the stated mount prior is what the option said
        camera = store.get_camera(store.get_image(1)["camera_id"])
    np.testing.assert_allclose(np.degrees(camera["sigma_boresight_rad"]), [SIGMA_BORESIGHT_DEG] * 3, rtol=1e-12)
    np.testing.assert_allclose(camera["sigma_lever_arm_m"], [0.02] * 3, rtol=1e-12)
    return json.loads(out)


def read_pairs(db: Path, n: int) -> list[dict]:
    """Every pair as ``mri3d pair ID --json`` shows it, in frame order."""
    pairs = []
    for pair_id in range(1, n + 1):
        code, out = run("pair", pair_id, "--db", db, "--json")
        assert code == 0, out
        pairs.append(json.loads(out))
    return sorted(pairs, key=lambda p: p["frame"])


def left_poses(pairs):
    """(N, 4, 4) T_enu_from_left, (N, 6, 6) covariance, (4, 4) T_enu_from_ecef of the project, pose sources."""
    T = np.array([p["left"]["T_enu_from_cam"] for p in pairs])
    C = np.array([p["left"]["covariance"]["matrix"] for p in pairs])
    T_enu_from_ecef = T[0] @ np.linalg.inv(np.array(pairs[0]["left"]["T_ecef_from_cam"]))
    return T, C, T_enu_from_ecef, [p["left"]["pose_source"] for p in pairs]


def pose_errors(T, T_true):
    """(N, 6) estimated minus true in mri3d's convention (position added, rotation on the left in ENU)."""
    dth = Rotation.from_matrix(np.einsum("nij,nkj->nik", T[:, :3, :3], T_true[:, :3, :3])).as_rotvec()
    return np.concatenate([T[:, :3, 3] - T_true[:, :3, 3], dth], axis=1)


def rms(a) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(np.sum(a.reshape(len(a), -1) ** 2, axis=1))))


def control_points(drive, rng, n_points=4):
    """CSV text (ECEF, EPSG:4978) of ``n_points`` scene points spread along the drive, each seen in >= 3 images of
    either camera (pixels: truth projections + N(0, 0.5 px), only where the truth ray hits that very point),
    coordinates + N(0, control sigma). Images are named ``image_02/data/0000000007.png`` (left) and
    ``image_03/data/...`` (right): the two share their basename, so the file must give more of the path."""
    (W, H) = drive.size_px
    T_ecef_from_enu = np.linalg.inv(drive.T_enu_from_ecef)
    rows, truth = [], []
    for j, (k, uv) in enumerate(zip(np.linspace(2, drive.n_frames - 8, n_points).round().astype(int),
                                    [(200.0, 150.0), (1000.0, 140.0), (300.0, 300.0), (950.0, 310.0)][:n_points])):
        X, idx = drive.scene.hit_points(drive.K[3], drive.T_enu_from_cam(3)[k], np.array([uv]))
        assert idx[0] >= 0, "control point ray hits the sky"
        X = X[0]
        obs = []
        for cam in (2, 3):
            K, T_enu = drive.K[cam], drive.T_enu_from_cam(cam)
            for i in range(drive.n_frames):
                x = T_enu[i, :3, :3].T @ (X - T_enu[i, :3, 3])
                if not 3.0 < x[2] < 40.0:
                    continue
                p = (K @ x)[:2] / x[2]
                if not (10 <= p[0] <= W - 11 and 10 <= p[1] <= H - 11):
                    continue
                hit, _ = drive.scene.hit_points(K, T_enu[i], p[None])
                if np.linalg.norm(hit[0] - X) > 1e-3:      # hidden behind another surface
                    continue
                obs.append((cam, i, p + rng.normal(0.0, CONTROL_PIXEL_SIGMA_PX, 2)))
        assert len(obs) >= 3 and {c for c, _, _ in obs} == {2, 3}, f"control point {j}: {len(obs)} images"
        X_stated = X + rng.normal(0.0, DEFAULT_CONTROL_SIGMA_M, 3)
        xyz = (T_ecef_from_enu @ np.r_[X_stated, 1.0])[:3]
        for cam, i, p in obs:
            rows.append(f"G{j},{xyz[0]:.4f},{xyz[1]:.4f},{xyz[2]:.4f},{p[0]:.3f},{p[1]:.3f},"
                        f"image_0{cam}/data/{drive.frame_names[i]}")
        truth.append(X)
    return "# crs: EPSG:4978\nid,x,y,z,u,v,image\n" + "\n".join(rows) + "\n", np.array(truth), len(rows)


# ---------- fixtures: the drive once, ingested once, adjusted twice -------------------------------------------

@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return write_biased_drive(tmp_path_factory.mktemp("biased"), FIXTURES / "kitti" / "2011_09_26",
                              GEOID_GRID.resolve(), n_frames=N_FRAMES, spacing_m=2.0, turn_deg=90.0,
                              boresight_error_rad=BORESIGHT_ERROR_RAD, bias_enu_m=BIAS_ENU_M,
                              white_sigma_enu_m=WHITE_SIGMA_ENU_M, white_sigma_rpy_rad=WHITE_SIGMA_RPY_RAD,
                              pos_accuracy_m=POS_ACCURACY_M, seed=12)


@pytest.fixture(scope="module")
def ingested(drive, tmp_path_factory):
    db = tmp_path_factory.mktemp("db") / "drive.sqlite"
    report = ingest(drive.drive_dir, db)
    assert report["stored"] == N_FRAMES and report["skipped"] == 0, report
    return db


def _adjust(drive, ingested, tmp_path_factory, name, *extra):
    db = copy_db(ingested, tmp_path_factory.mktemp(name) / "drive.sqlite")
    before = read_pairs(db, N_FRAMES)
    code, out = run("adjust", "--db", db, "--calibrate", "boresight", "--json", *extra)
    assert code == 0, out
    report = json.loads(out)
    after = read_pairs(db, N_FRAMES)
    T0, C0, T_enu_from_ecef, src0 = left_poses(before)
    T1, C1, T_enu_from_ecef_1, src1 = left_poses(after)
    assert np.allclose(T_enu_from_ecef, T_enu_from_ecef_1, atol=1e-9)
    assert set(src0) == {"direct"} and set(src1) == {"adjusted"}
    truth = np.einsum("ij,njk->nik", T_enu_from_ecef, drive.T_ecef_from_cam[2])
    return {"report": report, "before": T0, "after": T1, "cov_before": C0, "cov_after": C1, "truth": truth,
            "T_enu_from_ecef": T_enu_from_ecef, "db": db}


@pytest.fixture(scope="module")
def plain(drive, ingested, tmp_path_factory):
    """``mri3d adjust --calibrate boresight`` without control points."""
    return _adjust(drive, ingested, tmp_path_factory, "plain")


@pytest.fixture(scope="module")
def controlled(drive, ingested, plain, tmp_path_factory):
    """The same with 4 control points (``--gcp``)."""
    text, truth_points, n_obs = control_points(drive, np.random.default_rng(4))
    gcp = tmp_path_factory.mktemp("gcp") / "gcp.csv"
    gcp.write_text(text)
    out = _adjust(drive, ingested, tmp_path_factory, "controlled", "--gcp", gcp)
    out["gcp_text"], out["control_truth_enu"], out["control_observations"] = text, truth_points, n_obs
    return out


# ---------- the checks ----------------------------------------------------------------------------------------

def test_the_drive_states_its_errors_honestly(drive, plain):
    """The stored direct poses are the written packets with the nominal mount, and what the service assumes
    (bias and white sigmas) is what the drive was drawn with."""
    direct = np.einsum("ij,njk->nik", plain["T_enu_from_ecef"], drive.T_ecef_from_cam_nominal[2])
    e = pose_errors(plain["before"], direct)
    assert np.abs(e[:, :3]).max() < 1e-6 and np.abs(e[:, 3:]).max() < 1e-9
    problem = plain["report"]["problem"]
    assert problem["bias_share"] == BIAS_SHARE
    sigma_bias = np.array(problem["bias_prior_sigma"])
    np.testing.assert_allclose(sigma_bias[:3], np.sqrt(BIAS_SHARE) * STATED_SIGMA_ENU_M, rtol=0.01)
    np.testing.assert_allclose(np.degrees(sigma_bias[3:]), np.sqrt(BIAS_SHARE) * np.array(SIGMA_RPY_DEG), rtol=0.02)
    assert problem["mount_prior_source"] == "stored camera"
    np.testing.assert_allclose(np.degrees(np.linalg.norm(drive.boresight_error_rad)), 0.5, atol=1e-9)


def test_rotations_within_a_tenth_of_their_error_before(plain):
    before = np.linalg.norm(pose_errors(plain["before"], plain["truth"])[:, 3:], axis=1)
    after_e = pose_errors(plain["after"], plain["truth"])[:, 3:]
    after = np.linalg.norm(after_e, axis=1)
    print(f"\nrotation RMS before {np.degrees(rms(before)):.4f} deg, after {np.degrees(rms(after)):.4f} deg "
          f"(ratio {rms(after) / rms(before):.3f}); mean error after (e, n, u) "
          f"{np.round(np.degrees(after_e.mean(axis=0)), 4)} deg")
    assert np.degrees(rms(before)) > 0.45          # the 0.5 deg mount error is in the direct poses
    assert rms(after) < 0.1 * rms(before)


def test_consecutive_positions_within_a_fifth(plain):
    step = lambda T: np.diff(T[:, :3, 3], axis=0)
    before = step(plain["before"]) - step(plain["truth"])
    after = step(plain["after"]) - step(plain["truth"])
    print(f"\nconsecutive-position error RMS before {rms(before):.4f} m, after {rms(after):.4f} m "
          f"(ratio {rms(after) / rms(before):.3f})")
    assert rms(after) < 0.2 * rms(before)


def test_boresight_recovered_within_its_sigma(drive, plain):
    mount = plain["report"]["mount"]
    est = np.array(mount["boresight_deg"])
    sigma = np.array(mount["sigma_boresight_deg"])
    truth = np.degrees(drive.boresight_error_rad)
    z = (est - truth) / sigma
    print(f"\nboresight (IMU axes) {np.round(est, 4)} +- {np.round(sigma, 4)} deg, truth {np.round(truth, 4)} deg, "
          f"z {np.round(z, 2)}; determined {mount['determined']}")
    assert all(mount["determined"][f"mount.boresight_{a}"] for a in "xyz")
    assert np.all(np.abs(z) < 3.0)
    assert np.all(sigma < 0.2 * np.degrees(np.linalg.norm(drive.boresight_error_rad)))


def test_nees_of_the_adjusted_poses(plain):
    """NEES of the 40 adjusted left-camera poses with their stored 6x6 covariances.

    The errors of one drive are strongly correlated from pose to pose (the position bias is one datum shift
    no image sees; the heading is one drive-wide unknown), so the mean over the poses is close to ONE draw
    of a chi-square with about 6 degrees of freedom, not an average of 40: its mean is 6, its 5-95 % range
    about 1.6-12.6. The bound 2 < mean < 12 refuses a covariance too optimistic by a factor of two in
    variance and one too pessimistic by three; 80 % of the poses below the chi-square(6) 95 % point."""
    e = pose_errors(plain["after"], plain["truth"])
    C = plain["cov_after"]
    nees = np.array([ei @ np.linalg.solve(ci, ei) for ei, ci in zip(e, C)])
    pos = np.array([ei[:3] @ np.linalg.solve(ci[:3, :3], ei[:3]) for ei, ci in zip(e, C)])
    rot = np.array([ei[3:] @ np.linalg.solve(ci[3:, 3:], ei[3:]) for ei, ci in zip(e, C)])
    coverage = float(np.mean(nees < CHI2_6_95))
    print(f"\nNEES of {len(nees)} adjusted poses: mean {nees.mean():.2f} (6 expected; position block "
          f"{pos.mean():.2f}, rotation block {rot.mean():.2f}), 95 % coverage {coverage:.3f}; "
          f"sigma0 {plain['report']['sigma0']:.3f}")
    assert 2.0 < nees.mean() < 12.0
    assert coverage > 0.8


def test_control_points_bring_the_absolute_error_to_their_level(drive, plain, controlled):
    err_plain = pose_errors(plain["after"], plain["truth"])[:, :3]
    err_ctrl = pose_errors(controlled["after"], controlled["truth"])[:, :3]
    rep = controlled["report"]
    print(f"\nabsolute position error RMS: direct {rms(pose_errors(plain['before'], plain['truth'])[:, :3]):.4f} m, "
          f"adjusted without control {rms(err_plain):.4f} m (mean {np.round(err_plain.mean(axis=0), 4)}), "
          f"with {rep['control']['count']} control points {rms(err_ctrl):.4f} m "
          f"(mean {np.round(err_ctrl.mean(axis=0), 4)}); GNSS bias {np.round(drive.bias_enu_m, 4)} "
          f"(|b| {np.linalg.norm(drive.bias_enu_m):.4f} m); control residual RMS {rep['control']['rms_m']:.4f} m")
    assert rep["control"]["count"] == 4
    assert rep["problem"]["control_points_used"] == 4
    assert rep["problem"]["control_observations_unmatched_image"] == 0
    assert rms(err_plain) > 0.5 * np.linalg.norm(drive.bias_enu_m)       # the bias stays without control
    assert rms(err_ctrl) < 3.0 * DEFAULT_CONTROL_SIGMA_M                   # the control points' level
    assert rms(err_ctrl) < 0.5 * rms(err_plain)
