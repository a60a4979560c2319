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
from tqdm import tqdm

from mri3d.db.store import Store, Transaction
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


def _write_image(tx: Transaction, image_id: int, p: Prepared) -> None:
    tx.put_features(image_id, p.keypoints, p.descriptors, MAX_SIDE_PX)
    tx.put_vector(image_id, VOCABULARY_NAME, p.vector)


def write_pair(tx: Transaction, left_id: int, right_id: int, left: Prepared, right: Prepared,
               found: TwoViewLandmarks) -> int:
    """Features, vectors and stereo landmarks of a freshly stored pair; the number of landmarks."""
    _write_image(tx, left_id, left)
    _write_image(tx, right_id, right)
    tx.put_landmarks(left_id, found.index_a, found.xyz_enu, found.covariance)
    tx.put_landmarks(right_id, found.index_b, found.xyz_enu, found.covariance)
    return len(found.xyz_enu)


def _view_of(row: dict) -> View:
    return View(np.array(row["K"]), np.array(row["dist"]), np.array(row["T_enu_from_cam"]),
                (row["width_px"], row["height_px"]))


def neighbours(reads: Store | Transaction, image_id: int, view: View, project_id: int) -> list[tuple[int, dict]]:
    """(id, image record) of up to NEIGHBOURS stored posed images with features near ``view`` (see the module
    docstring), nearest first."""
    row = reads.get_image(image_id)
    box = near_box(row["lat_deg"], row["lon_deg"], NEIGHBOUR_RADIUS_M)
    c, axis = view.T_enu_from_cam[:3, 3], view.T_enu_from_cam[:3, 2]
    found = []
    for cand in reads.image_ids(bbox=box):
        if cand["id"] == image_id:
            continue
        other = reads.get_image(cand["id"])
        if other is None or other["project_id"] != project_id:
            continue
        T_enu_from_other = np.array(other["T_enu_from_cam"])
        d = float(np.linalg.norm(T_enu_from_other[:3, 3] - c))
        angle = np.degrees(np.arccos(np.clip(T_enu_from_other[:3, 2] @ axis, -1, 1)))
        if d <= NEIGHBOUR_RADIUS_M and angle <= NEIGHBOUR_ANGLE_DEG and d > 1e-6:
            found.append((d, cand["id"], other))
    with_features = set(reads.images_with_features_among([i for _, i, _ in found]))
    return [(i, other) for _, i, other in sorted(found, key=lambda f: (f[0], f[1])) if i in with_features][:NEIGHBOURS]


def write_single(tx: Transaction, image_id: int, p: Prepared, project_id: int) -> int:
    """Features, vector and landmarks (with its neighbours) of a freshly stored single image."""
    _write_image(tx, image_id, p)
    return link_neighbours(tx, image_id, p.view, (p.keypoints, p.descriptors), project_id)


def link_neighbours(tx: Transaction, image_id: int, view: View, feats, project_id: int) -> int:
    lm = LandmarkSet()
    lm.load(image_id, tx.get_landmarks(image_id))
    touched = [image_id]
    for other, other_row in neighbours(tx, image_id, view, project_id):
        lm.load(other, tx.get_landmarks(other))
        found = two_view_landmarks(view, _view_of(other_row), feats, tx.get_features(other), MAX_SIDE_PX)
        lm.add_pairing(image_id, other, found)
        touched.append(other)
    for i in touched:
        tx.put_landmarks(i, *lm.arrays(i))
    return len(lm.arrays(image_id)[0])


def index_images(store: Store, progress: bool = False) -> dict:
    """Add features, vectors and landmarks to every stored image that lacks them; counts of what was done."""
    done = {"features": 0, "landmarks": 0, "vectors": 0}
    todo = store.images_missing("landmark")
    todo_vec = set(store.images_missing("retrieval"))
    todo_feat = set(store.images_missing("feature"))
    ids = sorted(set(todo) | todo_vec | todo_feat)
    for image_id in tqdm(ids, desc="index", unit="image", disable=not progress):
        row = store.get_image(image_id)
        view = _view_of(row)
        feats, vector = store.get_features(image_id), None
        with store.write() as tx:
            if feats is None:
                p = _prepare_stored(store, row)
                tx.put_features(image_id, p.keypoints, p.descriptors, MAX_SIDE_PX)
                feats, vector, done["features"] = (p.keypoints, p.descriptors), p.vector, done["features"] + 1
            if image_id in todo_vec:
                tx.put_vector(image_id, VOCABULARY_NAME, vlad(feats[1]) if vector is None else vector)
                done["vectors"] += 1
            if image_id in todo and tx.get_landmarks(image_id) is None:
                done["landmarks"] += 1
                partner = _pair_partner(tx, image_id)
                if partner is None:
                    link_neighbours(tx, image_id, view, feats, row["project_id"])
                else:
                    _link_partner(store, tx, image_id, view, feats, partner)
    return done


def _prepare_stored(store: Store, row: dict) -> Prepared:
    """Features and vector of a stored image, read from the image store."""
    with open(store.blob_path(row["blob_sha256"], _suffix(row)), "rb") as fh:
        return prepare_one(_gray(fh.read()), _view_of(row))


def _link_partner(store: Store, tx: Transaction, image_id: int, view: View, feats, partner: int) -> None:
    """Stereo landmarks of an image with its pair partner (whose features are added when missing)."""
    partner_row = tx.get_image(partner)
    other = tx.get_features(partner)
    if other is None:
        q = _prepare_stored(store, partner_row)
        _write_image(tx, partner, q)
        other = (q.keypoints, q.descriptors)
    found = two_view_landmarks(view, _view_of(partner_row), feats, other, MAX_SIDE_PX)
    tx.put_landmarks(image_id, found.index_a, found.xyz_enu, found.covariance)
    tx.put_landmarks(partner, found.index_b, found.xyz_enu, found.covariance)


def _pair_partner(reads: Store | Transaction, image_id: int) -> int | None:
    row = reads.pair_of_image(image_id)
    if row is None:
        return None
    return row["right_image_id"] if row["left_image_id"] == image_id else row["left_image_id"]


def _suffix(row: dict) -> str:
    from mri3d.db.store import SUFFIXES
    return SUFFIXES[row["media_type"]]
