"""Height datums through PROJ grids: the geoid is applied, and a missing grid is an error."""

import numpy as np
import pytest
from conftest import GEOID_GRID

from mri3d.errors import DatumError, InputError
from mri3d.frames.heights import HeightDatum

KARLSRUHE = (49.0113716292, 8.3642036401)


def test_egm96_undulation_at_karlsruhe():
    datum = HeightDatum.resolve("EGM96", GEOID_GRID)
    n = datum.undulation_m(*KARLSRUHE)[0]
    # EGM96 at Karlsruhe is about 48 m (issue text; NGA's calculator gives 48.2 m near 49.0 N 8.4 E).
    assert 47.5 < n < 48.8
    h = datum.ellipsoidal_from_source(*KARLSRUHE, 115.857)
    assert h[0] == pytest.approx(115.857 + n, abs=1e-9)


def test_crop_agrees_with_full_grid_when_installed():
    from pathlib import Path

    full = Path("/usr/share/proj/egm96_15.gtx")
    if not full.exists():
        pytest.skip("Debian proj-data not installed")
    lat = np.array([46.5, 49.0113716292, 52.3, 55.9])
    lon = np.array([4.2, 8.3642036401, 13.4, 15.9])
    np.testing.assert_allclose(HeightDatum.resolve("EGM96", GEOID_GRID).undulation_m(lat, lon),
                               HeightDatum.resolve("EGM96", full).undulation_m(lat, lon), atol=1e-6)


def test_missing_grid_is_an_error_not_a_zero(monkeypatch, tmp_path):
    monkeypatch.delenv("MRI3D_GEOID_GRID", raising=False)
    import mri3d.frames.heights as heights

    monkeypatch.setattr(heights, "_search_dirs", lambda: [tmp_path])
    with pytest.raises(DatumError, match="proj-data"):
        HeightDatum.resolve("EGM96")
    with pytest.raises(DatumError, match="does not exist"):
        HeightDatum.resolve("EGM96", tmp_path / "nope.gtx")


def test_point_outside_the_grid_is_refused():
    datum = HeightDatum.resolve("EGM96", GEOID_GRID)
    with pytest.raises(DatumError, match="outside"):
        datum.undulation_m(30.0, 8.0)


def test_ellipsoidal_and_receiver_datums():
    assert HeightDatum("ellipsoidal").ellipsoidal_from_source(49.0, 8.0, 100.0)[0] == 100.0
    assert HeightDatum("receiver").ellipsoidal_from_source(49.0, 8.0, 100.0, 47.5)[0] == 147.5
    with pytest.raises(DatumError):
        HeightDatum("receiver").ellipsoidal_from_source(49.0, 8.0, 100.0, np.nan)
    with pytest.raises(InputError, match="height_datum"):
        HeightDatum("mean sea level")
