"""Relocalising a new photo against stored images with known poses (brute-force matching, PnP, resection)."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mri3d.db.store import Store
from mri3d.errors import GeometryError, InputError
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.relocalize.index import index_images
from mri3d.relocalize.query import relocalize
from mri3d.vision.features import extract, match
from tests.synthetic.scene import build_scene, look

STRECHA = Path(__file__).resolve().parents[3] / "shared" / "data" / "strecha_fountain_P11"
ORIGIN = {"lat_deg": 49.0, "lon_deg": 8.4, "h_m": 150.0}


def _sql(store: Store, sql: str, args=()) -> list[tuple]:
    """Run one statement on the store's SQLite file directly (the test inspects or alters the storage itself)."""
    conn = sqlite3.connect(store.path)
    try:
        with conn:
            return conn.execute(sql, args).fetchall()
    finally:
        conn.close()


def rotation_error_deg(R_a, R_b) -> float:
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def photo_set(tmp_path, camera: dict, images: list[tuple[str, np.ndarray]], origin=ORIGIN,
              sigma_position_m: float = 0.01, sigma_attitude_deg: float = 0.01) -> Path:
    m = {"format": "mri3d-manifest/1", "name": "photos", "origin": origin,
         "rig": {"name": "camera", "cameras": {"cam": {**camera, "T_imu_from_cam": np.eye(4).tolist()}}},
         "images": [{"camera": "cam", "path": str(p), "T_enu_from_cam": T.tolist(), "frame": Path(p).stem,
                     "sigma_position_m": sigma_position_m, "sigma_attitude_deg": sigma_attitude_deg}
                    for p, T in images]}
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(m))
    return path


# ---- synthetic -----------------------------------------------------------------------------------------------

SIZE = (800, 600)
K_SYN = np.array([[600.0, 0, 399.5], [0, 600.0, 299.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reloc")
    track = np.array([[-10.0, 0, 0], [40.0, 0, 0]])
    scene = build_scene(track, ground_up=-1.6, seed=7)
    stored = [look([2.0 * k, -1.0 + 0.4 * k, 0.0], 35.0 - 4 * k, -12.0) for k in range(6)]
    images = []
    for k, T in enumerate(stored):
        path = tmp / f"view{k}.png"
        cv2.imwrite(str(path), scene.render(K_SYN, T, SIZE, gray=True))
        images.append((path, T))
    camera = {"K": K_SYN.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
    store = Store(tmp / "db.sqlite")
    report = ingest(store, load_manifest(photo_set(tmp, camera, images)))
    assert report.stored == 6, report.summary()
    assert store.images_missing("feature") == []  # stored at ingest, with the pair
    assert index_images(store) == {"features": 0, "landmarks": 0, "vectors": 0}
    T_new = look([5.1, 0.35, 0.25], 24.0, -8.0)  # between the stored views, off their track
    ok, png = cv2.imencode(".png", scene.render(K_SYN, T_new, SIZE, gray=True))
    yield store, T_new, png.tobytes()
    store.close()


def test_features_roundtrip_and_full_resolution_keypoints(synthetic):
    store, _, png = synthetic
    kp, desc = store.get_features(1)
    assert kp.dtype == np.float32 and desc.dtype == np.uint8 and kp.shape[1] == 2 and desc.shape[1] == 128
    [(count, max_side_px)] = _sql(store, "SELECT count, max_side_px FROM feature WHERE image_id = 1")
    assert count == len(kp) > 500 and max_side_px == 1600
    gray = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    kp_full, d_full = extract(gray)
    kp_half, d_half = extract(gray, max_side_px=400)  # half resolution, keypoints scaled back
    pairs = match(d_full, d_half)
    assert len(pairs) > 50
    assert np.median(np.linalg.norm(kp_full[pairs[:, 0]] - kp_half[pairs[:, 1]], axis=1)) < 1.0


def test_relocalise_synthetic_view(synthetic):
    store, T_true, png = synthetic
    t0 = time.perf_counter()
    r = relocalize(store, png, camera={"K": K_SYN.tolist(), "dist": [0, 0, 0, 0, 0]})
    dt = time.perf_counter() - t0
    d_pos = np.linalg.norm(np.array(r["position"]["enu_m"]) - T_true[:3, 3])
    d_rot = rotation_error_deg(r["R_enu_from_cam"], T_true[:3, :3])
    print(f"synthetic, known K: {d_pos * 100:.2f} cm, {d_rot:.4f} deg, {r['inliers']} inliers of "
          f"{r['correspondences']}, rms {r['reprojection_rms_px']:.3f} px, {dt:.2f} s, {r['matched_images']}")
    assert d_pos < 0.05 and d_rot < 0.2
    assert r["inliers"] >= 20 and 3 <= len(r["matched_images"]) <= 6  # stops early when the place is clear
    assert set(r["position"]) == {"lat_deg", "lon_deg", "h_m", "ecef_m", "enu_m"}
    assert np.all(np.isfinite(r["covariance"]["matrix"]))


def test_relocalise_synthetic_view_unknown_focal(synthetic):
    store, T_true, png = synthetic
    r = relocalize(store, png)
    d_pos = np.linalg.norm(np.array(r["position"]["enu_m"]) - T_true[:3, 3])
    d_rot = rotation_error_deg(r["R_enu_from_cam"], T_true[:3, :3])
    print(f"synthetic, focal estimated {r['focal_px']:.1f} px (true 600): {d_pos * 100:.2f} cm, {d_rot:.4f} deg")
    assert r["focal_estimated"] and abs(r["focal_px"] - 600.0) < 6.0
    assert d_pos < 0.10 and d_rot < 0.3


def test_not_an_image_is_input_error(synthetic):
    store, _, _ = synthetic
    with pytest.raises(InputError) as exc:
        relocalize(store, b"this is not a picture")
    assert exc.value.field == "photo"


@pytest.mark.parametrize("kind", ["blank", "sky", "noise"])
def test_blank_sky_or_noise_is_refused(synthetic, kind):
    store, _, _ = synthetic
    if kind == "blank":
        img = np.full((600, 800), 128, np.uint8)
    elif kind == "sky":
        img = np.full((600, 800), 200, np.uint8) + np.random.default_rng(0).integers(0, 3, (600, 800), np.uint8)
    else:
        img = np.random.default_rng(1).integers(0, 256, (600, 800), np.uint8)
    with pytest.raises(GeometryError):
        relocalize(store, cv2.imencode(".png", img)[1].tobytes())


# ---- Strecha fountain-P11 ------------------------------------------------------------------------------------

def read_strecha_camera(path: Path):
    rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()]
    K, R, C = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
    U, _, Vt = np.linalg.svd(R)  # the files' R is orthonormal to ~1e-6 only; the manifest wants a rotation
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = U @ Vt, C  # R is camera-to-world, C the centre: P = K [R' | -R' C]
    return K, T, tuple(int(v) for v in rows[8])


@pytest.mark.skipif(not STRECHA.is_dir(), reason="../shared/data/strecha_fountain_P11 is not available")
@pytest.mark.parametrize("q", [0, 5, 10])
def test_strecha_fountain_leave_one_out(tmp_path, q):
    """Store the ten other photos with their true cameras (features, landmarks and vectors at ingest),
    relocalise photo q with its true K; the full table of all eleven is bench/relocalize_eval.py's."""
    folder = next(STRECHA.rglob("0000.jpg")).parent
    cams = {k: read_strecha_camera(next(STRECHA.rglob(f"{k:04d}.jpg.camera"))) for k in range(11)}
    K, _, size = cams[0]
    camera = {"K": K.tolist(), "size_px": list(size), "dist": [0, 0, 0, 0, 0]}
    images = [(folder / f"{k:04d}.jpg", cams[k][1]) for k in range(11) if k != q]
    t0 = time.perf_counter()
    with Store(tmp_path / "db.sqlite") as store:
        origin = {"lat_deg": 46.519, "lon_deg": 6.566, "h_m": 400.0}
        assert ingest(store, load_manifest(photo_set(tmp_path, camera, images, origin))).stored == 10
        t1 = time.perf_counter()
        r = relocalize(store, (folder / f"{q:04d}.jpg").read_bytes(), camera={"K": K.tolist()})
        d_pos = float(np.linalg.norm(np.array(r["position"]["enu_m"]) - cams[q][1][:3, 3]))
        d_rot = rotation_error_deg(r["R_enu_from_cam"], cams[q][1][:3, :3])
        print(f"fountain {q:04d}: {d_pos * 100:.2f} cm, {d_rot:.4f} deg, {r['inliers']} inliers, "
              f"rms {r['reprojection_rms_px']:.2f} px, sigma {np.round(r['sigma']['enu_m'], 4)} m, "
              f"ingest {t1 - t0:.1f} s, query {time.perf_counter() - t1:.2f} s")
    assert d_pos < 0.25 and d_rot < 2.0
    # the true camera within 4 sigma of the answer (the covariance is not optimistic)
    C = np.array(r["covariance"]["matrix"])[:3, :3]
    e = np.array(r["position"]["enu_m"]) - cams[q][1][:3, 3]
    assert float(e @ np.linalg.solve(C, e)) < 4.0 ** 2 * 3


def test_relocalise_over_http_and_cli(synthetic, tmp_path):
    import io
    import json

    from click.testing import CliRunner

    from mri3d.api.app import create_app
    from mri3d.cli import main

    store, T_true, png = synthetic
    app = create_app({"DB_PATH": str(store.path), "TESTING": True, "MAX_CONTENT_LENGTH": 2 * 1024 * 1024})
    client = app.test_client()
    camera = json.dumps({"K": K_SYN.tolist(), "dist": [0, 0, 0, 0, 0]})
    r = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(png), "q.png"), "camera": camera},
                    content_type="multipart/form-data")
    assert r.status_code == 200, r.get_json()
    assert np.linalg.norm(np.array(r.get_json()["position"]["enu_m"]) - T_true[:3, 3]) < 0.05
    gj = client.post("/api/v1/relocalize?format=geojson", data={"photo": (io.BytesIO(png), "q.png"),
                                                                "camera": camera}, content_type="multipart/form-data")
    assert gj.status_code == 200 and gj.headers["Content-Type"] == "application/geo+json"
    feature, answer = json.loads(gj.data), r.get_json()
    assert feature["type"] == "Feature" and feature["geometry"]["type"] == "Point"
    assert feature["geometry"]["coordinates"] == [answer["position"][k] for k in ("lon_deg", "lat_deg", "h_m")]
    assert feature["properties"]["covariance"] == answer["covariance"]
    assert feature["properties"]["position_enu_m"] == answer["position"]["enu_m"]
    bad = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(b"not an image"), "q.png")},
                      content_type="multipart/form-data")
    assert bad.status_code == 415 and bad.headers["Content-Type"] == "application/problem+json"
    big = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(b"0" * (3 * 1024 * 1024)), "q.png")},
                      content_type="multipart/form-data")
    assert big.status_code == 413
    missing = client.post("/api/v1/relocalize", data={}, content_type="multipart/form-data")
    assert missing.status_code == 400 and missing.get_json()["field"] == "photo"
    far = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(png), "q.png"), "camera": camera,
                                                  "prior": json.dumps({"lat_deg": 10.0, "lon_deg": 10.0})},
                      content_type="multipart/form-data")
    assert far.status_code == 422 and far.get_json()["field"] == "prior"
    broken = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(png), "q.png"), "prior": "{lat"},
                         content_type="multipart/form-data")
    assert broken.status_code == 400 and broken.get_json()["field"] == "prior"
    for factor in (1.06, 1.3):   # a given focal length 6 % or 30 % off: refused, not a confident wrong pose
        wrong_k = json.dumps({"K": (K_SYN @ np.diag([factor, factor, 1.0])).tolist()})
        wrong = client.post("/api/v1/relocalize", data={"photo": (io.BytesIO(png), "q.png"), "camera": wrong_k},
                            content_type="multipart/form-data")
        assert wrong.status_code == 422, wrong.get_json()
        assert "camera" in wrong.get_json()["detail"], wrong.get_json()
    (tmp_path / "q.png").write_bytes(png)
    (tmp_path / "camera.json").write_text(camera)
    result = CliRunner().invoke(main, ["relocalize", str(tmp_path / "q.png"), "--db", str(store.path),
                                       "--camera", str(tmp_path / "camera.json"), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["inliers"] >= 20
    result = CliRunner().invoke(main, ["relocalize", str(tmp_path / "q.png"), "--db", str(store.path),
                                       "--near", "10", "10", "50"])
    assert result.exit_code != 0 and "no stored image within 50 m" in result.output


def test_look_alike_places_are_refused_and_a_prior_resolves_them(synthetic, tmp_path):
    """The same six views stored again 200 m east (a look-alike place: identical images, other poses). The
    retrieval finds both places, both verify: the answer is a refusal, not a guess. A GNSS prior at the true
    place (R*Tree) searches only there and gives the right pose."""
    from mri3d.frames.geodesy import LocalFrame

    store, T_true, png = synthetic
    rows = [store.get_image(i)["source_path"] for i in range(1, 7)]
    stored = [look([2.0 * k, -1.0 + 0.4 * k, 0.0], 35.0 - 4 * k, -12.0) for k in range(6)]
    images = [(p, T) for p, T in zip(rows, stored)]
    for p, T in zip(rows, stored):
        T2 = T.copy()
        T2[:3, 3] += [200.0, 0.0, 0.0]
        copy = tmp_path / f"copy_{Path(p).name}"
        copy.write_bytes(Path(p).read_bytes())
        images.append((copy, T2))
    camera = {"K": K_SYN.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
    with Store(tmp_path / "twins.sqlite") as twins:
        assert ingest(twins, load_manifest(photo_set(tmp_path, camera, images))).stored == 12
        with pytest.raises(GeometryError, match="ambiguous"):
            relocalize(twins, png, camera={"K": K_SYN.tolist()})
        lat, lon, _ = LocalFrame(ORIGIN["lat_deg"], ORIGIN["lon_deg"], ORIGIN["h_m"]).geodetic_from_enu(T_true[:3, 3][None])[0]
        r = relocalize(twins, png, camera={"K": K_SYN.tolist()}, prior={"lat_deg": lat, "lon_deg": lon, "radius_m": 50})
        assert np.linalg.norm(np.array(r["position"]["enu_m"]) - T_true[:3, 3]) < 0.05
        assert all(m["image_id"] <= 6 for m in r["matched_images"]) and r["prior"]["source"] == "given"
        with pytest.raises(GeometryError, match="no stored image within"):
            relocalize(twins, png, camera={"K": K_SYN.tolist()}, prior={"lat_deg": lat + 0.1, "lon_deg": lon})
        with pytest.raises(InputError):
            relocalize(twins, png, prior={"lat_deg": 95.0, "lon_deg": lon})


def test_index_brings_an_old_database_to_what_ingest_stores(synthetic, tmp_path):
    """Ingest without features (an older database), then `mri3d index`: the same features, landmarks and
    vectors as ingest computes (same images, same code path), and the photo relocalises the same."""
    from mri3d.relocalize.index import index_images

    store, T_true, png = synthetic
    rows = [store.get_image(i)["source_path"] for i in range(1, 7)]
    stored = [look([2.0 * k, -1.0 + 0.4 * k, 0.0], 35.0 - 4 * k, -12.0) for k in range(6)]
    camera = {"K": K_SYN.tolist(), "size_px": list(SIZE), "dist": [0, 0, 0, 0, 0]}
    with Store(tmp_path / "old.sqlite") as old:
        ingest(old, load_manifest(photo_set(tmp_path, camera, list(zip(rows, stored)))), features=False)
        assert old.images_with_features_among(range(1, 7)) == []
        with pytest.raises(GeometryError, match="retrieval vector"):
            relocalize(old, png, camera={"K": K_SYN.tolist()})
        done = index_images(old)
        assert done == {"features": 6, "landmarks": 6, "vectors": 6}
        assert index_images(old) == {"features": 0, "landmarks": 0, "vectors": 0}
        for i in range(1, 7):
            a, b = old.get_features(i), store.get_features(i)
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
            la, lb = old.get_landmarks(i), store.get_landmarks(i)
            assert len(la[0]) > 100 and abs(len(la[0]) - len(lb[0])) <= 0.2 * len(lb[0])
        r = relocalize(old, png, camera={"K": K_SYN.tolist()})
        assert np.linalg.norm(np.array(r["position"]["enu_m"]) - T_true[:3, 3]) < 0.05


def test_stored_pose_error_moves_a_photo_taken_from_the_stored_camera_by_exactly_that_error(synthetic):
    """Landmarks hanging from one stored pose with covariance S: a rigid shift and turn of them moves a camera
    at that pose by the same shift and turn, so the propagated stored-pose part equals S (by hand:
    dX_j = dc - [X_j - c]x dtheta, and the resection inverts it exactly for a camera at c)."""
    from mri3d.adjustment.resection import pose_covariance_from_points
    from mri3d.measure.rays import load_camera
    from mri3d.relocalize.query import _stored_pose_factor

    store, _, _ = synthetic
    cam = load_camera(store, 1)
    S = np.diag([0.3, 0.2, 0.5, 1e-4, 2e-4, 3e-4]) ** 2
    S[0, 4] = S[4, 0] = 0.5 * 0.3 * 2e-4
    _sql(store, "UPDATE pose SET covariance = ? WHERE image_id = 1", [json.dumps(S.tolist())])
    try:
        rng = np.random.default_rng(5)
        T = load_camera(store, 1).T_enu_from_cam
        X = T[:3, 3] + (rng.uniform([-4, -3, 5], [4, 3, 25], (60, 3)) @ T[:3, :3].T)
        F = _stored_pose_factor(store, [("image", 1)] * 60, X)
        d = X[7] - T[:3, 3]
        L = np.hstack([np.eye(3), -np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])])
        assert np.allclose((F @ F.T)[21:24, 21:24], L @ S @ L.T, atol=1e-15)
        out = pose_covariance_from_points(cam.K, T, X, factor=F)
        assert np.allclose(out, S, rtol=1e-6, atol=1e-15)
    finally:
        _sql(store, "UPDATE pose SET covariance = ? WHERE image_id = 1", [json.dumps(cam.covariance.tolist())])


def test_exif_focal_and_gnss_are_used_when_no_camera_is_given(synthetic):
    """A JPEG of the new view carrying EXIF: FocalLengthIn35mmFilm 26 (diagonal rule: 26 / 43.267 * 1000 px =
    601 px, the truth being 600) and the GNSS position of the true place; the answer says it used both."""
    import io

    from PIL import Image

    from mri3d.frames.geodesy import LocalFrame

    store, T_true, png = synthetic
    lat, lon, h = LocalFrame(ORIGIN["lat_deg"], ORIGIN["lon_deg"], ORIGIN["h_m"]).geodetic_from_enu(T_true[:3, 3][None])[0]
    img = Image.open(io.BytesIO(png))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = 26
    dms = lambda x: (int(x), int(x * 60) % 60, round((x * 3600) % 60, 4))  # noqa: E731
    exif.get_ifd(0x8825).update({1: "N", 2: dms(lat), 3: "E", 4: dms(lon), 6: 150.0})
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=95, exif=exif)
    r = relocalize(store, buf.getvalue())
    assert r["camera_source"] == "exif" and r["prior"]["source"] == "exif"
    assert abs(r["prior"]["lat_deg"] - lat) < 1e-6 and abs(r["prior"]["lon_deg"] - lon) < 1e-6
    assert r["focal_px"] == pytest.approx(600.0, rel=0.01)
    assert np.linalg.norm(np.array(r["position"]["enu_m"]) - T_true[:3, 3]) < 0.05
    assert "principal_point" in r["covariance_parts"]
    no_exif = relocalize(store, buf.getvalue(), use_exif=False)
    assert no_exif["camera_source"] == "guess" and no_exif["prior"] is None


# ---- the covariance against exact truth: fixtures/reloc_synthetic (a stereo drive, photos inside and beyond) ----

FAR_FIXTURE = Path(__file__).resolve().parents[2] / "fixtures" / "reloc_synthetic"
CHI2_3_95, CHI2_3_3SIGMA = 7.815, 14.16      # chi2 with 3 dof: 95 %, and 99.73 % (a 1-D 3 sigma)


def _far_manifest(tmp: Path, truth: dict, shift_pair: int | None = None, shift_m=(0.0, 0.0, 0.0)) -> Path:
    from tests.synthetic import far_drive
    pairs = []
    for k, p in enumerate(truth["pairs"]):
        T = np.array(p["T_enu_from_left"])
        if k == shift_pair:
            T[:3, 3] += shift_m
        pairs.append((FAR_FIXTURE / p["left"], FAR_FIXTURE / p["right"], T))
    path = tmp / "manifest.json"
    path.write_text(json.dumps(far_drive.manifest("reloc-fixture", np.array(truth["K"]), truth["size_px"], pairs)))
    return path


def _position_nees(answer: dict, T_true: np.ndarray) -> float:
    e = np.array(answer["position"]["enu_m"]) - T_true[:3, 3]
    return float(e @ np.linalg.solve(np.array(answer["covariance"]["matrix"])[:3, :3], e))


@pytest.fixture(scope="module")
def far_answers(tmp_path_factory):
    """The fixture's five pairs stored with their exact poses (declared 0.1 mm, 0.0001 deg), every photo
    relocalised with the true K: {photo name: answer dict or the GeometryError}."""
    truth = json.loads((FAR_FIXTURE / "truth.json").read_text())
    tmp = tmp_path_factory.mktemp("far")
    answers = {}
    with Store(tmp / "db.sqlite") as store:
        assert ingest(store, load_manifest(_far_manifest(tmp, truth))).stored == len(truth["pairs"])
        for q in truth["queries"]:
            try:
                answers[q["path"]] = relocalize(store, (FAR_FIXTURE / q["path"]).read_bytes(), camera={"K": truth["K"]})
            except GeometryError as exc:
                answers[q["path"]] = exc
    return truth, answers


def test_the_fixture_shows_what_its_truth_says():
    """The stored truth is the images' (not the code's): a clean render at the truth pose differs from the stored
    photo by the 2 grey levels of sensor noise only."""
    from tests.synthetic import far_drive
    from tests.synthetic.make_reloc_fixture import SEED
    truth = json.loads((FAR_FIXTURE / "truth.json").read_text())
    q = truth["queries"][-1]
    clean = far_drive.street(SEED).render(np.array(truth["K"]), np.array(q["T_enu_from_cam"]), truth["size_px"],
                                          gray=True).astype(float)
    stored = cv2.imread(str(FAR_FIXTURE / q["path"]), cv2.IMREAD_GRAYSCALE).astype(float)
    assert abs(np.mean(stored - clean)) < 0.1
    assert np.std(stored - clean) == pytest.approx(far_drive.IMAGE_NOISE_DN, rel=0.1)


def test_covariance_covers_the_error_inside_the_drive(far_answers):
    """Photos between the stored pairs, stored poses exact, white image noise: every one answered.

    The propagated model before the real-photo factor (photo keypoints + landmarks + stored poses, each as
    computed) is honest here: a mean position NEES e' C^-1 e of chi2_3 size (3; a covariance 1.5x too small in
    sigma gives about 7, one 2x too large 0.75). The reported covariance, with the factor calibrated on real
    photos (OBSERVATION_INFLATION), is then conservative, never overconfident: at most one of the six outside
    its 95 % ellipsoid, and not more than about 4x too large in sigma (mean NEES above 0.2)."""
    from mri3d.relocalize.query import OBSERVATION_INFLATION
    truth, answers = far_answers
    inside = [q for q in truth["queries"] if q["kind"] == "inside"]
    assert all(isinstance(answers[q["path"]], dict) for q in inside), {q["path"]: answers[q["path"]] for q in inside}
    reported = np.array([_position_nees(answers[q["path"]], np.array(q["T_enu_from_cam"])) for q in inside])
    model = []
    for q in inside:
        a, T = answers[q["path"]], np.array(q["T_enu_from_cam"])
        parts = {k: np.array(v)[:3, :3] for k, v in a["covariance_parts"].items()}
        e = np.array(a["position"]["enu_m"]) - T[:3, 3]
        model.append(float(e @ np.linalg.solve(parts["photo_keypoints"] + parts["landmarks"] + parts["stored_poses"], e)))
    model = np.array(model)
    print(f"inside NEES, model {model.round(2)}, reported (factor {OBSERVATION_INFLATION}) {reported.round(2)}")
    assert 1.0 < model.mean() < 7.0
    assert np.sum(reported > CHI2_3_95) <= 1
    assert 0.2 < reported.mean() < 7.0


def test_photos_seen_only_from_afar_are_refused_or_covered(far_answers):
    """Photos 5-25 m past the last pair (the drive saw those places from 10-60 m, depth sigmas of metres): each
    is refused, or its error is inside its 3-sigma ellipsoid; the near ones are answered (not all refused)."""
    truth, answers = far_answers
    beyond = [q for q in truth["queries"] if q["kind"] == "beyond"]
    for q in beyond:
        a = answers[q["path"]]
        if isinstance(a, dict):
            nees = _position_nees(a, np.array(q["T_enu_from_cam"]))
            print(f"{q['past_last_pair_m']:.1f} m past: NEES {nees:.2f}, sigma {a['sigma']['enu_m']}")
            assert nees < CHI2_3_3SIGMA, (q, nees)
        else:
            print(f"{q['past_last_pair_m']:.1f} m past: refused ({a})")
    assert isinstance(answers[beyond[0]["path"]], dict)


def test_sift_copies_of_one_pixel_are_one_keypoint():
    """OpenCV's SIFT returns a keypoint once per dominant orientation; extract keeps one per pixel (the
    strongest) and nothing else is lost."""
    from mri3d.vision.features import unique_positions
    img = cv2.imread(str(FAR_FIXTURE / "left_0.png"), cv2.IMREAD_GRAYSCALE)
    raw = cv2.SIFT_create(nfeatures=4000).detect(img, None)
    positions = np.unique(np.array([k.pt for k in raw]), axis=0)
    assert len(positions) < 0.92 * len(raw)                     # over 8 % of OpenCV's keypoints are copies
    kp, desc = extract(img)
    assert len(np.unique(kp, axis=0)) == len(kp) == len(positions) == len(desc)
    pts = np.array([[1.0, 2.0], [5.0, 5.0], [1.0, 2.0], [1.0, 2.004]])
    assert unique_positions(pts, np.array([0.1, 0.5, 0.3, 0.2])).tolist() == [1, 2]


def test_a_pixel_or_landmark_matched_twice_counts_once():
    """Candidates from an older database (stored copies) or two pairs seeing one point: the joint
    correspondences hold each photo keypoint, photo pixel and landmark once."""
    from mri3d.relocalize.query import Candidate, _gather
    kp = np.array([[10.0, 10.0], [10.0, 10.0], [50.0, 60.0], [70.0, 80.0]], np.float32)  # 0 and 1: one pixel
    X = np.array([[1.0, 2.0, 10.0], [1.0, 2.0, 10.0], [3.0, 1.0, 12.0], [2.0, 2.0, 11.0]])
    cov = np.tile(np.eye(3) * 1e-4, (4, 1, 1))
    a = Candidate(1, 0.9, np.array([0, 1, 2]), X[:3], cov[:3], ("pair", 1))
    b = Candidate(3, 0.8, np.array([2, 3]), X[[3, 1]], cov[:2], ("pair", 2))     # keypoint 3 sees landmark 1 again
    q, Xg, _, refs = _gather([a, b], kp)
    assert q.tolist() == [0, 2] and refs == [("pair", 1), ("pair", 1)] and len(Xg) == 2


def test_far_landmarks_carry_their_stereo_depth_sigma():
    """Landmarks of one fixture pair 25-60 m away: their sigma along the viewing ray is the stereo depth sigma
    Z^2 / (f B) * sqrt(2) sigma_px (two independent x measurements make the disparity; metres at these ranges
    with a 0.57 m baseline), and their true errors (ray cast into the scene) are inside 3 of those sigmas."""
    from mri3d.relocalize.landmarks import View, two_view_landmarks
    from tests.synthetic import far_drive
    from tests.synthetic.make_reloc_fixture import SEED
    truth = json.loads((FAR_FIXTURE / "truth.json").read_text())
    K, size, B = np.array(truth["K"]), tuple(truth["size_px"]), truth["baseline_m"]
    T_left = np.array(truth["pairs"][0]["T_enu_from_left"])
    T_right = T_left.copy()
    T_right[:3, 3] += B * T_left[:3, 0]
    imgs = [cv2.imread(str(FAR_FIXTURE / truth["pairs"][0][s]), cv2.IMREAD_GRAYSCALE) for s in ("left", "right")]
    feats = [extract(i) for i in imgs]
    found = two_view_landmarks(View(K, np.zeros(5), T_left, size), View(K, np.zeros(5), T_right, size), *feats, 1600)
    ray = found.xyz_enu - T_left[:3, 3]
    Z = ray @ T_left[:3, 2]
    far = (Z > 25) & (Z < 60)
    assert far.sum() > 30
    u = ray[far] / np.linalg.norm(ray[far], axis=1, keepdims=True)
    sigma_ray = np.sqrt(np.einsum("ni,nij,nj->n", u, found.covariance[far], u))
    stereo = Z[far] ** 2 / (K[0, 0] * B) * np.sqrt(2) * found.sigma_px
    assert np.allclose(sigma_ray / stereo, 1.0, atol=0.15)
    assert np.all(sigma_ray[Z[far] > 40] > 0.5)                    # metre-level at 40-60 m
    true_xyz, surface = far_drive.street(SEED).hit_points(K, T_left, feats[0][0][found.index_a[far]].astype(float))
    ok = surface >= 0
    along = np.einsum("ni,ni->n", found.xyz_enu[far][ok] - true_xyz[ok], u[ok])
    print(f"{far.sum()} far landmarks, sigma {found.sigma_px:.2f} px, |error| / sigma along the ray: median "
          f"{np.median(np.abs(along) / sigma_ray[ok]):.2f}")
    assert np.mean(np.abs(along) < 3 * sigma_ray[ok]) > 0.95


def test_a_wrong_stored_pose_declared_exact_is_refused_not_answered(tmp_path):
    """The fixture with pair 2 stored 1 m east of where it was but declared exact (0.1 mm): the agreeing images'
    own resections disagree beyond their covariances, so the answer is a refusal with the figures, not a pose
    half a metre off with a millimetre sigma (the same photo with the right poses is answered: far_answers)."""
    truth = json.loads((FAR_FIXTURE / "truth.json").read_text())
    with Store(tmp_path / "db.sqlite") as store:
        ingest(store, load_manifest(_far_manifest(tmp_path, truth, shift_pair=2, shift_m=(1.0, 0.0, 0.0))))
        q = next(q for q in truth["queries"] if q["kind"] == "inside" and 2.0 < q["T_enu_from_cam"][0][3] < 4.5)
        with pytest.raises(GeometryError, match="disagree beyond their covariance"):
            relocalize(store, (FAR_FIXTURE / q["path"]).read_bytes(), camera={"K": truth["K"]})
