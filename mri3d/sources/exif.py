"""EXIF of a photo: decoded image size, focal length in pixels and the GNSS prior.

Units and conventions:

- ``width_px``/``height_px`` are the size of the image as ``cv2.imdecode`` returns it. OpenCV applies the
  EXIF Orientation tag when decoding, so for orientations 5..8 (90-degree turns) they are the stored
  width and height swapped. A 90-degree turn leaves the focal length in pixels unchanged.
- ``focal_px`` is in pixels of that decoded image, found by the first of these that gives a plausible
  value (0.2 to 10 times the longer image side; cameras often write bogus focal-plane values):
  1. ``focal_plane_resolution``: FocalLength (mm) times FocalPlaneXResolution (pixels per
     FocalPlaneResolutionUnit: 2 inch (the Exif default when absent), 3 cm, 4 mm, 5 um), scaled by
     real stored width / ExifImageWidth when the photo was resized after capture.
  2. ``35mm_equivalent``: FocalLengthIn35mmFilm, read as an equal *diagonal* field of view:
     focal_px = f35 / 43.267 * sqrt(w^2 + h^2), with 43.267 mm = sqrt(36^2 + 24^2) the diagonal of the
     36 x 24 mm frame. The Exif standard (CIPA DC-008) says only "equivalent focal length assuming a 35mm
     film camera"; ExifTool's ScaleFactor35efl and Apple's AVFoundation ("measured diagonally") use the
     diagonal. OpenSfM instead uses the width convention focal_px = f35 / 36 * max(w, h); both agree for
     3:2 images and differ by 4 % for 4:3 ones (iPhone 4S, 3264 x 2448, f35 = 35: 3300 px by diagonal,
     3173 px by width).
- ``lat_deg``/``lon_deg`` are WGS84 degrees from the GPS IFD, negative south and west; ``alt_m`` is
  GPSAltitude in metres, negative when GPSAltitudeRef is 1 (below the reference, which Exif leaves as
  "sea level"); ``gps_dop`` is GPSDOP as written.
- Camera dicts follow OpenCV: the centre of the top-left pixel is (0, 0), so the principal point of an
  uncalibrated photo is ((w - 1) / 2, (h - 1) / 2).

Missing or garbled tags give None; only bytes Pillow cannot open as an image raise ``InputError``.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass

from PIL import Image

from mri3d.errors import InputError

FRAME_35MM_DIAGONAL_MM = math.hypot(36.0, 24.0)   # 43.2666 mm
PLAUSIBLE_FOCAL = (0.2, 10.0)                    # focal_px in units of the longer image side
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # FocalPlaneResolutionUnit -> millimetres
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825


@dataclass(frozen=True)
class PhotoExif:
    width_px: int | None
    height_px: int | None
    focal_px: float | None
    focal_source: str | None
    make: str | None
    model: str | None
    orientation: int
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None
    gps_dop: float | None

    def has_gnss(self) -> bool:
        """True when both latitude and longitude were read."""
        return self.lat_deg is not None and self.lon_deg is not None


def _num(value) -> float | None:
    """A finite float from an EXIF number (int, float, IFDRational or a (num, den) pair), else None."""
    try:
        if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
            value = value[0] / value[1]
        if isinstance(value, (str, bytes, bytearray, tuple, list)) or value is None:
            return None
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return None
    return out if math.isfinite(out) else None


def _text(value) -> str | None:
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).decode("utf-8", "replace")
    if not isinstance(value, str):
        return None
    value = value.replace("\x00", "").strip()
    return value or None


def _degrees(value, ref, positive: str, negative: str, limit: float) -> float | None:
    """Degrees from (d, m, s) or a single number, signed by the hemisphere reference."""
    if isinstance(value, (tuple, list)) and len(value) == 3:
        parts = [_num(v) for v in value]
        if any(p is None for p in parts):
            return None
        deg = parts[0] + parts[1] / 60.0 + parts[2] / 3600.0
    else:
        deg = _num(value)
    ref = (_text(ref) or positive).upper()[:1]
    if deg is None or ref not in (positive, negative) or abs(deg) > limit:
        return None
    return -abs(deg) if ref == negative else deg


def _ifd(exif, tag) -> dict:
    try:
        return dict(exif.get_ifd(tag))
    except Exception:  # noqa: BLE001 - a broken IFD pointer is missing EXIF, not an error
        return {}


def _plausible(focal: float | None, w: int, h: int) -> float | None:
    lo, hi = PLAUSIBLE_FOCAL
    if focal is None or not lo * max(w, h) <= focal <= hi * max(w, h):
        return None
    return focal


def _focal(ex: dict, w: int, h: int) -> tuple[float | None, str | None]:
    """Focal length in pixels (of a w x h stored image) and the rule that gave it."""
    f_mm, res = _num(ex.get(37386)), _num(ex.get(41486))
    unit = ex.get(41488, 2)
    unit_mm = _UNIT_MM.get(unit) if isinstance(unit, int) else None
    if f_mm and res and unit_mm and f_mm > 0 and res > 0:
        exif_w = _num(ex.get(40962))
        scale = w / exif_w if exif_w and exif_w > 0 else 1.0
        focal = _plausible(f_mm * res / unit_mm * scale, w, h)
        if focal is not None:
            return focal, "focal_plane_resolution"
    f35 = _num(ex.get(41989))
    if f35 and f35 > 0:
        focal = _plausible(f35 / FRAME_35MM_DIAGONAL_MM * math.hypot(w, h), w, h)
        if focal is not None:
            return focal, "35mm_equivalent"
    return None, None


def read_exif(image_bytes: bytes) -> PhotoExif:
    """The EXIF of an encoded photo; raises ``InputError(.., "photo")`` if Pillow cannot open it."""
    with warnings.catch_warnings():  # Pillow warns "Corrupt EXIF data"; that is missing EXIF here
        warnings.simplefilter("ignore")
        return _read(image_bytes)


def _read(image_bytes: bytes) -> PhotoExif:
    try:
        image = Image.open(io.BytesIO(image_bytes))
        stored_w, stored_h = (int(v) for v in image.size)
    except Exception as exc:  # Pillow raises many kinds for undecodable bytes
        raise InputError(f"not an image Pillow can open ({type(exc).__name__})", "photo") from exc
    try:
        exif = image.getexif()
        ifd0 = dict(exif)
    except Exception:  # noqa: BLE001 - garbled EXIF block: read as no EXIF
        exif, ifd0 = None, {}
    ex = _ifd(exif, _EXIF_IFD) if exif is not None else {}
    gps = _ifd(exif, _GPS_IFD) if exif is not None else {}

    orientation = ifd0.get(274, 1)
    if not isinstance(orientation, int) or not 1 <= orientation <= 8:
        orientation = 1
    focal, source = (None, None)
    if stored_w > 0 and stored_h > 0:
        focal, source = _focal(ex, stored_w, stored_h)
    w, h = (stored_h, stored_w) if orientation >= 5 else (stored_w, stored_h)

    lat = _degrees(gps.get(2), gps.get(1), "N", "S", 90.0)
    lon = _degrees(gps.get(4), gps.get(3), "E", "W", 180.0)
    alt = _num(gps.get(6))
    alt_ref = gps.get(5, 0)
    if isinstance(alt_ref, (bytes, bytearray)):
        alt_ref = alt_ref[0] if alt_ref else 0
    if alt is not None and alt_ref == 1:
        alt = -abs(alt)
    dop = _num(gps.get(11))
    return PhotoExif(
        width_px=w or None, height_px=h or None, focal_px=focal, focal_source=source,
        make=_text(ifd0.get(271)), model=_text(ifd0.get(272)), orientation=orientation,
        lat_deg=lat, lon_deg=lon, alt_m=alt, gps_dop=dop if dop is not None and dop >= 0 else None,
    )


def camera_from_exif(exif: PhotoExif) -> dict | None:
    """{K, dist} of the decoded photo (fx = fy = focal_px, centred principal point, no distortion), or None."""
    if exif.focal_px is None or not exif.width_px or not exif.height_px:
        return None
    f, cx, cy = float(exif.focal_px), (exif.width_px - 1) / 2.0, (exif.height_px - 1) / 2.0
    return {"K": [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], "dist": [0.0, 0.0, 0.0, 0.0, 0.0]}
