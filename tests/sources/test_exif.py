"""EXIF reading: decoded size, focal length in pixels, GNSS prior (mri3d.sources.exif).

Synthetic JPEGs are written here with Pillow and an EXIF built tag by tag, so these tests run on a fresh
clone; the two real Mapillary photos of the OpenSfM Berlin/Lund sets are checked when ../shared is present.
Expected numbers are worked by hand in the comments.
"""

from __future__ import annotations

import io
import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from mri3d.errors import InputError
from mri3d.sources.exif import camera_from_exif, read_exif

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "opensfm_berlin_lund" / "data"
BERLIN = DATA / "berlin" / "images" / "01.jpg"
LUND = DATA / "lund" / "images" / "01.jpg"


def jpeg(size=(400, 300), ifd0=None, exif_ifd=None, gps=None) -> bytes:
    """A grey JPEG of size (w, h) whose EXIF holds the given IFD0, Exif-IFD (0x8769) and GPS-IFD (0x8825) tags."""
    exif = Image.Exif()
    for tag, value in (ifd0 or {}).items():
        exif[tag] = value
    if exif_ifd:
        exif.get_ifd(0x8769).update(exif_ifd)
    if gps:
        exif.get_ifd(0x8825).update(gps)
    buf = io.BytesIO()
    Image.new("RGB", size, (128, 128, 128)).save(buf, "JPEG", exif=exif)
    return buf.getvalue()


def test_southern_western_hemisphere_and_altitude_below_reference():
    # Santiago de Chile: 33 deg 27' 0" S = -(33 + 27/60) = -33.45; 70 deg 40' 12" W = -(70 + 40/60 + 12/3600)
    # = -(70 + 0.666667 + 0.003333) = -70.67. GPSAltitudeRef 1 flips 12.5 m to -12.5 m.
    e = read_exif(jpeg(gps={1: "S", 2: (33.0, 27.0, 0.0), 3: "W", 4: (70.0, 40.0, 12.0),
                            5: b"\x01", 6: 12.5, 11: 2.5}))
    assert e.lat_deg == pytest.approx(-33.45, abs=1e-9)
    assert e.lon_deg == pytest.approx(-70.67, abs=1e-9)
    assert e.alt_m == pytest.approx(-12.5)
    assert e.gps_dop == pytest.approx(2.5)
    assert e.has_gnss()


def test_northern_eastern_hemisphere_positive_altitude():
    # 10 deg 30' 36" N = 10 + 0.5 + 0.01 = 10.51; 20 deg 15' 0" E = 20.25; GPSAltitudeRef 0 keeps +100 m.
    e = read_exif(jpeg(gps={1: "N", 2: (10.0, 30.0, 36.0), 3: "E", 4: (20.0, 15.0, 0.0), 5: b"\x00", 6: 100.0}))
    assert (e.lat_deg, e.lon_deg, e.alt_m, e.gps_dop) == (pytest.approx(10.51), pytest.approx(20.25), 100.0, None)


def test_focal_plane_resolution_in_cm_scaled_to_the_resized_image():
    # Captured 4000 px wide with FocalPlaneXResolution 2000 px/cm = 200 px/mm; f = 5 mm -> 1000 px at 4000 px.
    # The file is 400 px wide (resized by 1/10) -> 100 px, inside 0.2..10 x 400 = 80..4000.
    e = read_exif(jpeg(size=(400, 300), exif_ifd={37386: 5.0, 41486: 2000.0, 41487: 2000.0, 41488: 3,
                                                  40962: 4000, 40963: 3000, 41989: 28}))
    assert e.focal_source == "focal_plane_resolution"
    assert e.focal_px == pytest.approx(100.0)


def test_bogus_focal_plane_falls_back_to_35mm_equivalent_by_diagonal():
    # 72 px/inch (a screen dpi, not a sensor): 5 mm * 72 / 25.4 = 14.2 px < 0.2 * 400 = 80 -> rejected.
    # FocalLengthIn35mmFilm 28 mm by diagonal: 400 x 300 has diagonal 500 px, the 36 x 24 frame
    # sqrt(1296 + 576) = 43.2666 mm -> 28 / 43.2666 * 500 = 323.575 px (width rule would give 28/36*400 = 311.1).
    e = read_exif(jpeg(size=(400, 300), exif_ifd={37386: 5.0, 41486: 72.0, 41488: 2, 41989: 28}))
    assert e.focal_source == "35mm_equivalent"
    assert e.focal_px == pytest.approx(323.575, abs=0.002)


def test_orientation_6_swaps_decoded_size_like_cv2_imdecode():
    # Stored 64 x 48 with Orientation 6 (rotate 90 deg CW to display): OpenCV decodes it 48 wide, 64 high.
    data = jpeg(size=(64, 48), ifd0={274: 6, 271: "TestMake\x00", 272: " Model 1 "}, exif_ifd={41989: 35})
    rows, cols = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).shape
    e = read_exif(data)
    assert (e.orientation, e.width_px, e.height_px) == (6, cols, rows) == (6, 48, 64)
    assert (e.make, e.model) == ("TestMake", "Model 1")
    # focal unchanged by the turn: diagonal 80 px, 35 / 43.2666 * 80 = 64.715 px
    assert e.focal_px == pytest.approx(64.715, abs=1e-3)
    cam = camera_from_exif(e)
    # principal point (w - 1)/2, (h - 1)/2 = 23.5, 31.5 in the decoded image
    assert cam["K"] == [[pytest.approx(64.715, abs=1e-3), 0.0, 23.5], [0.0, pytest.approx(64.715, abs=1e-3), 31.5],
                        [0.0, 0.0, 1.0]]
    assert cam["dist"] == [0.0] * 5


def test_no_exif_at_all():
    buf = io.BytesIO()
    Image.new("L", (32, 24)).save(buf, "PNG")
    e = read_exif(buf.getvalue())
    assert (e.width_px, e.height_px, e.orientation) == (32, 24, 1)
    assert all(v is None for v in (e.focal_px, e.focal_source, e.make, e.model, e.lat_deg, e.lon_deg,
                                   e.alt_m, e.gps_dop))
    assert not e.has_gnss()
    assert camera_from_exif(e) is None


def raw_exif(ifd0: dict, exif_ifd: dict, gps: dict) -> bytes:
    """An APP1 EXIF block written byte by byte (little-endian TIFF), so tags can carry types Pillow's
    writer would refuse; each dict maps tag -> (TIFF type, count, payload bytes)."""
    def size(d):
        return 2 + 12 * len(d) + 4 + sum(len(p) + len(p) % 2 for _, _, p in d.values() if len(p) > 4)

    ifd0 = {**ifd0, 0x8769: (4, 1, b""), 0x8825: (4, 1, b"")}
    off0 = 8
    offs = [off0, off0 + size(ifd0), off0 + size(ifd0) + size(exif_ifd)]
    ifd0[0x8769], ifd0[0x8825] = (4, 1, struct.pack("<I", offs[1])), (4, 1, struct.pack("<I", offs[2]))
    out = b"II*\x00" + struct.pack("<I", off0)
    for d, start in zip((ifd0, exif_ifd, gps), offs):
        data_at, head, data = start + 2 + 12 * len(d) + 4, struct.pack("<H", len(d)), b""
        for tag in sorted(d):
            typ, count, payload = d[tag]
            if len(payload) > 4:
                head += struct.pack("<HHII", tag, typ, count, data_at + len(data))
                data += payload + b"\x00" * (len(payload) % 2)
            else:
                head += struct.pack("<HHI", tag, typ, count) + payload.ljust(4, b"\x00")
        out += head + struct.pack("<I", 0) + data
    return b"Exif\x00\x00" + out


def ascii_tag(text: str):
    raw = text.encode() + b"\x00"
    return (2, len(raw), raw)


def test_garbled_tags_give_none_not_an_exception():
    # text where numbers belong, a 2-element longitude, an unknown hemisphere: all read as missing
    block = raw_exif(
        ifd0={274: ascii_tag("sideways"), 271: ascii_tag("Make")},
        exif_ifd={37386: ascii_tag("abc"), 41486: ascii_tag("x"), 41488: ascii_tag("cm"), 41989: ascii_tag("wide")},
        gps={1: ascii_tag("Q"), 2: ascii_tag("north-ish"), 3: ascii_tag("E"),
             4: (5, 2, struct.pack("<4I", 1, 1, 0, 1)), 5: ascii_tag("below"), 6: ascii_tag("high"),
             11: ascii_tag("good")})
    buf = io.BytesIO()
    Image.new("RGB", (40, 30)).save(buf, "JPEG", exif=block)
    data = buf.getvalue()
    assert Image.open(io.BytesIO(data)).getexif().get_ifd(0x8825)[2] == "north-ish"   # the garbage got through
    e = read_exif(data)
    assert (e.width_px, e.height_px, e.make) == (40, 30, "Make")
    assert (e.orientation, e.focal_px, e.focal_source) == (1, None, None)
    assert (e.lat_deg, e.lon_deg, e.alt_m, e.gps_dop) == (None, None, None, None)
    assert camera_from_exif(e) is None


def test_truncated_exif_block_reads_as_missing():
    buf = io.BytesIO()
    Image.new("RGB", (40, 30)).save(buf, "JPEG", exif=raw_exif({}, {37386: (5, 1, b"")}, {})[:30])
    e = read_exif(buf.getvalue())
    assert (e.width_px, e.height_px, e.focal_px, e.lat_deg) == (40, 30, None, None)


def test_zero_denominator_rational_and_out_of_range_latitude_are_none():
    from PIL.TiffImagePlugin import IFDRational
    e = read_exif(jpeg(exif_ifd={41989: 0}, gps={1: "N", 2: (95.0, 0.0, 0.0), 6: IFDRational(5, 0)}))
    assert (e.focal_px, e.lat_deg, e.alt_m) == (None, None, None)


def test_non_image_bytes_raise_input_error():
    with pytest.raises(InputError) as info:
        read_exif(b"this is not a photo at all")
    assert info.value.field == "photo"


@pytest.mark.shared_data
@pytest.mark.skipif(not BERLIN.exists(), reason="needs ../shared/data (OpenSfM Berlin set)")
def test_berlin_iphone_4s_photo():
    e = read_exif(BERLIN.read_bytes())
    assert (e.width_px, e.height_px, e.orientation) == (3264, 2448, 1)
    # 52 deg 31' 8.1" N = 52 + 0.516667 + 0.00225 = 52.518917; Mapillary's own MAPLatitude in the
    # ImageDescription JSON says 52.518918. 13 deg 24' 1.06" E = 13 + 0.4 + 0.000294 = 13.400294 (MAP: 13.400295).
    assert e.lat_deg == pytest.approx(52.518917, abs=2e-6)
    assert e.lon_deg == pytest.approx(13.400294, abs=2e-6)
    assert (e.alt_m, e.gps_dop) == (pytest.approx(27.0), pytest.approx(5.0))
    # no focal-plane tags; f35 = 35 by diagonal: sqrt(3264^2 + 2448^2) = 4080, 35 / 43.2666 * 4080 = 3300.47 px
    # (the width rule gives 35 / 36 * 3264 = 3173.3 px)
    assert e.focal_source == "35mm_equivalent"
    assert e.focal_px == pytest.approx(3300.47, abs=0.02)
    K = camera_from_exif(e)["K"]
    assert (K[0][2], K[1][2]) == (1631.5, 1223.5)


@pytest.mark.shared_data
@pytest.mark.skipif(not LUND.exists(), reason="needs ../shared/data (OpenSfM Lund set)")
def test_lund_photo():
    e = read_exif(LUND.read_bytes())
    assert (e.width_px, e.height_px) == (1024, 768)
    # 55 deg 41' 53.4" N = 55 + 0.683333 + 0.014833 = 55.698167 (MAP: 55.698167);
    # 13 deg 11' 43.4" E = 13 + 0.183333 + 0.012056 = 13.195389 (MAP: 13.195389)
    assert e.lat_deg == pytest.approx(55.698167, abs=1e-6)
    assert e.lon_deg == pytest.approx(13.195389, abs=1e-6)
    assert (e.alt_m, e.gps_dop) == (pytest.approx(37.0), pytest.approx(10.0))
    # diagonal 1280 px: 35 / 43.2666 * 1280 = 1035.44 px
    assert e.focal_px == pytest.approx(1035.44, abs=0.02)
    assert math.isclose(camera_from_exif(e)["K"][0][0], e.focal_px)
