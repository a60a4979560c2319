"""How arrays and JSON columns are packed into rows, the same for SQLite and PostgreSQL.

Features: keypoints (N, 2) little-endian float32 and descriptors (N, 128) uint8.
Landmarks: keypoint indices (N,) uint32, points (N, 3) float64 ENU metres, covariances (N, 3, 3) m^2 kept as
their 6 upper-triangle entries in float32. Retrieval vectors: float32. The image rows' matrices (poses,
intrinsics, covariances) are JSON text.
"""

from __future__ import annotations

import json

import numpy as np

from mri3d.db.common import DatabaseError

KEYPOINT_DTYPE = np.dtype("<f4")
UPPER = np.triu_indices(3)
IMAGE_JSON_COLUMNS = ("T_enu_from_cam", "pose_covariance", "K", "dist", "T_imu_from_cam")


def decode_image_row(row: dict) -> dict:
    """An image row with its JSON columns (:data:`IMAGE_JSON_COLUMNS`) parsed."""
    return {k: (json.loads(v) if k in IMAGE_JSON_COLUMNS and v is not None else v) for k, v in row.items()}


def feature_row(image_id: int, kp, desc, max_side_px: int = 0) -> dict:
    """The ``feature`` row of one image's keypoints (N, 2) and descriptors (N, 128); DatabaseError if N differ."""
    kp = np.ascontiguousarray(np.asarray(kp, KEYPOINT_DTYPE).reshape(-1, 2))
    desc = np.ascontiguousarray(np.asarray(desc, np.uint8).reshape(-1, 128))
    if len(kp) != len(desc):
        raise DatabaseError(f"image {image_id}: {len(kp)} keypoints but {len(desc)} descriptors")
    return {"image_id": int(image_id), "count": len(kp), "keypoints": kp.tobytes(),
            "descriptors": desc.tobytes(), "max_side_px": int(max_side_px)}


def features_from_row(row: dict) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints (N, 2) float32, descriptors (N, 128) uint8) of a ``feature`` row (count, keypoints, descriptors)."""
    n = row["count"]
    kp = np.frombuffer(row["keypoints"], KEYPOINT_DTYPE).reshape(n, 2).astype(np.float32)
    desc = np.frombuffer(row["descriptors"], np.uint8).reshape(n, 128).copy()
    return kp, desc


def landmark_row(image_id: int, keypoint_index, xyz_enu, covariance) -> dict:
    """The ``landmark`` row of one image: indices (N,), points (N, 3) ENU m, covariances (N, 3, 3) m^2."""
    idx = np.ascontiguousarray(np.asarray(keypoint_index, "<u4").ravel())
    xyz = np.ascontiguousarray(np.asarray(xyz_enu, "<f8").reshape(-1, 3))
    cov = np.asarray(covariance, float).reshape(-1, 3, 3)
    if not (len(idx) == len(xyz) == len(cov)):
        raise DatabaseError(f"image {image_id}: {len(idx)} indices, {len(xyz)} points, {len(cov)} covariances")
    packed = np.ascontiguousarray(cov[:, UPPER[0], UPPER[1]].astype("<f4"))
    return {"image_id": int(image_id), "count": len(idx), "keypoint_index": idx.tobytes(),
            "xyz_enu": xyz.tobytes(), "covariance": packed.tobytes()}


def landmarks_from_row(row: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(keypoint indices (N,) int64, points (N, 3) float64 ENU m, covariances (N, 3, 3) m^2) of a ``landmark`` row."""
    n = row["count"]
    idx = np.frombuffer(row["keypoint_index"], "<u4").astype(np.int64)
    xyz = np.frombuffer(row["xyz_enu"], "<f8").reshape(n, 3).copy()
    packed = np.frombuffer(row["covariance"], "<f4").reshape(n, 6).astype(float)
    cov = np.zeros((n, 3, 3))
    cov[:, UPPER[0], UPPER[1]] = packed
    cov[:, UPPER[1], UPPER[0]] = packed
    return idx, xyz, cov


def vector_row(image_id: int, vocabulary: str, vector) -> dict:
    """The ``retrieval`` row of one image's vector (float32)."""
    v = np.ascontiguousarray(np.asarray(vector, "<f4").ravel())
    return {"image_id": int(image_id), "vocabulary": vocabulary, "dim": len(v), "vector": v.tobytes()}


def vectors_from_rows(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(image ids (M,) int64, vectors (M, dim) float32) of ``retrieval`` rows (empty: shapes (0,), (0, 0))."""
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, 0), np.float32)
    return (np.array([r["image_id"] for r in rows], np.int64),
            np.stack([np.frombuffer(r["vector"], "<f4") for r in rows]))
