"""Tests for mri3d.sources.kitti against the real KITTI 2011_09_26_drive_0001 files in fixtures/kitti.

Oracles are independent of the module: numbers from fixtures/kitti/SOURCE.md, the
raw extrinsics R_0i/T_0i (not used by the module), pykitti's own construction
written out by hand, the devkit projection formula, pyproj.Geod, calendar.timegm.
"""

from __future__ import annotations

import calendar
import shutil
import sys
from datetime import datetime
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyproj
import pytest
from hypothesis import given
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # until the repo declares pytest's pythonpath
    sys.path.insert(0, str(ROOT))

from mri3d.errors import InputError  # noqa: E402
from mri3d.sources import kitti  # noqa: E402

DATE = ROOT / "fixtures" / "kitti" / "2011_09_26"
DRIVE = DATE / "2011_09_26_drive_0001_sync"


def raw_values(name: str, key: str) -> np.ndarray:
    """The numbers of ``key:`` in a calib file, parsed without mri3d."""
    for line in (DATE / name).read_text().splitlines():
        if line.startswith(key + ":"):
            return np.array([float(x) for x in line.split(":", 1)[1].split()])
    raise KeyError(key)


def raw_rigid(name: str, r_key: str = "R", t_key: str = "T") -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = raw_values(name, r_key).reshape(3, 3)
    if t_key:
        T[:3, 3] = raw_values(name, t_key)
    return T


@pytest.fixture(scope="module")
def calib():
    return kitti.read_calibration(kitti.find_date_dir(DRIVE))


@pytest.fixture(scope="module")
def oxts():
    return kitti.read_oxts(DRIVE)


@pytest.fixture
def date_copy(tmp_path) -> Path:
    return Path(shutil.copytree(DATE, tmp_path / "2011_09_26"))


# --- calibration -----------------------------------------------------------------

def test_read_calib_file_keeps_text_and_numbers():
    d = kitti.read_calib_file(DATE / "calib_cam_to_cam.txt")
    assert d["calib_time"] == "09-Jan-2012 13:57:47"
    assert d["P_rect_02"].shape == (12,) and d["P_rect_02"][0] == 721.5377
    np.testing.assert_array_equal(d["S_rect_00"], [1242.0, 375.0])


def test_cameras(calib):
    assert sorted(calib.cameras) == [0, 1, 2, 3]
    for i, cam in calib.cameras.items():
        assert cam.index == i and cam.size_px == (1242, 375)
        np.testing.assert_array_equal(cam.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
        # P_rect = K [I | t]: the stated translation reproduces the file's last column.
        np.testing.assert_allclose(cam.K @ cam.T_rect_from_rect0[:3, 3], cam.P_rect[:, 3], atol=1e-12)
        assert not cam.K.flags.writeable


def test_baselines_and_centres_match_raw_extrinsics(calib):
    """Rectification only rotates cameras: rectified centres equal R_rect_00 (-R_0i' T_0i)."""
    R_rect_00 = raw_values("calib_cam_to_cam.txt", "R_rect_00").reshape(3, 3)
    for i in range(4):
        R, T = (raw_values("calib_cam_to_cam.txt", f"{k}_0{i}") for k in ("R", "T"))
        centre_raw = R_rect_00 @ (-R.reshape(3, 3).T @ T)
        centre = -calib.cameras[i].T_rect_from_rect0[:3, 3]
        assert np.linalg.norm(centre - centre_raw) < 5e-4  # 0.39 mm for cams 2, 3
    c = {i: -calib.cameras[i].T_rect_from_rect0[:3, 3] for i in range(4)}
    b_rgb = np.linalg.norm(c[3] - c[2])
    T02, T03 = raw_values("calib_cam_to_cam.txt", "T_02"), raw_values("calib_cam_to_cam.txt", "T_03")
    R02, R03 = (raw_values("calib_cam_to_cam.txt", k).reshape(3, 3) for k in ("R_02", "R_03"))
    b_raw = np.linalg.norm(R03.T @ T03 - R02.T @ T02)
    assert 0.530 < b_rgb < 0.535 and abs(b_rgb - b_raw) < 1e-5
    assert 0.535 < np.linalg.norm(c[1] - c[0]) < 0.540
    assert c[2][0] < 0 < c[3][0] < c[1][0]  # left to right: cam2, cam0, cam3, cam1


def pykitti_T_cam_imu(n: int) -> np.ndarray:
    """pykitti raw.py ``T_camN_imu``, written out: TN @ R_rect_00 @ T_cam0unrect_velo @ T_velo_imu."""
    P = raw_values("calib_cam_to_cam.txt", f"P_rect_0{n}").reshape(3, 4)
    TN = np.eye(4)
    TN[0, 3] = P[0, 3] / P[0, 0]
    return (TN @ raw_rigid("calib_cam_to_cam.txt", "R_rect_00", None)
            @ raw_rigid("calib_velo_to_cam.txt") @ raw_rigid("calib_imu_to_velo.txt"))


@pytest.mark.parametrize("n", [0, 1])
def test_gray_cameras_equal_pykitti(calib, n):
    pyk = pykitti_T_cam_imu(n)
    np.testing.assert_allclose(calib.T_rect_from_imu(n), pyk, rtol=0, atol=1e-12)
    # pykitti: camera position in the IMU frame = inv(T_camN_imu) @ 0. Ours is the rigid
    # inverse; the files' rotations are orthonormal to ~1e-7 only, hence 1e-6, not 1e-12.
    np.testing.assert_allclose(calib.T_imu_from_rect(n)[:3, 3],
                               (np.linalg.inv(pyk) @ [0, 0, 0, 1])[:3], rtol=0, atol=1e-6)


@pytest.mark.parametrize("n", [2, 3])
def test_colour_cameras_differ_from_pykitti_by_dropped_terms(calib, n):
    """pykitti keeps P[0,3]/fx of the shift K^-1 p; the terms it drops are 3.6 and 4.3 mm here."""
    pyk = pykitti_T_cam_imu(n)
    ours = calib.T_rect_from_imu(n)
    np.testing.assert_allclose(ours[:3, :3], pyk[:3, :3], rtol=0, atol=1e-12)
    P = raw_values("calib_cam_to_cam.txt", f"P_rect_0{n}").reshape(3, 4)
    fx, cx, fy, cy, (_p0, p1, p2) = P[0, 0], P[0, 2], P[1, 1], P[1, 2], P[:, 3]
    dropped = np.array([-cx * p2 / fx, (p1 - cy * p2) / fy, p2])
    np.testing.assert_allclose(ours[:3, 3] - pyk[:3, 3], dropped, rtol=0, atol=1e-12)
    gap = np.linalg.norm(calib.T_imu_from_rect(n)[:3, 3] - (np.linalg.inv(pyk) @ [0, 0, 0, 1])[:3])
    assert 3e-3 < np.linalg.norm(dropped) < 5e-3 and abs(gap - np.linalg.norm(dropped)) < 1e-6


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_projection_equals_devkit_formula(calib, n):
    """Devkit readme: Y = P_rect_0n R_rect_00 (R|T)_velo_to_cam (R|T)_imu_to_velo X."""
    rng = np.random.default_rng(n)
    X = np.vstack([rng.uniform([5, -5, -2], [40, 5, 3], (50, 3)).T, np.ones(50)])  # IMU, ahead
    P = raw_values("calib_cam_to_cam.txt", f"P_rect_0{n}").reshape(3, 4)
    Y = P @ raw_rigid("calib_cam_to_cam.txt", "R_rect_00", None) @ raw_rigid(
        "calib_velo_to_cam.txt") @ raw_rigid("calib_imu_to_velo.txt") @ X
    y = calib.cameras[n].K @ (calib.T_rect_from_imu(n) @ X)[:3]
    np.testing.assert_allclose(y[:2] / y[2], Y[:2] / Y[2], rtol=0, atol=1e-9)


def test_camera_frame_in_imu_frame(calib):
    """Camera x right, y down, z forward vs IMU x forward, y left, z up."""
    T = calib.T_imu_from_rect(0)
    R = T[:3, :3]
    assert R[:, 2] @ [1, 0, 0] > 0.999 and R[:, 0] @ [0, -1, 0] > 0.999 and R[:, 1] @ [0, 0, -1] > 0.999
    assert 1.0 < T[0, 3] < 1.2 and -0.4 < T[1, 3] < -0.2 and 0.6 < T[2, 3] < 0.8
    np.testing.assert_array_equal(R, calib.T_rect_from_imu(0)[:3, :3].T)
    np.testing.assert_allclose(T @ calib.T_rect_from_imu(0), np.eye(4), rtol=0, atol=1e-6)


# --- OXTS and timestamps ------------------------------------------------------------

def test_first_packet_matches_source_md(oxts):
    assert len(oxts.t_s) == 108 and oxts.raw.shape == (108, 30)
    assert oxts.lat_deg[0] == 49.015003823272 and oxts.lon_deg[0] == 8.4342971002335
    assert round(oxts.alt_m[0], 2) == 116.43 and round(oxts.yaw_rad[0], 4) == -2.6087
    assert oxts.numsats.min() == 7 and oxts.numsats.max() == 11 and set(oxts.posmode) == {6}
    assert oxts.numsats.dtype == np.int64 and oxts.names[13] == "az" and len(oxts.names) == 30
    assert oxts.time_scale == "kitti_capture_clock" and not oxts.raw.flags.writeable


def test_speed_and_heading_agree_with_geodesic_track(oxts):
    az, _, dist = pyproj.Geod(ellps="WGS84").inv(oxts.lon_deg[:-1], oxts.lat_deg[:-1],
                                                 oxts.lon_deg[1:], oxts.lat_deg[1:])
    dt = np.diff(oxts.t_s)
    vf_mid = 0.5 * (oxts.vf[1:] + oxts.vf[:-1])
    assert 100 < dist.sum() < 115  # SOURCE.md: ~107 m at ~9.7 m/s
    assert abs(dist.sum() / np.sum(vf_mid * dt) - 1) < 0.02
    assert np.all(np.abs(dist / dt / vf_mid - 1) < 0.03)
    # yaw: 0 = east, counter-clockwise; geodesic azimuth: 0 = north, clockwise.
    track_yaw = np.deg2rad(90.0 - az)
    yaw_mid = np.angle(np.exp(1j * oxts.yaw_rad[:-1]) + np.exp(1j * oxts.yaw_rad[1:]))
    assert np.all(np.abs(np.angle(np.exp(1j * (track_yaw - yaw_mid)))) < np.deg2rad(1.0))


def test_timestamps_exact_and_synchronised(oxts):
    assert oxts.source_time[0] == "2011-09-26 13:02:25.964389445"
    exact0 = calendar.timegm((2011, 9, 26, 13, 2, 25)) + Fraction(964389445, 10**9)
    assert abs(Fraction(oxts.t_s[0]) - exact0) <= Fraction(np.spacing(oxts.t_s[0]))
    dt = np.diff(oxts.t_s)
    assert np.all((0.09 < dt) & (dt < 0.12)) and abs(dt.mean() - 0.1032) < 1e-3
    # Devkit: OXTS (100 Hz) sample closest to each image_00 frame, so within 5 ms.
    t_img, _ = kitti.read_timestamps(DRIVE / "image_00" / "timestamps.txt")
    assert 0 < np.abs(oxts.t_s - t_img).max() <= 0.0051


def test_sub_microsecond_digits_survive(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:25.964389000\n\n")
    t, raw = kitti.read_timestamps(path)
    assert 2e-7 < t[0] - t[1] < 7e-7  # 445 ns, to float64 resolution (2.4e-7 s here)
    assert raw == ("2011-09-26 13:02:25.964389445", "2011-09-26 13:02:25.964389000")


@given(st.datetimes(min_value=datetime(2000, 1, 1), max_value=datetime(2099, 12, 31)),
       st.integers(0, 10**9 - 1))
def test_timestamp_round_trip(tmp_path_factory, when, ns):
    path = tmp_path_factory.mktemp("ts") / "timestamps.txt"
    path.write_text(f"{when:%Y-%m-%d %H:%M:%S}.{ns:09d}\n")
    t, _ = kitti.read_timestamps(path)
    exact = calendar.timegm(when.timetuple()) + Fraction(ns, 10**9)
    assert abs(Fraction(t[0]) - exact) <= Fraction(np.spacing(t[0]))


# --- bad input --------------------------------------------------------------------

def edit_line(path: Path, startswith: str, new: str) -> None:
    lines = path.read_text().splitlines()
    k = next(k for k, line in enumerate(lines) if line.startswith(startswith))
    lines[k] = new
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("line, field", [
    ("P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.2153",
     "calib_cam_to_cam.txt:P_rect_02"),
    ("P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+", "calib_cam_to_cam.txt:P_rect_02"),
    ("R_rect_00: nan 0 0 0 1 0 0 0 1", "calib_cam_to_cam.txt:R_rect_00"),
    ("S_rect_03:", "calib_cam_to_cam.txt:S_rect_03"),
    ("K_00 9.842439e+02", "calib_cam_to_cam.txt:line 4"),
])
def test_bad_calib_line(date_copy, line, field):
    edit_line(date_copy / "calib_cam_to_cam.txt", line.split(":")[0].split()[0], line)
    with pytest.raises(InputError) as exc:
        kitti.read_calibration(date_copy)
    assert exc.value.field == field


def test_missing_calib_key(date_copy):
    path = date_copy / "calib_cam_to_cam.txt"
    path.write_text("".join(ln for ln in path.read_text().splitlines(True)
                            if not ln.startswith("R_rect_00")))
    with pytest.raises(InputError) as exc:
        kitti.read_calibration(date_copy)
    assert exc.value.field == "calib_cam_to_cam.txt:R_rect_00"


def test_not_a_rotation(date_copy):
    edit_line(date_copy / "calib_imu_to_velo.txt", "R:", "R: 2 0 0 0 1 0 0 0 1")
    with pytest.raises(InputError) as exc:
        kitti.read_calibration(date_copy)
    assert exc.value.field == "calib_imu_to_velo.txt:R"


def test_missing_calib_file(date_copy):
    (date_copy / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(InputError) as exc:
        kitti.find_date_dir(date_copy / DRIVE.name)
    assert exc.value.field == "calib_imu_to_velo.txt"


@pytest.mark.parametrize("index, token, field", [
    (8, "nan", "oxts/data/0000000005.txt:vf"),
    (0, "inf", "oxts/data/0000000005.txt:lat"),
    (26, "eleven", "oxts/data/0000000005.txt:numsats"),
    (27, "6.5", "oxts/data/0000000005.txt:posmode"),
    (29, None, "oxts/data/0000000005.txt:orimode"),  # value missing
])
def test_bad_oxts_value(date_copy, index, token, field):
    path = date_copy / DRIVE.name / "oxts" / "data" / "0000000005.txt"
    values = path.read_text().split()
    if token is None:
        del values[index]
    else:
        values[index] = token
    path.write_text(" ".join(values) + "\n")
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == field


def test_missing_timestamps_file(date_copy):
    (date_copy / DRIVE.name / "oxts" / "timestamps.txt").unlink()
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == "oxts/timestamps.txt" and "not found" in exc.value.reason


def test_count_mismatch_and_gap(date_copy):
    data = date_copy / DRIVE.name / "oxts" / "data"
    (data / "0000000107.txt").unlink()
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == "oxts/timestamps.txt" and "108 timestamps for 107" in exc.value.reason
    (data / "0000000050.txt").unlink()
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == "oxts/data/0000000051.txt"


def test_bad_timestamp_line_and_no_packets(date_copy):
    oxts_dir = date_copy / DRIVE.name / "oxts"
    edit_line(oxts_dir / "timestamps.txt", "2011-09-26 13:02:26.174598199", "2011-09-26 13:02:26")
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == "oxts/timestamps.txt:line 3"
    shutil.rmtree(oxts_dir / "data")
    with pytest.raises(InputError) as exc:
        kitti.read_oxts(date_copy / DRIVE.name)
    assert exc.value.field == "oxts/data"
