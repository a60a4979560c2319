"""The mri3d manifest: an open JSON description of any rig, trajectory and image set.

The format is documented in the README ("Manifest format"); this module
validates it field by field (every error names its JSON path) and turns it
into a :class:`mri3d.ingest.drive.DriveSource`. Paths are relative to the manifest.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.heights import HeightDatum
from mri3d.frames.rotations import is_rotation, skew, with_nearest_rotation
from mri3d.frames.timescale import ns_from_text, seconds_since
from mri3d.ingest.drive import DriveSource, Exposure
from mri3d.pose.camera import Camera, Rig, RigCamera
from mri3d.pose.georeference import CameraPose, Mounting
from mri3d.sources.trajectories import read_trajectory

FORMAT = "mri3d-manifest/1"
_T_KEY = re.compile(r"^T_(\w+)_from_cam$")


def _all_numbers(value) -> bool:
    if isinstance(value, list):
        return all(_all_numbers(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class Fields:
    """Typed access to a JSON object that names the path of whatever is wrong."""

    def __init__(self, obj, path: str):
        if not isinstance(obj, dict):
            raise InputError(f"must be an object, got {type(obj).__name__}", path or "manifest")
        self.obj, self.path = obj, path

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.obj

    def get(self, key: str, kind, default=...):
        if key not in self.obj:
            if default is ...:
                raise InputError("is required", self._name(key))
            return default
        value = self.obj[key]
        ok = isinstance(value, kind) and not (kind in (int, float, (int, float)) and isinstance(value, bool))
        if not ok:
            names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise InputError(f"must be {names}, got {type(value).__name__}", self._name(key))
        return value

    def sub(self, key: str) -> "Fields":
        return Fields(self.get(key, dict), self._name(key))

    def array(self, key: str, shape: tuple, default=...) -> np.ndarray:
        if key not in self.obj and default is not ...:
            return np.asarray(default, float)
        value = self.get(key, (list, int, float))
        if not _all_numbers(value):
            raise InputError("must hold numbers only", self._name(key))
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError("must be numbers", self._name(key)) from exc
        if shape and a.ndim == 0 and len(shape) == 1:
            a = np.full(shape, float(a))
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise InputError(f"must be finite numbers of shape {list(shape)}, got shape {list(a.shape)}",
                             self._name(key))
        return a


def _rigid(f: Fields, key: str) -> np.ndarray:
    T = f.array(key, (4, 4))
    if not is_rotation(T[:3, :3]) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError("must be a rigid 4x4 transform (proper rotation, last row 0 0 0 1)", f._name(key))
    return with_nearest_rotation(T)


def _camera(f: Fields, name: str) -> tuple[Camera, tuple[str, np.ndarray]]:
    size = f.array("size_px", (2,))
    dist = f.get("dist", list, [0, 0, 0, 0, 0])
    if not _all_numbers(dist):
        raise InputError("must hold numbers only", f._name("dist"))
    dist = np.asarray(dist, float)
    try:
        camera = Camera(name, f.array("K", (3, 3)), (int(size[0]), int(size[1])), dist, f.get("rectified", bool, False))
    except InputError as exc:
        raise InputError(exc.reason, f._name(exc.field.split(": ")[-1])) from exc
    refs = [(m.group(1), key) for key in f.obj if (m := _T_KEY.match(key))]
    if len(refs) != 1:
        raise InputError("needs exactly one of T_imu_from_cam or T_<camera>_from_cam", f.path)
    ref, key = refs[0]
    return camera, (ref, _rigid(f, key))


def _reference_order(parsed: dict) -> list[str]:
    """Camera names ordered so that each comes after the camera its transform refers to."""
    order: list[str] = []
    while len(order) < len(parsed):
        for name, (_, (ref, _)) in parsed.items():
            if name not in order and (ref == "imu" or ref in order):
                order.append(name)
    return order


def read_rig(f: Fields) -> Rig:
    """A rig from the manifest's ``rig``; a camera placed relative to another inherits its sigmas."""
    cams = f.sub("cameras")
    parsed = {name: _camera(cams.sub(name), name) for name in cams.obj}
    if not parsed:
        raise InputError("needs at least one camera", cams.path)
    T_imu = {}
    for _ in range(len(parsed)):
        for name, (_, (ref, T)) in parsed.items():
            if name in T_imu:
                continue
            if ref == "imu":
                T_imu[name] = T
            elif ref in T_imu:
                T_imu[name] = T_imu[ref] @ T
            elif ref not in parsed:
                raise InputError(f"names an unknown camera {ref!r}", f"{cams.path}.{name}.T_{ref}_from_cam")
    if len(T_imu) != len(parsed):
        raise InputError("camera transforms refer to each other in a loop", cams.path)
    rig_cameras = {}
    for name in _reference_order(parsed):
        camera, (ref, _) = parsed[name]
        cf = cams.sub(name)
        inherited = rig_cameras[ref].mounting if ref in rig_cameras else None
        lever = inherited.sigma_lever_arm_m if inherited else np.zeros(3)
        boresight_deg = np.degrees(inherited.sigma_boresight_rad) if inherited else np.zeros(3)
        mounting = Mounting(T_imu[name], cf.array("sigma_lever_arm_m", (3,), lever),
                            np.radians(cf.array("sigma_boresight_deg", (3,), boresight_deg)))
        rig_cameras[name] = RigCamera(camera, mounting)
    rig_cameras = {name: rig_cameras[name] for name in parsed}
    stereo = f.get("stereo", list, None)
    if stereo is not None and (len(stereo) != 2 or not all(isinstance(s, str) and s in parsed for s in stereo)):
        raise InputError(f"must be [left camera name, right camera name] of {sorted(parsed)}", f._name("stereo"))
    return Rig(f.get("name", str), rig_cameras, *(stereo or (None, None)))


def _time_s(p: Fields, time_origin: int, default=None) -> float:
    """Seconds since the drive's origin from ``time_s`` (a number, or a decimal string for full precision)."""
    if not p.has("time_s") and default is not None:
        return default
    ns = ns_from_text(p.get("time_s", (int, float, str)), "s", p._name("time_s"))
    return float(seconds_since([ns], time_origin)[0])


def _pairs(f: Fields, base: Path, rig: Rig, time_origin: int) -> list[Exposure]:
    items = f.get("pairs", list, [])
    if items and (rig.left is None or rig.right is None):
        raise InputError("pairs need the rig's stereo cameras named in rig.stereo", "rig.stereo")
    exposures = []
    for k, item in enumerate(items):
        p = Fields(item, f"pairs[{k}]")
        exposures.append(Exposure(
            t_s=_time_s(p, time_origin, float(k) if p.has("T_enu_from_left") else None),
            frame=str(p.get("frame", str, str(k))),
            images={rig.left: base / p.get("left", str), rig.right: base / p.get("right", str)},
            source_time=p.get("source_time", str, None), poses=_known_pair_poses(p, rig)))
    return exposures


def _known_sigma(p: Fields) -> np.ndarray:
    """(6, 6) diagonal pose covariance from sigma_position_m and sigma_attitude_deg (defaults 1 cm, 0.01 deg)."""
    sigma = np.concatenate([p.array("sigma_position_m", (3,), np.full(3, 0.01)),
                            np.radians(p.array("sigma_attitude_deg", (3,), np.full(3, 0.01)))])
    return np.diag(sigma**2)


def _known_pair_poses(p: Fields, rig: Rig) -> dict[str, CameraPose] | None:
    """A pair with a surveyed pose (a rig on a tripod): the left pose given, the right one by the rig."""
    if not p.has("T_enu_from_left"):
        return None
    T_enu_from_left = _rigid(p, "T_enu_from_left")
    cov_left = _known_sigma(p)
    T_enu_from_right = T_enu_from_left @ rig.T_left_from_right
    J = np.eye(6)
    J[:3, 3:] = -skew(T_enu_from_right[:3, 3] - T_enu_from_left[:3, 3])  # one rigid error of the whole rig
    return {rig.left: CameraPose(T_enu_from_left, cov_left), rig.right: CameraPose(T_enu_from_right, J @ cov_left @ J.T)}


def _posed_images(f: Fields, base: Path, rig: Rig, time_origin: int) -> list[Exposure]:
    exposures = []
    for k, item in enumerate(f.get("images", list, [])):
        p = Fields(item, f"images[{k}]")
        camera = p.get("camera", str)
        if camera not in rig.cameras:
            raise InputError(f"names no camera of the rig ({sorted(rig.cameras)})", p._name("camera"))
        pose = CameraPose(_rigid(p, "T_enu_from_cam"), _known_sigma(p))
        exposures.append(Exposure(t_s=_time_s(p, time_origin, float(k)),
                                  frame=str(p.get("frame", str, Path(p.get("path", str)).stem)),
                                  images={camera: base / p.get("path", str)}, poses={camera: pose}))
    return exposures


def load_manifest(path: str | Path, geoid_grid: str | None = None) -> DriveSource:
    """Read and validate a manifest file into a DriveSource (InputError names the bad field)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise InputError(f"manifest {path} does not exist", "manifest") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON: {exc}", "manifest") from exc
    f = Fields(obj, "")
    if f.get("format", str) != FORMAT:
        raise InputError(f"must be {FORMAT!r}", "format")
    base = path.parent.resolve()
    rig = read_rig(f.sub("rig"))
    origin = None
    if f.has("origin"):
        o = f.sub("origin")
        origin = (o.get("lat_deg", (int, float)), o.get("lon_deg", (int, float)), o.get("h_m", (int, float)))
    samples, time_scale, datum, attitude = None, f.get("time_scale", str, "unix_utc"), "ellipsoidal", "none"
    time_origin = 0
    if f.has("trajectory"):
        t = f.sub("trajectory")
        grid = geoid_grid or (str(base / t.get("geoid_grid", str)) if t.has("geoid_grid") else None)
        height_datum = HeightDatum.resolve(t.get("height_datum", str), grid)
        samples, attitude, time_origin = read_trajectory(t, base, height_datum, origin)
        datum = height_datum.describe()
    exposures = _pairs(f, base, rig, time_origin) + _posed_images(f, base, rig, time_origin)
    if not exposures:
        raise InputError("lists no pairs and no images", "pairs")
    if samples is None and any(e.poses is None for e in exposures):
        raise InputError("pairs without known poses need a trajectory", "trajectory")
    return DriveSource(name=f.get("name", str), kind="manifest", source_path=str(path.resolve()), rig=rig,
                       exposures=exposures, samples=samples, time_scale=time_scale, time_origin_s=time_origin, height_datum=datum,
                       attitude_source=attitude, origin=origin)

