"""Resection as a service: synthetic truth through CRS conversions, and the real Berlin control points."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FIXTURES

from mri3d.cli import main
from mri3d.errors import GeometryError, InputError
from mri3d.frames.geodesy import LocalFrame, crs_from_geodetic
from mri3d.frames.rotations import R_enu_from_cam_from_opk
from mri3d.quality.resection import ControlPoint, read_gcp_list, resect_photo

GCP = FIXTURES / "berlin" / "gcp_list.txt"
ORIGIN = LocalFrame(52.51896296296295, 13.400376851851851, 0.0)  # reconstruction_example.json reference_lla
EXIF_GPS_ENU = {"01.jpg": [-5.594, -5.152], "02.jpg": [0.817, -4.224], "03.jpg": [4.777, 9.376]}
F_EXIF_PX = 35.0 / 36.0 * 3264  # 35 mm-equivalent focal length on the 3264 px wide sensor
CAMERA = {"K": [[F_EXIF_PX, 0, 1631.5], [0, F_EXIF_PX, 1223.5], [0, 0, 1]], "size": [3264, 2448],
          "dist": [0.08851464962037196, -0.2324428377906099, 0, 0, 0]}


def test_synthetic_pose_through_utm(tmp_path):
    """Control points in UTM 32N, a known camera: the pose comes back exactly."""
    frame = LocalFrame(49.01, 8.40, 150.0)
    rng = np.random.default_rng(1)
    X_enu = rng.uniform([-15, 30, -3], [15, 60, 5], (12, 3))
    R = R_enu_from_cam_from_opk(np.radians(88.0), np.radians(5.0), np.radians(3.0))  # looks north, 2 deg down
    c = np.array([1.0, -2.0, 1.6])
    K = np.array([[1500.0, 0, 960], [0, 1500.0, 540], [0, 0, 1]])
    x = (X_enu - c) @ R
    uv = (x[:, :2] / x[:, 2:]) * 1500.0 + [960, 540]
    assert np.all(x[:, 2] > 0) and np.all((uv > 0) & (uv < [1920, 1080]))
    geo = frame.geodetic_from_enu(X_enu)
    utm = crs_from_geodetic("EPSG:32632", geo[:, 0], geo[:, 1], geo[:, 2])
    pts = [ControlPoint(f"P{k}", uv[k], utm[k]) for k in range(12)]
    out = resect_photo({"K": K.tolist(), "size": [1920, 1080]}, pts, "EPSG:32632", frame)
    np.testing.assert_allclose(out["position"]["enu_m"], c, atol=1e-6)
    np.testing.assert_allclose(np.array(out["R_enu_from_cam"]), R, atol=1e-9)
    assert out["sigma0_px"] < 1e-6 and out["blunders"] == []


@pytest.mark.parametrize("image", ["01.jpg", "03.jpg"])
def test_berlin_photo_from_its_control_points(image):
    crs, by_image = read_gcp_list(GCP)
    assert crs == "EPSG:4979" and len(by_image[image]) >= 6
    out = resect_photo(CAMERA, by_image[image], crs, ORIGIN, sigma_px=1.0, estimate_focal=True)
    # the focal length found from the control points agrees with the EXIF 35 mm equivalent
    assert out["focal_px"] == pytest.approx(F_EXIF_PX, rel=0.05)
    # the fit is at the pixel level, and the camera lies where the phone's GPS (DOP 5) put it
    assert out["sigma0_px"] < 2.0 and out["blunders"] == []
    horizontal = np.subtract(out["position"]["enu_m"][:2], EXIF_GPS_ENU[image])
    assert np.hypot(*horizontal) < 10.0
    assert set(out["dop"]) >= {"XDOP", "YDOP", "ZDOP", "PDOP", "omegaDOP", "phiDOP", "kappaDOP", "ADOP"}


def test_without_the_focal_the_wrong_camera_shows_in_sigma0_and_blunders():
    crs, by_image = read_gcp_list(GCP)
    wrong = dict(CAMERA, K=[[2838.7, 0, 1631.5], [0, 2838.7, 1223.5], [0, 0, 1]])  # 10 % short
    out = resect_photo(wrong, by_image["01.jpg"], crs, ORIGIN, sigma_px=1.0)
    assert out["sigma0_px"] > 3.0 and len(out["blunders"]) > 0


def test_refusals(tmp_path):
    crs, by_image = read_gcp_list(GCP)
    with pytest.raises(GeometryError):
        resect_photo(CAMERA, by_image["01.jpg"][:3], crs, ORIGIN)
    with pytest.raises(InputError, match="outside"):
        resect_photo(dict(CAMERA, size=[100, 100]), by_image["01.jpg"], crs, ORIGIN)
    bad = tmp_path / "bad.txt"
    bad.write_text("WGS84\n1 2 three 4 5 a.jpg\n")
    with pytest.raises(InputError, match="line 2"):
        read_gcp_list(bad)


def test_cli_and_http(tmp_path):
    camera = tmp_path / "camera.json"
    camera.write_text(json.dumps(CAMERA))
    result = CliRunner().invoke(main, ["resect", str(GCP), "--image", "01.jpg", "--camera", str(camera),
                                       "--estimate-focal", "--json"])
    assert result.exit_code == 0, result.output
    cli = json.loads(result.output)
    assert cli["focal_px"] == pytest.approx(F_EXIF_PX, rel=0.05)
    from mri3d.api.app import create_app

    client = create_app({"DB_PATH": str(tmp_path / "none.sqlite"), "TESTING": True}).test_client()
    crs, by_image = read_gcp_list(GCP)
    body = {"camera": CAMERA, "crs": "EPSG:4979", "estimate_focal": True,
            "control_points": [{"id": p.id, "px": p.px.tolist(), "xyz": p.xyz.tolist()} for p in by_image["01.jpg"]]}
    r = client.post("/api/v1/resection", json=body)
    assert r.status_code == 200, r.get_json()
    answer = r.get_json()
    np.testing.assert_allclose(answer["position"]["enu_m"][:2],
                               np.array(cli["position"]["enu_m"][:2]) + 0.0, atol=20.0)  # other ENU origin
    assert answer["position"]["lat_deg"] == pytest.approx(cli["position"]["lat_deg"], abs=1e-9)
    assert set(answer) >= {"position", "R_enu_from_cam", "attitude_deg", "sigma0_px", "covariance", "dop",
                           "residuals_px", "blunders"}
    r = client.post("/api/v1/resection", json={**body, "control_points": body["control_points"][:3]})
    assert r.status_code == 400 and r.headers["Content-Type"] == "application/problem+json"  # the schema: min 4


def test_resecting_a_stored_image_replaces_its_pose_and_keeps_the_direct_one(tmp_path):
    from conftest import GEOID_GRID

    from mri3d.catalog import image_json
    from mri3d.db.store import Store
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.kitti import kitti_source
    from mri3d.quality.resection import resect_stored_image
    from tests.synthetic.kitti_drive import write_synthetic_drive

    drive = write_synthetic_drive(tmp_path, FIXTURES / "kitti" / "2011_09_26", GEOID_GRID.resolve(), n_frames=1)
    with Store(tmp_path / "db.sqlite") as store:
        ingest(store, kitti_source(drive.drive_dir, geoid_grid=GEOID_GRID))
        before = image_json(store, 1)
        rng = np.random.default_rng(4)
        uv = np.column_stack([rng.uniform(50, 1190, 40), rng.uniform(40, 370, 40)])
        X, surface = drive.scene.hit_points(drive.K[2], drive.T_enu_from_cam[2][0], uv)
        keep = surface >= 0
        frame = LocalFrame(*drive.origin_lat_lon_h)
        geo = frame.geodetic_from_enu(X[keep])
        points = [ControlPoint(f"G{k}", uv[keep][k], np.array([geo[k, 1], geo[k, 0], geo[k, 2]]))
                  for k in range(int(keep.sum()))]
        out = resect_stored_image(store, 1, points, "EPSG:4979", apply=True)
        np.testing.assert_allclose(out["position"]["enu_m"], drive.T_enu_from_cam[2][0][:3, 3], atol=1e-6)
        after = image_json(store, 1)
    assert after["pose_source"] == "resection" and before["pose_source"] == "direct"
    assert [p["source"] for p in after["pose_history"]] == ["direct", "resection"]
    assert [p["current"] for p in after["pose_history"]] == [False, True]
    # resection from exact control points is far tighter than the GNSS/INS pose
    assert max(after["sigma"]["enu_m"]) < max(before["sigma"]["enu_m"])


def test_csv_control_points_and_dropping_a_blunder(tmp_path):
    crs, by_image = read_gcp_list(GCP)
    rows = ["# crs: EPSG:4979", "id,x,y,z,u,v,image"]
    for k, p in enumerate(by_image["01.jpg"]):
        u = p.px[0] + (60.0 if k == 4 else 0.0)  # one control point clicked 60 px off
        rows.append(f"G{k},{p.xyz[0]:.10f},{p.xyz[1]:.10f},{p.xyz[2]:.6f},{u:.6f},{p.px[1]:.6f},01.jpg")
    (tmp_path / "gcp.csv").write_text("\n".join(rows) + "\n")
    from mri3d.quality.resection import read_control_points, without

    crs_csv, points = read_control_points(tmp_path / "gcp.csv")
    assert crs_csv == "EPSG:4979"
    bad = resect_photo(CAMERA, points["01.jpg"], crs_csv, ORIGIN, estimate_focal=True)
    assert bad["blunders"][0] == "G4"
    good = resect_photo(CAMERA, without(points["01.jpg"], ["G4"]), crs_csv, ORIGIN, estimate_focal=True)
    assert good["blunders"] == [] and good["sigma0_px"] < bad["sigma0_px"]
    with pytest.raises(InputError, match="exclude"):
        without(points["01.jpg"], ["nope"])
