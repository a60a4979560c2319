"""What relocalisation needs of every stored image: features, 3D landmarks, a retrieval vector.

Ingest calls :func:`prepare` before a pair's transaction (the slow part: SIFT, matching,
triangulation, VLAD; no database access) and :func:`write_pair` / :func:`write_single`
inside it, so an image is stored with its features, landmarks and vector or not at all.
:func:`index_images` (``mri3d index``) brings an older database up to date, one pair or
image per transaction, with a progress bar.

Pairs get their landmarks from the stereo partner; an image without a partner (photo
sets) from up to ``NEIGHBOURS`` already-stored posed images of the same project within
``NEIGHBOUR_RADIUS_M`` whose optical axes differ by less than ``NEIGHBOUR_ANGLE_DEG``
(the partners' landmark rows are extended in the same transaction).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from sqlite_utils import Database
from tqdm import tqdm

from mri3d.db import features as feature_rows
from mri3d.db import landmarks as landmark_rows
from mri3d.db import records
from mri3d.db.store import Store
from mri3d.frames.geodesy import near_box
from mri3d.relocalize.landmarks import LandmarkSet, TwoViewLandmarks, View, two_view_landmarks
from mri3d.relocalize.retrieval import VOCABULARY_NAME, vlad
from mri3d.vision.features import MAX_FEATURES, MAX_SIDE_PX, extract

NEIGHBOURS = 4
NEIGHBOUR_RADIUS_M = 60.0
NEIGHBOUR_ANGLE_DEG = 60.0
_pool = ThreadPoolExecutor(max_workers=2)   # OpenCV's SIFT releases the GIL: both images of a pair at once


@dataclass
class Prepared:
    """An image's features and retrieval vector, computed before its transaction."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    vector: np.ndarray
    view: View


def _gray(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError("the image cannot be decoded")
    return img


def prepare_one(gray: np.ndarray, view: View) -> Prepared:
    kp, desc = extract(gray, MAX_SIDE_PX, MAX_FEATURES)
    return Prepared(kp, desc, vlad(desc), view)


def prepare(images: dict[str, tuple[bytes, View]], pair: tuple[str, str] | None = None) -> dict:
    """{name: Prepared} for {name: (file bytes, view)}, the images in parallel; with ``pair`` (left, right
    names) also the pair's stereo landmarks under the key "stereo" (no database access: before the
    transaction)."""
    futures = {name: _pool.submit(lambda d, v: prepare_one(_gray(d), v), data, view)
               for name, (data, view) in images.items()}
    out = {name: f.result() for name, f in futures.items()}
    if pair is not None:
        left, right = out[pair[0]], out[pair[1]]
        out["stereo"] = two_view_landmarks(left.view, right.view, (left.keypoints, left.descriptors),
                                           (right.keypoints, right.descriptors), MAX_SIDE_PX)
    return out


def _write_image(db: Database, image_id: int, p: Prepared) -> None:
    feature_rows.put_features(db, image_id, p.keypoints, p.descriptors, MAX_SIDE_PX)
    landmark_rows.put_vector(db, image_id, VOCABULARY_NAME, p.vector)


def write_pair(db: Database, left_id: int, right_id: int, left: Prepared, right: Prepared,
               found: TwoViewLandmarks) -> int:
    """Features, vectors and stereo landmarks of a freshly stored pair; the number of landmarks."""
    _write_image(db, left_id, left)
    _write_image(db, right_id, right)
    landmark_rows.put_landmarks(db, left_id, found.index_a, found.xyz_enu, found.covariance)
    landmark_rows.put_landmarks(db, right_id, found.index_b, found.xyz_enu, found.covariance)
    return len(found.xyz_enu)


def _view_of(row: dict) -> View:
    return View(np.array(row["K"]), np.array(row["dist"]), np.array(row["T_enu_from_cam"]),
                (row["width_px"], row["height_px"]))


def neighbours(db: Database, image_id: int, view: View, project_id: int) -> list[tuple[int, dict]]:
    """(id, image record) of up to NEIGHBOURS stored posed images with features near ``view`` (see the module
    docstring), nearest first."""
    row = records.get_image(db, image_id)
    box = near_box(row["lat_deg"], row["lon_deg"], NEIGHBOUR_RADIUS_M)
    c, axis = view.T_enu_from_cam[:3, 3], view.T_enu_from_cam[:3, 2]
    found = []
    for cand in records.image_ids(db, bbox=box):
        if cand["id"] == image_id:
            continue
        other = records.get_image(db, cand["id"])
        if other is None or other["project_id"] != project_id:
            continue
        T_enu_from_other = np.array(other["T_enu_from_cam"])
        d = float(np.linalg.norm(T_enu_from_other[:3, 3] - c))
        angle = np.degrees(np.arccos(np.clip(T_enu_from_other[:3, 2] @ axis, -1, 1)))
        if d <= NEIGHBOUR_RADIUS_M and angle <= NEIGHBOUR_ANGLE_DEG and d > 1e-6:
            found.append((d, cand["id"], other))
    with_features = set(feature_rows.images_with_features_among(db, [i for _, i, _ in found]))
    return [(i, other) for _, i, other in sorted(found, key=lambda f: (f[0], f[1])) if i in with_features][:NEIGHBOURS]


def write_single(db: Database, image_id: int, p: Prepared, project_id: int) -> int:
    """Features, vector and landmarks (with its neighbours) of a freshly stored single image."""
    _write_image(db, image_id, p)
    return link_neighbours(db, image_id, p.view, (p.keypoints, p.descriptors), project_id)


def link_neighbours(db: Database, image_id: int, view: View, feats, project_id: int) -> int:
    lm = LandmarkSet()
    lm.load(image_id, landmark_rows.get_landmarks(db, image_id))
    touched = [image_id]
    for other, other_row in neighbours(db, image_id, view, project_id):
        lm.load(other, landmark_rows.get_landmarks(db, other))
        found = two_view_landmarks(view, _view_of(other_row), feats, feature_rows.get_features(db, other), MAX_SIDE_PX)
        lm.add_pairing(image_id, other, found)
        touched.append(other)
    for i in touched:
        landmark_rows.put_landmarks(db, i, *lm.arrays(i))
    return len(lm.arrays(image_id)[0])


def index_images(store: Store, progress: bool = False) -> dict:
    """Add features, vectors and landmarks to every stored image that lacks them; counts of what was done."""
    db = store.db
    done = {"features": 0, "landmarks": 0, "vectors": 0}
    todo = landmark_rows.images_missing(db, "landmark")
    todo_vec = set(landmark_rows.images_missing(db, "retrieval"))
    todo_feat = set(landmark_rows.images_missing(db, "feature"))
    ids = sorted(set(todo) | todo_vec | todo_feat)
    for image_id in tqdm(ids, desc="index", unit="image", disable=not progress):
        row = records.get_image(db, image_id)
        view = _view_of(row)
        feats, vector = feature_rows.get_features(db, image_id), None
        with store.write() as w:
            if feats is None:
                p = _prepare_stored(store, row)
                feature_rows.put_features(w, image_id, p.keypoints, p.descriptors, MAX_SIDE_PX)
                feats, vector, done["features"] = (p.keypoints, p.descriptors), p.vector, done["features"] + 1
            if image_id in todo_vec:
                landmark_rows.put_vector(w, image_id, VOCABULARY_NAME, vlad(feats[1]) if vector is None else vector)
                done["vectors"] += 1
            if image_id in todo and landmark_rows.get_landmarks(w, image_id) is None:
                done["landmarks"] += 1
                partner = _pair_partner(w, image_id)
                if partner is None:
                    link_neighbours(w, image_id, view, feats, row["project_id"])
                else:
                    _link_partner(store, w, image_id, view, feats, partner)
    return done


def _prepare_stored(store: Store, row: dict) -> Prepared:
    """Features and vector of a stored image, read from the image store."""
    with open(store.blob_path(row["blob_sha256"], _suffix(row)), "rb") as fh:
        return prepare_one(_gray(fh.read()), _view_of(row))


def _link_partner(store: Store, db: Database, image_id: int, view: View, feats, partner: int) -> None:
    """Stereo landmarks of an image with its pair partner (whose features are added when missing)."""
    partner_row = records.get_image(db, partner)
    other = feature_rows.get_features(db, partner)
    if other is None:
        q = _prepare_stored(store, partner_row)
        _write_image(db, partner, q)
        other = (q.keypoints, q.descriptors)
    found = two_view_landmarks(view, _view_of(partner_row), feats, other, MAX_SIDE_PX)
    landmark_rows.put_landmarks(db, image_id, found.index_a, found.xyz_enu, found.covariance)
    landmark_rows.put_landmarks(db, partner, found.index_b, found.xyz_enu, found.covariance)


def _pair_partner(db: Database, image_id: int) -> int | None:
    row = next(iter(db.query("SELECT left_image_id, right_image_id FROM pair WHERE left_image_id = ? "
                             "OR right_image_id = ?", [image_id, image_id])), None)
    if row is None:
        return None
    return row["right_image_id"] if row["left_image_id"] == image_id else row["left_image_id"]


def _suffix(row: dict) -> str:
    from mri3d.db.store import SUFFIXES
    return SUFFIXES[row["media_type"]]
