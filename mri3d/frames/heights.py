"""Height datums: ellipsoidal heights from heights above a geoid, through PROJ grids.

A trajectory states the datum of its heights:

- ``ellipsoidal``: heights above the WGS 84 ellipsoid, used as they are;
- ``EGM96`` / ``EGM2008``: heights above that geoid (mean sea level), as
  KITTI's OXTS and most NMEA receivers give them; ``h = H + N`` with the geoid
  undulation N interpolated by PROJ's ``vgridshift`` from a grid file;
- ``receiver``: heights above the geoid with N from the NMEA GGA sentence itself.

A grid is looked for in this order: the file the user names (``--geoid-grid``,
the manifest's ``geoid_grid``, or ``$MRI3D_GEOID_GRID``), then the folders of
:func:`mri3d.frames.proj_grids.grid_dirs` (``$MRI3D_GRID_DIR``, PROJ's data
directories, ``/usr/share/proj`` where Debian's ``proj-data`` puts
``egm96_15.gtx``, and last mri3d's bundled EGM96 crop for central Europe). If
none is found, or the point lies outside the grid, a :class:`DatumError` says
so: heights are never silently left on the wrong datum.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mri3d.errors import DatumError, InputError
from mri3d.frames.geodesy import _pipeline
from mri3d.frames.proj_grids import grid_dirs

GRID_FILES = {
    "EGM96": ("us_nga_egm96_15.tif", "egm96_15.gtx"),
    "EGM2008": ("us_nga_egm08_25.tif", "egm08_25.gtx"),
}
DATUMS = ("ellipsoidal", "receiver", *GRID_FILES)


def _search_dirs() -> list[Path]:
    return grid_dirs()


def find_geoid_grid(model: str, grid: str | os.PathLike | None = None) -> Path:
    """The grid file for a geoid model, or DatumError with what to install."""
    named = grid or os.environ.get("MRI3D_GEOID_GRID")
    if named:
        path = Path(named).expanduser().resolve()
        if not path.is_file():
            raise DatumError(f"geoid grid {path} does not exist", "geoid_grid")
        return path
    for directory in _search_dirs():
        for name in GRID_FILES[model]:
            if (directory / name).is_file():
                return (directory / name).resolve()
    raise DatumError(
        f"heights are above the {model} geoid and no grid for it was found "
        f"({' or '.join(GRID_FILES[model])} in {', '.join(map(str, _search_dirs()))}): "
        "install Debian's proj-data, or pass --geoid-grid PATH (or set MRI3D_GEOID_GRID)",
        "height_datum",
    )


@dataclass(frozen=True)
class HeightDatum:
    """The datum a source's heights are on, with the grid that converts it."""

    name: str
    grid_path: Path | None = None

    def __post_init__(self):
        if self.name not in DATUMS:
            raise InputError(f"unknown height datum {self.name!r}; expected one of {DATUMS}", "height_datum")

    @classmethod
    def resolve(cls, name: str, grid: str | os.PathLike | None = None) -> "HeightDatum":
        """Find the grid a geoid datum needs now, so that a missing grid fails before any work."""
        if name not in GRID_FILES:
            return cls(name)
        return cls(name, find_geoid_grid(name, grid))

    def ellipsoidal_from_source(self, lat_deg, lon_deg, h_src_m, geoid_sep_m=None) -> np.ndarray:
        """(N,) ellipsoidal heights (m) from heights on this datum.

        ``geoid_sep_m`` is the receiver's own undulation, used for ``receiver``.
        """
        lat, lon, h = (np.atleast_1d(np.asarray(a, float)) for a in (lat_deg, lon_deg, h_src_m))
        if self.name == "ellipsoidal":
            return h.copy()
        if self.name == "receiver":
            sep = np.atleast_1d(np.asarray(geoid_sep_m if geoid_sep_m is not None else np.nan, float))
            if not np.all(np.isfinite(sep)):
                raise DatumError("the log gives no geoid separation for some fixes", "height_datum")
            return h + sep
        return h + self.undulation_m(lat, lon)

    def undulation_m(self, lat_deg, lon_deg) -> np.ndarray:
        """(N,) geoid undulation N (m) at the points, from the grid."""
        t = _pipeline(
            "+proj=pipeline +step +proj=axisswap +order=2,1 "
            "+step +proj=unitconvert +xy_in=deg +xy_out=rad "
            f"+step +proj=vgridshift +grids={self.grid_path} +multiplier=1 "
            "+step +proj=unitconvert +xy_in=rad +xy_out=deg +step +proj=axisswap +order=2,1"
        )
        lat, lon = np.atleast_1d(lat_deg), np.atleast_1d(lon_deg)
        _, _, n = t.transform(lat, lon, np.zeros(len(lat)))
        n = np.asarray(n, float)
        if not np.all(np.isfinite(n)):
            raise DatumError(f"some points lie outside the geoid grid {self.grid_path}", "geoid_grid")
        return n

    def describe(self) -> str:
        return self.name if self.grid_path is None else f"{self.name} ({self.grid_path.name})"
