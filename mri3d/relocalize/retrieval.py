"""Image retrieval for relocalisation: VLAD over RootSIFT, searched with FAISS.

VLAD (Jegou et al. 2010, with the intra-normalisation of Arandjelovic & Zisserman 2013):
each RootSIFT descriptor (unit L2) is assigned to its nearest of k vocabulary centres;
the residuals are summed per centre, each centre's sum is L2-normalised
(intra-normalisation), then the signed square root and a global L2 normalisation give a
unit vector of k x 128 floats; images are compared by the inner product (cosine).

The vocabulary (k = 64 centres, ``mri3d/data/vlad_k64.npy``) ships with the package so a
pair's vector can be computed when it is ingested; ``bench/train_vocabulary.py`` trains it
(faiss k-means, fixed seed) on the bundled Karlsruhe and Middlebury images. Its name is
stored with each vector, so vectors of another vocabulary are never mixed.

``RetrievalIndex`` holds every stored vector in a FAISS ``IndexIDMap2(IndexFlatIP)``
keyed by image id (exact search; 32 KB per image) and is cached per database until rows
are added.
"""

from __future__ import annotations

import threading
from functools import lru_cache
from pathlib import Path

import faiss
import numpy as np

from mri3d.vision.features import root_sift

VOCABULARY_NAME = "vlad_k64"
VOCABULARY_PATH = Path(__file__).resolve().parents[1] / "data" / f"{VOCABULARY_NAME}.npy"


@lru_cache(maxsize=1)
def vocabulary() -> np.ndarray:
    """(k, 128) float32 centres in RootSIFT space."""
    return np.load(VOCABULARY_PATH).astype(np.float32)


def train_vocabulary(descriptors: np.ndarray, k: int = 64, seed: int = 1, iterations: int = 25) -> np.ndarray:
    """(k, 128) float32 k-means centres of SIFT descriptors (uint8 or float), in RootSIFT space."""
    x = np.ascontiguousarray(root_sift(descriptors))
    km = faiss.Kmeans(x.shape[1], int(k), niter=int(iterations), seed=int(seed), verbose=False)
    km.train(x)
    return km.centroids.astype(np.float32)


def vlad(descriptors: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
    """(k * 128,) float32 unit VLAD vector of SIFT descriptors (N, 128); zeros when N == 0."""
    C = vocabulary() if centres is None else np.asarray(centres, np.float32)
    out = np.zeros(C.shape, np.float32)
    if len(descriptors):
        x = root_sift(descriptors)
        d2 = (x * x).sum(1)[:, None] - 2.0 * x @ C.T + (C * C).sum(1)[None]
        nearest = np.argmin(d2, axis=1)
        np.add.at(out, nearest, x - C[nearest])
        norms = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, norms, out=np.zeros_like(out), where=norms > 0)
    v = np.sign(out) * np.sqrt(np.abs(out))
    v = v.ravel()
    norm = float(np.linalg.norm(v))
    return (v / norm if norm > 0 else v).astype(np.float32)


class RetrievalIndex:
    """Exact inner-product search over the stored VLAD vectors, by image id."""

    def __init__(self, image_ids: np.ndarray, vectors: np.ndarray):
        dim = vectors.shape[1] if len(vectors) else vocabulary().size
        self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))
        if len(image_ids):
            self.index.add_with_ids(np.ascontiguousarray(vectors, np.float32), np.asarray(image_ids, np.int64))
        self.size = int(len(image_ids))

    def search(self, vector: np.ndarray, k: int, allowed_ids=None) -> list[tuple[int, float]]:
        """Up to k (image id, cosine) best first; only ``allowed_ids`` when given."""
        if self.size == 0:
            return []
        params = None
        if allowed_ids is not None:
            allowed = np.asarray(list(allowed_ids), np.int64)
            if not len(allowed):
                return []
            params = faiss.SearchParameters(sel=faiss.IDSelectorBatch(allowed))
        q = np.ascontiguousarray(np.asarray(vector, np.float32).reshape(1, -1))
        scores, ids = self.index.search(q, min(int(k), self.size), params=params)
        return [(int(i), float(s)) for i, s in zip(ids[0], scores[0]) if i >= 0]

    def memory_bytes(self) -> int:
        return int(self.size * self.index.d * 4 + self.size * 8)


_cache: dict[str, tuple[tuple, RetrievalIndex]] = {}
_lock = threading.Lock()


def index_for(store) -> RetrievalIndex:
    """The database's retrieval index, rebuilt only when vectors were added or removed."""
    key = store.location  # the SQLite file or the PostgreSQL URL: one index per database and process
    gen = store.retrieval_generation()
    with _lock:
        hit = _cache.get(key)
        if hit is not None and hit[0] == gen:
            return hit[1]
    ids, vecs = store.retrieval_vectors(VOCABULARY_NAME)
    index = RetrievalIndex(ids, vecs)
    with _lock:
        _cache[key] = (gen, index)
    return index
