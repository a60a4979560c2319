"""Terrain maps end to end: synthetic surfaces with known truth, the real Karlsruhe road, gating, outputs, routes."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES, GEOID_GRID, KARLSRUHE_MANIFEST

from mri3d.cli import main
from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.kitti import kitti_source
from mri3d.ingest.manifest import load_manifest
from mri3d.sources.karlsruhe import CAMERA_HEIGHT_ABOVE_ROAD_M
from mri3d.terrain.maps import T_ground_from_cam, TerrainOptions, ValidityBox, build_terrain
from mri3d.terrain.writers import read_ply
from tests.synthetic.kitti_drive import write_synthetic_drive


def plane_distance(points, surfaces):
    """(N,) distance of each point to the nearest scene plane (planes taken as unbounded: a lower bound)."""
    d = np.stack([np.abs((points - s.origin) @ s.normal) for s in surfaces], axis=1)
    return d.min(axis=1)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("terrain")
    drive = write_synthetic_drive(root, FIXTURES / "kitti" / "2011_09_26", GEOID_GRID.resolve(), n_frames=4)
    store = Store(root / "db.sqlite")
    ingest(store, kitti_source(drive.drive_dir, geoid_grid=GEOID_GRID))
    yield root, drive, store
    store.close()


def test_synthetic_map_lies_on_the_true_surfaces(synthetic):
    root, drive, store = synthetic
    options = TerrainOptions(camera_height_m=1.65, box=ValidityBox(x_max_m=25.0, z_max_m=8.0), min_spacing_m=0.0)
    report = build_terrain(store, drive.drive_dir.name, root / "map.ply", options)
    assert report["pairs_used"] == 4 and report["points_written"] > 100_000
    _, body = read_ply(root / "map.ply")
    P = np.column_stack([body["x"], body["y"], body["z"]])
    d = plane_distance(P, drive.scene.surfaces)
    # range of each point from the nearest camera centre used
    centres = np.array([drive.T_enu_from_cam[2][k][:3, 3] for k in range(4)])
    rng = np.min(np.linalg.norm(P[:, None, :] - centres[None], axis=2), axis=1)
    near, far = rng < 10, (rng >= 10) & (rng < 25)
    # stereo depth error grows as Z^2/(f b): at 10 m with f 721 px and b 0.53 m, 0.25 px is 7 cm
    assert np.median(d[near]) < 0.03 and np.percentile(d[near], 90) < 0.15
    assert np.median(d[far]) < 0.15
    assert np.median(d[far]) > np.median(d[near])  # error grows with range, as it must


def test_ground_frame_of_a_level_camera():
    T_enu_from_cam = np.eye(4)
    T_enu_from_cam[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]  # looking east, level
    T_enu_from_cam[:3, 3] = [10.0, 20.0, 1.5]
    T = T_ground_from_cam(T_enu_from_cam, 1.5)
    # a point 8 m ahead on the optical axis lies 8 m forward, 1.5 m above the ground origin
    np.testing.assert_allclose(T @ [0, 0, 8.0, 1], [8.0, 0, 1.5, 1], atol=1e-12)
    # a point 1.5 m below the camera (camera y is down) is on the ground
    np.testing.assert_allclose(T @ [0, 1.5, 8.0, 1], [8.0, 0, 0, 1], atol=1e-12)


@pytest.fixture(scope="module")
def karlsruhe(tmp_path_factory):
    root = tmp_path_factory.mktemp("karlsruhe-terrain")
    store = Store(root / "db.sqlite")
    ingest(store, load_manifest(KARLSRUHE_MANIFEST))
    yield root, store
    store.close()


def test_karlsruhe_road_is_a_level_surface_under_the_car(karlsruhe):
    root, store = karlsruhe
    options = TerrainOptions(camera_height_m=CAMERA_HEIGHT_ABOVE_ROAD_M, min_spacing_m=0.0,
                             box=ValidityBox(x_min_m=4.0, x_max_m=12.0, y_min_m=-2.0, y_max_m=2.0,
                                             z_min_m=-1.0, z_max_m=1.0))
    report = build_terrain(store, "2010_03_09_drive_0023", root / "road.ply", options, grid_cell_m=0.5,
                           grid_path=root / "road.tif")
    _, body = read_ply(root / "road.ply")
    P = np.column_stack([body["x"], body["y"], body["z"]])
    cam = np.array([pair["left"]["position"]["enu_m"] for pair in
                    [__import__("mri3d.catalog", fromlist=["pair_json"]).pair_json(store, i) for i in (1, 10)]])
    ground_up = cam[:, 2].mean() - CAMERA_HEIGHT_ABOVE_ROAD_M
    # the lane 4-12 m ahead: heights within a few cm of the road below the camera, in every metre of it
    assert abs(np.median(P[:, 2]) - ground_up) < 0.10
    assert np.percentile(np.abs(P[:, 2] - np.median(P[:, 2])), 80) < 0.10
    # a plane fitted to the road is level to within the road's GNSS slope (~0.7 deg) plus a degree
    A = np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])
    (a, b, _), *_ = np.linalg.lstsq(A, P[:, 2], rcond=None)
    assert np.degrees(np.arctan(np.hypot(a, b))) < 2.0
    assert report["files"]["grid"].endswith("road.tif")


def test_karlsruhe_facade_is_vertical(karlsruhe):
    """The building front on the right of the road (x 8-25 m ahead, 11-13.5 m to the right, 1-6 m high)."""
    root, store = karlsruhe
    options = TerrainOptions(camera_height_m=CAMERA_HEIGHT_ABOVE_ROAD_M, min_spacing_m=0.0, stride_px=1,
                             box=ValidityBox(x_min_m=8.0, x_max_m=25.0, y_min_m=-13.5, y_max_m=-11.0,
                                             z_min_m=1.0, z_max_m=6.0))
    build_terrain(store, "2010_03_09_drive_0023", root / "facade.ply", options)
    _, body = read_ply(root / "facade.ply")
    P = np.column_stack([body["x"], body["y"], body["z"]])
    assert len(P) > 1000
    centred = P - P.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    # a vertical wall has a horizontal normal
    assert abs(normal[2]) < np.sin(np.radians(10.0))


def test_gating_by_spacing_is_reported(karlsruhe):
    root, store = karlsruhe
    report = build_terrain(store, "2010_03_09_drive_0023", root / "spaced.ply",
                           TerrainOptions(min_spacing_m=2.0, stride_px=8))
    # frames are ~1.3 m apart: every other pair is skipped with the reason
    assert report["pairs_used"] == 5 and len(report["pairs_skipped"]) == 5
    assert {s["reason_code"] for s in report["pairs_skipped"]} == {"min_spacing"}


def test_cli_builds_las_with_crs_records_the_map_and_serves_it(karlsruhe, tmp_path):
    root, store = karlsruhe
    db = str(root / "db.sqlite")
    out = tmp_path / "map.laz"
    result = CliRunner().invoke(main, ["terrain", "build", "--db", db, "--out", str(out), "--crs", "EPSG:32632",
                                       "--stride", "6", "--voxel", "0.2", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    import laspy

    las = laspy.read(out)
    assert len(las.points) == report["points_written"] > 1000
    assert 450_000 < float(np.median(las.x)) < 460_000 and 5_420_000 < float(np.median(las.y)) < 5_440_000
    assert las.header.parse_crs().to_epsg() == 32632
    from mri3d.api.app import create_app

    client = create_app({"DB_PATH": db, "TESTING": True}).test_client()
    maps = client.get("/api/v1/terrain/maps").get_json()["items"]
    assert maps[0]["id"] == report["map_id"] and maps[0]["points"] == report["points_written"]
    r = client.get(f"/api/v1/terrain/maps/{report['map_id']}/files/cloud")
    assert r.status_code == 200 and r.data[:4] == b"LASF"
    assert client.get("/api/v1/terrain/maps/999").status_code == 404


def test_follow_mode_equals_the_offline_map(karlsruhe, tmp_path):
    root, store = karlsruhe
    db = str(root / "db.sqlite")
    runner = CliRunner()
    off = runner.invoke(main, ["terrain", "build", "--db", db, "--out", str(tmp_path / "off.ply"), "--stride", "8"])
    on = runner.invoke(main, ["terrain", "build", "--db", db, "--out", str(tmp_path / "on.ply"), "--stride", "8",
                              "--follow", "--follow-idle-s", "0.5"])
    assert off.exit_code == 0 and on.exit_code == 0, on.output
    _, a = read_ply(tmp_path / "off.ply")
    _, b = read_ply(tmp_path / "on.ply")
    assert np.array_equal(a, b)


def test_migration_adds_the_terrain_table_to_an_old_database(tmp_path):
    import sqlite3

    from sqlite_utils import Database

    from mri3d.db.schema import migrations

    conn = sqlite3.connect(tmp_path / "old.sqlite", isolation_level=None)
    migrations.apply(Database(conn), stop_before="0002_terrain_map")
    conn.execute("INSERT INTO project (name, origin_lat_deg, origin_lon_deg, origin_h_m, created_at) "
                 "VALUES ('p', 49, 8, 100, 'then')")
    conn.close()
    with Store(tmp_path / "old.sqlite") as store:
        assert store.terrain_maps() == []  # the table exists now
        assert store.get_project(1)["name"] == "p"
    db = Database(tmp_path / "old.sqlite")  # the migrations on record in the file itself
    try:
        names = [m["name"] for m in db.query("SELECT name FROM _sqlite_migrations")]
        assert names[:2] == ["0001_core", "0002_terrain_map"] and not migrations.pending(db)
        assert db["terrain_map"].exists()
    finally:
        db.close()


def test_pairs_sharing_one_gnss_fix_are_not_all_added(tmp_path):
    """A camera at ~10 Hz over a GNSS at ~5 Hz (every other INS row kept): every second pair shares a fix."""
    from conftest import absolute

    m = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    rows = open(m["trajectory"]["path"]).read().splitlines()
    (tmp_path / "ins5hz.txt").write_text("\n".join(rows[::2]) + "\n")
    m["trajectory"]["path"] = str(tmp_path / "ins5hz.txt")
    m["pairs"] = m["pairs"][:9]  # frames 0-8 lie inside the thinned trajectory
    (tmp_path / "m.json").write_text(json.dumps(m))
    with Store(tmp_path / "db.sqlite") as store:
        assert ingest(store, load_manifest(tmp_path / "m.json")).stored == 9
        report = build_terrain(store, "2010_03_09_drive_0023", tmp_path / "map.ply",
                               TerrainOptions(min_spacing_m=0.0, stride_px=8))
    assert report["pairs_used"] == 5
    assert [s["reason_code"] for s in report["pairs_skipped"]] == ["same_gnss_fix"] * 4
