"""Where PROJ's grid files (geoid models, datum shifts) are found, for mri3d and for PROJ itself.

Search order, first hit wins:

1. ``$MRI3D_GRID_DIR`` (one or more folders, separated by ``os.pathsep``);
2. ``$PROJ_DATA`` / ``$PROJ_LIB`` and pyproj's own data folder;
3. ``/usr/share/proj`` and ``/usr/local/share/proj`` (Debian's ``proj-data`` puts the
   worldwide ``egm96_15.gtx`` there);
4. mri3d's bundled ``mri3d/data/grids`` (an EGM96 crop for central Europe, named
   ``egm96_15.gtx`` so that PROJ takes it for EPSG:5773 heights there).

:func:`use_grid_dirs` hands the same folders to PROJ, so that a transformation PROJ
describes with a grid (``+grids=us_nga_egm96_15.tif``, whose older name is
``egm96_15.gtx``) runs when the file is in any of them. Network access stays as PROJ
is configured (off by default): nothing is downloaded.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyproj.datadir

BUNDLED_GRID_DIR = Path(__file__).resolve().parents[1] / "data" / "grids"
_SYSTEM_DIRS = (Path("/usr/share/proj"), Path("/usr/local/share/proj"))
_pyproj_own_dir = pyproj.datadir.get_data_dir()
_registered: tuple[str, ...] | None = None


def _env_dirs(*names: str) -> list[Path]:
    return [Path(d) for name in names for d in os.environ.get(name, "").split(os.pathsep) if d]


def grid_dirs() -> list[Path]:
    """The folders searched for grid files, in order (existing or not)."""
    dirs = _env_dirs("MRI3D_GRID_DIR", "PROJ_DATA", "PROJ_LIB")
    dirs += [Path(d) for d in _pyproj_own_dir.split(os.pathsep) if d]
    dirs += [*_SYSTEM_DIRS, BUNDLED_GRID_DIR]
    seen, out = set(), []
    for d in dirs:
        key = str(d)
        if key not in seen:
            seen.add(key)
            out.append(d)
    return out


def use_grid_dirs() -> bool:
    """Point PROJ at :func:`grid_dirs` (pyproj's own folder first, for proj.db); True if that changed.

    Cheap when nothing changed, so callers may call it before every transformer they build.
    """
    global _registered
    existing = tuple(str(d) for d in grid_dirs() if d.is_dir())
    if existing == _registered:
        return False
    own = [d for d in _pyproj_own_dir.split(os.pathsep) if d]
    pyproj.datadir.set_data_dir(os.pathsep.join(own + [d for d in existing if d not in own]))
    _registered = existing
    return True
