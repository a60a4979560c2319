"""Heights on every datum: a compound CRS (horizontal + vertical) goes through its geoid grid, or is refused.

PROJ offers a "ballpark" vertical step for EPSG:4979 -> EPSG:32632+5773 that leaves the
ellipsoidal height unchanged under the EGM96 name (48.18 m wrong at Karlsruhe). mri3d must
apply the geoid grid or refuse, everywhere a CRS is read or written: measurement, ``?crs=``
on pairs and images, control points, check points, LAS/LAZ and GeoTIFF.

The expected heights are computed on an independent path: the horizontal part through
pyproj's 2D CRS, the height as H = h - N with N from an explicit ``vgridshift`` pipeline on
the bundled EGM96 crop (:class:`mri3d.frames.heights.HeightDatum`, itself checked against the
worldwide grid and against NGA's 48.2 m in test_heights.py), and for a grid we make here,
N from the numbers we wrote into it.
"""

import json
import struct

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import GEOID_GRID
from pyproj import CRS

from mri3d.api.app import create_app
from mri3d.cli import main
from mri3d.errors import DatumError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic, geodetic_from_crs
from mri3d.frames.heights import HeightDatum

KARLSRUHE = (49.0113716292, 8.3642036401)
EGM96 = HeightDatum.resolve("EGM96", GEOID_GRID)
UTM_EGM96 = "EPSG:32632+5773"
FRAME = LocalFrame(49.0110, 8.4160, 160.0)


def expected_utm_egm96(lat, lon, h):
    """(N, 3) easting, northing from 2D UTM 32N and H = h - N(EGM96) from the explicit grid pipeline."""
    lat, lon, h = (np.atleast_1d(np.asarray(a, float)) for a in (lat, lon, h))
    en = crs_from_geodetic("EPSG:32632", lat, lon, h)[:, :2]
    return np.column_stack([en, h - EGM96.undulation_m(lat, lon)])


def write_gtx(path, lat0, lon0, step, rows, cols, values):
    """A NOAA VDatum GTX grid: big-endian header (lower-left lat, lon, dlat, dlon, rows, cols), rows south first."""
    with open(path, "wb") as f:
        f.write(struct.pack(">4d2i", lat0, lon0, step, step, rows, cols))
        f.write(np.asarray(values, ">f4").reshape(rows, cols).tobytes())


# --- the conversion itself ---------------------------------------------------------------------------

def test_egm96_compound_crs_applies_the_geoid():
    lat, lon, h = *KARLSRUHE, 164.036
    got = crs_from_geodetic(UTM_EGM96, lat, lon, h)[0]
    np.testing.assert_allclose(got, expected_utm_egm96(lat, lon, h)[0], atol=1e-6)
    assert 115.0 < got[2] < 116.5  # 164.04 m above the ellipsoid is ~115.9 m above EGM96 (N = 48.18 m)
    back = geodetic_from_crs(UTM_EGM96, got[None])[0]
    np.testing.assert_allclose(back, [lat, lon, h], atol=1e-7)


def test_points_outside_the_bundled_grid_are_refused(monkeypatch):
    import mri3d.frames.proj_grids as proj_grids

    monkeypatch.setattr(proj_grids, "_SYSTEM_DIRS", ())  # only the bundled crop, even where proj-data is installed
    for var in ("MRI3D_GRID_DIR", "PROJ_DATA", "PROJ_LIB"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(DatumError, match="outside the grid"):
        crs_from_geodetic(UTM_EGM96, 40.0, 8.0, 100.0)
    assert crs_from_geodetic(UTM_EGM96, *KARLSRUHE, 164.036)[0, 2] == pytest.approx(115.857, abs=0.01)


@pytest.mark.parametrize("crs, grid", [("EPSG:4326+3855", "egm08"), ("EPSG:25832+7837", "gcg2016")])
def test_compound_crs_without_its_grid_is_refused_naming_it(crs, grid):
    """EGM2008 and DHHN2016 grids are not installed here: the answer is a refusal naming the grid."""
    try:
        got = crs_from_geodetic(crs, *KARLSRUHE, 164.036)
    except DatumError as exc:
        assert grid in str(exc).lower() and "ballpark" in str(exc)
        return
    # where the grid is installed the height must differ from the ellipsoidal one by a real undulation
    assert 40.0 < 164.036 - got[0, 2] < 55.0


def test_a_grid_in_mri3d_grid_dir_is_used_exactly(tmp_path, monkeypatch):
    """A user's EGM2008 grid (here a made-up plane N = 40 + 0.5 (lat - 48) + 0.25 (lon - 7)) is found and applied."""
    lat0, lon0, step, rows, cols = 48.0, 7.0, 0.25, 9, 13
    la, lo = np.meshgrid(lat0 + step * np.arange(rows), lon0 + step * np.arange(cols), indexing="ij")
    write_gtx(tmp_path / "egm08_25.gtx", lat0, lon0, step, rows, cols, 40.0 + 0.5 * (la - 48) + 0.25 * (lo - 7))
    monkeypatch.setenv("MRI3D_GRID_DIR", str(tmp_path))
    lat, lon, h = 49.1, 8.3, 150.0
    got = crs_from_geodetic("EPSG:4326+3855", lat, lon, h)[0]
    n_true = 40.0 + 0.5 * (lat - 48) + 0.25 * (lon - 7)  # bilinear interpolation of a plane is exact
    np.testing.assert_allclose(got, [lon, lat, h - n_true], atol=1e-4)
    np.testing.assert_allclose(geodetic_from_crs("EPSG:4326+3855", got[None])[0], [lat, lon, h], atol=1e-6)
    monkeypatch.delenv("MRI3D_GRID_DIR")
    with pytest.raises(DatumError, match="egm08"):
        crs_from_geodetic("EPSG:4326+3855", lat, lon, h)


def test_two_dimensional_crs_keeps_the_ellipsoidal_height():
    got = crs_from_geodetic("EPSG:32632", *KARLSRUHE, 164.036)[0]
    assert got[2] == pytest.approx(164.036, abs=1e-9)


# --- measurement and the catalogue over HTTP -------------------------------------------------------

@pytest.fixture(scope="module")
def client(karlsruhe_db):
    return create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()


CAR = [790.0, 150.0]      # pair 2's left image: the parked white car's rear window, ~27 m ahead


def test_measured_point_in_utm_egm96(client):
    r = client.post("/api/v1/measure/point", json={"pair_id": 2, "left_px": CAR, "right_px": [776.08, 149.93],
                                                   "crs": UTM_EGM96})
    assert r.status_code == 200, r.get_json()
    p = r.get_json()["position"]
    np.testing.assert_allclose(p["crs_xyz"], expected_utm_egm96(p["lat_deg"], p["lon_deg"], p["h_m"])[0],
                               atol=1e-4)
    assert p["h_m"] - p["crs_xyz"][2] == pytest.approx(48.18, abs=0.05)
    assert "EGM96" in p["crs_transformation"] and "ballpark" not in p["crs_transformation"]


@pytest.mark.parametrize("crs", ["EPSG:4326+3855", "EPSG:25832+7837"])
def test_measurement_in_a_crs_without_its_grid_is_a_422_naming_the_grid(client, crs):
    r = client.post("/api/v1/measure/point", json={"pair_id": 2, "left_px": CAR, "right_px": [776.08, 149.93],
                                                   "crs": crs})
    if r.status_code == 200:
        pytest.skip(f"the grid for {crs} is installed on this machine")
    assert r.status_code == 422 and r.content_type == "application/problem+json"
    body = r.get_json()
    assert body["type"].endswith("datum-refused") and ".tif" in body["detail"]


def test_pairs_and_images_with_a_compound_crs(client):
    pair = client.get("/api/v1/pairs/1?crs=EPSG:32632%2B5773").get_json()
    p = pair["left"]["position"]
    np.testing.assert_allclose(p["crs_xyz"], expected_utm_egm96(p["lat_deg"], p["lon_deg"], p["h_m"])[0], atol=1e-4)
    image = client.get(f"/api/v1/images/{pair['left']['id']}?crs=EPSG:32632+5773").get_json()  # '+' read as a space
    assert image["position"]["crs_xyz"] == pytest.approx(p["crs_xyz"])
    refused = client.get("/api/v1/pairs/1?crs=EPSG:25832%2B7837")
    assert refused.status_code in (200, 422)
    if refused.status_code == 422:
        assert "gcg2016" in refused.get_json()["detail"]


def test_cli_measure_in_a_compound_crs(karlsruhe_db):
    out = CliRunner().invoke(main, ["measure", "point", "2", "790,150", "--right-px", "776.08,149.93", "--crs",
                                    UTM_EGM96, "--db", str(karlsruhe_db), "--json"])
    assert out.exit_code == 0, out.output
    p = json.loads(out.output)["position"]
    assert p["crs_xyz"][2] == pytest.approx(p["h_m"] - EGM96.undulation_m(p["lat_deg"], p["lon_deg"])[0], abs=1e-4)
    bad = CliRunner().invoke(main, ["measure", "point", "2", "790,150", "--right-px", "776.08,149.93", "--crs",
                                    "EPSG:25832+7837", "--db", str(karlsruhe_db)])
    if bad.exit_code != 0:
        assert "gcg2016" in bad.output and len(bad.output.strip().splitlines()) == 1


# --- check points and control points read in a compound CRS ----------------------------------------

def test_check_points_in_utm_egm96_score_as_in_wgs84(client):
    """The measured point given back as its own truth, once ellipsoidal, once in UTM + EGM96: zero error both times."""
    obs = {"pair_id": 2, "left_px": CAR, "right_px": [776.08, 149.93]}
    p = client.post("/api/v1/measure/point", json=obs).get_json()["position"]
    truth_wgs84 = [p["lon_deg"], p["lat_deg"], p["h_m"]]
    truth_utm = expected_utm_egm96(p["lat_deg"], p["lon_deg"], p["h_m"])[0].tolist()
    for crs, xyz in (("EPSG:4979", truth_wgs84), (UTM_EGM96, truth_utm)):
        r = client.post("/api/v1/accuracy", json={"crs": crs, "points": [dict(obs, id="C1", xyz=xyz)]})
        assert r.status_code == 200, r.get_json()
        assert r.get_json()["points"][0]["error_3d_m"] == pytest.approx(0.0, abs=2e-4), crs
    # a ballpark step would have put the truth 48 m too low: that would show as a 48 m error, not be hidden
    r = client.post("/api/v1/accuracy", json={"crs": "EPSG:32632", "points": [dict(obs, id="C1", xyz=truth_utm)]})
    assert r.get_json()["points"][0]["error_3d_m"] == pytest.approx(48.18, abs=0.05)


def test_control_points_in_utm_egm96(tmp_path):
    """Synthetic camera and points: the pose from UTM + EGM96 control points equals the one from ellipsoidal ones."""
    from mri3d.frames.rotations import R_enu_from_cam_from_opk
    from mri3d.quality.resection import ControlPoint, read_control_points, resect_photo

    rng = np.random.default_rng(3)
    X_enu = rng.uniform([-15, 30, -3], [15, 60, 5], (12, 3))
    R = R_enu_from_cam_from_opk(np.radians(88.0), np.radians(5.0), np.radians(3.0))
    c = np.array([1.0, -2.0, 1.6])
    x = (X_enu - c) @ R
    uv = (x[:, :2] / x[:, 2:]) * 1500.0 + [960, 540]
    geo = FRAME.geodetic_from_enu(X_enu)
    xyz = expected_utm_egm96(geo[:, 0], geo[:, 1], geo[:, 2])
    rows = ["# crs: EPSG:32632+5773", "id,x,y,z,u,v,image"]
    rows += ["P%d,%r,%r,%r,%r,%r,a.jpg" % (k, *map(float, (*xyz[k], *uv[k]))) for k in range(12)]
    (tmp_path / "gcp.csv").write_text("\n".join(rows))
    crs, by_image = read_control_points(tmp_path / "gcp.csv")
    camera = {"K": [[1500.0, 0, 960], [0, 1500.0, 540], [0, 0, 1]], "size": [1920, 1080]}
    out = resect_photo(camera, by_image["a.jpg"], crs, FRAME)
    np.testing.assert_allclose(out["position"]["enu_m"], c, atol=1e-4)
    # the same numbers read as if they were ellipsoidal heights put the camera 48 m too low
    wrong = resect_photo(camera, [ControlPoint(p.id, p.px, p.xyz) for p in by_image["a.jpg"]], "EPSG:32632", FRAME)
    assert out["position"]["enu_m"][2] - wrong["position"]["enu_m"][2] == pytest.approx(48.18, abs=0.1)


# --- files: LAS/LAZ and GeoTIFF carry the vertical CRS and its heights -------------------------------

@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_in_utm_egm96_has_orthometric_z_and_the_vertical_crs(tmp_path, suffix):
    import laspy

    from mri3d.terrain.writers import PointCloudWriter

    rng = np.random.default_rng(4)
    p = np.column_stack([rng.uniform(-50, 50, 500), rng.uniform(-50, 50, 500), rng.uniform(-3, 3, 500)])
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    with PointCloudWriter(tmp_path / f"cloud{suffix}", FRAME, UTM_EGM96) as w:
        w.write(p, rgb)
    las = laspy.read(tmp_path / f"cloud{suffix}")
    g = FRAME.geodetic_from_enu(p)
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), expected_utm_egm96(*g.T), atol=0.0011)
    crs = las.header.parse_crs()
    assert crs.is_compound and CRS("EPSG:5773") == crs.sub_crs_list[1]


def test_geotiff_in_utm_egm96_has_orthometric_heights_and_the_vertical_crs(tmp_path):
    import rasterio

    from mri3d.terrain.grid import ElevationGrid, write_geotiff

    rng = np.random.default_rng(5)
    p = np.column_stack([rng.uniform(-40, 40, 20000), rng.uniform(-40, 40, 20000), np.full(20000, 2.0)])
    grid = ElevationGrid(1.0)
    grid.add(p)
    path = write_geotiff(tmp_path / "dem.tif", grid, FRAME, crs=UTM_EGM96, statistic="max")
    with rasterio.open(path) as ds:
        z = ds.read(1)
        crs = CRS.from_wkt(ds.crs.to_wkt())
        assert crs.is_compound and crs.sub_crs_list[1] == CRS("EPSG:5773")
        r, c = np.argwhere(np.isfinite(z))[len(np.argwhere(np.isfinite(z))) // 2]
        x, y = ds.xy(r, c)
    lat, lon, _ = geodetic_from_crs("EPSG:32632", np.array([[x, y, 0.0]]))[0]
    h = FRAME.geodetic_from_enu(np.array([[*FRAME.enu_from_geodetic(lat, lon, FRAME.h_m)[0][:2], 2.0]]))[0, 2]
    assert z[r, c] == pytest.approx(h - EGM96.undulation_m(lat, lon)[0], abs=0.01)
