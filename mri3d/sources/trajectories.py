"""Trajectory readers for the manifest: CSV tables with a column map, and NMEA logs.

Both give :class:`mri3d.pose.trajectory.Samples` with times in seconds since the
drive's whole-second time origin (see :mod:`mri3d.frames.timescale`), ellipsoidal heights (through
:class:`mri3d.frames.heights.HeightDatum`) and say where the attitude came from:
``columns`` (an IMU's roll, pitch, yaw) or ``track`` (yaw and pitch from the
GNSS track, roll 0: Rovira-Mas's set-up without an IMU).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from mri3d.errors import InputError
from mri3d.frames.geodesy import LocalFrame, check_geodetic
from mri3d.frames.heights import HeightDatum
from mri3d.frames.timescale import ns_from_text, origin_s, seconds_since
from mri3d.pose.trajectory import Samples, with_track_attitude

ANGLES = ("roll", "pitch", "yaw")


def _read_table(t, base: Path) -> tuple[list[list[str]], dict[str, int]]:
    path = base / t.get("path", str)
    if not path.is_file():
        raise InputError(f"{path} does not exist", "trajectory.path")
    delimiter = t.get("delimiter", str, ",")
    header = t.get("header", bool, True)
    with open(path, newline="") as fh:
        if delimiter == "whitespace":
            rows = [line.split() for line in fh if line.strip() and not line.startswith("#")]
        else:
            rows = [r for r in csv.reader(fh, delimiter=delimiter) if r and not r[0].startswith("#")]
    names = {}
    if header:
        names = {name.strip(): k for k, name in enumerate(rows[0])}
        rows = rows[1:]
    if not rows:
        raise InputError(f"{path} has no data rows", "trajectory.path")
    return rows, names


def _column(rows, names, t, key: str, required: bool = True):
    """The raw strings of one mapped column, or None."""
    cols = t.sub("columns")
    if not cols.has(key):
        if required:
            raise InputError("is required", f"trajectory.columns.{key}")
        return None
    ref = cols.get(key, (int, str))
    index = names.get(ref) if isinstance(ref, str) else ref
    if index is None:
        raise InputError(f"no column called {ref!r} in the header", f"trajectory.columns.{key}")
    try:
        return [row[index] for row in rows]
    except IndexError as exc:
        raise InputError(f"column {ref} is missing in some rows", f"trajectory.columns.{key}") from exc


def _floats(values, field: str) -> np.ndarray:
    try:
        a = np.array([float(v) for v in values])
    except ValueError as exc:
        raise InputError(f"not a number: {exc}", field) from exc
    if not np.all(np.isfinite(a)):
        raise InputError(f"row {int(np.argmin(np.isfinite(a)))} is NaN or infinite", field)
    return a


def _times_ns(raw: list[str], unit: str) -> np.ndarray:
    """(N,) int64 nanoseconds, parsed exactly from the column's text."""
    return np.array([ns_from_text(v.strip(), unit, f"trajectory.columns.time (row {k})")
                     for k, v in enumerate(raw)], dtype=np.int64)


def _angles(rows, names, t, n: int) -> np.ndarray | None:
    out = np.zeros((n, 3))
    for k, angle in enumerate(ANGLES):
        rad = _column(rows, names, t, f"{angle}_rad", required=False)
        deg = _column(rows, names, t, f"{angle}_deg", required=False)
        if rad is None and deg is None:
            return None
        out[:, k] = _floats(rad, f"trajectory.columns.{angle}_rad") if rad is not None else np.radians(
            _floats(deg, f"trajectory.columns.{angle}_deg"))
    return out


def _finish(t, samples: Samples, origin, default: str = "columns") -> tuple[Samples, str]:
    attitude = t.get("attitude", str, default)
    if attitude not in ("columns", "track"):
        raise InputError("must be 'columns' or 'track'", "trajectory.attitude")
    if attitude == "track":
        frame = LocalFrame(*(origin or (samples.lat_deg[0], samples.lon_deg[0], samples.h_m[0])))
        sigma_roll = np.radians(t.array("sigma_attitude_deg", (3,), np.full(3, 3.0))[0])
        track = t.sub("track") if t.has("track") else None
        options = {} if track is None else {
            "baseline_m": track.get("baseline_m", (int, float), 5.0),
            "sigma_relative_m": track.get("sigma_relative_m", (int, float), 0.05)}
        samples = with_track_attitude(samples, frame, sigma_roll, **options)
    return samples, attitude


def read_csv_trajectory(t, base: Path, datum: HeightDatum, origin) -> tuple[Samples, str, int]:
    rows, names = _read_table(t, base)
    n = len(rows)
    raw_time = _column(rows, names, t, "time")
    t_ns = _times_ns(raw_time, t.get("time_unit", str, "s"))
    time_origin = origin_s(t_ns)
    t_s = seconds_since(t_ns, time_origin)
    lat = _floats(_column(rows, names, t, "lat_deg"), "trajectory.columns.lat_deg")
    lon = _floats(_column(rows, names, t, "lon_deg"), "trajectory.columns.lon_deg")
    h_src = _floats(_column(rows, names, t, "h_m"), "trajectory.columns.h_m")
    check_geodetic(lat, lon, h_src, "trajectory")
    rpy = _angles(rows, names, t, n)
    attitude = t.get("attitude", str, "columns")
    if rpy is None and attitude == "columns":
        raise InputError("attitude 'columns' needs roll, pitch and yaw columns (or use 'track')", "trajectory.attitude")
    rpy = np.zeros((n, 3)) if rpy is None else rpy
    sigma_enu = np.tile(t.array("sigma_position_m", (3,), [1.0, 1.0, 2.0]), (n, 1))
    sigma_rpy = np.tile(np.radians(t.array("sigma_attitude_deg", (3,), [1.0, 1.0, 2.0])), (n, 1))
    for k, axis in enumerate("enu"):
        col = _column(rows, names, t, f"sigma_{axis}_m", required=False)
        if col is not None:
            sigma_enu[:, k] = _floats(col, f"trajectory.columns.sigma_{axis}_m")
    ints = {}
    for key in ("fix_quality", "num_sats"):
        col = _column(rows, names, t, key, required=False)
        ints[key] = _floats(col, f"trajectory.columns.{key}").astype(int) if col is not None else np.full(n, -1)
    hdop_col = _column(rows, names, t, "hdop", required=False)
    order = np.argsort(t_s, kind="stable")
    samples = Samples(
        t_s=t_s[order], lat_deg=lat[order], lon_deg=lon[order],
        h_m=datum.ellipsoidal_from_source(lat, lon, h_src)[order], h_source_m=h_src[order],
        roll_rad=rpy[order, 0], pitch_rad=rpy[order, 1], yaw_rad=rpy[order, 2],
        sigma_enu_m=sigma_enu[order], sigma_rpy_rad=sigma_rpy[order],
        fix_quality=ints["fix_quality"][order], num_sats=ints["num_sats"][order],
        hdop=(_floats(hdop_col, "trajectory.columns.hdop") if hdop_col else np.full(n, np.nan))[order],
        source_time=tuple(raw_time[k] for k in order),
    )
    return (*_finish(t, samples, origin), time_origin)


def read_nmea_trajectory(t, base: Path, datum: HeightDatum, origin) -> tuple[Samples, str, int]:
    from mri3d.sources.nmea import read_nmea

    path = base / t.get("path", str)
    track = read_nmea(path)
    if t.get("attitude", str, "track") != "track":
        raise InputError("an NMEA log has no attitude: use 'track'", "trajectory.attitude")
    uere = t.get("uere_m", (int, float), 3.0)
    hdop = np.where(np.isfinite(track.hdop), track.hdop, 99.0)
    vdop = np.where(np.isfinite(track.vdop), track.vdop, 1.5 * hdop)
    sigma_h = hdop * uere / np.sqrt(2.0)
    n = len(track.t_s)
    t_ns = np.round(track.t_s * 1e9).astype(np.int64)  # NMEA times have 1-10 ms resolution
    time_origin = origin_s(t_ns)
    samples = Samples(
        t_s=seconds_since(t_ns, time_origin), lat_deg=track.lat_deg, lon_deg=track.lon_deg,
        h_m=datum.ellipsoidal_from_source(track.lat_deg, track.lon_deg, track.h_msl_m, track.geoid_sep_m),
        h_source_m=track.h_msl_m, roll_rad=np.zeros(n), pitch_rad=np.zeros(n), yaw_rad=np.zeros(n),
        sigma_enu_m=np.column_stack([sigma_h, sigma_h, vdop * uere]), sigma_rpy_rad=np.full((n, 3), np.pi),
        fix_quality=track.fix_quality, num_sats=track.num_sats, hdop=track.hdop, source_time=track.source_time,
    )
    return (*_finish(t, samples, origin, default="track"), time_origin)


def read_trajectory(t, base: Path, datum: HeightDatum, origin) -> tuple[Samples, str, int]:
    """(samples, attitude source, time origin in whole seconds) from the manifest's ``trajectory``."""
    kind = t.get("format", str)
    if kind == "csv":
        return read_csv_trajectory(t, base, datum, origin)
    if kind == "nmea":
        return read_nmea_trajectory(t, base, datum, origin)
    raise InputError("must be 'csv' or 'nmea'", "trajectory.format")
