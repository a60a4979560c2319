"""The bundle inputs of a stored drive (mri3d.adjust.problem), on the 10 bundled Karlsruhe pairs."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from conftest import KARLSRUHE_MANIFEST, absolute

from mri3d.adjust import problem as problem_module
from mri3d.adjust.problem import (
    MIN_DEPTH_M,
    PAIR_EPIPOLAR_PX,
    build_problem,
    cross_epoch_threshold_px,
    epipolar_filter,
    split_navigation_covariance,
)
from mri3d.adjust.tracks import TrackBuilder, UnionFind
from mri3d.adjustment.bundle import BundleOptions, adjust_drive
from mri3d.catalog import project_frame
from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError, NotFoundError
from mri3d.frames.rotations import make_T
from mri3d.pose.georeference import Mounting, camera_pose
from mri3d.pose.trajectory import ImuPose
from mri3d.vision.rectification import undistorted_pixels

DRIVE = "2010_03_09_drive_0023"
OPTIONS = BundleOptions(relative_error_tol=1e-5, max_iterations=300, landmark_covariances=False)


@pytest.fixture(scope="module")
def store(karlsruhe_db):
    with Store(karlsruhe_db) as s:
        yield s


@pytest.fixture(scope="module", autouse=True)
def cached_matcher():
    """The one matcher, memoised on the descriptors' bytes: every build in this module after the first
    matches nothing twice (matching is 90 % of a build's time)."""
    real, memo = problem_module.match, {}

    def match(desc_a, desc_b):
        key = (hashlib.sha1(np.ascontiguousarray(desc_a)).digest(), hashlib.sha1(np.ascontiguousarray(desc_b)).digest())
        if key not in memo:
            memo[key] = real(desc_a, desc_b)
        return memo[key].copy()

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(problem_module, "match", match)
        yield


@pytest.fixture(scope="module")
def problem(store):
    return build_problem(store, DRIVE, window=2, max_tracks=1500)


# ---------- tracks and the covariance split (no database) ---------------------------------------

def test_union_find_and_track_rules():
    uf = UnionFind(4)
    uf.union(0, 1), uf.union(2, 3)
    assert uf.find(0) == uf.find(1) != uf.find(2) == uf.find(3)
    b = TrackBuilder()
    b.add(1, 2, [0, 5], [0, 5])        # (1,0)-(2,0) and (1,5)-(2,5)
    b.add(2, 3, [0], [7])              # chain: (1,0)-(2,0)-(3,7): one track over three images
    b.add(1, 3, [5, 9], [8, 7])        # (1,9)-(3,7) puts two keypoints of image 1 in the first track
    b.add(3, 4, [8], [1])              # (1,5)-(2,5)-(3,8)-(4,1)
    t = b.tracks()
    assert t.inconsistent == 1 and t.count == 1
    assert sorted(zip(t.image_id.tolist(), t.keypoint_index.tolist())) == [(1, 5), (2, 5), (3, 8), (4, 1)]
    with pytest.raises(ValueError):
        b.add(2, 2, [0], [1])


def test_split_takes_out_exactly_the_mount_part_camera_pose_added():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    imu_cov = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    imu = ImuPose(0.0, R, np.array([10.0, -4.0, 2.0]), imu_cov, 4, 0)
    T_imu_from_cam = make_T(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float), np.array([1.2, 0.3, -0.8]))
    lever, bore = np.array([0.05, 0.02, 0.1]), np.radians([0.3, 0.5, 0.2])
    with_mount = camera_pose(imu, Mounting(T_imu_from_cam, lever, bore))
    without = camera_pose(imu, Mounting(T_imu_from_cam))
    G = with_mount.T_enu_from_cam[None]
    white, sigma_bias, nav = split_navigation_covariance(G, with_mount.covariance[None], T_imu_from_cam, lever, bore, 0.3)
    np.testing.assert_allclose(nav[0], without.covariance, atol=1e-12)
    np.testing.assert_allclose(white[0], 0.7 * without.covariance, atol=1e-12)
    np.testing.assert_allclose(sigma_bias, np.sqrt(0.3 * np.diag(without.covariance)), rtol=1e-9)
    with pytest.raises(InputError):
        split_navigation_covariance(G, with_mount.covariance[None], T_imu_from_cam, lever, bore, 1.0)


# ---------- the Karlsruhe drive -----------------------------------------------------------------

def test_problem_is_well_formed(store, problem):
    P = problem
    n = len(P.pair_ids)
    assert n == 10 and P.image_ids.shape == (n, 2)
    times = [store.get_pair(int(p))["t_s"] for p in P.pair_ids]
    assert times == sorted(times)
    for p, (li, ri) in zip(P.pair_ids, P.image_ids):
        row = store.get_pair(int(p))
        assert (row["left_image_id"], row["right_image_id"]) == (li, ri)
    o = P.observations
    L = P.landmarks_enu.shape[0]
    assert o.count == P.keypoint_index.shape[0] and L == 1500 and o.landmark.max() == L - 1
    assert np.all(np.bincount(o.landmark, minlength=L) >= 2)
    # navigation: the stored direct poses of the left cameras; the rig from the cameras' mounts
    for k, li in enumerate(P.image_ids[:, 0]):
        row = store.get_image(int(li))
        assert row["pose_source"] == "direct"
        np.testing.assert_allclose(P.navigation.G_enu_from_left[k], row["T_enu_from_cam"], atol=1e-12)
        np.testing.assert_allclose(P.direct_covariance[k], row["pose_covariance"], atol=1e-15)
    left, right = store.get_image(int(P.image_ids[0, 0])), store.get_image(int(P.image_ids[0, 1]))
    np.testing.assert_allclose(P.rig.T_left_from_right,
                               np.linalg.inv(left["T_imu_from_cam"]) @ np.array(right["T_imu_from_cam"]), atol=1e-12)
    assert abs(np.linalg.norm(P.rig.T_left_from_right[:3, 3]) - 0.5708) < 1e-3   # calib.txt's baseline
    # the white part is half of the GNSS/INS part; the bias takes the other half
    assert np.all(np.linalg.eigvalsh(P.navigation.covariance) > 0)
    assert np.all(np.diagonal(P.navigation.covariance, axis1=1, axis2=2) < np.diagonal(P.direct_covariance, axis1=1, axis2=2))
    # every observation is a stored keypoint, undistorted
    for k in range(n):
        for c in (0, 1):
            sel = (o.exposure == k) & (o.camera == c)
            image = store.get_image(int(P.image_ids[k, c]))
            kp, _ = store.get_features(int(P.image_ids[k, c]))
            expected = undistorted_pixels(np.asarray(kp, float)[P.keypoint_index[sel]], np.array(image["K"]),
                                          np.array(image["dist"]))
            np.testing.assert_array_equal(o.uv_px[sel], expected)
            # one observation of a landmark per image
            assert len(np.unique(o.landmark[sel])) == sel.sum()
    # landmarks in front of every camera that sees them, at plausible ranges
    T = P.navigation.G_enu_from_left[o.exposure]
    T = np.where((o.camera == 1)[:, None, None], T @ P.rig.T_left_from_right, T)
    x = np.einsum("mji,mj->mi", T[:, :3, :3], P.landmarks_enu[o.landmark] - T[:, :3, 3])
    assert np.all(x[:, 2] >= MIN_DEPTH_M)
    r = np.linalg.norm(x, axis=1)
    inside = (r >= 1.0) & (r <= 80.0)
    assert inside.mean() > 0.85, np.percentile(r, [5, 50, 95])
    # tracks across epochs
    seen = np.unique(np.stack([o.landmark, o.exposure], 1), axis=0)
    span = np.bincount(seen[:, 0], minlength=L)
    assert P.statistics["tracks_in_3_or_more_exposures"] == int(np.sum(span >= 3)) > 500
    assert P.statistics["cross_epoch_tracks"] == int(np.sum(span >= 2))
    assert P.statistics["observations_per_exposure"] == np.bincount(o.exposure, minlength=n).tolist()
    assert P.statistics["ransac_rejected"] > 0 and P.statistics["epipolar_rejected_in_pair"] > 0
    json.dumps(P.statistics)
    print("\nstatistics:", json.dumps({k: v for k, v in P.statistics.items() if k != "observations_per_exposure"}))


def test_epipolar_filter_rejects_a_planted_wrong_match(problem):
    P = problem
    o = P.observations
    K = P.rig.K_left
    G = P.navigation.G_enu_from_left

    # true left-left matches between exposures 0 and 1, and a planted one moved 60 px down
    a = {int(j): uv for j, uv in zip(o.landmark[(o.exposure == 0) & (o.camera == 0)],
                                     o.uv_px[(o.exposure == 0) & (o.camera == 0)])}
    b = {int(j): uv for j, uv in zip(o.landmark[(o.exposure == 1) & (o.camera == 0)],
                                     o.uv_px[(o.exposure == 1) & (o.camera == 0)])}
    common = sorted(set(a) & set(b))[:200]
    uv_a, uv_b = np.array([a[j] for j in common]), np.array([b[j] for j in common])
    planted_a, planted_b = uv_a[0], uv_b[0] + np.array([0.0, 60.0])
    tight = np.diag([0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-4]) ** 2      # a well-known trajectory
    thr = cross_epoch_threshold_px(K[0, 0], G[0], tight, G[1], tight, 3.0)
    assert 3.0 < thr < 30.0
    print(f"\nthreshold with 1 cm / 0.006 deg sigmas: {thr:.1f} px")
    keep = epipolar_filter(K, G[0], np.vstack([uv_a, planted_a]), K, G[1], np.vstack([uv_b, planted_b]), thr)
    assert not keep[-1] and keep[:-1].mean() > 0.9
    # with the stored (metre-level) sigmas the threshold is generous, as documented
    loose = cross_epoch_threshold_px(K[0, 0], G[0], P.navigation.covariance[0], G[1], P.navigation.covariance[1], 3.0)
    assert loose > 100

    # within the pair: the calibrated rig; a right pixel moved 10 px across the epipolar line is refused
    sel_l, sel_r = (o.exposure == 0) & (o.camera == 0), (o.exposure == 0) & (o.camera == 1)
    left = {int(j): uv for j, uv in zip(o.landmark[sel_l], o.uv_px[sel_l])}
    right = {int(j): uv for j, uv in zip(o.landmark[sel_r], o.uv_px[sel_r])}
    both = sorted(set(left) & set(right))[:200]
    ul, ur = np.array([left[j] for j in both]), np.array([right[j] for j in both])
    T_r = G[0] @ P.rig.T_left_from_right
    keep = epipolar_filter(K, G[0], np.vstack([ul, ul[0]]), P.rig.K_right, T_r, np.vstack([ur, ur[0] + [0, 10.0]]),
                           PAIR_EPIPOLAR_PX)
    assert keep[:-1].all() and not keep[-1]


def test_a_planted_wrong_match_is_counted_and_kept_out_of_the_tracks(store, monkeypatch):
    real = problem_module.match
    planted = []

    def match_with_a_wrong_one(desc_a, desc_b):
        m = real(desc_a, desc_b)
        if not planted:            # the first call is left-right of exposure 0: pair a keypoint with a far one
            i, j = int(m[0, 0]), int(m[len(m) // 2, 1])
            planted.append((i, j))
            m = np.vstack([m[(m[:, 0] != i) & (m[:, 1] != j)], [[i, j]]])
        return m

    monkeypatch.setattr(problem_module, "match", match_with_a_wrong_one)
    P = build_problem(store, DRIVE, window=1)
    i, j = planted[0]
    o = P.observations
    in_left = o.landmark[(o.exposure == 0) & (o.camera == 0) & (P.keypoint_index == i)]
    in_right = o.landmark[(o.exposure == 0) & (o.camera == 1) & (P.keypoint_index == j)]
    assert not set(in_left.tolist()) & set(in_right.tolist())
    assert P.statistics["epipolar_rejected_in_pair"] >= 1


def test_adjust_drive_converges_on_the_problem(problem):
    P = problem
    for mount in (None, P.mount_prior):
        r = adjust_drive(P.navigation, P.rig, P.observations, landmarks_enu=P.landmarks_enu, mount=mount,
                         options=OPTIONS)
        before = np.sqrt(np.mean(np.sum(r.residuals_before_px ** 2, axis=1)))
        after = np.sqrt(np.mean(np.sum(r.residuals_after_px ** 2, axis=1)))
        print(f"\nmount={'yes' if mount else 'no'}: {r.iterations} iterations, RMS {before:.3f} -> {after:.3f} px, "
              f"sigma0 {r.sigma0:.3f}")
        assert r.iterations < OPTIONS.max_iterations
        assert after < 0.8 * before and np.isfinite(r.sigma0)
        if mount is not None:
            print("boresight (deg):", np.degrees(r.mount.delta_boresight_rad).round(4).tolist(),
                  "undetermined:", r.undetermined)
            assert np.all(np.isfinite(r.mount.delta_boresight_rad))


def test_control_and_check_points_from_a_gcp_file(store, problem, tmp_path):
    """Three landmarks written as control points (WGS84 lon/lat/h, raw pixels, image basenames); one is a check point."""
    P = problem
    o = P.observations
    frame = project_frame(store, store.get_image(int(P.image_ids[0, 0]))["project_id"])
    counts = np.bincount(o.landmark)
    chosen = np.flatnonzero(counts >= 4)[:3]
    lines = ["WGS84"]
    for n_, j in enumerate(chosen):
        lat, lon, h = frame.geodetic_from_enu(P.landmarks_enu[j][None])[0]
        for k in np.flatnonzero(o.landmark == j):
            image = store.get_image(int(P.image_ids[o.exposure[k], o.camera[k]]))
            kp, _ = store.get_features(image["id"])
            u, v = np.asarray(kp, float)[P.keypoint_index[k]]
            name = image["source_path"].rsplit("/", 1)[-1]
            lines.append(f"{lon:.10f} {lat:.10f} {h:.4f} {u:.4f} {v:.4f} {name} gcp{n_}")
    gcp = tmp_path / "gcp_list.txt"
    gcp.write_text("\n".join(lines) + "\n")
    Q = build_problem(store, DRIVE, window=1, max_tracks=300, gcp_file=str(gcp), check_names=["gcp2"])
    assert Q.control_names == ["gcp0", "gcp1"] and Q.check_names == ["gcp2"]
    np.testing.assert_allclose(Q.control.xyz_enu, P.landmarks_enu[chosen[:2]], atol=2e-4)
    np.testing.assert_allclose(Q.check.xyz_enu, P.landmarks_enu[chosen[2:]], atol=2e-4)
    np.testing.assert_allclose(Q.control.covariance, np.tile(np.eye(3) * 1e-4, (2, 1, 1)))
    for idx, j in zip(np.r_[Q.control.index, Q.check.index], chosen):
        assert np.sum(Q.observations.landmark == idx) == counts[j]
        assert np.all(Q.keypoint_index[Q.observations.landmark == idx] == -1)
    with pytest.raises(InputError, match="names no point"):
        build_problem(store, DRIVE, window=1, gcp_file=str(gcp), check_names=["nope"])


# ---------- refusals ----------------------------------------------------------------------------

def test_refusals(store, monkeypatch):
    with pytest.raises(NotFoundError):
        build_problem(store, "no such drive")
    with pytest.raises(InputError, match="window"):
        build_problem(store, DRIVE, window=0)
    with pytest.raises(InputError, match="bias_share"):
        build_problem(store, DRIVE, bias_share=1.0)
    with pytest.raises(InputError, match="gcp_file"):
        build_problem(store, DRIVE, check_names=["a"])
    monkeypatch.setattr(problem_module, "match", lambda a, b: np.zeros((0, 2), np.int64))
    with pytest.raises(GeometryError, match="tracks"):
        build_problem(store, DRIVE, window=1)


def test_a_drive_stored_without_features_is_refused(tmp_path):
    from mri3d.ingest.drive import ingest
    from mri3d.ingest.manifest import load_manifest

    m = absolute(json.loads(KARLSRUHE_MANIFEST.read_text()))
    m["pairs"] = m["pairs"][:3]
    path = tmp_path / "m.json"
    path.write_text(json.dumps(m))
    with Store(tmp_path / "nofeat.sqlite") as s:
        assert ingest(s, load_manifest(path), features=False).stored == 3
        with pytest.raises(InputError, match="run `mri3d index`"):
            build_problem(s, DRIVE)


def test_control_points_are_tied_to_images_by_their_path_not_only_the_basename():
    """A KITTI drive's left and right files share their basename: a gcp line must name the camera's folder."""
    from pathlib import Path

    from mri3d.adjust.problem import image_for_name

    paths = ["/d/2011_09_26_drive_0001_sync/image_02/data/0000000005.png",
             "/d/2011_09_26_drive_0001_sync/image_03/data/0000000005.png",
             "/d/2011_09_26_drive_0001_sync/image_02/data/0000000006.png"]
    stored = [(Path(paths[0]).parts, ("left", 5)), (Path(paths[1]).parts, ("right", 5)), (Path(paths[2]).parts, ("left", 6))]
    assert image_for_name(stored, "image_02/data/0000000005.png") == ("left", 5)
    assert image_for_name(stored, "image_03/data/0000000005.png") == ("right", 5)
    assert image_for_name(stored, paths[1]) == ("right", 5)
    assert image_for_name(stored, "0000000006.png") == ("left", 6)          # unique: a basename is enough
    assert image_for_name(stored, "image_03/data/0000000006.png") is None
    assert image_for_name(stored, "data/0000000005.png.bak") is None
    with pytest.raises(InputError, match="names 2 of the drive's images"):
        image_for_name(stored, "0000000005.png")
