"""Stored local features of an image: keypoints (float32 little-endian, N x 2, full-resolution raw pixels)
and SIFT descriptors (uint8, N x 128) as BLOBs. Private to ``mri3d.db``: the rest of mri3d calls the
methods of ``Store`` and of its ``Transaction`` (``with store.write() as tx``), which call these."""

from __future__ import annotations

import numpy as np
from sqlite_utils import Database

from mri3d.db.landmarks import images_missing
from mri3d.db.packing import feature_row, features_from_row


def put_features(db: Database, image_id: int, kp: np.ndarray, desc: np.ndarray, max_side_px: int = 0) -> None:
    """Store (replace) the features of one image."""
    db["feature"].upsert(feature_row(image_id, kp, desc, max_side_px), pk="image_id")


def get_features(db: Database, image_id: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(keypoints (N, 2) float32, descriptors (N, 128) uint8) of one image, or None when none are stored."""
    rows = list(db.query("SELECT count, keypoints, descriptors FROM feature WHERE image_id = ?", [int(image_id)]))
    return features_from_row(rows[0]) if rows else None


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
