"""mri3d.sources.nmea.read_nmea against gpsd's own decoding of the same sentences, and hand decodes.

Fixtures (fixtures/nmea/, provenance in its SOURCE.md): excerpts of gpsd regression
logs and gpsd's expected output for them (``*.log.chk``: each input sentence,
followed by the JSON that gpsd emitted after reading it).
"""

from __future__ import annotations

import datetime
import functools
import json
import math
import operator
from pathlib import Path

import numpy as np
import pytest

from mri3d.errors import InputError
from mri3d.sources.nmea import read_nmea

FIXTURES = Path(__file__).resolve().parents[2] / "fixtures" / "nmea"
UTC = datetime.timezone.utc
KNOT_MPS = 1852.0 / 3600.0
LOGS = ["bt451", "sirfstarv-nmea", "ublox-zed-f9p-nmea"]
TIME_FIELD = {"GGA": 1, "RMC": 1, "ZDA": 1, "GLL": 5}


def sentence(body: str) -> str:
    """'GPGGA,...' -> '$GPGGA,...*hh' with the NMEA checksum (XOR of the body's bytes)."""
    return f"${body}*{functools.reduce(operator.xor, body.encode(), 0):02X}"


def write_log(tmp_path: Path, lines: list[str], name: str = "log.nmea") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def utc_s(*args) -> float:
    return datetime.datetime(*args, tzinfo=UTC).timestamp()


@functools.lru_cache
def gpsd_decode(name: str):
    """From gpsd's .chk: the last TPV per UTC time of day, the last SKY per epoch, valid RMC times.

    SKY reports carry no time; each is keyed by the time field of the latest
    timed sentence (GGA, RMC, ZDA, GLL) gpsd had read before it.
    """
    tpv, sky, rmc_times, epoch = {}, {}, set(), None
    for line in (FIXTURES / f"{name}.log.chk").read_text().splitlines():
        if line.startswith("$"):
            fields = line.split("*")[0].split(",")
            kind = fields[0][3:]
            if kind in TIME_FIELD:
                epoch = fields[TIME_FIELD[kind]] or None
            if kind == "RMC" and fields[2] == "A":
                rmc_times.add(fields[1])
        elif line.startswith("{"):
            record = json.loads(line)
            if record["class"] == "TPV" and "time" in record:
                tpv[record["time"][11:-1]] = record          # "hh:mm:ss.sss"
            elif record["class"] == "SKY" and epoch:
                sky[epoch] = record
    return tpv, sky, rmc_times


def gpsd_time_of_day(source_time: str) -> str:
    """'143306.50' -> '14:33:06.500', gpsd's ISO 8601 spelling."""
    return f"{source_time[:2]}:{source_time[2:4]}:{float(source_time[4:]):06.3f}"


@pytest.mark.parametrize("name, n_epochs", [("bt451", 13), ("sirfstarv-nmea", 26), ("ublox-zed-f9p-nmea", 2)])
def test_positions_heights_times_match_gpsd(name, n_epochs):
    track = read_nmea(FIXTURES / f"{name}.log")
    tpv, _, _ = gpsd_decode(name)
    assert len(track.t_s) == n_epochs
    compared = 0
    for i, source_time in enumerate(track.source_time):
        ref = tpv.get(gpsd_time_of_day(source_time))
        if ref is None:                       # bt451's last GGA: gpsd never closed that cycle
            continue
        compared += 1
        # gpsd prints degrees with 9 decimals and metres with 3
        assert abs(track.lat_deg[i] - ref["lat"]) <= 1e-9
        assert abs(track.lon_deg[i] - ref["lon"]) <= 1e-9
        assert abs(track.h_msl_m[i] - ref["altMSL"]) <= 5e-4
        assert abs(track.geoid_sep_m[i] - ref["geoidSep"]) <= 5e-4
        assert abs(track.h_msl_m[i] + track.geoid_sep_m[i] - ref["altHAE"]) <= 1e-3
        assert (track.fix_quality[i] >= 1) == (ref["mode"] >= 2)
        ours = datetime.datetime.fromtimestamp(track.t_s[i], UTC)
        assert ours.strftime("%H:%M:%S.%f")[:-3] == ref["time"][11:-1]
        if name != "bt451":                   # gpsd's harness shifts bt451's date (see SOURCE.md)
            assert ours.isoformat(timespec="milliseconds")[:-6] == ref["time"][:-1]
    assert compared >= n_epochs - 1


@pytest.mark.parametrize("name", LOGS)
def test_speed_and_course_match_gpsd(name):
    track = read_nmea(FIXTURES / f"{name}.log")
    tpv, _, rmc_times = gpsd_decode(name)
    for i, source_time in enumerate(track.source_time):
        ref = tpv.get(gpsd_time_of_day(source_time))
        if source_time not in rmc_times:      # no RMC or VTG at that epoch (bt451 143306.00)
            assert math.isnan(track.speed_mps[i]) and math.isnan(track.course_deg[i])
            continue
        if ref is None:
            continue
        assert abs(track.speed_mps[i] - ref["speed"]) <= 5e-4     # gpsd: 3 decimals, m/s
        if "track" in ref:
            assert abs(track.course_deg[i] - ref["track"]) <= 5e-5
        else:                                 # RMC course field empty at walking speed
            assert math.isnan(track.course_deg[i])


@pytest.mark.parametrize("name", LOGS)
def test_dops_match_gpsd_sky(name):
    track = read_nmea(FIXTURES / f"{name}.log")
    _, sky, _ = gpsd_decode(name)
    compared = 0
    for i, source_time in enumerate(track.source_time):
        ref = sky.get(source_time)
        if ref is None:                       # sirfstarv sends GSV (hence SKY) every 5 s only
            continue
        compared += 1
        for dop in ("hdop", "pdop", "vdop"):
            assert abs(getattr(track, dop)[i] - ref[dop]) <= 5e-3, dop
    assert compared >= 2


def test_satellites_in_use_match_gpsd_for_a_single_constellation_receiver():
    track = read_nmea(FIXTURES / "bt451.log")
    _, sky, _ = gpsd_decode("bt451")
    for i, source_time in enumerate(track.source_time):
        used = sum(sat["used"] for sat in sky[source_time]["satellites"])
        assert track.num_sats[i] == used


def test_hand_decode_of_one_car_sentence():
    # bt451.log: $GPGGA,143306.50,5546.82983,N,02334.72123,E,1,09,1.26,128.9,M,26.9,M,,*50
    #            $GPRMC,143306.50,A,5546.82983,N,02334.72123,E,30.324,221.16,091209,,,A*52
    track = read_nmea(FIXTURES / "bt451.log")
    i = track.source_time.index("143306.50")
    assert track.t_s[i] == utc_s(2009, 12, 9, 14, 33, 6, 500000)
    assert track.lat_deg[i] == pytest.approx(55 + 46.82983 / 60, abs=1e-12)
    assert track.lon_deg[i] == pytest.approx(23 + 34.72123 / 60, abs=1e-12)
    assert (track.h_msl_m[i], track.geoid_sep_m[i]) == (128.9, 26.9)
    assert (track.fix_quality[i], track.num_sats[i], track.hdop[i]) == (1, 9, 1.26)
    assert (track.pdop[i], track.vdop[i]) == (3.25, 2.99)   # the GSA after this GGA
    assert track.speed_mps[i] == pytest.approx(30.324 * KNOT_MPS, rel=1e-12)
    assert track.course_deg[i] == 221.16


def test_southern_and_western_hemispheres_are_negative():
    # ublox: $GNGGA,003956.00,4552.65403,S,17030.00668,E,1,12,0.64,14.2,M,1.8,M,,*56
    south = read_nmea(FIXTURES / "ublox-zed-f9p-nmea.log")
    assert south.lat_deg[0] == pytest.approx(-(45 + 52.65403 / 60), abs=1e-12)
    assert south.lon_deg[0] == pytest.approx(170 + 30.00668 / 60, abs=1e-12)
    assert south.t_s[0] == utc_s(2019, 4, 12, 0, 39, 56)
    # sirfstarv: $GPGGA,020935.000,4404.1351,N,12118.8556,W,1,08,0.9,1123.9,M,-19.6,M,,0000*5E
    west = read_nmea(FIXTURES / "sirfstarv-nmea.log")
    assert west.lat_deg[0] == pytest.approx(44 + 4.1351 / 60, abs=1e-12)
    assert west.lon_deg[0] == pytest.approx(-(121 + 18.8556 / 60), abs=1e-12)
    assert west.geoid_sep_m[0] == -19.6


def test_gp_and_gl_gga_of_one_epoch_keep_the_first():
    # sirfstarv sends $GPGGA (08 satellites) then $GLGGA (02) with the same time; the
    # first GGA precedes the first (dated) RMC, so its date comes from the RMC after it
    track = read_nmea(FIXTURES / "sirfstarv-nmea.log")
    assert len(set(track.source_time)) == len(track.source_time) == 26
    assert track.num_sats[0] == 8
    assert track.t_s[0] == utc_s(2019, 2, 5, 2, 9, 35)
    assert np.all(np.diff(track.t_s) == 1.0)


def test_out_of_order_concatenation_is_sorted_and_comments_are_not_skips():
    # bt451 holds a stationary part (15:25 UTC) and then, further down, a car part (14:33)
    track = read_nmea(FIXTURES / "bt451.log")
    assert track.source_time[0] == "143306.00" and track.source_time[-1] == "152508.50"
    assert np.all(np.diff(track.t_s) > 0)
    assert track.skipped_lines == 0
    assert not track.t_s.flags.writeable


def test_bad_checksum_and_garbage_lines_are_skipped_and_counted(tmp_path):
    lines = (FIXTURES / "bt451.log").read_text().splitlines()
    good = "$GPGGA,143307.00,5546.82649,N,02334.71625,E,1,09,1.26,128.1,M,26.9,M,,*57"
    assert good in lines
    lines[lines.index(good)] = good[:-2] + "58"
    lines += ["not nmea at all", "$GPGGA,143309.00,5546.8,N,02334.7,E,1,09,1.26,128.1,M,26.9,M,,"]
    track = read_nmea(write_log(tmp_path, lines))
    assert track.skipped_lines == 3           # bad checksum, garbage, missing checksum
    assert "143307.00" not in track.source_time
    assert len(track.t_s) == 12


def test_quality_zero_kept_placeholder_dops_and_void_rmc_are_nan(tmp_path):
    # haicom-305N.log lines 17, 18, 22, 23 (SiRF-II before its first fix), verbatim
    lines = ["$GPGGA,095258.809,2712.6404,S,15303.1201,E,0,00,00.0,4.0,M,42.2,M,,*74",
             "$GPGSA,A,1,,,,,,,,,,,,,0.0,0.0,0.0*30",
             "$GPRMC,095258.809,V,2712.6404,S,15303.1201,E,0.00,0.00,080407,,,A*6B",
             "$GPVTG,0.00,T,,,0.00,N,0.00,K,A*70",
             sentence("GPGGA,095259.809,,,,,0,00,,,M,,M,,")]     # no position: dropped
    track = read_nmea(write_log(tmp_path, lines), date=datetime.date(2007, 4, 8))
    assert track.source_time == ("095258.809",)
    assert track.fix_quality[0] == 0 and track.num_sats[0] == 0
    assert np.isnan([track.hdop[0], track.pdop[0], track.vdop[0]]).all()
    assert np.isnan([track.speed_mps[0], track.course_deg[0]]).all()
    assert track.t_s[0] == pytest.approx(utc_s(2007, 4, 8, 9, 52, 58, 809000), abs=1e-6)


def test_log_without_date_needs_the_date_argument(tmp_path):
    path = write_log(tmp_path, [sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")])
    with pytest.raises(InputError) as info:
        read_nmea(path)
    assert info.value.field == "date"
    track = read_nmea(path, date=datetime.date(1994, 3, 23))
    assert track.t_s[0] == utc_s(1994, 3, 23, 12, 0, 0)
    assert track.lat_deg[0] == pytest.approx(48 + 7.038 / 60, abs=1e-12)


def test_midnight_rollover_advances_the_date(tmp_path):
    lines = [sentence("GPGGA,235959.50,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
             sentence("GPGGA,000000.50,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")]
    track = read_nmea(write_log(tmp_path, lines), date=datetime.date(2020, 2, 28))
    assert track.t_s.tolist() == [utc_s(2020, 2, 28, 23, 59, 59, 500000), utc_s(2020, 2, 29, 0, 0, 0, 500000)]
    assert track.source_time == ("235959.50", "000000.50")


def test_rollover_around_a_dated_sentence_either_side(tmp_path):
    lines = [sentence("GPGGA,235959.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
             sentence("GPRMC,000000.00,A,4807.038,N,01131.000,E,0.0,,010120,,,A"),
             sentence("GPGGA,000000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")]
    track = read_nmea(write_log(tmp_path, lines), date=datetime.date(1999, 1, 1))  # log's date wins
    assert track.t_s.tolist() == [utc_s(2019, 12, 31, 23, 59, 59), utc_s(2020, 1, 1)]


@pytest.mark.parametrize("content", ["", "\n\n", "hello\nworld\n", "# only a comment\n",
                                     "$GPGGA,,,,,,0,00,99.99,,,,,,*48\n"])
def test_file_without_a_fix_is_an_input_error_naming_it(tmp_path, content):
    path = tmp_path / "empty.nmea"
    path.write_text(content)
    with pytest.raises(InputError) as info:
        read_nmea(path)
    assert info.value.field == "path" and "empty.nmea" in str(info.value)


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError) as info:
        read_nmea(tmp_path / "nope.nmea")
    assert info.value.field == "path"


@pytest.mark.parametrize("lost", ["$GPGGA,,,,,,0,00,99.99,,,,,,*48",     # bt451's no-fix GGA
                                  sentence("GPGGA,120001.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")[:-1] + "0"],
                         ids=["no-time", "bad-checksum"])
def test_gsa_after_a_lost_epoch_is_not_credited_to_the_one_before(tmp_path, lost):
    lines = [sentence("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),
             sentence("GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,0.9,2.1"),
             lost,                                                    # no time, or a bad checksum
             sentence("GPGSA,A,1,,,,,,,,,,,,,99.99,99.99,99.99")]
    track = read_nmea(write_log(tmp_path, lines), date=datetime.date(2020, 1, 1))
    assert track.source_time == ("120000.00",)
    assert (track.pdop[0], track.vdop[0]) == (2.5, 2.1)
