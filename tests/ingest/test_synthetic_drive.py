"""Self-checks of the synthetic KITTI drive generator (the oracle for pose ingestion tests).

These tests check the oracle against the raw inputs (calibration, OXTS
packets, timestamps) with independent little computations, and check that
the rendered images obey the truth geometry.  Nothing here imports mri3d.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from tests.synthetic.kitti_drive import DRIVE_NAME, write_synthetic_drive

REPO = Path(__file__).resolve().parents[2]
KITTI_FIXTURE = REPO / "fixtures" / "kitti" / "2011_09_26"
KITTI_SHARED = Path("/work/shared/data/kitti_raw_2011_09_26_drive_0001/2011_09_26")
GEOID = REPO / "fixtures" / "geoid" / "egm96_15_central_europe.gtx"
OFFSET_S = 0.037
N_FRAMES = 12
TS_LINE = re.compile(r"^\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}\.\d{9}$")


def _source_date_dir() -> Path:
    if KITTI_FIXTURE.exists():
        return KITTI_FIXTURE
    if KITTI_SHARED.exists():
        return KITTI_SHARED
    pytest.fail(f"KITTI input missing: neither {KITTI_FIXTURE} nor {KITTI_SHARED} exists")


@pytest.fixture(scope="module")
def src() -> Path:
    return _source_date_dir()


@pytest.fixture(scope="module")
def drive(tmp_path_factory, src):
    return write_synthetic_drive(tmp_path_factory.mktemp("drive"), src, GEOID,
                                 n_frames=N_FRAMES, cameras=(2, 3), exposure_offset_s=OFFSET_S)


@pytest.fixture(scope="module")
def drive_at_packets(tmp_path_factory, src):
    """Exposures exactly at the OXTS packet times, all four cameras."""
    return write_synthetic_drive(tmp_path_factory.mktemp("drive0"), src, GEOID,
                                 n_frames=2, cameras=(0, 1, 2, 3), exposure_offset_s=0.0)


# ------------------------------------------------------------ small independent helpers
def _calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, _, val = line.partition(":")
        try:
            out[key] = np.array(val.split(), float)
        except ValueError:
            pass
    return out


def _ns(line: str) -> int:
    import calendar
    import time
    date, frac = line.strip().split(".")
    return calendar.timegm(time.strptime(date, "%Y-%m-%d %H:%M:%S")) * 10**9 + int(frac)


def _packet_pose(packet_file: Path) -> np.ndarray:
    """T_ecef_from_imu of one OXTS packet, built independently of the generator."""
    lat, lon, alt, roll, pitch, yaw = (float(x) for x in packet_file.read_text().split()[:6])
    geoid = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=axisswap +order=2,1 +step +proj=unitconvert +xy_in=deg +xy_out=rad "
        f"+step +proj=vgridshift +grids={GEOID.resolve()} +multiplier=1 "
        "+step +proj=unitconvert +xy_in=rad +xy_out=deg +step +proj=axisswap +order=2,1")
    _, _, h = geoid.transform(lat, lon, alt)
    assert 47.5 < h - alt < 49.0                      # EGM96 N at Karlsruhe ~48.2 m
    x, y, z = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True).transform(lon, lat, h)
    la, lo = np.radians(lat), np.radians(lon)
    east = np.array([-np.sin(lo), np.cos(lo), 0.0])
    north = np.array([-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)])
    up = np.array([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([east, north, up]) @ Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def _angle(Ra, Rb) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec()))


# ------------------------------------------------------------ (1) stereo baseline
def test_truth_baseline_matches_calibration(drive, src):
    c = _calib(src / "calib_cam_to_cam.txt")
    tau = {}
    for i in (2, 3):
        P = c[f"P_rect_0{i}"].reshape(3, 4)
        tau[i] = np.linalg.solve(P[:, :3], P[:, 3])   # T_rectI_from_rect0 translation
    baseline = np.linalg.norm(tau[2] - tau[3])
    assert 0.530 < baseline < 0.535
    for frames in (drive.T_ecef_from_cam, drive.T_enu_from_cam):
        T2, T3 = frames[2], frames[3]
        d = np.linalg.norm(T3[:, :3, 3] - T2[:, :3, 3], axis=1)
        np.testing.assert_allclose(d, baseline, rtol=0, atol=1e-9)
        for k in range(N_FRAMES):
            # same orientation, and camera 3 sits at tau2 - tau3 (mostly +x) in camera 2's frame
            np.testing.assert_allclose(T2[k, :3, :3], T3[k, :3, :3], rtol=0, atol=1e-12)
            rel = np.linalg.solve(T2[k, :3, :3], T3[k, :3, 3] - T2[k, :3, 3])
            np.testing.assert_allclose(rel, tau[2] - tau[3], rtol=0, atol=1e-9)


# ------------------------------------------------------------ (2) interpolation
def test_truth_at_packet_times_equals_oxts(drive_at_packets, src):
    d = drive_at_packets
    oxts = src / DRIVE_NAME / "oxts" / "data"
    np.testing.assert_array_equal(d.interp_alpha, 0.0)
    for k in range(len(d.frame_times_s)):
        T = _packet_pose(oxts / f"{k:010d}.txt")
        np.testing.assert_array_equal(d.T_ecef_from_imu[k, :3, 3], T[:3, 3])
        assert _angle(d.T_ecef_from_imu[k, :3, :3], T[:3, :3]) < 1e-12
        for i in d.cameras:   # camera pose = IMU pose @ T_imu_from_cam
            np.testing.assert_allclose(d.T_ecef_from_cam[i][k], T @ d.T_imu_from_cam[i], rtol=0, atol=1e-8)
    # ENU origin is the first packet
    T0 = _packet_pose(oxts / f"{0:010d}.txt")
    np.testing.assert_allclose(d.T_enu_from_ecef @ np.append(T0[:3, 3], 1.0), [0, 0, 0, 1], atol=1e-8)
    lat, lon, alt = (float(x) for x in (oxts / f"{0:010d}.txt").read_text().split()[:3])
    assert d.origin_lat_lon_h[:2] == (lat, lon)
    assert abs(d.origin_lat_lon_h[2] - alt - 48.186) < 0.01


def test_truth_between_packets_lies_on_segment(drive, src):
    drv = src / DRIVE_NAME
    oxts_ns = [_ns(s) for s in (drv / "oxts" / "timestamps.txt").read_text().splitlines()]
    img_ns = [_ns(s) for s in (drive.drive_dir / "image_02" / "timestamps.txt").read_text().splitlines()]
    for k in range(N_FRAMES):
        Ta, Tb = (_packet_pose(drv / "oxts" / "data" / f"{j:010d}.txt") for j in (k, k + 1))
        alpha = (img_ns[k] - oxts_ns[k]) / (oxts_ns[k + 1] - oxts_ns[k])
        assert 0.2 < alpha < 0.5                               # 37 ms into a ~100 ms interval
        assert img_ns[k] - oxts_ns[k] == round(OFFSET_S * 1e9)
        p, pa, pb = drive.T_ecef_from_imu[k, :3, 3], Ta[:3, 3], Tb[:3, 3]
        seg = pb - pa
        a = (p - pa) @ seg / (seg @ seg)
        assert abs(a - alpha) < 1e-9
        assert np.linalg.norm(p - (pa + a * seg)) < 1e-9       # on the segment, not just near it
        R, Ra, Rb = drive.T_ecef_from_imu[k, :3, :3], Ta[:3, :3], Tb[:3, :3]
        full = _angle(Ra, Rb)
        assert full > 1e-5
        assert abs(_angle(Ra, R) + _angle(R, Rb) - full) < 1e-9   # on the geodesic (SLERP)
        assert abs(_angle(Ra, R) - alpha * full) < 1e-9
        for i in (2, 3):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
            np.testing.assert_allclose(drive.T_ecef_from_cam[i][k], T @ drive.T_imu_from_cam[i], rtol=0, atol=1e-8)
            enu = drive.T_enu_from_ecef @ drive.T_ecef_from_cam[i][k]
            np.testing.assert_allclose(drive.T_enu_from_cam[i][k], enu, rtol=0, atol=1e-8)


# ------------------------------------------------------------ (3) the images obey the truth
def _subpixel_peak(r: np.ndarray) -> tuple[float, float]:
    iy, ix = np.unravel_index(np.argmax(r), r.shape)
    assert 0 < iy < r.shape[0] - 1 and 0 < ix < r.shape[1] - 1, "NCC peak on the search border"

    def parab(a, b, c):
        den = a - 2 * b + c
        return 0.0 if den == 0 else 0.5 * (a - c) / den

    return ix + parab(*r[iy, ix - 1:ix + 2]), iy + parab(*r[iy - 1:iy + 2, ix])


def _gray(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY).astype(np.float32)


def test_rendering_obeys_truth_geometry(drive):
    """A pixel of image_02 and the truth projection of its 3D point into image_03 show the same content.

    11x11 template around the image_02 pixel, NCC over +-3 px, parabolic subpixel
    peak.  The stereo pair sees a plane with a disparity gradient (ground:
    ~0.32 px per row, so +-1.6 px of shear across the template), which biases
    plain NCC by up to a few tenths of a pixel; image_03 is therefore first
    resampled into image_02's geometry through the plane homography that the
    truth poses induce (from four truth hit points 10 px around the pixel).
    A wrong truth pose or a wrong rendering misplaces that homography and the
    match moves off the predicted point.
    """
    half, search, r = 5, 3, 10
    scene = drive.scene
    W, H = drive.size_px
    names = [s.name for s in scene.surfaces]
    us, vs = np.meshgrid(np.arange(2 * r, W - 2 * r, 9), np.arange(2 * r, H - 2 * r, 9))
    grid = np.column_stack([us.ravel(), vs.ravel()]).astype(float)
    errors = {"ground": [], "facade": []}
    for k in (0, N_FRAMES // 2, N_FRAMES - 1):
        img2 = _gray(drive.drive_dir / "image_02" / "data" / f"{k:010d}.png")
        img3 = _gray(drive.drive_dir / "image_03" / "data" / f"{k:010d}.png")
        T2, T3 = drive.T_enu_from_cam[2][k], drive.T_enu_from_cam[3][k]
        K2, K3 = drive.K[2], drive.K[3]

        def to_image3(X):
            xc = (np.linalg.inv(T3) @ np.column_stack([X, np.ones(len(X))]).T)[:3]
            return (K3 @ xc)[:2].T / xc[2][:, None], xc[2]

        X, idx = scene.hit_points(K2, T2, grid)
        p3, z3 = to_image3(X)
        texture = cv2.cornerMinEigenVal(img2, 2 * half + 1, 3)   # Shi-Tomasi: well-textured templates
        for kind in errors:
            on = np.array([j >= 0 and (names[j] == "ground" if kind == "ground" else names[j].startswith("facade"))
                           for j in idx])
            ok = on & (z3 > 3.0) & (z3 < 25.0) & np.all((p3 >= 2 * r) & (p3 < (W - 2 * r, H - 2 * r)), axis=1)
            cand = np.flatnonzero(ok)
            cand = cand[np.argsort(-texture[grid[cand, 1].astype(int), grid[cand, 0].astype(int)])]
            taken = 0
            for c in cand:
                if taken == 4:
                    break
                (u, v), j = grid[c], idx[c]
                corners = np.array([[u - r, v - r], [u + r, v - r], [u + r, v + r], [u - r, v + r]])
                Xc, jc = scene.hit_points(K2, T2, corners)
                q3, _ = to_image3(Xc)
                _, j3 = scene.hit_points(K3, T3, np.vstack([q3, p3[c]]))
                if np.any(jc != j) or np.any(j3 != j):     # one plane, seen by both cameras
                    continue
                X3, _ = scene.hit_points(K3, T3, p3[c:c + 1])
                assert np.linalg.norm(X3[0] - X[c]) < 1e-6 * np.linalg.norm(X[c] - T3[:3, 3])
                Hm = cv2.getPerspectiveTransform(corners.astype(np.float32), q3.astype(np.float32))
                warped = cv2.warpPerspective(img3, Hm, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
                ui, vi = int(u), int(v)
                tpl = img2[vi - half:vi + half + 1, ui - half:ui + half + 1]
                win = warped[vi - half - search:vi + half + search + 1, ui - half - search:ui + half + search + 1]
                res = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
                assert res.max() > 0.95, f"frame {k} pixel {(u, v)} on {names[j]}: weak match {res.max():.3f}"
                px, py = _subpixel_peak(res)
                found = cv2.perspectiveTransform(np.array([[[u + px - search, v + py - search]]], np.float32), Hm)
                err = float(np.linalg.norm(found[0, 0] - p3[c]))
                assert err < 0.3, f"frame {k} pixel {(u, v)} on {names[j]}: {err:.3f} px"
                errors[kind].append(err)
                taken += 1
    assert all(len(e) >= 10 for e in errors.values()), {k: len(e) for k, e in errors.items()}
    med = float(np.median(errors["ground"] + errors["facade"]))
    assert med < 0.15, f"median NCC error {med:.3f} px"


# ------------------------------------------------------------ (4) KITTI layout
def test_files_follow_kitti_layout(drive, drive_at_packets, src):
    assert drive.date_dir.name == "2011_09_26" and drive.drive_dir == drive.date_dir / DRIVE_NAME
    for name in ("calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        assert (drive.date_dir / name).read_bytes() == (src / name).read_bytes()
    oxts, src_oxts = drive.drive_dir / "oxts", src / DRIVE_NAME / "oxts"
    assert (oxts / "dataformat.txt").read_bytes() == (src_oxts / "dataformat.txt").read_bytes()
    names = sorted(p.name for p in (oxts / "data").iterdir())
    assert names == [f"{k:010d}.txt" for k in range(N_FRAMES + 1)]
    for n in names:
        assert (oxts / "data" / n).read_bytes() == (src_oxts / "data" / n).read_bytes()
    lines = (oxts / "timestamps.txt").read_text().splitlines()
    assert lines == (src_oxts / "timestamps.txt").read_text().splitlines()[:N_FRAMES + 1]
    for d, n_frames in ((drive, N_FRAMES), (drive_at_packets, 2)):
        for i in d.cameras:
            cam = d.drive_dir / f"image_0{i}"
            pngs = sorted(p.name for p in (cam / "data").iterdir())
            assert pngs == [f"{k:010d}.png" for k in range(n_frames)]
            ts = (cam / "timestamps.txt").read_text()
            assert ts.endswith("\n")
            ts_lines = ts.splitlines()
            assert len(ts_lines) == n_frames and all(TS_LINE.match(s) for s in ts_lines)
            secs = [float(_ns(s) // 10**9) + float(_ns(s) % 10**9) / 1e9 for s in ts_lines]
            np.testing.assert_array_equal(d.frame_times_s, secs)
            img = cv2.imread(str(cam / "data" / pngs[0]), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8
            assert img.shape == ((375, 1242) if i in (0, 1) else (375, 1242, 3))
            assert d.size_px == (1242, 375)
    # colour cameras really are colour, gray ones gray; the sky is the plain sky colour
    img2 = cv2.imread(str(drive.drive_dir / "image_02" / "data" / f"{0:010d}.png"))
    assert np.abs(img2[..., 0].astype(int) - img2[..., 2]).mean() > 3
    sky = np.isin(drive.scene.hit_points(drive.K[2], drive.T_enu_from_cam[2][0], [(621, 0)])[1], [-1])
    assert sky.all()
    np.testing.assert_array_equal(img2[0, 621], np.rint(drive.scene.sky_rgb[::-1]).astype(np.uint8))
