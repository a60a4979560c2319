"""Measurement from stored images: synthetic truth through the whole service, correlation of shared poses."""

import numpy as np
import pytest
from conftest import FIXTURES, GEOID_GRID

from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.ingest.drive import ingest
from mri3d.ingest.kitti import kitti_source
from mri3d.measure import rays
from tests.synthetic.kitti_drive import write_synthetic_drive


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("measure")
    drive = write_synthetic_drive(root, FIXTURES / "kitti" / "2011_09_26", GEOID_GRID.resolve(), n_frames=3)
    store = Store(root / "db.sqlite")
    assert ingest(store, kitti_source(drive.drive_dir, geoid_grid=GEOID_GRID)).stored == 3
    yield drive, store
    store.close()


def truth_point(drive, k, uv_left):
    """The scene point seen at a left pixel of frame k, and its exact pixel in the right image."""
    X, surface = drive.scene.hit_points(drive.K[2], drive.T_enu_from_cam[2][k], np.array([uv_left], float))
    assert surface[0] >= 0
    T_cam_from_enu = np.linalg.inv(drive.T_enu_from_cam[3][k])
    x = T_cam_from_enu[:3, :3] @ X[0] + T_cam_from_enu[:3, 3]
    uv_right = (drive.K[3] @ (x / x[2]))[:2]
    return X[0], uv_right


@pytest.mark.parametrize("uv", [(300.0, 300.0), (900.0, 320.0), (150.0, 120.0), (620.0, 260.0)])
def test_exact_pixels_give_the_true_point(synthetic, uv):
    drive, store = synthetic
    X, uv_right = truth_point(drive, 1, uv)
    p = rays.measure_in_pair(store, 2, list(uv), list(uv_right))
    np.testing.assert_allclose(p.X_enu, X, atol=1e-6)
    j = rays.point_json(p)
    assert abs(j["y_parallax_px"]) < 1e-6 and np.max(np.abs(j["residuals_px"])) < 1e-6
    assert j["match_score"] is None


def test_matched_points_agree_with_truth_within_their_sigma(synthetic):
    drive, store = synthetic
    rng = np.random.default_rng(5)
    normalised = []
    for _ in range(40):
        uv = (rng.uniform(200, 1040), rng.uniform(150, 360))
        X, uv_right = truth_point(drive, 0, uv)
        try:
            p = rays.measure_in_pair(store, 1, list(uv))
        except GeometryError:
            continue  # a refused match is allowed; a wrong one is not
        j = rays.point_json(p)
        assert abs(j["right_px"][0] - uv_right[0]) < 1.0  # never a gross mismatch
        err = p.X_enu - X
        normalised.append(err / np.sqrt(np.diag(p.result.cov_image)))
    normalised = np.array(normalised)
    assert len(normalised) >= 25  # the rest refused (ambiguous texture, weak or edge peaks), never wrong
    # poses are exact here, so the image part of the covariance must cover the error: never overconfident.
    # (Noise-free renderings match better than the matcher's sigma, calibrated on real Middlebury pairs,
    # predicts; the two-sided check of that sigma is in test_stereo_match.py.)
    rms = np.sqrt(np.mean(normalised**2))
    assert rms < 1.2, rms


def test_pair_pose_correlation_makes_short_distances_precise(synthetic):
    """A rig pose error moves both points of one pair rigidly: it cannot change their distance."""
    drive, store = synthetic
    a = rays.measure_in_pair(store, 1, [400.0, 300.0], list(truth_point(drive, 0, (400.0, 300.0))[1]), 0.01)
    b = rays.measure_in_pair(store, 1, [700.0, 310.0], list(truth_point(drive, 0, (700.0, 310.0))[1]), 0.01)
    d = rays.distance(a, b)
    Xa, Xb = truth_point(drive, 0, (400.0, 300.0))[0], truth_point(drive, 0, (700.0, 310.0))[0]
    assert d["distance_m"] == pytest.approx(np.linalg.norm(Xb - Xa), abs=1e-6)
    assert d["sigma_distance_m"] < 0.2 * d["sigma_distance_if_uncorrelated_m"]


def test_distance_sigma_matches_monte_carlo_of_the_rig_error(synthetic):
    """Perturb the whole rig by draws of its pose covariance, re-intersect exact pixels, compare the scatter."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    drive, store = synthetic
    uvs = [(400.0, 300.0), (700.0, 310.0)]
    pts = [rays.measure_in_pair(store, 1, list(uv), list(truth_point(drive, 0, uv)[1]), sigma_px=1e-4)
           for uv in uvs]
    d0 = rays.distance(*pts)
    left, right = pts[0].cameras
    cov = rays.joint_pose_covariance([left, right])
    rng = np.random.default_rng(11)
    samples = []
    for _ in range(1500):
        delta = rng.multivariate_normal(np.zeros(12), cov, method="eigh")
        cams = []
        for i, cam in enumerate((left, right)):
            T = cam.T_enu_from_cam.copy()
            T[:3, :3] = Rotation.from_rotvec(delta[6 * i + 3:6 * i + 6]).as_matrix() @ T[:3, :3]
            T[:3, 3] += delta[6 * i:6 * i + 3]
            cams.append(replace(cam, T_enu_from_cam=T))
        X = [rays._intersect(cams, np.array([uv, truth_point(drive, 0, uv)[1]]), 1e-4).X for uv in uvs]
        samples.append(np.linalg.norm(X[1] - X[0]))
    scatter = np.std(samples)
    assert scatter == pytest.approx(d0["sigma_distance_m"], rel=0.15)


def test_polygon_area_of_a_ground_quadrilateral(synthetic):
    drive, store = synthetic
    uvs = [(500.0, 300.0), (750.0, 300.0), (800.0, 350.0), (450.0, 350.0)]
    pts, truth = [], []
    for uv in uvs:
        X, uv_right = truth_point(drive, 0, uv)
        truth.append(X)
        pts.append(rays.measure_in_pair(store, 1, list(uv), list(uv_right)))
    out = rays.polygon(pts)
    T = np.array(truth)
    x, y = T[:, 0], T[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert out["area_horizontal_m2"] == pytest.approx(area, rel=1e-6)
    assert out["area_3d_m2"] >= out["area_horizontal_m2"] - 1e-9
    assert out["sigma_area_horizontal_m2"] > 0


def test_refusals(synthetic):
    _, store = synthetic
    with pytest.raises(InputError, match="outside"):
        rays.measure_in_pair(store, 1, [5000.0, 10.0])
    with pytest.raises(InputError, match="left_px"):
        rays.measure_in_pair(store, 1, [np.nan, 10.0])
    with pytest.raises(NotFoundError):
        rays.measure_in_pair(store, 99, [10.0, 10.0])
    with pytest.raises(GeometryError):
        rays.measure_in_pair(store, 1, [620.0, 20.0])  # the plain sky: no texture to match
    with pytest.raises(InputError, match="observations"):
        rays.measure_observations(store, [{"image_id": 1, "px": [10, 10]}])
