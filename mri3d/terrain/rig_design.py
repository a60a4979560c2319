"""Stereo rig design (Rovira-Mas, section 4): what a baseline and a lens give at a range.

For a parallel (rectified) pair with baseline ``B`` (m), focal length ``f``
in pixels (``f = focal_mm * 1000 / pixel_um``) and an image ``W x H`` pixels:

- field of view ``fov = 2 atan(W p / (2 F))`` (p pixel pitch, F focal
  length, same units), likewise for H and the diagonal;
- disparity ``d = f B / Z`` (px);
- depth resolution ``dZ = Z^2 / (f B) * sigma_d`` (m), from
  ``Z = f B / d`` and ``|dZ/dd| = f B / d^2 = Z^2 / (f B)``;
- the nearest range seen by both cameras: the left camera's right edge ray
  ``X = Z tan(hfov/2)`` meets the right camera's left edge ray
  ``X = B - Z tan(hfov/2)`` at ``Z_min = B / (2 tan(hfov/2)) = B f / W``;
  there the disparity is W, so everything nearer has no match;
- the range where the depth error reaches ``max_err``:
  ``Z = sqrt(max_err f B / sigma_d)``;
- the width covered at a range: one camera ``Z W / f``; both cameras (the
  stereo field, where depth exists) ``Z W / f - B``; height ``Z H / f``.

Lengths are metres, angles degrees in the returned dictionary (JSON-ready).
"""

from __future__ import annotations

import math

from mri3d.errors import InputError

DEFAULT_RANGES_M = (1.0, 2.0, 5.0, 10.0, 12.0, 20.0)


def _positive(value, field: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise InputError("must be a number", field) from exc
    if not math.isfinite(x) or x <= 0:
        raise InputError("must be a finite number greater than 0", field)
    return x


def _positive_int(value, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise InputError("must be a whole number of pixels greater than 0", field)
    return value


def rig_design(baseline_m: float, focal_mm: float, pixel_um: float, width_px: int, height_px: int,
               disparity_sigma_px: float = 0.25, max_depth_error_m: float | None = None,
               ranges_m=DEFAULT_RANGES_M) -> dict:
    """Field of view, stereo overlap, disparity and depth resolution of a parallel stereo rig.

    Returns a dict with the inputs, ``focal_px``, ``hfov_deg``, ``vfov_deg``,
    ``dfov_deg``, ``min_overlap_range_m`` (nearest range seen by both
    cameras), ``max_range_m`` (range where dZ reaches ``max_depth_error_m``,
    None without it) and ``ranges``: one dict per range with ``range_m``,
    ``disparity_px``, ``depth_error_m``, ``depth_error_pct``,
    ``field_width_m`` (one camera), ``stereo_width_m`` (both cameras; 0
    before the overlap starts), ``field_height_m``, ``in_stereo_field`` and
    ``within_max_error`` (None without a limit).
    """
    B = _positive(baseline_m, "baseline_m")
    F = _positive(focal_mm, "focal_mm")
    p = _positive(pixel_um, "pixel_um")
    W = _positive_int(width_px, "width_px")
    H = _positive_int(height_px, "height_px")
    sigma = _positive(disparity_sigma_px, "disparity_sigma_px")
    max_err = None if max_depth_error_m is None else _positive(max_depth_error_m, "max_depth_error_m")
    try:
        ranges = [_positive(z, "ranges_m") for z in ranges_m]
    except TypeError as exc:
        raise InputError("must be a list of ranges in metres", "ranges_m") from exc
    if not ranges:
        raise InputError("must hold at least one range", "ranges_m")

    f = F * 1000.0 / p  # focal length in pixels
    hfov = 2.0 * math.atan(W / (2.0 * f))
    vfov = 2.0 * math.atan(H / (2.0 * f))
    dfov = 2.0 * math.atan(math.hypot(W, H) / (2.0 * f))
    z_min = B / (2.0 * math.tan(hfov / 2.0))  # = B f / W
    z_max = None if max_err is None else math.sqrt(max_err * f * B / sigma)

    rows = []
    for z in ranges:
        dz = z * z / (f * B) * sigma
        width = z * W / f
        rows.append({
            "range_m": z,
            "disparity_px": f * B / z,
            "depth_error_m": dz,
            "depth_error_pct": 100.0 * dz / z,
            "field_width_m": width,
            "stereo_width_m": max(width - B, 0.0),
            "field_height_m": z * H / f,
            "in_stereo_field": z >= z_min,
            "within_max_error": None if max_err is None else dz <= max_err,
        })
    return {
        "baseline_m": B, "focal_mm": F, "pixel_um": p, "width_px": W, "height_px": H,
        "disparity_sigma_px": sigma, "max_depth_error_m": max_err,
        "sensor_width_mm": W * p / 1000.0, "sensor_height_mm": H * p / 1000.0,
        "focal_px": f,
        "hfov_deg": math.degrees(hfov), "vfov_deg": math.degrees(vfov), "dfov_deg": math.degrees(dfov),
        "min_overlap_range_m": z_min,
        "max_range_m": z_max,
        "ranges": rows,
    }
