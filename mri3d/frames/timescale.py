"""Exact times: source timestamps to integer nanoseconds, and float seconds since a drive's origin.

A float64 holds Unix time only to 2.4e-7 s (at 10 m/s, 2.4 micrometres), so
every drive stores its times as float64 seconds since an integer-second
``time_origin_s`` on its time scale (for example ``unix_utc``). Source
timestamps are parsed to integer nanoseconds first, so nothing is lost before
the origin is taken off; the source text is kept as it came.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation

import numpy as np

from mri3d.errors import InputError

NS_PER_UNIT = {"s": 10**9, "ms": 10**6, "us": 10**3, "ns": 1}


def ns_from_text(value, unit: str, field: str) -> int:
    """Integer nanoseconds from a number or decimal string in ``unit`` (exact for strings and integers)."""
    if unit not in NS_PER_UNIT:
        raise InputError(f"must be one of {sorted(NS_PER_UNIT)}", "time_unit")
    if isinstance(value, bool):
        raise InputError(f"{value!r} is not a time", field)
    try:
        d = Decimal(value) if isinstance(value, (str, int)) else Decimal(repr(float(value)))
    except (InvalidOperation, TypeError, ValueError) as exc:
        raise InputError(f"{value!r} is not a time", field) from exc
    if not d.is_finite():
        raise InputError(f"{value!r} is not a finite time", field)
    return int((d * NS_PER_UNIT[unit]).to_integral_value())


def origin_s(ns: np.ndarray) -> int:
    """The whole second at or before the earliest time: a drive's time origin."""
    return int(np.min(ns) // 10**9)


def seconds_since(ns, origin: int) -> np.ndarray:
    """float64 seconds since ``origin`` (whole seconds) from integer nanoseconds, rounded once."""
    rel = np.asarray(ns, dtype=np.int64) - np.int64(origin) * 10**9
    whole, frac = np.divmod(rel, 10**9)
    return whole.astype(np.float64) + frac.astype(np.float64) / 1e9
