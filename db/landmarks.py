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

from mri3d.db.common import DatabaseError

_UPPER = np.triu_indices(3)


def put_landmarks(db: Database, image_id: int, keypoint_index, xyz_enu, covariance) -> None:
    """Store (replace) the landmarks of one image: indices (N,), points (N, 3), covariances (N, 3, 3)."""
    idx = np.ascontiguousarray(np.asarray(keypoint_index, "<u4").ravel())
    xyz = np.ascontiguousarray(np.asarray(xyz_enu, "<f8").reshape(-1, 3))
    cov = np.asarray(covariance, float).reshape(-1, 3, 3)
    if not (len(idx) == len(xyz) == len(cov)):
        raise DatabaseError(f"image {image_id}: {len(idx)} indices, {len(xyz)} points, {len(cov)} covariances")
    packed = np.ascontiguousarray(cov[:, _UPPER[0], _UPPER[1]].astype("<f4"))
    db["landmark"].upsert({"image_id": int(image_id), "count": len(idx), "keypoint_index": idx.tobytes(),
                           "xyz_enu": xyz.tobytes(), "covariance": packed.tobytes()}, pk="image_id")


def get_landmarks(db: Database, image_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(keypoint indices (N,) int64, points (N, 3) float64 ENU m, covariances (N, 3, 3) m^2), or None."""
    rows = list(db.query("SELECT count, keypoint_index, xyz_enu, covariance FROM landmark WHERE image_id = ?",
                         [int(image_id)]))
    if not rows:
        return None
    n = rows[0]["count"]
    idx = np.frombuffer(rows[0]["keypoint_index"], "<u4").astype(np.int64)
    xyz = np.frombuffer(rows[0]["xyz_enu"], "<f8").reshape(n, 3).copy()
    packed = np.frombuffer(rows[0]["covariance"], "<f4").reshape(n, 6).astype(float)
    cov = np.zeros((n, 3, 3))
    cov[:, _UPPER[0], _UPPER[1]] = packed
    cov[:, _UPPER[1], _UPPER[0]] = packed
    return idx, xyz, cov


def put_vector(db: Database, image_id: int, vocabulary: str, vector) -> None:
    v = np.ascontiguousarray(np.asarray(vector, "<f4").ravel())
    db["retrieval"].upsert({"image_id": int(image_id), "vocabulary": vocabulary, "dim": len(v),
                            "vector": v.tobytes()}, pk="image_id")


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
    rows = list(db.query(sql + " ORDER BY image_id", args))
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
    ids = np.array([r["image_id"] for r in rows], np.int64)
    return ids, np.stack([np.frombuffer(r["vector"], "<f4") for r in rows])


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
