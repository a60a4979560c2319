"""Geodetic, ECEF, local ENU and EPSG coordinates, all through pyproj.

Frames (DESIGN.md): ``geodetic`` is (lat_deg, lon_deg, h_m) on WGS 84
(EPSG:4979, ellipsoidal height); ``ecef`` is EPSG:4978 in metres; ``enu`` is
the local tangent plane at a project origin (PROJ's ``topocentric``
conversion). No ellipsoid formula is written here by hand.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError, ProjError
from pyproj.transformer import TransformerGroup

from mri3d.errors import DatumError, InputError
from mri3d.frames.proj_grids import grid_dirs, use_grid_dirs
from mri3d.frames.rotations import make_T


def _transformer(src: str, dst: str) -> Transformer:
    """The best transformation PROJ has from ``src`` to ``dst`` (always_xy) that is not a "ballpark" one.

    A ballpark vertical step leaves a height unchanged under a new datum's name (an
    EGM96 height would be the ellipsoidal one, 48 m off at Karlsruhe); a ballpark
    horizontal step ignores a datum shift. Either is refused: DatumError names the
    grids the real transformation needs when they are not installed.
    """
    if use_grid_dirs():
        _transformer_cached.cache_clear()
    return _transformer_cached(src, dst)


@lru_cache(maxsize=64)
def _transformer_cached(src: str, dst: str) -> Transformer:
    with warnings.catch_warnings():  # pyproj warns of a missing grid; the refusal below names it
        warnings.simplefilter("ignore", UserWarning)
        group = TransformerGroup(src, dst, always_xy=True, allow_ballpark=False)
    if group.transformers:
        return group.transformers[0]
    missing = sorted({g.short_name for op in group.unavailable_operations for g in op.grids if not g.available})
    names = _crs_names(src, dst)
    if missing:
        raise DatumError(
            f"converting {names} needs the grid {' or '.join(missing)}, which is not installed (searched "
            f"{', '.join(map(str, grid_dirs()))}); without it PROJ would only offer a 'ballpark' step that "
            "leaves heights unchanged. Put the grid file in one of those folders or in $MRI3D_GRID_DIR",
            "crs")
    raise DatumError(f"PROJ knows no transformation for {names} other than a 'ballpark' one", "crs")


def _crs_names(src: str, dst: str) -> str:
    def name(text):
        try:
            return CRS.from_user_input(text).name
        except CRSError:
            return text
    return f"from {name(src)} to {name(dst)}"


def _grids_of(t: Transformer) -> str:
    grids = [g.short_name for op in (t.operations or []) for g in getattr(op, "grids", [])]
    return ", ".join(grids) if grids else "the transformation's grids"


def transformation_description(src: str, dst: str) -> str:
    """What PROJ does between two CRSs (e.g. 'WGS 84 to EGM96 height (1) + UTM zone 32N'), for reports."""
    return _transformer(parse_crs(src).srs, parse_crs(dst).srs).description


@lru_cache(maxsize=8)
def _conversion(src: str, dst: str) -> Transformer:
    """A pure conversion between two WGS 84 CRSs (geodetic 3D <-> ECEF): no datum change, no grid."""
    return Transformer.from_crs(src, dst, always_xy=True, only_best=True)


@lru_cache(maxsize=64)
def _pipeline(text: str) -> Transformer:
    return Transformer.from_pipeline(text)


def check_geodetic(lat_deg, lon_deg, h_m=0.0, field: str = "position") -> None:
    """Refuse NaN, infinite or out-of-range geodetic coordinates."""
    lat, lon, h = (np.asarray(a, dtype=float) for a in (lat_deg, lon_deg, h_m))
    if not (np.all(np.isfinite(lat)) and np.all(np.isfinite(lon)) and np.all(np.isfinite(h))):
        raise InputError("latitude, longitude and height must be finite numbers", field)
    if np.any(np.abs(lat) > 90.0):
        raise InputError("latitude must lie in [-90, 90] degrees", field)
    if np.any(np.abs(lon) > 180.0):
        raise InputError("longitude must lie in [-180, 180] degrees", field)
    if np.any(np.abs(h) > 1.0e5):
        raise InputError("height must lie within 100 km of the ellipsoid", field)


def ecef_from_geodetic(lat_deg, lon_deg, h_m) -> np.ndarray:
    """(N, 3) ECEF metres from WGS 84 latitude, longitude (degrees) and ellipsoidal height."""
    x, y, z = _conversion("EPSG:4979", "EPSG:4978").transform(
        np.atleast_1d(np.asarray(lon_deg, float)),
        np.atleast_1d(np.asarray(lat_deg, float)),
        np.atleast_1d(np.asarray(h_m, float)),
    )
    return np.column_stack([x, y, z])


def geodetic_from_ecef(xyz_ecef: np.ndarray) -> np.ndarray:
    """(N, 3) columns lat_deg, lon_deg, h_m (ellipsoidal) from (N, 3) ECEF metres."""
    xyz = np.atleast_2d(np.asarray(xyz_ecef, float))
    lon, lat, h = _conversion("EPSG:4978", "EPSG:4979").transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    return np.column_stack([lat, lon, h])


def R_ecef_from_enu_at(lat_deg: float, lon_deg: float) -> np.ndarray:
    """(3, 3) rotation whose columns are the east, north and up unit vectors at a geodetic point.

    Up is the ellipsoid normal (geodetic latitude), as PROJ's topocentric
    conversion defines it; tests check this against pyproj.
    """
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    east = [-so, co, 0.0]
    north = [-sl * co, -sl * so, cl]
    up = [cl * co, cl * so, sl]
    return np.column_stack([east, north, up])


@dataclass(frozen=True)
class LocalFrame:
    """A local east-north-up tangent plane at a geodetic origin (ellipsoidal height)."""

    lat_deg: float
    lon_deg: float
    h_m: float

    def __post_init__(self):
        for name in ("lat_deg", "lon_deg", "h_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        check_geodetic(self.lat_deg, self.lon_deg, self.h_m, field="origin")

    @property
    def origin_ecef(self) -> np.ndarray:
        return ecef_from_geodetic(self.lat_deg, self.lon_deg, self.h_m)[0]

    @property
    def R_ecef_from_enu(self) -> np.ndarray:
        return R_ecef_from_enu_at(self.lat_deg, self.lon_deg)

    @property
    def T_ecef_from_enu(self) -> np.ndarray:
        return make_T(self.R_ecef_from_enu, self.origin_ecef)

    @property
    def T_enu_from_ecef(self) -> np.ndarray:
        R = self.R_ecef_from_enu
        return make_T(R.T, -R.T @ self.origin_ecef)

    def _topocentric(self) -> Transformer:
        return _pipeline(
            "+proj=pipeline +step +proj=topocentric +ellps=WGS84 "
            f"+lat_0={self.lat_deg!r} +lon_0={self.lon_deg!r} +h_0={self.h_m!r}"
        )

    def enu_from_ecef(self, xyz_ecef: np.ndarray) -> np.ndarray:
        """(N, 3) ENU metres from (N, 3) ECEF metres."""
        xyz = np.atleast_2d(np.asarray(xyz_ecef, float))
        e, n, u = self._topocentric().transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
        return np.column_stack([e, n, u])

    def ecef_from_enu(self, enu: np.ndarray) -> np.ndarray:
        """(N, 3) ECEF metres from (N, 3) ENU metres."""
        p = np.atleast_2d(np.asarray(enu, float))
        x, y, z = self._topocentric().transform(p[:, 0], p[:, 1], p[:, 2], direction="INVERSE")
        return np.column_stack([x, y, z])

    def enu_from_geodetic(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        return self.enu_from_ecef(ecef_from_geodetic(lat_deg, lon_deg, h_m))

    def geodetic_from_enu(self, enu: np.ndarray) -> np.ndarray:
        """(N, 3) lat_deg, lon_deg, h_m from (N, 3) ENU metres."""
        return geodetic_from_ecef(self.ecef_from_enu(enu))


_COMPOUND_WITH_SPACE = re.compile(r"^\s*(EPSG:\d+) (\d+)\s*$", re.IGNORECASE)


def parse_crs(text: str, field: str = "crs") -> CRS:
    """A pyproj CRS from 'EPSG:32632', 'EPSG:32632+5773' (compound), a PROJ string or WKT; InputError if unknown.

    'EPSG:32632 5773' is read as 'EPSG:32632+5773': an unescaped '+' in a URL's query string arrives as a space.
    """
    if isinstance(text, str) and _COMPOUND_WITH_SPACE.match(text):
        text = _COMPOUND_WITH_SPACE.sub(r"\1+\2", text)
    try:
        return CRS.from_user_input(text)
    except (CRSError, TypeError) as exc:
        raise InputError(f"unknown coordinate reference system {text!r}", field) from exc


def _run(t: Transformer, crs: str, a, b, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply ``t``; a point outside one of its grids, or any non-finite result, is a DatumError."""
    try:
        out = t.transform(a, b, c, errcheck=True)
    except ProjError as exc:
        if "grid" in str(exc).lower():
            raise DatumError(f"a point lies outside the grid {_grids_of(t)} that {crs} needs ({exc})", "crs") from exc
        raise InputError(f"cannot transform with {crs}: {exc}", "crs") from exc
    out = tuple(np.asarray(v, float) for v in out)
    if not all(np.all(np.isfinite(v)) for v in out):
        raise DatumError(f"PROJ gave no finite coordinates with {crs} ({t.description})", "crs")
    return out


def crs_from_geodetic(crs: str, lat_deg, lon_deg, h_m) -> np.ndarray:
    """(N, 3) coordinates in any CRS, in that CRS's x, y(, z) order as pyproj's always_xy gives it.

    z is the CRS's own height: for a compound CRS (e.g. EPSG:32632+5773) the height above
    its vertical datum through the geoid grid, never a ballpark copy of the ellipsoidal
    height (DatumError when the grid is missing); for a 2D CRS the WGS 84 ellipsoidal height.
    """
    dst = parse_crs(crs)
    x, y, z = _run(_transformer("EPSG:4979", dst.srs), crs, np.atleast_1d(np.asarray(lon_deg, float)),
                   np.atleast_1d(np.asarray(lat_deg, float)), np.atleast_1d(np.asarray(h_m, float)))
    return np.column_stack([x, y, z])


def geodetic_from_crs(crs: str, xyz: np.ndarray) -> np.ndarray:
    """(N, 3) lat_deg, lon_deg, h_m (ellipsoidal) from coordinates in ``crs`` (x, y, z as always_xy orders them).

    For a compound CRS z is a height above its vertical datum, made ellipsoidal through
    the geoid grid (DatumError when missing); for a 2D CRS z is taken as ellipsoidal.
    """
    src = parse_crs(crs)
    p = np.atleast_2d(np.asarray(xyz, float))
    z = p[:, 2] if p.shape[1] > 2 else np.zeros(len(p))
    lon, lat, h = _run(_transformer(src.srs, "EPSG:4979"), crs, p[:, 0], p[:, 1], z)
    return np.column_stack([lat, lon, h])


def near_box(lat: float, lon: float, radius_m: float) -> tuple[float, float, float, float]:
    """A (min_lat, min_lon, max_lat, max_lon) box in degrees that surely holds the circle of ``radius_m``
    metres around (lat, lon) (1 % margin), for an R*Tree look-up.

    Where the circle reaches a pole or crosses the antimeridian, the box spans
    all longitudes: slower, never wrong. The exact distance filters afterwards.
    """
    dlat = np.degrees(radius_m * 1.01 / 6_356_752.0)
    if abs(lat) + dlat >= 89.9:
        return max(lat - dlat, -90.0), -180.0, min(lat + dlat, 90.0), 180.0
    dlon = np.degrees(radius_m * 1.01 / (6_378_137.0 * np.cos(np.radians(abs(lat) + dlat))))
    if lon - dlon < -180.0 or lon + dlon > 180.0:
        return lat - dlat, -180.0, lat + dlat, 180.0
    return lat - dlat, lon - dlon, lat + dlat, lon + dlon
