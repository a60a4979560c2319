"""A KITTI raw ``*_sync`` drive as a :class:`mri3d.ingest.drive.DriveSource`.

Reads the date folder's calibration chain and the drive's OXTS packets
through :mod:`mri3d.sources.kitti`, and pairs the rectified colour (image_02,
image_03; the default) or gray (image_00, image_01) images. OXTS heights are
above mean sea level: they are converted to ellipsoidal heights with the
EGM96 geoid (a grid is required, see :mod:`mri3d.frames.heights`).

Sigmas not in the packets are the OXTS RT3003 data-sheet figures: roll and
pitch 0.03 deg, heading 0.1 deg; the vertical position sigma is taken as
twice the packet's ``pos_accuracy`` (which is horizontal). Lever-arm and
boresight sigmas default to 2 cm and 0.1 deg.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.heights import HeightDatum
from mri3d.frames.timescale import origin_s, seconds_since
from mri3d.ingest.drive import DriveSource, Exposure
from mri3d.pose.camera import Camera, Rig, RigCamera
from mri3d.pose.georeference import Mounting
from mri3d.pose.trajectory import Samples
from mri3d.sources import kitti

SIGMA_RPY_DEG = (0.03, 0.03, 0.1)


def _samples(packets: kitti.OxtsPackets, t_s: np.ndarray, datum: HeightDatum) -> Samples:
    """Samples at ``t_s`` (seconds since the drive's time origin)."""
    n = len(packets.t_s)
    acc = np.maximum(np.asarray(packets.pos_accuracy_m, float), 0.01)
    return Samples(
        t_s=t_s, lat_deg=packets.lat_deg, lon_deg=packets.lon_deg,
        h_m=datum.ellipsoidal_from_source(packets.lat_deg, packets.lon_deg, packets.alt_m),
        h_source_m=np.asarray(packets.alt_m, float),
        roll_rad=packets.roll_rad, pitch_rad=packets.pitch_rad, yaw_rad=packets.yaw_rad,
        sigma_enu_m=np.column_stack([acc, acc, 2.0 * acc]),
        sigma_rpy_rad=np.tile(np.radians(SIGMA_RPY_DEG), (n, 1)),
        fix_quality=np.full(n, -1), num_sats=np.asarray(packets.numsats, int), hdop=np.full(n, np.nan),
        source_time=packets.source_time,
    )


def kitti_source(drive_dir: str | Path, gray: bool = False, geoid_grid: str | None = None,
                 height_datum: str = "EGM96", sigma_lever_arm_m: float = 0.02,
                 sigma_boresight_deg: float = 0.1) -> DriveSource:
    """Describe a KITTI raw drive folder (``..._sync``) for :func:`mri3d.ingest.drive.ingest`."""
    drive_dir = Path(drive_dir).resolve()
    if not drive_dir.is_dir():
        raise InputError(f"{drive_dir} is not a folder", "drive_dir")
    datum = HeightDatum.resolve(height_datum, geoid_grid)
    calib = kitti.read_calibration(kitti.find_date_dir(drive_dir))
    packets = kitti.read_oxts(drive_dir)
    left, right = (0, 1) if gray else (2, 3)
    cameras = {}
    for i in (left, right):
        cam = calib.cameras[i]
        mounting = Mounting(calib.T_imu_from_rect(i), np.full(3, sigma_lever_arm_m),
                            np.radians(np.full(3, sigma_boresight_deg)))
        cameras[f"cam{i}"] = RigCamera(Camera(f"cam{i}", cam.K, cam.size_px, np.zeros(5), True), mounting)
    rig = Rig(f"kitti-{drive_dir.parent.name}-{'gray' if gray else 'color'}", cameras, f"cam{left}", f"cam{right}")
    oxts_ns, _ = kitti.read_timestamps_ns(drive_dir / "oxts" / "timestamps.txt")
    image_ns, raw = kitti.read_timestamps_ns(drive_dir / f"image_{left:02d}" / "timestamps.txt")
    origin = origin_s(oxts_ns)
    times = seconds_since(image_ns, origin)
    exposures = [
        Exposure(t_s=float(t), frame=f"{k:010d}", source_time=raw[k],
                 images={f"cam{i}": drive_dir / f"image_{i:02d}" / "data" / f"{k:010d}.png" for i in (left, right)})
        for k, t in enumerate(times)
    ]
    return DriveSource(name=drive_dir.name, kind="kitti", source_path=str(drive_dir), rig=rig, exposures=exposures,
                       samples=_samples(packets, seconds_since(oxts_ns, origin), datum),
                       time_scale="kitti_capture_clock", time_origin_s=origin,
                       height_datum=datum.describe(), attitude_source="oxts")
