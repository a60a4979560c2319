"""Stored local features of an image: keypoints (float32 little-endian, N x 2, full-resolution raw pixels)
and SIFT descriptors (uint8, N x 128) as BLOBs. Private to ``mri3d.db``: the rest of mri3d calls the
methods of ``Store`` and of its ``Transaction`` (``with store.write() as tx``), which call these."""

from __future__ import annotations

import numpy as np
from sqlite_utils import Database

from mri3d.db.common import DatabaseError
from mri3d.db.landmarks import images_missing

_KP = np.dtype("<f4")


def put_features(db: Database, image_id: int, kp: np.ndarray, desc: np.ndarray, max_side_px: int = 0) -> None:
    """Store (replace) the features of one image."""
    kp = np.ascontiguousarray(np.asarray(kp, _KP).reshape(-1, 2))
    desc = np.ascontiguousarray(np.asarray(desc, np.uint8).reshape(-1, 128))
    if len(kp) != len(desc):
        raise DatabaseError(f"image {image_id}: {len(kp)} keypoints but {len(desc)} descriptors")
    db["feature"].upsert({"image_id": int(image_id), "count": len(kp), "keypoints": kp.tobytes(),
                          "descriptors": desc.tobytes(), "max_side_px": int(max_side_px)}, pk="image_id")


def get_features(db: Database, image_id: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(keypoints (N, 2) float32, descriptors (N, 128) uint8) of one image, or None when none are stored."""
    rows = list(db.query("SELECT count, keypoints, descriptors FROM feature WHERE image_id = ?", [int(image_id)]))
    if not rows:
        return None
    n = rows[0]["count"]
    kp = np.frombuffer(rows[0]["keypoints"], _KP).reshape(n, 2).astype(np.float32)
    desc = np.frombuffer(rows[0]["descriptors"], np.uint8).reshape(n, 128).copy()
    return kp, desc


def images_without_features(db: Database) -> list[int]:
    """Ids of the stored images that have no feature row yet, ascending."""
    return images_missing(db, "feature")


def images_with_features_among(db: Database, image_ids) -> list[int]:
    """Those of ``image_ids`` that have a feature row."""
    ids = [int(i) for i in image_ids]
    if not ids:
        return []
    return [r["image_id"] for r in db.query(
        f"SELECT image_id FROM feature WHERE image_id IN ({','.join('?' * len(ids))})", ids)]
