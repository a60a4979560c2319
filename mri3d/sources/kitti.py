"""Read the KITTI raw layout (calibration, OXTS packets, timestamps) into numpy.

Plain parsing: no database, no georeferencing beyond the calibration chain::

    <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
    <date>/<date>_drive_<nnnn>_sync/oxts/{dataformat.txt, timestamps.txt, data/0000000000.txt ...}

Conventions implemented and relied on. Checked in stored copies of the raw-data
devkit ``readme.txt`` (pratikac/kitti ``readme.raw.txt``), ``oxts/dataformat.txt``,
devkit ``matlab/convertOxtsToPose.m``, and utiasSTARS/pykitti ``utils.py``
(``transform_from_rot_trans``, ``pose_from_oxts_packet``) and ``raw.py``
(``_load_calib_rigid``, ``_load_calib_cam_to_cam``, ``T_cam2_imu``):

- Frames (all right-handed). ``imu`` (OXTS body) and ``velo``: x forward, y left,
  z up. ``cam0..3`` (unrectified) and ``rect0..3`` (rectified): x right, y down,
  z forward. (convertOxtsToPose.m's comment says "y = right, z = down"; the
  readme, the sign conventions below and its own matrices use y left, z up.)
- Attitude: roll positive = left side up, pitch positive = front down, yaw 0 =
  east, positive counter-clockwise. convertOxtsToPose (and pykitti
  ``pose_from_oxts_packet``): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, right-handed
  elementary rotations, maps IMU-body vectors into the local level (east, north,
  up) frame at the vehicle: ``R_enu_from_imu`` of that packet (not applied here).
- Calibration chain IMU -> velodyne -> camera 0 -> rectified camera 0 ->
  rectified camera i. ``calib_imu_to_velo.txt`` R|T is ``T_velo_from_imu``,
  ``calib_velo_to_cam.txt`` R|T is ``T_cam0_from_velo``, ``R_rect_00`` is
  ``T_rect0_from_cam0``. The devkit projects an IMU point X as
  ``P_rect_0i @ R_rect_00 @ (R|T)_velo_to_cam @ (R|T)_imu_to_velo @ X``: ``P_rect_0i``
  takes rectified-camera-0 coordinates. Rectified cameras share one orientation,
  so ``P_rect_0i = K_i [I | K_i^-1 p_i]``, ``p_i = P_rect_0i[:, 3]``, and rectified
  camera i is rectified camera 0 translated by ``K_i^-1 p_i`` (``T_rect_from_rect0``).
  pykitti keeps only ``p_i[0] / f_x`` of it; for the 2011_09_26 colour cameras the
  dropped terms are 3.6 and 4.3 mm. Matrices are stored row-major.
- Heights: OXTS ``alt`` is above mean sea level, NOT above the WGS 84 ellipsoid.
- Time: ``YYYY-MM-DD HH:MM:SS.nnnnnnnnn`` on KITTI's capture clock, read as if it
  were UTC into float64 seconds since 1970 on the scale ``TIME_SCALE =
  "kitti_capture_clock"``: differences are meaningful, the offset to UTC or GPS
  time is not known. The fraction is parsed as an integer (datetime would cut it
  to microseconds), so only float64 resolution (0.24 us at 1.3e9 s) limits it;
  the raw strings are kept.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import Iterable, Mapping

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.rotations import invert_T, is_rotation, make_T

TIME_SCALE = "kitti_capture_clock"
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
#: The 30 OXTS fields in file order (devkit readme). dataformat.txt of 2011_09_26
#: repeats "ay" for the 14th field, which is "az".
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au", "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)
_DATAFORMAT_TYPO = (13, "ay")
# OxtsPackets attribute -> OXTS field, float64 then int64 ones.
_OXTS_FLOATS = {"lat_deg": "lat", "lon_deg": "lon", "alt_m": "alt", "roll_rad": "roll",
                "pitch_rad": "pitch", "yaw_rad": "yaw", "vn": "vn", "ve": "ve", "vf": "vf",
                "vl": "vl", "vu": "vu", "pos_accuracy_m": "pos_accuracy",
                "vel_accuracy_mps": "vel_accuracy"}
_OXTS_INTS = OXTS_FIELDS[-5:]
# Values per calibration key, suffix _00.._03 removed.
_CALIB_SIZES = {"S": 2, "K": 9, "D": 5, "R": 9, "T": 3, "S_rect": 2, "R_rect": 9,
                "P_rect": 12, "corner_dist": 1, "delta_f": 2, "delta_c": 2}
_ORTHO_TOL = 1e-5  # rotations are given to 7 significant digits
_TIME_RE = re.compile(r"(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})\.(\d{1,9})")


def _frozen(a, shape: tuple[int, ...], dtype, name: str) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    if arr.shape != shape:
        raise InputError(f"expected shape {shape}, got {arr.shape}", field=name)
    arr.setflags(write=False)
    return arr


def _rigid(R9: np.ndarray, t3: np.ndarray, field: str) -> np.ndarray:
    """(4, 4) ``[R t; 0 1]`` from a row-major rotation and a translation (m)."""
    R = np.asarray(R9, dtype=np.float64).reshape(3, 3)
    if not is_rotation(R, _ORTHO_TOL):
        raise InputError("not a rotation matrix (R'R != I or det <= 0)", field=field)
    return make_T(R, t3)


def _read_text(path: Path, label: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", field=label) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read: {exc}", field=label) from exc


def read_calib_file(path, *, required: Iterable[str] = ()) -> dict[str, np.ndarray | str]:
    """Parse a KITTI ``key: v v v`` file into 1-D float64 arrays (row-major order).

    A value with no number, of a key that is not a known matrix key, is kept as
    text (``calib_time``). InputError ``field="<file>:<key>"`` for a value partly
    numeric, not finite, or of the wrong length for a known key (``P_rect_02``
    needs 12: a truncated line), a duplicate key, or a missing ``required`` key;
    ``"<file>:line n"`` for a line without a key; ``"<file>"`` if unreadable.
    """
    path = Path(path)
    out: dict[str, np.ndarray | str] = {}
    for n, line in enumerate(_read_text(path, path.name).splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or not re.fullmatch(r"\w+", key):
            raise InputError("expected 'key: values'", field=f"{path.name}:line {n}")
        if key in out:
            raise InputError("duplicate key", field=f"{path.name}:{key}")
        out[key] = _calib_value(key, value, f"{path.name}:{key}")
    missing = [k for k in required if k not in out]
    if missing:
        more = f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else ""
        raise InputError("required key missing" + more, field=f"{path.name}:{missing[0]}")
    return out


def _calib_value(key: str, value: str, where: str) -> np.ndarray | str:
    tokens = value.split()
    numbers = []
    for tok in tokens:
        try:
            numbers.append(float(tok))
        except ValueError:
            pass
    size = _CALIB_SIZES.get(re.sub(r"_\d\d$", "", key))
    if tokens and not numbers and size is None:
        return value.strip()
    if not tokens or len(numbers) != len(tokens):
        raise InputError(f"malformed numeric value {value.strip()!r}", field=where)
    arr = np.array(numbers)
    if not np.all(np.isfinite(arr)):
        raise InputError("value is NaN or infinite", field=where)
    if size is not None and arr.size != size:
        raise InputError(f"expected {size} values, got {arr.size} (truncated line?)", field=where)
    return arr


@dataclass(frozen=True)
class KittiCamera:
    """One rectified KITTI camera i (0, 1 gray left/right; 2, 3 colour left/right).

    Attributes
    ----------
    index : i in 0..3.
    K : (3, 3) rectified intrinsics ``P_rect[:, :3]`` (pixels; (u, v) = (column, row)).
    size_px : (width, height) of the rectified image, from ``S_rect_0i``.
    P_rect : (3, 4) ``P_rect_0i``: rectified-camera-0 coordinates (m) -> pixels.
    T_rect_from_rect0 : (4, 4) rectified camera i from rectified camera 0:
        identity rotation, translation ``K^-1 @ P_rect[:, 3]`` (m).
    """

    index: int
    K: np.ndarray
    size_px: tuple[int, int]
    P_rect: np.ndarray
    T_rect_from_rect0: np.ndarray

    def __post_init__(self):
        name = f"calib_cam_to_cam.txt:P_rect_0{self.index}"
        for attr, shape in (("K", (3, 3)), ("P_rect", (3, 4)), ("T_rect_from_rect0", (4, 4))):
            object.__setattr__(self, attr, _frozen(getattr(self, attr), shape, np.float64, name))


@dataclass(frozen=True)
class KittiCalibration:
    """The KITTI rig calibration of one recording day; all (4, 4) in metres.

    Attributes
    ----------
    cameras : rectified cameras by index 0..3 (read-only mapping).
    T_velo_from_imu : ``calib_imu_to_velo.txt`` R|T.
    T_cam0_from_velo : ``calib_velo_to_cam.txt`` R|T, to unrectified camera 0.
    T_rect0_from_cam0 : ``R_rect_00``, zero translation.
    """

    cameras: Mapping[int, KittiCamera]
    T_velo_from_imu: np.ndarray
    T_cam0_from_velo: np.ndarray
    T_rect0_from_cam0: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "cameras", MappingProxyType(dict(self.cameras)))
        for attr in ("T_velo_from_imu", "T_cam0_from_velo", "T_rect0_from_cam0"):
            object.__setattr__(self, attr, _frozen(getattr(self, attr), (4, 4), np.float64, attr))

    def T_rect_from_imu(self, i: int) -> np.ndarray:
        """(4, 4) rectified camera i from IMU body (``T_rectN_from_imu``).

        ``T_rect_from_rect0 @ T_rect0_from_cam0 @ T_cam0_from_velo @ T_velo_from_imu``;
        ``K_i @ (T @ X)[:3]`` is the devkit's ``P_rect_0i @ R_rect_00 @ ... @ X``.
        """
        if i not in self.cameras:
            raise InputError(f"no camera {i!r}; have {sorted(self.cameras)}", field="camera")
        return (self.cameras[i].T_rect_from_rect0 @ self.T_rect0_from_cam0
                @ self.T_cam0_from_velo @ self.T_velo_from_imu)

    def T_imu_from_rect(self, i: int) -> np.ndarray:
        """(4, 4) IMU body from rectified camera i, the rigid inverse of ``T_rect_from_imu``.

        Its translation is the camera centre in the IMU frame (m).
        """
        return invert_T(self.T_rect_from_imu(i))


def _read_camera(i: int, c2c: Mapping[str, np.ndarray]) -> KittiCamera:
    P, S = c2c[f"P_rect_0{i}"].reshape(3, 4), c2c[f"S_rect_0{i}"]
    K = P[:, :3]
    if not (min(K[0, 0], K[1, 1]) > 0 and K[1, 0] == K[2, 0] == K[2, 1] == 0 and K[2, 2] == 1):
        raise InputError("P[:, :3] is not an upper-triangular K with K[2, 2] = 1",
                         field=f"{CALIB_FILES[0]}:P_rect_0{i}")
    if np.any(S <= 0) or np.any(S != np.round(S)):
        raise InputError("size must be positive integers", field=f"{CALIB_FILES[0]}:S_rect_0{i}")
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(K, P[:, 3])
    return KittiCamera(index=i, K=K, size_px=(int(S[0]), int(S[1])), P_rect=P,
                       T_rect_from_rect0=T)


def read_calibration(date_dir) -> KittiCalibration:
    """Read the three ``calib_*.txt`` of a KITTI date folder (e.g. ``.../2011_09_26``)."""
    date_dir = Path(date_dir)
    c2c = read_calib_file(date_dir / CALIB_FILES[0], required=["R_rect_00"] + [
        f"{k}_0{i}" for i in range(4) for k in ("P_rect", "S_rect")])
    v2c = read_calib_file(date_dir / CALIB_FILES[1], required=("R", "T"))
    i2v = read_calib_file(date_dir / CALIB_FILES[2], required=("R", "T"))
    return KittiCalibration(
        cameras={i: _read_camera(i, c2c) for i in range(4)},
        T_velo_from_imu=_rigid(i2v["R"], i2v["T"], f"{CALIB_FILES[2]}:R"),
        T_cam0_from_velo=_rigid(v2c["R"], v2c["T"], f"{CALIB_FILES[1]}:R"),
        T_rect0_from_cam0=_rigid(c2c["R_rect_00"], np.zeros(3), f"{CALIB_FILES[0]}:R_rect_00"),
    )


def find_date_dir(drive_dir) -> Path:
    """The folder holding ``calib_*.txt``: the parent of a ``<date>_drive_<n>_sync`` folder."""
    drive_dir = Path(drive_dir)
    if not drive_dir.is_dir():
        raise InputError("drive folder not found", field=drive_dir.name or str(drive_dir))
    date_dir = drive_dir.resolve().parent
    missing = [name for name in CALIB_FILES if not (date_dir / name).is_file()]
    if missing:
        raise InputError(f"not beside the drive folder: {', '.join(missing)}", field=missing[0])
    return date_dir


def read_timestamps_ns(path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Read a KITTI ``timestamps.txt`` exactly: ``(t_ns, source_time)``.

    ``t_ns`` (N,) int64 nanoseconds since 1970 on ``TIME_SCALE`` (the capture
    clock read as UTC); ``source_time`` the N lines as written. Their order is
    not checked. InputError ``field="<folder>/timestamps.txt:line n"`` for a
    malformed line (blank lines only at the end), ``"<folder>/timestamps.txt"``
    when missing or empty.
    """
    path = Path(path)
    label = f"{path.parent.name}/{path.name}"
    lines = _read_text(path, label).splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise InputError("no timestamps", field=label)
    t_ns = np.empty(len(lines), dtype=np.int64)
    for n, line in enumerate(lines):
        m = _TIME_RE.fullmatch(line.strip())
        try:
            if m is None:
                raise ValueError(f"expected 'YYYY-MM-DD HH:MM:SS.fraction', got {line!r}")
            whole = datetime(*map(int, m.groups()[:6]), tzinfo=timezone.utc)
        except ValueError as exc:
            raise InputError(str(exc), field=f"{label}:line {n + 1}") from None
        frac = m[7][:9].ljust(9, "0")
        t_ns[n] = int(whole.timestamp()) * 1_000_000_000 + int(frac)
    return t_ns, tuple(line.strip() for line in lines)


def read_timestamps(path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Like :func:`read_timestamps_ns`, in float64 seconds since 1970 (resolution ~2.4e-7 s)."""
    t_ns, source_time = read_timestamps_ns(path)
    whole, frac = np.divmod(t_ns, 1_000_000_000)
    return whole.astype(np.float64) + frac / 1e9, source_time


@dataclass(frozen=True)
class OxtsPackets:
    """N OXTS RT3003 packets of one drive (synchronised to image_00), read-only (N,) arrays.

    Attributes
    ----------
    t_s, source_time : seconds on ``time_scale``, and the timestamp lines as written.
    lat_deg, lon_deg : WGS 84 latitude, longitude (degrees).
    alt_m : height above mean sea level as OXTS gives it (m); NOT ellipsoidal.
    roll_rad, pitch_rad, yaw_rad : attitude, devkit signs (module docstring).
    vn, ve : velocity north, east; vf, vl : forward, leftward parallel to the
        earth surface; vu : upward (all m/s).
    pos_accuracy_m, vel_accuracy_mps : OXTS accuracy figures (m, m/s).
    navstat, numsats, posmode, velmode, orimode : int64 status codes.
    names : the 30 field names in file order (``OXTS_FIELDS``).
    raw : (N, 30) float64, every field as read.
    time_scale : ``"kitti_capture_clock"``.
    """

    t_s: np.ndarray
    source_time: tuple[str, ...]
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    vn: np.ndarray
    ve: np.ndarray
    vf: np.ndarray
    vl: np.ndarray
    vu: np.ndarray
    pos_accuracy_m: np.ndarray
    vel_accuracy_mps: np.ndarray
    navstat: np.ndarray
    numsats: np.ndarray
    posmode: np.ndarray
    velmode: np.ndarray
    orimode: np.ndarray
    names: tuple[str, ...]
    raw: np.ndarray
    time_scale: str = TIME_SCALE

    def __post_init__(self):
        n = len(self.source_time)
        object.__setattr__(self, "raw", _frozen(self.raw, (n, len(self.names)), np.float64, "raw"))
        for attr, dtype in [(a, np.float64) for a in ("t_s", *_OXTS_FLOATS)] + [
                (a, np.int64) for a in _OXTS_INTS]:
            object.__setattr__(self, attr, _frozen(getattr(self, attr), (n,), dtype, attr))


def _check_dataformat(path: Path) -> None:
    """Refuse a ``dataformat.txt`` whose field order differs from ``OXTS_FIELDS``."""
    label = "oxts/dataformat.txt"
    found = [ln.split(":")[0].strip() for ln in _read_text(path, label).splitlines() if ln.strip()]
    if len(found) != len(OXTS_FIELDS):
        raise InputError(f"expected {len(OXTS_FIELDS)} fields, found {len(found)}", field=label)
    for j, (name, expected) in enumerate(zip(found, OXTS_FIELDS)):
        if name != expected and (j, name) != _DATAFORMAT_TYPO:
            raise InputError(f"expected {expected!r}, found {name!r}", field=f"{label}:line {j + 1}")


def _read_packet(path: Path) -> np.ndarray:
    label = f"oxts/data/{path.name}"
    lines = [ln for ln in _read_text(path, label).splitlines() if ln.strip()]
    if len(lines) != 1:
        raise InputError(f"expected one line, found {len(lines)}", field=label)
    tokens = lines[0].split()
    if len(tokens) != len(OXTS_FIELDS):
        where = f"{label}:{OXTS_FIELDS[len(tokens)]}" if len(tokens) < len(OXTS_FIELDS) else label
        raise InputError(f"expected {len(OXTS_FIELDS)} values, got {len(tokens)}", field=where)
    values = np.empty(len(OXTS_FIELDS))
    for j, (tok, name) in enumerate(zip(tokens, OXTS_FIELDS)):
        try:
            values[j] = float(tok)
        except ValueError:
            raise InputError(f"not a number: {tok!r}", field=f"{label}:{name}") from None
        if not np.isfinite(values[j]):
            raise InputError(f"not finite: {tok!r}", field=f"{label}:{name}")
        if name in _OXTS_INTS and values[j] != round(values[j]):
            raise InputError(f"not an integer: {tok!r}", field=f"{label}:{name}")
    return values


def read_oxts(drive_dir) -> OxtsPackets:
    """Read ``oxts/data/*.txt`` and ``oxts/timestamps.txt`` of a ``..._sync`` drive folder.

    Data files must be ``0000000000.txt`` .. N-1 without gaps (file k belongs to
    timestamp line k); ``oxts/dataformat.txt``, if present, must list
    ``OXTS_FIELDS`` (its "ay" for "az" typo is accepted). InputError
    ``field="oxts/data/<file>:<field>"`` for a NaN, inf, non-numeric, missing or
    non-integer status value; ``"oxts/data/<file>"`` for extra values or lines or
    a numbering gap; ``"oxts/data"`` without packets; ``"oxts/timestamps.txt"``
    when missing or when its line count differs from the number of data files.
    """
    oxts_dir = Path(drive_dir) / "oxts"
    files = sorted((oxts_dir / "data").glob("*.txt"))
    if not files:
        raise InputError("no OXTS packet files", field="oxts/data")
    for k, path in enumerate(files):
        if path.name != f"{k:010d}.txt":
            raise InputError(f"expected {k:010d}.txt (frames 0..N-1)",
                             field=f"oxts/data/{path.name}")
    t_s, source_time = read_timestamps(oxts_dir / "timestamps.txt")
    if len(t_s) != len(files):
        raise InputError(f"{len(t_s)} timestamps for {len(files)} data files",
                         field="oxts/timestamps.txt")
    if (oxts_dir / "dataformat.txt").exists():
        _check_dataformat(oxts_dir / "dataformat.txt")
    raw = np.stack([_read_packet(path) for path in files])
    column = {name: raw[:, j] for j, name in enumerate(OXTS_FIELDS)}
    return OxtsPackets(t_s=t_s, source_time=source_time, names=OXTS_FIELDS, raw=raw,
                       **{attr: column[name] for attr, name in _OXTS_FLOATS.items()},
                       **{name: column[name] for name in _OXTS_INTS})
