"""Ingest a drive: gate every exposure on its pose, store each pair whole or not at all.

Readers (``mri3d.ingest.kitti``, ``mri3d.ingest.manifest``) turn a source into a
:class:`DriveSource`; :func:`ingest` does the rest the same way for all of
them. Re-ingesting the same drive adds nothing twice; a pair that cannot be
trusted is skipped with its reason and the rest goes on.
"""

from __future__ import annotations

import hashlib
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mri3d.db.store import SUFFIXES, ConflictError, DatabaseError, Store, now_iso
from mri3d.errors import InputError, PoseRejected, StorageError
from mri3d.frames.geodesy import LocalFrame
from mri3d.pose.camera import Rig
from mri3d.pose.georeference import CameraPose, camera_pose
from mri3d.pose.trajectory import Gates, Samples, Trajectory
from mri3d.relocalize import index

PREPARED_AHEAD = 2
"""Exposures whose files are read and features computed at once while the oldest is written."""

MEDIA_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".tif": "image/tiff",
               ".tiff": "image/tiff"}


@dataclass(frozen=True)
class Exposure:
    """One rig exposure: its time, a frame label, and an image file per camera name.

    ``poses`` holds known camera poses (source ``imported``) for photo sets
    without a trajectory; otherwise poses come from the trajectory.
    """

    t_s: float
    frame: str
    images: dict[str, Path]
    source_time: str | None = None
    poses: dict[str, CameraPose] | None = None


@dataclass(frozen=True)
class DriveSource:
    """Everything a reader found in a source, before any gating."""

    name: str
    kind: str
    source_path: str
    rig: Rig
    exposures: list[Exposure]
    samples: Samples | None
    time_scale: str
    height_datum: str
    attitude_source: str
    time_origin_s: int = 0  # every t_s of the drive is seconds since this whole second on time_scale
    origin: tuple[float, float, float] | None = None  # project origin (lat, lon, h ellipsoidal) if stated


@dataclass
class IngestReport:
    drive_id: int
    drive: str
    stored: int = 0
    already_stored: int = 0
    skipped: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        by_reason = Counter(s["reason_code"] for s in self.skipped)
        return {"drive_id": self.drive_id, "drive": self.drive, "stored": self.stored,
                "already_stored": self.already_stored, "skipped": len(self.skipped),
                "skipped_by_reason": dict(sorted(by_reason.items())), "skipped_items": self.skipped}


def _sample_rows(samples: Samples) -> list[dict]:
    rows = []
    for i in range(len(samples.t_s)):
        rows.append({
            "t_s": float(samples.t_s[i]), "lat_deg": float(samples.lat_deg[i]), "lon_deg": float(samples.lon_deg[i]),
            "h_m": float(samples.h_m[i]), "h_source_m": float(samples.h_source_m[i]),
            "roll_rad": float(samples.roll_rad[i]), "pitch_rad": float(samples.pitch_rad[i]),
            "yaw_rad": float(samples.yaw_rad[i]),
            **{f"sigma_{a}_m": float(samples.sigma_enu_m[i, k]) for k, a in enumerate("enu")},
            **{f"sigma_{a}_rad": float(samples.sigma_rpy_rad[i, k]) for k, a in enumerate(("roll", "pitch", "yaw"))},
            "fix_quality": int(samples.fix_quality[i]), "num_sats": int(samples.num_sats[i]),
            "hdop": float(samples.hdop[i]) if np.isfinite(samples.hdop[i]) else None,
            "source_time": samples.source_time[i] if samples.source_time else None,
        })
    return rows


def _camera_records(rig: Rig) -> list[dict]:
    return [{"name": name, "K": rc.camera.K, "dist": rc.camera.dist, "size_px": rc.camera.size_px,
             "rectified": rc.camera.rectified, "T_imu_from_cam": rc.mounting.T_imu_from_cam,
             "sigma_lever_arm_m": rc.mounting.sigma_lever_arm_m,
             "sigma_boresight_rad": rc.mounting.sigma_boresight_rad} for name, rc in rig.cameras.items()]


class SkipPair(Exception):
    def __init__(self, code: str, reason: str):
        self.code, self.reason = code, reason
        super().__init__(reason)


def read_image_file(path: Path, expected_size_px: tuple[int, int]) -> tuple[bytes, dict]:
    """The file's bytes and blob record; SkipPair if missing, unreadable or of the wrong size."""
    if not path.is_file():
        raise SkipPair("missing_image", f"image file {path} does not exist")
    media_type = MEDIA_TYPES.get(path.suffix.lower())
    if media_type is None:
        raise SkipPair("unreadable_image", f"{path}: not a PNG, JPEG or TIFF file name")
    data = path.read_bytes()
    pixels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if pixels is None:
        raise SkipPair("unreadable_image", f"{path} cannot be decoded as an image")
    h, w = pixels.shape[:2]
    if (w, h) != tuple(expected_size_px):
        raise SkipPair("image_size_mismatch", f"{path} is {w}x{h} px, the camera is "
                                              f"{expected_size_px[0]}x{expected_size_px[1]} px")
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    blob = {"sha256": hashlib.sha256(data).hexdigest(), "size_bytes": len(data), "media_type": media_type,
            "width_px": w, "height_px": h, "channels": channels}
    return data, blob


class Ingestor:
    """Stores one :class:`DriveSource` into a :class:`Store`."""

    def __init__(self, store: Store, source: DriveSource, project: str = "default", gates: Gates | None = None,
                 features: bool = True):
        self.store, self.source, self.gates, self.features = store, source, gates or Gates(), features
        self.frame, self.trajectory, self.drive_id, self.camera_ids = self._prepare(project)
        self.project_id = self.store.drive_project_id(self.drive_id)

    def _prepare(self, project_name: str):
        src = self.source
        origin = src.origin
        if origin is None:
            if src.samples is not None:
                origin = (src.samples.lat_deg[0], src.samples.lon_deg[0], src.samples.h_m[0])
            else:
                raise InputError("a photo set without a trajectory must state the project origin", "project.origin")
        try:
            with self.store.write() as tx:
                project = tx.ensure_project(project_name, *map(float, origin))
                frame = LocalFrame(project["origin_lat_deg"], project["origin_lon_deg"], project["origin_h_m"])
                camera_ids = tx.ensure_rig(project["id"], src.rig.name, _camera_records(src.rig),
                                           src.rig.left, src.rig.right)
                rig_id = tx.camera_rig_id(next(iter(camera_ids.values())))
                drive_id, created = tx.ensure_drive(
                    project["id"], rig_id, src.name, source_kind=src.kind, source_path=src.source_path,
                    time_scale=src.time_scale, time_origin_s=src.time_origin_s, height_datum=src.height_datum,
                    attitude_source=src.attitude_source)
                if created and src.samples is not None:
                    tx.insert_samples(drive_id, _sample_rows(src.samples))
        except ConflictError as exc:
            raise InputError(str(exc), "rig" if "rig" in str(exc) else "name") from exc
        except DatabaseError as exc:
            raise StorageError(str(exc)) from exc
        trajectory = Trajectory(src.samples, frame, self.gates) if src.samples is not None else None
        return frame, trajectory, drive_id, camera_ids

    def _image_record(self, name: str, path: Path, exposure: Exposure, pose: CameraPose, blob: dict) -> dict:
        lat, lon, h = self.frame.geodetic_from_enu(pose.T_enu_from_cam[:3, 3])[0]
        return {"camera_id": self.camera_ids[name], "t_s": exposure.t_s, "source_time": exposure.source_time,
                "source_path": str(path), "lat_deg": float(lat), "lon_deg": float(lon), "h_m": float(h),
                "blob": blob, "pose": {"source": "imported" if exposure.poses else "direct",
                                       "T_enu_from_cam": pose.T_enu_from_cam, "covariance": pose.covariance}}

    def _already_stored(self, exposure: Exposure) -> bool:
        table = "pair" if set(exposure.images) == {self.source.rig.left, self.source.rig.right} else "image"
        return self.store.stored_at(table, self.drive_id, exposure.t_s) is not None

    def _poses(self, exposure: Exposure) -> dict[str, CameraPose]:
        if exposure.poses is not None:
            return exposure.poses
        try:
            imu = self.trajectory.pose_at(exposure.t_s)
        except PoseRejected as exc:
            raise SkipPair(exc.code, exc.reason) from exc
        return {name: camera_pose(imu, self.source.rig.cameras[name].mounting) for name in exposure.images}

    def _plan(self, exposure: Exposure) -> dict[str, CameraPose] | None:
        """The exposure's camera poses, None if it is stored already (database reads: the ingesting thread)."""
        return None if self._already_stored(exposure) else self._poses(exposure)

    def _read_and_prepare(self, exposure: Exposure, poses: dict[str, CameraPose]) -> tuple[dict, dict | None]:
        """(files {camera: (bytes, blob)}, features or None): no database access, so it may run on another
        thread while the previous exposure is written."""
        files = {name: read_image_file(path, self.source.rig.cameras[name].camera.size_px)
                 for name, path in exposure.images.items()}
        return files, (self._prepare_features(files, poses) if self.features else None)

    def _write(self, exposure: Exposure, poses: dict[str, CameraPose], files: dict, prepared: dict | None) -> bool:
        """Write the exposure's files, then its rows in one transaction; True if stored now."""
        records_by_camera = {}
        for name, (data, blob) in files.items():
            self.store.put_file(data, SUFFIXES[blob["media_type"]])
            records_by_camera[name] = self._image_record(name, exposure.images[name], exposure, poses[name], blob)
        rig = self.source.rig
        with self.store.write() as tx:
            if rig.left in records_by_camera and rig.right in records_by_camera and len(records_by_camera) == 2:
                pair_id, created = tx.insert_pair(self.drive_id, exposure.t_s, exposure.frame,
                                                  records_by_camera[rig.left], records_by_camera[rig.right])
                if created and prepared is not None:
                    pair = tx.get_pair(pair_id)
                    index.write_pair(tx, pair["left_image_id"], pair["right_image_id"],
                                        prepared[rig.left], prepared[rig.right], prepared["stereo"])
                return created
            created_any = False
            for name, rec in records_by_camera.items():
                image_id, created = tx.insert_single_image(self.drive_id, rec)
                if created and prepared is not None:
                    index.write_single(tx, image_id, prepared[name], self.project_id)
                created_any |= created
            return created_any

    def _prepare_features(self, files: dict, poses: dict) -> dict:
        """Features and retrieval vectors of the exposure's images (before the transaction)."""
        cams = self.source.rig.cameras
        views = {name: (data, index.View(cams[name].camera.K, cams[name].camera.dist,
                                            poses[name].T_enu_from_cam, cams[name].camera.size_px))
                 for name, (data, _) in files.items()}
        rig = self.source.rig
        stereo = (rig.left, rig.right) if set(files) == {rig.left, rig.right} else None
        try:
            return index.prepare(views, stereo)
        except ValueError as exc:
            raise SkipPair("unreadable_image", str(exc)) from exc

    def run(self, progress: bool = False) -> IngestReport:
        """Store every exposure in order. The next ``PREPARED_AHEAD`` exposures' files are read and their
        features computed at once (SIFT and matching release the GIL) while this one is written, so that both
        cores stay busy through each preparation's serial parts; each exposure is still written whole or not at
        all, in the source's order."""
        report = IngestReport(self.drive_id, self.source.name)
        started = now_iso()
        bar = tqdm(self.source.exposures, desc=f"ingest {self.source.name}", unit="pair", disable=not progress)
        with ThreadPoolExecutor(max_workers=PREPARED_AHEAD, thread_name_prefix="ingest-ahead") as ahead:
            pending: deque = deque()
            for exposure in bar:
                pending.append(self._submit(ahead, exposure))
                if len(pending) > PREPARED_AHEAD:
                    self._finish(pending.popleft(), report)
            while pending:
                self._finish(pending.popleft(), report)
        with self.store.write() as tx:
            tx.insert_ingest_run(self.drive_id, started, report.stored, len(report.skipped), report.summary())
        return report

    def _submit(self, ahead: ThreadPoolExecutor, exposure: Exposure) -> tuple:
        """(exposure, its poses or None if stored already, the preparation's future, or the SkipPair)."""
        try:
            poses = self._plan(exposure)
        except SkipPair as skip:
            return exposure, None, None, skip
        except (DatabaseError, OSError) as exc:
            raise StorageError(f"storing frame {exposure.frame} failed: {exc}") from exc
        future = ahead.submit(self._read_and_prepare, exposure, poses) if poses is not None else None
        return exposure, poses, future, None

    def _finish(self, planned: tuple, report: IngestReport) -> None:
        exposure, poses, future, skip = planned
        try:
            if skip is not None:
                raise skip
            if poses is not None and self._write(exposure, poses, *future.result()):
                report.stored += 1
            else:
                report.already_stored += 1
        except SkipPair as skip:
            report.skipped.append({"frame": exposure.frame, "t_s": exposure.t_s, "reason_code": skip.code,
                                   "reason": skip.reason})
        except (DatabaseError, OSError) as exc:
            raise StorageError(f"storing frame {exposure.frame} failed: {exc}") from exc


def ingest(store: Store, source: DriveSource, project: str = "default", gates: Gates | None = None,
           progress: bool = False, features: bool = True) -> IngestReport:
    """Store every trustworthy exposure of ``source``; see :class:`Ingestor`. With ``features`` (the
    default) each image is stored with its SIFT features, landmarks and retrieval vector
    (:mod:`mri3d.relocalize.index`) in the same transaction; without, ``mri3d index`` adds them later."""
    return Ingestor(store, source, project, gates, features).run(progress)
