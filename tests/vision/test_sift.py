"""The one SIFT matcher (mri3d.vision.features.match) and the tie points that use the stored features.

Known truth: a textured image and its warp by a known homography (every match must agree with the
mapping); planted descriptors (a permutation recovered exactly, an ambiguous duplicate removed by the
ratio test, a one-way best match removed by the mutual check); a brute-force numpy oracle of RootSIFT,
ratio test and mutual check. On the bundled Karlsruhe pairs: tie points from the stored features equal
those from extracting the images again (a database ingested with --no-features).
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import KARLSRUHE_MANIFEST

from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.quality import tie_points
from mri3d.vision.features import RATIO, extract, match, root_sift

MRI3D = Path(__file__).resolve().parents[2] / "mri3d"


def textured(size=(480, 640), seed=0) -> np.ndarray:
    """A gray image of smoothed noise at two scales plus random discs (corner-rich, no repetition)."""
    rng = np.random.default_rng(seed)
    h, w = size
    img = cv2.GaussianBlur(rng.normal(0, 1, (h, w)), (0, 0), 2.0) * 40
    img += cv2.resize(rng.normal(0, 1, (h // 16, w // 16)), (w, h), interpolation=cv2.INTER_CUBIC) * 30
    for _ in range(120):
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 15)),
                   float(rng.normal(0, 60)), -1)
    return np.clip(img + 128, 0, 255).astype(np.uint8)


def oracle(desc_a, desc_b, ratio):
    """Brute force in float64: RootSIFT, Lowe's ratio a -> b on distances, mutual best b -> a."""
    a, b = root_sift(desc_a).astype(np.float64), root_sift(desc_b).astype(np.float64)
    d = np.sqrt(np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0))
    order = np.argsort(d, axis=1, kind="stable")
    best, second = order[:, 0], order[:, 1]
    rows = np.arange(len(a))
    keep = (d[rows, best] < ratio * d[rows, second]) & (np.argmin(d, axis=0)[best] == rows)
    return np.column_stack([rows[keep], best[keep]])


def test_matches_agree_with_a_known_homography():
    left = textured()
    H = np.array([[0.97, -0.08, 25.0], [0.07, 0.98, -12.0], [2e-5, -1e-5, 1.0]])  # ~4.5 deg, 3 % scale
    right = cv2.warpPerspective(left, H, (left.shape[1], left.shape[0]), flags=cv2.INTER_LINEAR)
    kp_l, d_l = extract(left)
    kp_r, d_r = extract(right)
    pairs = match(d_l, d_r)
    assert len(pairs) > 200
    mapped = cv2.perspectiveTransform(kp_l[pairs[:, 0]].reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    err = np.linalg.norm(mapped - kp_r[pairs[:, 1]], axis=1)
    assert np.median(err) < 0.3            # SIFT's subpixel keypoints on a resampled image
    assert np.mean(err < 2.0) > 0.97        # and (almost) no wrong match
    # every keypoint index once at most on each side (the mutual check makes it one-to-one)
    assert len(np.unique(pairs[:, 0])) == len(pairs) == len(np.unique(pairs[:, 1]))


def test_planted_permutation_duplicate_and_one_way_match():
    rng = np.random.default_rng(5)
    n = 60
    a = rng.integers(0, 200, (n, 128)).astype(np.uint8)
    perm = rng.permutation(n)
    b = np.clip(a[perm].astype(int) + rng.integers(-2, 3, (n, 128)), 0, 255).astype(np.uint8)
    truth = np.column_stack([perm, np.arange(n)])            # a[perm[j]] ~ b[j]
    got = match(a, b)
    assert np.array_equal(got[np.argsort(got[:, 0])], truth[np.argsort(truth[:, 0])])

    # an ambiguous duplicate: b gets a second near copy of a[k] -> the ratio test drops a[k], nothing else
    k = 7
    b_dup = np.vstack([b, np.clip(a[k].astype(int) + rng.integers(-2, 3, 128), 0, 255).astype(np.uint8)])
    got = match(a, b_dup)
    assert k not in got[:, 0] and len(got) == n - 1

    # a one-way best match: z is nearest to b[j] (clear ratio), but b[j] is nearer to a[perm[j]]
    j = 11
    z = np.clip(0.75 * a[perm[j]] + 0.25 * rng.integers(0, 200, 128), 0, 255).astype(np.uint8)
    a_z = np.vstack([a, z])
    rz, rb = root_sift(z[None]), root_sift(b)
    dz = np.sort(np.linalg.norm(rb - rz, axis=1))
    assert np.argmin(np.linalg.norm(rb - rz, axis=1)) == j and dz[0] < RATIO * dz[1]   # passes the ratio test
    got = match(a_z, b)
    assert n not in got[:, 0]                                   # the mutual check removes it
    assert [perm[j], j] in got.tolist() and len(got) == n


def test_equals_a_brute_force_oracle_on_real_descriptors():
    _, d_l = extract(textured(seed=1))
    _, d_r = extract(cv2.GaussianBlur(textured(seed=1), (0, 0), 1.2)[::-1].copy())   # flipped: hard, few matches
    _, d_s = extract(cv2.resize(textured(seed=1), None, fx=0.8, fy=0.8, interpolation=cv2.INTER_AREA))
    for other in (d_r, d_s):
        for ratio in (0.7, RATIO, 0.9):
            got = match(d_l, other, ratio)
            want = oracle(d_l, other, ratio)
            assert np.array_equal(got, want), (ratio, len(got), len(want))


def test_too_few_descriptors_give_no_match():
    d = np.zeros((1, 128), np.uint8)
    assert match(d, np.ones((5, 128), np.uint8)).shape == (0, 2)
    assert match(np.zeros((0, 128), np.uint8), d).shape == (0, 2)


def test_only_extract_creates_sift_and_nothing_else_matches():
    hits = {}
    for path in MRI3D.rglob("*.py"):
        text = path.read_text()
        for name in ("SIFT_create", "BFMatcher", "FlannBasedMatcher", "knnMatch", "DescriptorMatcher"):
            if re.search(rf"\b{name}\b", text):
                hits.setdefault(name, []).append(path.relative_to(MRI3D).as_posix())
    assert hits == {"SIFT_create": ["vision/features.py"]}


# ---------- tie points from the stored features ----------------------------------------------------

@pytest.fixture(scope="module")
def no_features_db(tmp_path_factory):
    path = tmp_path_factory.mktemp("karlsruhe_nofeat") / "k.sqlite"
    with Store(path) as store:
        assert ingest(store, load_manifest(KARLSRUHE_MANIFEST), features=False).stored == 10
    return path


def test_tie_points_use_the_stored_features(karlsruhe_db, no_features_db, monkeypatch):
    with Store(karlsruhe_db, create=False) as store:
        assert store.get_features(1) is not None
        def refuse(*_):
            raise AssertionError("extracted although features are stored")
        with monkeypatch.context() as m:
            m.setattr(tie_points, "extract", refuse)
            stored = [tie_points.pair_tie_points(store, pid) for pid in (1, 6)]
    with Store(no_features_db, create=False) as store:
        assert store.get_features(1) is None
        again = [tie_points.pair_tie_points(store, pid) for pid in (1, 6)]
    for s, a in zip(stored, again):
        assert len(s.y_parallax_px) > 500 and s.outliers == a.outliers
        assert np.array_equal(s.uv_left_px, a.uv_left_px) and np.array_equal(s.uv_right_px, a.uv_right_px)
        assert np.array_equal(s.y_parallax_px, a.y_parallax_px)


def test_tie_points_are_stored_keypoints_matched_by_the_one_matcher(karlsruhe_db):
    with Store(karlsruhe_db, create=False) as store:
        pair = store.get_pair(2)
        kp_l, d_l = store.get_features(pair["left_image_id"])
        _, d_r = store.get_features(pair["right_image_id"])
        tp = tie_points.pair_tie_points(store, 2)
    pairs = match(d_l, d_r)
    assert len(tp.uv_left_px) + tp.outliers == len(pairs)
    left = {tuple(p) for p in kp_l[pairs[:, 0]].astype(float).tolist()}
    assert {tuple(p) for p in tp.uv_left_px.tolist()} <= left
