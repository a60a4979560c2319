"""Stored 3D landmarks of an image and its global retrieval descriptor, as BLOBs; writes go inside
``Store.write()``.

A landmark row holds, for the image's keypoints that were triangulated, their index into the
image's ``feature`` row (uint32), the point in the project's ENU frame (float64, N x 3, metres) and
its image-noise covariance (float32, N x 6: ee, en, eu, nn, nu, uu in m^2). A retrieval row holds
one float32 vector (VLAD, see mri3d.relocalize.retrieval) and the vocabulary's name.

Private to ``mri3d.db``: the rest of mri3d calls the methods of ``Store`` and of its ``Transaction``.
"""

from __future__ import annotations

import numpy as np
from sqlite_utils import Database

from mri3d.db.packing import landmark_row, landmarks_from_row, vector_row, vectors_from_rows


def put_landmarks(db: Database, image_id: int, keypoint_index, xyz_enu, covariance) -> None:
    """Store (replace) the landmarks of one image: indices (N,), points (N, 3), covariances (N, 3, 3)."""
    db["landmark"].upsert(landmark_row(image_id, keypoint_index, xyz_enu, covariance), pk="image_id")


def get_landmarks(db: Database, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(keypoint indices (N,) int64, points (N, 3) float64 ENU m, covariances (N, 3, 3) m^2), or None."""
    rows = list(db.query("SELECT count, keypoint_index, xyz_enu, covariance FROM landmark WHERE image_id = ?",
                         [int(image_id)]))
    return landmarks_from_row(rows[0]) if rows else None


def put_vector(db: Database, image_id: int, vocabulary: str, vector) -> None:
    db["retrieval"].upsert(vector_row(image_id, vocabulary, vector), pk="image_id")


def vectors(db: Database, vocabulary: str, image_ids=None) -> tuple[np.ndarray, np.ndarray]:
    """(image ids (M,) int64, vectors (M, D) float32) stored with ``vocabulary``, ascending ids."""
    sql = "SELECT image_id, dim, vector FROM retrieval WHERE vocabulary = ?"
    args: list = [vocabulary]
    if image_ids is not None:
        ids = [int(i) for i in image_ids]
        if not ids:
            return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
        sql += f" AND image_id IN ({','.join('?' * len(ids))})"
        args += ids
    return vectors_from_rows(list(db.query(sql + " ORDER BY image_id", args)))


def vector_ids(db: Database, vocabulary: str) -> np.ndarray:
    """Ids (M,) int64 of the images with a vector of ``vocabulary``, ascending."""
    return np.array([r["image_id"] for r in db.query(
        "SELECT image_id FROM retrieval WHERE vocabulary = ? ORDER BY image_id", [vocabulary])], np.int64)


def generation(db: Database) -> tuple:
    """Changes whenever retrieval rows are added or removed (for caches)."""
    row = next(iter(db.query("SELECT count(*) AS n, max(image_id) AS m, total(dim) AS d FROM retrieval")))
    return row["n"], row["m"], row["d"]


def images_missing(db: Database, table: str) -> list[int]:
    """Ids of stored images without a row in ``table`` ('feature', 'landmark' or 'retrieval'), ascending."""
    if table not in ("feature", "landmark", "retrieval"):
        raise ValueError(table)
    return [r["id"] for r in db.query(
        f"SELECT image.id FROM image LEFT JOIN {table} ON {table}.image_id = image.id "
        f"WHERE {table}.image_id IS NULL ORDER BY image.id")]
