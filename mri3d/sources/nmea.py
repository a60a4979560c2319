"""Read an NMEA 0183 receiver log into plain numpy arrays, one row per GGA fix.

Sentences are split and checksum-checked by pynmea2; the fields used here are
decoded explicitly (pynmea2's ``latitude`` turns an empty field into 0.0).
Times are UTC, as NMEA 0183 defines its time fields, given as float64 seconds
since 1970-01-01T00:00:00 UTC without leap seconds (POSIX). Positions are
WGS 84 latitude and longitude in degrees. Heights are what GGA carries: the
antenna above mean sea level (the receiver's own geoid model) and the geoid
separation N, so that the ellipsoidal height is ``h_msl_m + geoid_sep_m``.
"""

from __future__ import annotations

import datetime
import math
import os
import re
from dataclasses import dataclass, field, fields

import numpy as np
import pynmea2

from mri3d.errors import InputError

__all__ = ["NmeaTrack", "read_nmea"]

_DAY_S = 86400.0
_KNOT_MPS = 1852.0 / 3600.0
_UNIX_DAY = datetime.date(1970, 1, 1).toordinal()
_TIME_RE = re.compile(r"(\d\d)(\d\d)(\d\d(?:\.\d*)?)")
_DM_RE = re.compile(r"(\d{1,3})(\d\d(?:\.\d*)?)")
_NAN = float("nan")
_COLUMNS = ("t_s", "lat_deg", "lon_deg", "h_msl_m", "geoid_sep_m", "fix_quality", "num_sats",
            "hdop", "pdop", "vdop", "course_deg", "speed_mps")


@dataclass(frozen=True)
class NmeaTrack:
    """GNSS fixes of one NMEA log, one row per GGA epoch, in strictly increasing ``t_s``.

    Every array is (N,) and read-only; float64 unless marked int64.
    """

    t_s: np.ndarray           # UTC seconds since 1970-01-01 (POSIX, no leap seconds)
    lat_deg: np.ndarray       # WGS 84 latitude, degrees, north positive
    lon_deg: np.ndarray       # WGS 84 longitude, degrees, east positive
    h_msl_m: np.ndarray       # GGA antenna altitude above mean sea level (the geoid), metres; NaN if empty
    geoid_sep_m: np.ndarray   # GGA geoid separation N, metres (ellipsoidal h = h_msl_m + N); NaN if empty
    fix_quality: np.ndarray   # int64 GGA quality: 0 invalid, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 DR
    num_sats: np.ndarray      # int64 GGA satellites in use, as the receiver counts them; -1 if empty
    hdop: np.ndarray          # GGA horizontal DOP; NaN if empty or 0 (a placeholder: no real DOP is 0)
    pdop: np.ndarray          # from the latest GSA at or before the epoch; NaN if none (or 0)
    vdop: np.ndarray          # likewise
    course_deg: np.ndarray    # course over ground, degrees clockwise from true north, RMC else VTG
                              # of the same epoch; NaN if none or that epoch's RMC is void (status V)
    speed_mps: np.ndarray     # speed over ground, m/s, from the same RMC/VTG; NaN if none
    source_time: tuple[str, ...]  # the GGA time field (hhmmss.ss UTC) exactly as it came
    skipped_lines: int        # lines dropped for a bad or missing checksum or unusable content

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and value.shape != (len(self.source_time),):
                raise InputError(f"shape {value.shape}, expected ({len(self.source_time)},)", field=f.name)
        if np.any(np.diff(self.t_s) <= 0):
            raise InputError("times are not strictly increasing", field="t_s")


def read_nmea(path: str | os.PathLike, date: datetime.date | None = None) -> NmeaTrack:
    """Read the GGA fixes of an NMEA 0183 log (any talker: GP, GN, GL, ...).

    Parameters
    ----------
    path : str or path-like
        Text log, one sentence per line. Blank and ``#`` lines are ignored, and so
        are well-formed sentences of types pynmea2 does not know; any other line
        with a bad or missing checksum or undecodable fields is skipped and counted.
    date : datetime.date, optional
        UTC date of the first timed sentence; used only if the log has no dated
        RMC (status A) or ZDA.

    Returns
    -------
    NmeaTrack
        One row per GGA epoch with a position (quality 0 kept), sorted by time, as
        logs may be concatenated out of order; of rows with the same epoch (GPGGA
        and GLGGA) the first in the file is kept. Undated sentences take the date
        of their neighbours, advanced where the time of day falls by over 12 h.

    Raises
    ------
    InputError
        ``field="path"`` if the file cannot be read or holds no GGA position;
        ``field="date"`` if no date is in the log and ``date`` is None.
    """
    try:
        with open(path, "rb") as stream:
            text = stream.read().decode("ascii", errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read NMEA log {path}: {exc.strerror}", field="path") from exc

    log = _scan(text.splitlines())
    if not log.ggas:
        raise InputError(f"no GGA sentence with a position in {path}", field="path")
    days = _resolve_days(log.tods, log.days, date, path)
    t_all = [d * _DAY_S + tod for d, tod in zip(days, log.tods)]

    # Course and speed of an epoch: its first valid RMC, else NaN if an RMC says void, else its VTG.
    motion = {}
    for k, rank, speed, course in log.motion:
        if rank < motion.get(t_all[k], (3,))[0]:
            motion[t_all[k]] = (rank, speed, course)
    gsa_t = np.array([t_all[k] for k, _, _ in log.gsas], dtype=np.float64)
    gsa_order = np.argsort(gsa_t, kind="stable")

    t = np.array([t_all[k] for k, _, _ in log.ggas])
    order = np.argsort(t, kind="stable")
    keep = order[np.r_[True, np.diff(t[order]) > 0]]
    latest_gsa = np.searchsorted(gsa_t[gsa_order], t[keep], side="right") - 1
    rows = []
    for i, j in zip(keep, latest_gsa):
        pdop, vdop = log.gsas[gsa_order[j]][1:] if j >= 0 else (_NAN, _NAN)
        _, speed, course = motion.get(t[i], (3, _NAN, _NAN))
        rows.append((t[i], *log.ggas[i][2], pdop, vdop, course, speed))
    arrays = {}
    for name, column in zip(_COLUMNS, zip(*rows)):
        arrays[name] = np.array(column, dtype=np.int64 if name in ("fix_quality", "num_sats") else np.float64)
        arrays[name].setflags(write=False)
    return NmeaTrack(**arrays, source_time=tuple(log.ggas[i][1] for i in keep), skipped_lines=log.skipped)


@dataclass
class _Log:
    """What _scan keeps, in file order; k indexes the timed sentences (GGA, RMC, ZDA with a time)."""

    tods: list = field(default_factory=list)    # k -> UTC seconds of day
    days: list = field(default_factory=list)    # k -> days since 1970-01-01 from RMC/ZDA, else None
    ggas: list = field(default_factory=list)    # (k, GGA time field, _gga tuple)
    motion: list = field(default_factory=list)  # (k, rank 0 RMC / 1 void RMC / 2 VTG, speed_mps, course_deg)
    gsas: list = field(default_factory=list)    # (k of the latest timed sentence, pdop, vdop)
    skipped: int = 0


def _scan(lines) -> _Log:
    """Parse every line, keeping the fields read_nmea needs; count the lines it cannot use."""
    log, stamp = _Log(), None   # stamp: k of the latest timed sentence; None after an empty time or a skip
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            if not line.startswith("$"):
                raise ValueError("not an NMEA sentence")
            msg = pynmea2.parse(line, check=True)
        except pynmea2.SentenceTypeError:  # well-formed, checksum good, a type we do not use
            continue
        except ValueError:                 # pynmea2.ParseError and ChecksumError included
            log.skipped, stamp = log.skipped + 1, None   # what follows may belong to a lost epoch
            continue
        kind = msg.sentence_type
        try:
            if kind in ("GGA", "RMC", "ZDA"):
                tod = _seconds_of_day(_raw(msg, "timestamp"))
                gga = _gga(msg) if kind == "GGA" else None
                if tod is None and gga is not None:
                    raise ValueError("GGA position without a time")
                stamp = None if tod is None else len(log.tods)
                if stamp is None:
                    continue
                log.tods.append(tod)
                log.days.append(_day(msg, kind))
                if gga is not None:
                    log.ggas.append((stamp, _raw(msg, "timestamp"), gga))
                elif kind == "RMC" and _raw(msg, "status") == "A":
                    speed = _float(_raw(msg, "spd_over_grnd")) * _KNOT_MPS
                    log.motion.append((stamp, 0, speed, _float(_raw(msg, "true_course"))))
                elif kind == "RMC":
                    log.motion.append((stamp, 1, _NAN, _NAN))
            elif kind == "VTG" and stamp is not None and _raw(msg, "faa_mode") != "N":
                speed = _float(_raw(msg, "spd_over_grnd_kts")) * _KNOT_MPS
                if math.isnan(speed):
                    speed = _float(_raw(msg, "spd_over_grnd_kmph")) / 3.6
                log.motion.append((stamp, 2, speed, _float(_raw(msg, "true_track"))))
            elif kind == "GSA" and stamp is not None:
                log.gsas.append((stamp, _dop(_raw(msg, "pdop")), _dop(_raw(msg, "vdop"))))
        except ValueError:
            log.skipped, stamp = log.skipped + 1, None
    return log


def _raw(msg: pynmea2.NMEASentence, name: str) -> str:
    """The field ``name`` of a parsed sentence as the raw string ('' if absent)."""
    i = type(msg).name_to_idx[name]
    return msg.data[i].strip() if i < len(msg.data) else ""


def _gga(msg) -> tuple | None:
    """(lat_deg, lon_deg, h_msl_m, geoid_sep_m, quality, num_sats, hdop), None without a position."""
    lat = _degrees(_raw(msg, "lat"), _raw(msg, "lat_dir"), "N", "S", 90.0)
    lon = _degrees(_raw(msg, "lon"), _raw(msg, "lon_dir"), "E", "W", 180.0)
    if lat is None or lon is None:
        return None
    if {_raw(msg, "altitude_units"), _raw(msg, "geo_sep_units")} - {"M", ""}:
        raise ValueError("GGA height not in metres")
    sats = _raw(msg, "num_sats")
    return (lat, lon, _float(_raw(msg, "altitude")), _float(_raw(msg, "geo_sep")),
            int(_raw(msg, "gps_qual")), int(sats) if sats else -1, _dop(_raw(msg, "horizontal_dil")))


def _seconds_of_day(text: str) -> float | None:
    """hhmmss[.sss] (UTC) -> seconds since midnight; None if the field is empty."""
    if not text:
        return None
    m = _TIME_RE.fullmatch(text)
    if m is None or int(m[1]) > 23 or int(m[2]) > 59 or float(m[3]) >= 61.0:
        raise ValueError(f"bad time {text!r}")
    return int(m[1]) * 3600 + int(m[2]) * 60 + float(m[3])


def _degrees(value: str, hemisphere: str, positive: str, negative: str, limit: float) -> float | None:
    """[d]ddmm.mmmm and a hemisphere letter -> signed degrees; None if empty."""
    if not value:
        return None
    m = _DM_RE.fullmatch(value)
    deg = int(m[1]) + float(m[2]) / 60.0 if m and float(m[2]) < 60.0 else math.inf
    if deg > limit or hemisphere not in (positive, negative):
        raise ValueError(f"bad coordinate {value!r} {hemisphere!r}")
    return deg if hemisphere == positive else -deg


def _day(msg, kind: str) -> int | None:
    """Days since 1970-01-01 of the UTC date of a valid RMC (ddmmyy) or a ZDA; None if none."""
    if kind == "ZDA":
        day, month, year = (_raw(msg, name) for name in ("day", "month", "year"))
        return datetime.date(int(year), int(month), int(day)).toordinal() - _UNIX_DAY if year else None
    if kind == "RMC" and _raw(msg, "status") == "A" and _raw(msg, "datestamp"):
        return datetime.datetime.strptime(_raw(msg, "datestamp"), "%d%m%y").toordinal() - _UNIX_DAY
    return None


def _resolve_days(tods: list, days: list, date, path) -> list[int]:
    """Day (since 1970-01-01) of every timed sentence, walking out from the first dated one.

    An undated sentence takes its neighbour's day, plus or minus one where the
    time of day jumps by more than 12 h (midnight rollover).
    """
    first = next((k for k, d in enumerate(days) if d is not None), None)
    if first is None:
        if date is None:
            raise InputError(f"{path} has no dated RMC or ZDA sentence; give the UTC date "
                             "of its first timed sentence", field="date")
        if not isinstance(date, datetime.date):
            raise InputError(f"{date!r} is not a datetime.date", field="date")
        first, days = 0, [date.toordinal() - _UNIX_DAY] + days[1:]
    days = list(days)
    for k in list(range(first + 1, len(days))) + list(range(first - 1, -1, -1)):
        if days[k] is None:
            n = k - 1 if k > first else k + 1
            step = tods[k] - tods[n]
            days[k] = days[n] + (step < -_DAY_S / 2) - (step > _DAY_S / 2)
    return days


def _float(text: str) -> float:
    """A numeric field; NaN if empty."""
    value = float(text) if text else _NAN
    if text and not math.isfinite(value):
        raise ValueError(f"not a finite number: {text!r}")
    return value


def _dop(text: str) -> float:
    """A DOP field; NaN if empty or 0 (some receivers' placeholder before a fix)."""
    value = _float(text)
    return _NAN if value == 0 else value
