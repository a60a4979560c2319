"""Monoplotting (mri3d.terrain.monoplot, ``POST /measure/monoplot``): a point from one image and a DSM.

Oracles: synthetic scenes with known truth (a camera over a tilted plane written as a GeoTIFF in the
frame's local transverse Mercator, ENU heights, and a level plane written in UTM 32N with ellipsoidal
heights): the pixel of a known point must give that point back; a Monte Carlo over the pose, pixel and DSM
errors the covariance claims must fall inside its 95 % ellipsoid about 95 % of the time. Real input: the
bundled Karlsruhe drive's own terrain map (dense SGBM, a different method from the point matcher): the
monoplotted road points must agree with the stereo-measured ones within their independent sigmas.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import rasterio
from rasterio.transform import from_origin

from mri3d.errors import GeometryError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic, geodetic_from_crs
from mri3d.measure.rays import StoredCamera
from mri3d.terrain.grid import local_tmerc
from mri3d.terrain.monoplot import Dsm, monoplot_ray

FRAME = LocalFrame(49.0113716, 8.3642036, 115.0)
K = np.array([[800.0, 0, 640], [0, 800.0, 360], [0, 0, 1]])
DIST = np.array([-0.12, 0.05, 0.001, -0.0005, 0.0])


def plane_up(e, n):
    return 0.3 + 0.05 * e - 0.02 * n


def write_raster(path, values, west, north, cell, crs_text):
    profile = dict(driver="GTiff", height=values.shape[0], width=values.shape[1], count=1, dtype="float64",
                   crs=rasterio.crs.CRS.from_user_input(crs_text), transform=from_origin(west, north, cell, cell),
                   nodata=np.nan)
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(values, 1)
    return path


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """A tilted plane, ENU up, 0.25 m cells over e, n in [-40, 40] m, in the frame's local tmerc (as mri3d's grids)."""
    cell, half = 0.25, 40.0
    centres = -half + (np.arange(int(2 * half / cell)) + 0.5) * cell
    e, n = np.meshgrid(centres, centres[::-1])
    path = tmp_path_factory.mktemp("dsm") / "tilted.tif"
    write_raster(path, plane_up(e, n), -half, half, cell, local_tmerc(FRAME).replace(" +type=crs", ""))
    return Dsm(path, FRAME, heights="enu")


def camera(T=None, cov=None, dist=DIST) -> StoredCamera:
    """A camera 2.5 m above the origin looking north, 20 deg down (OpenCV axes: x right, y down, z forward)."""
    if T is None:
        pitch = np.radians(-20.0)
        fwd = np.array([0.0, np.cos(pitch), np.sin(pitch)])
        right = np.array([1.0, 0.0, 0.0])
        down = np.cross(fwd, right)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([right, down, fwd])
        T[:3, 3] = [0.0, 0.0, 2.5]
    cov = np.diag([0.03 ** 2] * 3 + [np.radians(0.05) ** 2] * 3) if cov is None else cov
    return StoredCamera(image_id=1, pair_id=None, K=K, dist=dist, size_px=(1280, 720), rectified=False,
                        T_enu_from_cam=T, covariance=cov, path="", project_id=1)


def project(cam: StoredCamera, X):
    import cv2
    R, c = cam.T_enu_from_cam[:3, :3], cam.T_enu_from_cam[:3, 3]
    return cv2.projectPoints(np.asarray(X, float)[None], cv2.Rodrigues(R.T)[0], -R.T @ c, cam.K, cam.dist)[0].ravel()


@pytest.mark.parametrize("e, n", [(1.5, 9.0), (-4.0, 14.0), (6.0, 25.0)])
def test_the_pixel_of_a_point_on_the_surface_gives_the_point_back(tilted, e, n):
    X = np.array([e, n, plane_up(e, n)])
    cam = camera()
    m = monoplot_ray(cam, project(cam, X), tilted)
    np.testing.assert_allclose(m.X_enu, X, rtol=0, atol=2e-5)
    assert m.range_m == pytest.approx(np.linalg.norm(X - cam.T_enu_from_cam[:3, 3]), abs=2e-5)
    assert m.slope_deg == pytest.approx(np.degrees(np.arctan(np.hypot(0.05, 0.02))), abs=1e-6)


def test_an_ellipsoidal_dsm_in_utm_gives_the_same_point(tmp_path):
    """A level ENU plane (up = -0.8 m) written as ellipsoidal heights on a UTM 32N grid: each cell's height is the
    ellipsoidal height of the plane's point below its centre, solved to 1e-9 m."""
    cell = 0.5
    centre = crs_from_geodetic("EPSG:32632", FRAME.lat_deg, FRAME.lon_deg, FRAME.h_m)[0]
    x = centre[0] - 40 + (np.arange(160) + 0.5) * cell
    y = centre[1] + 40 - (np.arange(160) + 0.5) * cell
    X, Y = np.meshgrid(x, y)
    h = np.full(X.size, FRAME.h_m - 0.8)
    for _ in range(4):
        geo = geodetic_from_crs("EPSG:32632", np.column_stack([X.ravel(), Y.ravel(), h]))
        up = FRAME.enu_from_geodetic(geo[:, 0], geo[:, 1], h)[:, 2]
        h = h - (up - (-0.8))
    path = write_raster(tmp_path / "utm.tif", h.reshape(X.shape), x[0] - cell / 2, y[0] + cell / 2, cell,
                        "EPSG:32632")
    dsm = Dsm(path, FRAME, heights="ellipsoidal")
    assert dsm.cell_m == pytest.approx(0.5)
    cam = camera()
    target = np.array([2.0, 12.0, -0.8])
    m = monoplot_ray(cam, project(cam, target), dsm)
    np.testing.assert_allclose(m.X_enu, target, rtol=0, atol=1e-4)   # bilinear between exact cell heights


def test_the_covariance_holds_95_percent_of_monte_carlo_errors(tilted):
    """Truth: the camera, the pixel of a known point, the plane. Each draw perturbs the stored pose by its
    covariance, the pixel by sigma_px and the DSM by sigma_dsm (a shift of the whole surface), then monoplots."""
    rng = np.random.default_rng(20261222)
    truth = camera()
    X_true = np.array([2.0, 12.0, plane_up(2.0, 12.0)])
    px_true = project(truth, X_true)
    sigma_px, sigma_dsm = 0.5, 0.05
    L = np.linalg.cholesky(truth.covariance)
    inside, nees = 0, []
    draws = 300
    for _ in range(draws):
        delta = L @ rng.standard_normal(6)
        T = truth.T_enu_from_cam.copy()
        T[:3, 3] += delta[:3]
        import cv2
        T[:3, :3] = cv2.Rodrigues(delta[3:].reshape(3, 1))[0] @ T[:3, :3]
        stored = camera(T=T, cov=truth.covariance)
        dsm = copy.copy(tilted)
        dsm.band = tilted.band + rng.normal(0, sigma_dsm)
        m = monoplot_ray(stored, px_true + rng.normal(0, sigma_px, 2), dsm, sigma_px, sigma_dsm)
        err = m.X_enu - X_true
        q = float(err @ np.linalg.solve(m.cov_enu, err))
        nees.append(q)
        inside += q <= 7.815                                  # chi-square, 3 dof, 95 %
    coverage = inside / draws
    print(f"monoplot Monte Carlo: {coverage:.3f} inside the 95 % ellipsoid, mean NEES {np.mean(nees):.2f}")
    assert 0.92 <= coverage <= 0.98
    assert 2.5 <= np.mean(nees) <= 3.5


def test_refusals(tilted):
    cam = camera()
    with pytest.raises(GeometryError, match="does not meet the DSM within 30 m"):
        monoplot_ray(cam, project(cam, [0.0, 30.0, 12.0]), tilted, max_range_m=30)   # above the horizon
    with pytest.raises(GeometryError, match="leaves the DSM's data"):
        monoplot_ray(cam, project(cam, [0.0, 30.0, 12.0]), tilted, max_range_m=60)   # and out of the DSM
    below = cam.T_enu_from_cam.copy()
    below[2, 3] = plane_up(0, 0) - 1.0
    with pytest.raises(GeometryError, match="below its surface"):
        monoplot_ray(camera(T=below), [640.0, 600.0], tilted)
    with pytest.raises(GeometryError, match="leaves the DSM|does not meet"):
        monoplot_ray(cam, project(cam, [0.0, 60.0, plane_up(0, 60)]), tilted, max_range_m=100)  # past its edge
    low = cam.T_enu_from_cam.copy()
    low[2, 3] = plane_up(0, 0) + 0.1                                 # 10 cm above the surface
    along = np.array([0.0, 1.0, -0.02]) / np.linalg.norm([0.0, 1.0, -0.02])   # down the plane's northward slope
    ray = along * np.cos(np.radians(0.5)) - np.array([0, 0, 1.0]) * np.sin(np.radians(0.5))  # 0.5 deg below it
    p = K @ (low[:3, :3].T @ ray)
    with pytest.raises(GeometryError, match="grazes the surface"):   # it meets the surface ~11 m out, at 89.5 deg
        monoplot_ray(camera(T=low, dist=np.zeros(5)), p[:2] / p[2], tilted)


# left pixels on the road and the kerb that the point matcher answers (bench.http_server.measure_calls, seed 0)
ROAD = [(5, [380.0, 290.3]), (5, [1148.9, 275.6]), (6, [1189.9, 262.1]), (7, [1292.5, 266.5]),
        (7, [1274.4, 322.5]), (8, [410.3, 262.6]), (10, [1113.6, 278.4]), (10, [1094.5, 259.7])]


def test_monoplotted_road_points_agree_with_stereo_on_the_real_drive(karlsruhe_terrain_db):
    """The same left pixel measured by stereo (point matcher, two rays) and by monoplotting (one ray, the drive's
    SGBM terrain grid). Both use the same pose, so they are compared with their independent parts: the stereo
    image-only covariance, the monoplot pixel and DSM parts."""
    from mri3d.api.app import create_app

    client = create_app({"DB_PATH": str(karlsruhe_terrain_db), "TESTING": True}).test_client()
    m2, diffs = [], []
    for pair_id, px in ROAD:
        stereo = client.post("/api/v1/measure/point", json={"pair_id": pair_id, "left_px": px})
        if stereo.status_code != 200:
            continue
        s = stereo.get_json()
        r = client.post("/api/v1/measure/monoplot", json={"image_id": s["image_ids"][0], "px": px})
        assert r.status_code == 200, r.get_json()
        mono = r.get_json()
        d = np.subtract(mono["position"]["enu_m"], s["position"]["enu_m"])
        C = (np.diag(np.square(s["sigma_image_only_enu_m"])) + np.diag(np.square(mono["sigma_pixel_only_enu_m"]))
             + np.diag(np.square(mono["sigma_dsm_only_enu_m"])))
        m2.append(float(d @ np.linalg.solve(C, d)))
        diffs.append(float(np.linalg.norm(d)))
        assert mono["dsm"]["heights"] == "enu" and mono["dsm"]["cell_m"] == pytest.approx(0.25)
    print(f"monoplot vs stereo on {len(diffs)} Karlsruhe road points: |d| median {np.median(diffs):.3f} m, "
          f"max {max(diffs):.3f} m; Mahalanobis^2 {np.round(m2, 2).tolist()}")
    assert len(diffs) >= 6
    assert np.median(diffs) < 0.10
    assert sum(q > 11.34 for q in m2) <= 1        # chi-square 3 dof 99 %: at most one of the points beyond it


def test_monoplot_over_http_refusals_and_geojson(karlsruhe_terrain_db, karlsruhe_db):
    from mri3d.api.app import create_app

    client = create_app({"DB_PATH": str(karlsruhe_terrain_db), "TESTING": True}).test_client()
    from mri3d.terrain.monoplot import DSM_CACHE

    body = {"image_id": 9, "px": [380.0, 290.3]}
    hits = DSM_CACHE.hits
    feature = client.post("/api/v1/measure/monoplot?format=geojson", json=body)
    assert feature.status_code == 200 and feature.headers["Content-Type"] == "application/geo+json"
    answer = client.post("/api/v1/measure/monoplot", json=body).get_json()
    assert json.loads(feature.data)["geometry"]["coordinates"] == [answer["position"][k]
                                                                 for k in ("lon_deg", "lat_deg", "h_m")]
    assert DSM_CACHE.hits >= hits + 1                 # the grid is read once per process, not per request
    sky = client.post("/api/v1/measure/monoplot", json={"image_id": 9, "px": [640.0, 20.0]})
    assert sky.status_code == 422 and sky.get_json()["field"] == "px"
    outside = client.post("/api/v1/measure/monoplot", json={"image_id": 9, "px": [5000.0, 20.0]})
    assert outside.status_code == 422 and outside.get_json()["field"] == "px"
    unknown = client.post("/api/v1/measure/monoplot", json={"image_id": 9, "px": [380.0, 290.3], "terrain_map_id": 7})
    assert unknown.status_code == 404
    no_map = create_app({"DB_PATH": str(karlsruhe_db), "TESTING": True}).test_client()
    missing = no_map.post("/api/v1/measure/monoplot", json=body)
    assert missing.status_code == 404 and "terrain build" in missing.get_json()["detail"]


def test_the_cli_monoplots_with_the_map_or_a_given_geotiff(karlsruhe_terrain_db, tmp_path):
    from click.testing import CliRunner

    from mri3d.cli import main

    db = str(karlsruhe_terrain_db)
    grid = karlsruhe_terrain_db.parent / "grid.tif"
    by_map = CliRunner().invoke(main, ["measure", "monoplot", "9", "380,290.3", "--db", db, "--json"])
    by_file = CliRunner().invoke(main, ["measure", "monoplot", "9", "380,290.3", "--db", db, "--dsm", str(grid),
                                        "--dsm-heights", "enu", "--json"])
    assert by_map.exit_code == 0 and by_file.exit_code == 0, by_map.output + by_file.output
    a, b = json.loads(by_map.output), json.loads(by_file.output)
    assert a["position"]["enu_m"] == b["position"]["enu_m"] and a["sigma_enu_m"] == b["sigma_enu_m"]
    text = CliRunner().invoke(main, ["measure", "monoplot", "9", "380,290.3", "--db", db])
    assert "incidence" in text.output and "DSM only" in text.output
    both = CliRunner().invoke(main, ["measure", "monoplot", "9", "380,290.3", "--db", db, "--dsm", str(grid),
                                     "--terrain-map", "1"])
    assert both.exit_code == 2 and "not both" in both.output
    (tmp_path / "bad.tif").write_bytes(b"not a tiff")
    bad = CliRunner().invoke(main, ["measure", "monoplot", "9", "380,290.3", "--db", db, "--dsm",
                                    str(tmp_path / "bad.tif")])
    assert bad.exit_code == 2 and "dsm:" in bad.output
