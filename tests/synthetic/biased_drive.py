"""A KITTI-layout drive round a corner whose GNSS/INS carries known errors and whose rig sits off its calibration.

The proof of ``mri3d adjust`` end to end (issue 12) needs a drive whose truth is known exactly while the
files carry the errors a real one has:

- Trajectory: ``n_frames`` OXTS packets at ``rate_hz``, ``spacing_m`` apart along a path on level ground
  whose heading turns by ``turn_deg`` (curvature rising and falling as sin^2, as in ``bundle_scene``), with
  a gentle roll / pitch sway. The TRUE packets (lat, lon, MSL altitude, roll, pitch, yaw) define the truth:
  ``T_ecef_from_imu`` of a packet is :func:`tests.synthetic.kitti_drive.T_ecef_from_imu_of_packet`, the
  devkit convention (EGM96 through the geoid grid).
- Mount: the calibration files are the real 2011_09_26 ones (the NOMINAL mount). The true rig is the
  nominal one turned by ``boresight_error_rad`` (a left rotation in IMU axes, the error model of
  ``mri3d.pose.georeference``) about the left camera's centre: ``T_imu_from_left_true = (Exp(b) R_nom,
  t_nom)`` and the right camera rigidly at the calibrated ``T_left_from_right``. The images are rendered
  from the TRUE camera poses.
- Written packets: position = truth + ``bias_enu_m`` (constant, ENU at the packet) + white noise
  N(0, diag(white_sigma_enu_m^2)); attitude = true roll, pitch, yaw + white noise N(0, white_sigma_rpy_rad^2)
  (no attitude bias); ``pos_accuracy`` = ``pos_accuracy_m``. The caller chooses the figures so that they
  agree with the covariance the reader states for them (mri3d: sigma (acc, acc, 2 acc) m and rpy data-sheet
  sigmas, half the variance a drive-wide bias and half white noise: see the end-to-end test).
- Exposures at the packet times exactly (no interpolation between noisy packets, whose variance would differ
  from the blend of the packets' covariances).
- Scene: an infinite textured ground plane 1.65 m below the cameras, facades of ``facade_height_m`` at
  ``facade_offset_m`` either side of the path (a polyline of finite planar panels, ``panel_m`` long),
  extended 12 m before the first and 60 m beyond the last exposure; images carry Gaussian sensor noise of
  ``image_noise_dn`` grey levels.

Frames: ``enu`` here is the local ENU at the first TRUE packet (the renderer's world frame); a reader that puts
its origin at the first WRITTEN packet differs from it by the bias and noise of that packet, so compare poses
in ECEF (``T_ecef_from_cam``). ``imu`` x forward, y left, z up; cameras OpenCV. No mri3d import.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from .kitti_drive import (
    _T,
    CALIB_FILES,
    DRIVE_NAME,
    GeoidGrid,
    R_ecef_from_enu,
    T_ecef_from_imu_of_packet,
    format_kitti_timestamp,
    read_kitti_calibration,
)
from .scene import TILE_TEXELS, Scene, Surface

CAMERA_HEIGHT_M = 1.65          # left camera above the ground at rest (KITTI: ~1.65 m)
ORIGIN_LAT_LON_ALT = (49.015003823272, 8.4342971002335, 116.43)   # the first packet of drive_0001 (MSL alt)
START_NS = 1_317_042_145_964_389_445                               # 2011-09-26 13:02:25.964389445
BORESIGHT_ERROR_RAD = np.radians(0.5) * np.array([0.48, 0.6, 0.64])   # IMU axes, left rotation (as bundle_scene)
WHITE_SIGMA_RPY_RAD = np.radians((0.021, 0.021, 0.071))
_GEODETIC_FROM_ECEF = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
_ECEF_FROM_GEODETIC = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)


@dataclass
class BiasedDrive:
    date_dir: Path
    drive_dir: Path
    n_frames: int
    frame_names: list                       # image file names, 0000000000.png ...
    K: dict                                 # cam -> (3, 3)
    size_px: tuple
    T_ecef_from_cam: dict                   # cam -> (F, 4, 4) TRUE camera poses (true mount)
    T_ecef_from_cam_nominal: dict           # cam -> (F, 4, 4) what direct georeferencing gives (noisy packets, nominal mount)
    T_ecef_from_imu: np.ndarray             # (F, 4, 4) true IMU poses
    T_ecef_from_imu_written: np.ndarray     # (F, 4, 4) the written (noisy) packets' IMU poses
    T_imu_from_cam_nominal: dict            # cam -> (4, 4) the calibration files' mount
    T_imu_from_cam_true: dict               # cam -> (4, 4)
    T_enu_from_ecef: np.ndarray             # (4, 4) the renderer's ENU (origin: first TRUE packet)
    boresight_error_rad: np.ndarray         # (3,) IMU axes, left rotation
    bias_enu_m: np.ndarray                  # (3,)
    white_position_enu_m: np.ndarray        # (F, 3) the white noise drawn
    white_rpy_rad: np.ndarray               # (F, 3)
    pos_accuracy_m: float
    scene: Scene

    def T_enu_from_cam(self, cam: int) -> np.ndarray:
        return self.T_enu_from_ecef @ self.T_ecef_from_cam[cam]


def _heading(u, turn_rad):
    u = np.clip(u, 0.0, 1.0)
    return turn_rad * (u - np.sin(2 * np.pi * u) / (2 * np.pi))


def _centre_line(s, length_m, turn_rad, heading0_rad):
    """(n, 2) east, north and (n,) heading at arc lengths s; integrated on a 5 cm grid."""
    grid = np.arange(-30.0, length_m + 90.0, 0.05)
    h = heading0_rad + _heading(grid / length_m, turn_rad)
    d = np.c_[np.cos(h), np.sin(h)]
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.diff(grid)[:, None] * 0.5 * (d[1:] + d[:-1]), axis=0)])
    xy -= np.array([np.interp(0.0, grid, xy[:, 0]), np.interp(0.0, grid, xy[:, 1])])
    s = np.asarray(s, float)
    return (np.c_[np.interp(s, grid, xy[:, 0]), np.interp(s, grid, xy[:, 1])],
            heading0_rad + _heading(s / length_m, turn_rad))


def _scene(length_m, turn_rad, heading0_rad, ground_up, facade_offset_m, facade_height_m, panel_m, seed):
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x42494153]))
    s = np.arange(-12.0, length_m + 60.0 + 1e-9, panel_m)
    c, h = _centre_line(s, length_m, turn_rad, heading0_rad)
    left = np.c_[-np.sin(h), np.cos(h)]
    up = np.array([0.0, 0.0, 1.0])
    h0 = np.array([np.cos(heading0_rad), np.sin(heading0_rad), 0.0])
    surfaces = [Surface("ground", np.array([0.0, 0.0, ground_up]), h0, np.cross(up, h0), (-np.inf, np.inf),
                        (-np.inf, np.inf), (235.0, 228.0, 210.0), tuple(rng.uniform(0, TILE_TEXELS, 2)), (0.5, 0.5))]
    for side, sign, tint in (("left", 1.0, (255.0, 215.0, 170.0)), ("right", -1.0, (200.0, 225.0, 255.0))):
        p = c + sign * facade_offset_m * left
        for k in range(len(p) - 1):
            a = np.r_[p[k + 1] - p[k], 0.0]
            length = float(np.linalg.norm(a))
            surfaces.append(Surface(f"facade_{side}_{k}", np.array([p[k, 0], p[k, 1], ground_up]), a / length, up,
                                    (0.0, length), (0.0, facade_height_m), tint, tuple(rng.uniform(0, TILE_TEXELS, 2))))
    return Scene(tuple(surfaces), seed=seed, info={"ground_up": ground_up})


def _packet_values(T_ecef_from_imu, geoid: GeoidGrid):
    """(lat, lon, MSL alt, roll, pitch, yaw) whose devkit pose is T_ecef_from_imu (h through the geoid)."""
    x, y, z = T_ecef_from_imu[:3, 3]
    lon, lat, h = _GEODETIC_FROM_ECEF.transform(x, y, z)
    N = float(geoid.ellipsoidal_height(lat, lon, 0.0))
    R_nav = R_ecef_from_enu(lat, lon).T @ T_ecef_from_imu[:3, :3]
    yaw, pitch, roll = Rotation.from_matrix(R_nav).as_euler("ZYX")
    return np.array([lat, lon, h - N, roll, pitch, yaw])


def write_biased_drive(out_root, source_date_dir, geoid_grid, *, n_frames=40, spacing_m=2.0, rate_hz=10.0,
                       turn_deg=90.0, heading0_deg=-150.0, sway_deg=(0.8, 0.6),
                       boresight_error_rad=BORESIGHT_ERROR_RAD,
                       bias_enu_m=(0.021, -0.021, 0.042), white_sigma_enu_m=(0.021, 0.021, 0.042),
                       white_sigma_rpy_rad=WHITE_SIGMA_RPY_RAD, pos_accuracy_m=0.03,
                       facade_offset_m=7.5, facade_height_m=12.0, panel_m=3.0, image_noise_dn=2.0,
                       cameras=(2, 3), seed=0) -> BiasedDrive:
    """Write ``out_root/2011_09_26/2011_09_26_drive_0001_sync`` (KITTI raw sync layout) and return the truth."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x4F585453]))
    src = Path(source_date_dir)
    geoid = GeoidGrid(geoid_grid)
    n = int(n_frames)
    length = max((n - 1) * spacing_m, spacing_m)
    turn, heading0 = np.radians(turn_deg), np.radians(heading0_deg)
    T_imu_from_cam_nom, K, size = read_kitti_calibration(src)
    left, right = cameras
    R_b = Rotation.from_rotvec(np.asarray(boresight_error_rad, float)).as_matrix()
    M_left_true = _T(R_b @ T_imu_from_cam_nom[left][:3, :3], T_imu_from_cam_nom[left][:3, 3])
    T_left_from_right = np.linalg.inv(T_imu_from_cam_nom[left]) @ T_imu_from_cam_nom[right]
    M_true = {left: M_left_true, right: M_left_true @ T_left_from_right}

    # ---- true IMU poses in the local ENU of the origin, then their packets (which define the truth)
    lat0, lon0, alt0 = ORIGIN_LAT_LON_ALT
    h0 = float(geoid.ellipsoidal_height(lat0, lon0, alt0))
    p0 = np.array(_ECEF_FROM_GEODETIC.transform(lon0, lat0, h0))
    R0 = R_ecef_from_enu(lat0, lon0)
    s = np.arange(n) * spacing_m
    xy, heading = _centre_line(s, length, turn, heading0)
    imu_height = CAMERA_HEIGHT_M - T_imu_from_cam_nom[left][2, 3]       # IMU above the ground
    true_packets = []
    for k in range(n):
        roll = np.radians(sway_deg[0]) * np.sin(0.7 * k + 0.3)
        pitch = np.radians(sway_deg[1]) * np.sin(0.45 * k + 1.1)
        R_enu = Rotation.from_euler("ZYX", [heading[k], pitch, roll]).as_matrix()
        T = _T(R0 @ R_enu, p0 + R0 @ np.array([xy[k, 0], xy[k, 1], imu_height]))
        true_packets.append(_packet_values(T, geoid))
    T_imu = np.stack([T_ecef_from_imu_of_packet(np.r_[pk, np.zeros(24)], geoid)[0] for pk in true_packets])

    # ---- written packets: bias + white noise in position, white noise in attitude
    bias = np.asarray(bias_enu_m, float)
    white_pos = rng.normal(0.0, 1.0, (n, 3)) * np.asarray(white_sigma_enu_m, float)
    white_rpy = rng.normal(0.0, 1.0, (n, 3)) * np.asarray(white_sigma_rpy_rad, float)
    written, T_imu_written = [], []
    dt = 1.0 / rate_hz
    for k in range(n):
        lat, lon = true_packets[k][:2]
        T = T_imu[k].copy()
        T[:3, 3] = T[:3, 3] + R_ecef_from_enu(lat, lon) @ (bias + white_pos[k])
        pk = _packet_values(T, geoid)
        pk[3:6] = true_packets[k][3:6] + white_rpy[k]
        # velocities (true, from the centre line), accelerations and rates: plausible, unused by the readers
        v = spacing_m / dt
        hd = heading[k]
        extra = np.zeros(24)
        extra[0:5] = [v * np.sin(hd), v * np.cos(hd), v, 0.0, 0.0]       # vn ve vf vl vu
        extra[17:19] = [pos_accuracy_m, 0.05]                              # pos_accuracy, vel_accuracy
        extra[19:24] = [4, 11, 6, 6, 6]                                    # navstat numsats posmode velmode orimode
        pk = np.r_[pk, extra]
        written.append(pk)
        T_imu_written.append(T_ecef_from_imu_of_packet(pk, geoid)[0])
    T_imu_written = np.stack(T_imu_written)

    T_cam_true = {c: T_imu @ M_true[c] for c in cameras}
    T_cam_nom = {c: T_imu_written @ T_imu_from_cam_nom[c] for c in cameras}
    R_enu_from_ecef = R0.T
    T_enu_from_ecef = _T(R_enu_from_ecef, -R_enu_from_ecef @ p0)

    ground_up = (T_enu_from_ecef @ T_cam_true[left][0])[2, 3] - CAMERA_HEIGHT_M
    scene = _scene(length, turn, heading0, ground_up, facade_offset_m, facade_height_m, panel_m, seed)

    # ---- files
    out_date = Path(out_root) / src.name
    out_drive = out_date / DRIVE_NAME
    (out_drive / "oxts" / "data").mkdir(parents=True, exist_ok=True)
    for name in CALIB_FILES:
        shutil.copyfile(src / name, out_date / name)
    shutil.copyfile(src / DRIVE_NAME / "oxts" / "dataformat.txt", out_drive / "oxts" / "dataformat.txt")
    times_ns = START_NS + np.round(np.arange(n) * dt * 1e9).astype(np.int64)
    ts_text = "".join(format_kitti_timestamp(int(t)) + "\n" for t in times_ns)
    (out_drive / "oxts" / "timestamps.txt").write_text(ts_text)
    names = [f"{k:010d}.png" for k in range(n)]
    for k, pk in enumerate(written):
        fields = [f"{v:.15g}" for v in pk[:25]] + [str(int(v)) for v in pk[25:]]
        (out_drive / "oxts" / "data" / f"{k:010d}.txt").write_text(" ".join(fields) + "\n")
    img_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x494D47]))
    for c in cameras:
        img_dir = out_drive / f"image_0{c}" / "data"
        img_dir.mkdir(parents=True, exist_ok=True)
        (out_drive / f"image_0{c}" / "timestamps.txt").write_text(ts_text)
        for k in range(n):
            img = scene.render(K[c], T_enu_from_ecef @ T_cam_true[c][k], size).astype(np.float32)
            if image_noise_dn > 0:
                img += img_rng.normal(0.0, image_noise_dn, img.shape).astype(np.float32)
            img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            if not cv2.imwrite(str(img_dir / names[k]), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {img_dir / names[k]}")
    return BiasedDrive(
        date_dir=out_date, drive_dir=out_drive, n_frames=n, frame_names=names, K={c: K[c] for c in cameras},
        size_px=size, T_ecef_from_cam=T_cam_true, T_ecef_from_cam_nominal=T_cam_nom, T_ecef_from_imu=T_imu,
        T_ecef_from_imu_written=T_imu_written, T_imu_from_cam_nominal={c: T_imu_from_cam_nom[c] for c in cameras},
        T_imu_from_cam_true=M_true, T_enu_from_ecef=T_enu_from_ecef,
        boresight_error_rad=np.asarray(boresight_error_rad, float), bias_enu_m=bias, white_position_enu_m=white_pos,
        white_rpy_rad=white_rpy, pos_accuracy_m=float(pos_accuracy_m), scene=scene)
