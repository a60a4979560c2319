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

``RetrievalIndex`` holds every stored vector in a FAISS ``IndexIDMap2(IndexScalarQuantizer)`` keyed by
image id: each component as one byte, uniform over [-1, 1] (a unit vector's components cannot leave it, so
nothing is fitted or clipped), 8 KB per image instead of 32; the search is exhaustive over the codes, and a
score differs from the exact cosine by 0.002 rms (the quantisation's step 2/255 over sqrt(12), for a unit
query; 0.007 at most on the bundled Karlsruhe images, tests/relocalize/test_saved_index.py);
``python bench/retrieval_scale.py`` measures it against the exact float index at 100,000 distinct places.
It is cached per database until rows are added. It is also kept on disk beside the image files
(``<images_dir>/retrieval/``, written whole to a temporary name and renamed): a new process (a restarted
server, a command) reads it instead of decoding every vector from the database, adds the vectors stored
since, and rewrites it (a relocalisation request only adds them in memory). The saved codes are mapped
into memory, not copied (``faiss.IO_FLAG_MMAP_IFC``): 0.07 s instead of 0.9 s for the 820 MB of 100,000
images, and the workers of a server share one copy in the page cache; a mapped index is copied into the
process's own memory only when vectors are added to it. ``MRI3D_INDEX_MMAP=0`` reads it whole instead (an
image folder on NFS, where a file replaced on another machine can vanish from under a mapping). It is
rebuilt from the database when a vector it holds is gone, when its ids or first and last
vectors disagree with the database, or when it cannot be read. ``mri3d ingest`` and
``mri3d index`` bring it up to date when they finish.
"""

from __future__ import annotations

import hashlib
import json
import os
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


QUANTISER = "SQ8 uniform [-1, 1]"
"""What the saved index's codes are (its description says so; a copy with other codes is rebuilt)."""


def _codes(dim: int) -> faiss.IndexScalarQuantizer:
    """An empty inner-product index of one byte per component, uniform over [-1, 1] (see the module docstring)."""
    codes = faiss.IndexScalarQuantizer(int(dim), faiss.ScalarQuantizer.QT_8bit_uniform, faiss.METRIC_INNER_PRODUCT)
    codes.train(np.array([[-1.0] * dim, [1.0] * dim], np.float32))    # the range: the unit vector's bound
    return codes


MAP_VARIABLE = "MRI3D_INDEX_MMAP"
"""Set to 0 to read the saved index whole instead of mapping it (see the module docstring)."""


def maps_saved_copies() -> bool:
    """Whether saved indexes are mapped into memory (``MRI3D_INDEX_MMAP``, default 1)."""
    return os.environ.get(MAP_VARIABLE, "1").strip() not in ("0", "false", "no", "off")


class RetrievalIndex:
    """Exhaustive inner-product search over the stored VLAD vectors' one-byte codes, by image id."""

    def __init__(self, image_ids: np.ndarray, vectors: np.ndarray):
        dim = vectors.shape[1] if len(vectors) else vocabulary().size
        self.index = faiss.IndexIDMap2(_codes(dim))
        self.mapped = False
        self.add(image_ids, vectors)

    @classmethod
    def of(cls, read: faiss.IndexIDMap2, mapped: bool = False) -> RetrievalIndex:
        """The index around an existing FAISS ``IndexIDMap2`` (one read from disk); ``mapped``: its codes are
        a read-only mapping of the file (copied into memory before anything is added)."""
        index = cls.__new__(cls)
        index.index = read
        index.mapped = bool(mapped)
        return index

    @property
    def size(self) -> int:
        """Vectors held."""
        return int(self.index.ntotal)

    def ids(self) -> np.ndarray:
        """Image ids held, in the order they were added."""
        return faiss.vector_to_array(self.index.id_map)

    def add(self, image_ids: np.ndarray, vectors: np.ndarray) -> None:
        if len(image_ids):
            if self.mapped:  # a mapping cannot grow: this process's own copy first
                self.index, self.mapped = _own_copy(self.index), False
            self.index.add_with_ids(np.ascontiguousarray(vectors, np.float32), np.asarray(image_ids, np.int64))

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
        """Bytes of the codes and the ids."""
        return int(self.size * faiss.downcast_index(self.index.index).code_size + self.size * 8)

    def as_stored(self, vectors: np.ndarray) -> np.ndarray:
        """(n, d) float32: ``vectors`` as this index holds them (encoded and decoded), what ``reconstruct`` gives."""
        codes = faiss.downcast_index(self.index.index)
        return codes.sa_decode(codes.sa_encode(np.ascontiguousarray(vectors, np.float32)))


def _own_copy(read: faiss.IndexIDMap2) -> faiss.IndexIDMap2:
    """The same codes and ids in this process's memory (``faiss.clone_index`` keeps a mapping's views, and
    serialising 820 MB takes 5.6 s; this takes 1-2.5 s at 100,000 images)."""
    codes = faiss.downcast_index(read.index)
    copy = faiss.IndexIDMap2(_codes(read.d))
    faiss.downcast_index(copy.index).add_sa_codes(
        faiss.vector_to_array(codes.codes).reshape(int(read.ntotal), int(codes.code_size)))
    faiss.copy_array_to_vector(faiss.vector_to_array(read.id_map), copy.id_map)
    copy.ntotal = read.ntotal
    copy.construct_rev_map()
    return copy


_cache: dict[str, tuple[tuple, RetrievalIndex]] = {}
_lock = threading.Lock()
SAVED_FOLDER = "retrieval"


def index_for(store, save: bool = True) -> RetrievalIndex:
    """The database's retrieval index: cached per process until vectors are added or removed, read from its
    saved copy (and brought up to date) when this process has none. ``save``: also rewrite the saved copy when it
    was behind (commands, a server's start); a request passes False, so that a worker which meets new vectors
    adds them in memory and does not spend its answer's time writing the whole index (``mri3d ingest`` and
    ``mri3d index``, which stored them, update the saved copy)."""
    key = store.location  # the SQLite file or the PostgreSQL URL: one index per database and process
    gen = store.retrieval_generation()
    with _lock:
        hit = _cache.get(key)
        if hit is not None and hit[0] == gen:
            return hit[1]
    index = _saved_or_built(store, save)
    with _lock:
        _cache[key] = (gen, index)
    return index


def saved_paths(store) -> tuple[Path, Path]:
    """(FAISS index, its JSON description) kept beside the database's image files, named by the database's
    location too (two databases may share an image folder; servers of one database share one copy)."""
    folder = Path(store.images_dir) / SAVED_FOLDER
    name = f"{VOCABULARY_NAME}-{hashlib.sha256(str(store.location).encode()).hexdigest()[:16]}"
    return folder / f"{name}.faiss", folder / f"{name}.json"


def _digest(ids: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(ids, np.int64).tobytes()).hexdigest()


def _saved_or_built(store, save: bool) -> RetrievalIndex:
    ids = store.retrieval_ids(VOCABULARY_NAME)
    index = _read_saved(store, ids)
    if index is not None and index.size == len(ids):
        return index
    if index is None:
        index = RetrievalIndex(*store.retrieval_vectors(VOCABULARY_NAME))
    else:  # the saved one holds a subset of today's ids: add the others
        index.add(*store.retrieval_vectors(VOCABULARY_NAME, np.setdiff1d(ids, index.ids())))
    if save:
        _write_saved(store, index)
    return index


def _read_saved(store, ids: np.ndarray) -> RetrievalIndex | None:
    """The saved index if it is whole and agrees with the database (its ids a subset of ``ids``, its first
    and last vectors equal to the stored ones), else None."""
    index_path, meta_path = saved_paths(store)
    try:
        meta = json.loads(meta_path.read_text())
        mapping = maps_saved_copies()
        read = faiss.read_index(str(index_path), faiss.IO_FLAG_MMAP_IFC if mapping else 0)  # the subclass written
    except (OSError, ValueError, RuntimeError):
        return None
    try:
        saved_ids = faiss.vector_to_array(read.id_map)
        if (meta.get("vocabulary") != VOCABULARY_NAME or meta.get("codes") != QUANTISER
                or meta.get("ids_sha256") != _digest(saved_ids) or not np.isin(saved_ids, ids).all()
                or not isinstance(read, faiss.IndexIDMap2)):
            return None
        index = RetrievalIndex.of(read, mapped=mapping)
        if len(saved_ids):
            probe = np.unique(saved_ids[[0, -1]])
            stored_ids, stored = store.retrieval_vectors(VOCABULARY_NAME, probe)
            if stored.shape[1] != read.d or not all(
                    np.array_equal(read.reconstruct(int(i)), v)
                    for i, v in zip(stored_ids, index.as_stored(stored))):
                return None
    except (RuntimeError, AttributeError, IndexError):
        return None
    return index


def _write_saved(store, index: RetrievalIndex) -> None:
    """Write the index and its description whole (temporary names, then renamed); a folder that cannot be
    written leaves the process with its in-memory index only."""
    index_path, meta_path = saved_paths(store)
    ids = index.ids()
    tag = f".tmp-{os.getpid()}-{threading.get_ident()}-"   # the image store's prefix for unfinished files
    index_tmp, meta_tmp = index_path.with_name(tag + index_path.name), meta_path.with_name(tag + meta_path.name)
    try:
        index_path.parent.mkdir(parents=True, exist_ok=True)
        faiss.write_index(index.index, str(index_tmp))
        os.replace(index_tmp, index_path)
        meta_tmp.write_text(json.dumps({"vocabulary": VOCABULARY_NAME, "codes": QUANTISER,
                                        "database": str(store.location), "images": int(len(ids)),
                                        "ids_sha256": _digest(ids)}) + "\n")
        os.replace(meta_tmp, meta_path)
    except (OSError, RuntimeError):
        for leftover in (index_tmp, meta_tmp):
            leftover.unlink(missing_ok=True)
