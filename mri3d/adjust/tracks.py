"""Tracks: pairwise keypoint matches chained into multi-image tie points by union-find.

A node is one stored keypoint, ``(image_id, keypoint index)``. Every accepted match joins its two
nodes; each connected set is a track. A track is dropped when it holds two different keypoints of
one image (the matches contradict each other: at least one is wrong, and which one is unknown), and
when it is seen in fewer than two images. Nothing here knows about poses or pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class UnionFind:
    """Disjoint sets over the integers 0..n-1 (path halving, union by size); grows on demand."""

    def __init__(self, n: int = 0):
        self.parent = list(range(n))
        self.size = [1] * n

    def add(self) -> int:
        self.parent.append(len(self.parent))
        self.size.append(1)
        return len(self.parent) - 1

    def find(self, a: int) -> int:
        parent = self.parent
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(self, a: int, b: int) -> int:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return ra
        if self.size[ra] < self.size[rb]:
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.size[ra] += self.size[rb]
        return ra


@dataclass(frozen=True)
class Tracks:
    """Observations of the kept tracks, sorted by (track, image).

    image_id (M,), keypoint_index (M,), track (M,) in 0..T-1 (consecutive);
    ``inconsistent``: tracks dropped for two keypoints in one image; ``single``: sets of one image
    (cannot happen from matches between different images, counted for completeness).
    """

    image_id: np.ndarray
    keypoint_index: np.ndarray
    track: np.ndarray
    inconsistent: int
    single: int

    @property
    def count(self) -> int:
        return int(self.track.max()) + 1 if self.track.size else 0


class TrackBuilder:
    """Collects matches ``add(image_a, image_b, index_a, index_b)`` and chains them (:meth:`tracks`)."""

    def __init__(self):
        self._uf = UnionFind()
        self._node: dict[tuple[int, int], int] = {}
        self._keys: list[tuple[int, int]] = []

    def _id(self, image_id: int, k: int) -> int:
        key = (image_id, k)
        node = self._node.get(key)
        if node is None:
            node = self._uf.add()
            self._node[key] = node
            self._keys.append(key)
        return node

    def add(self, image_a: int, image_b: int, index_a, index_b) -> None:
        if int(image_a) == int(image_b):
            raise ValueError("a match joins two different images")
        for i, j in zip(np.asarray(index_a, np.int64).tolist(), np.asarray(index_b, np.int64).tolist()):
            self._uf.union(self._id(int(image_a), i), self._id(int(image_b), j))

    def tracks(self) -> Tracks:
        n = len(self._keys)
        if n == 0:
            e = np.zeros(0, np.int64)
            return Tracks(e, e, e, 0, 0)
        keys = np.array(self._keys, np.int64).reshape(n, 2)
        root = np.array([self._uf.find(a) for a in range(n)], np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0], root))
        keys, root = keys[order], root[order]
        _, set_of = np.unique(root, return_inverse=True)
        n_sets = int(set_of.max()) + 1
        size = np.bincount(set_of, minlength=n_sets)
        images = np.zeros(n_sets, np.int64)
        # distinct images per set: (set, image) pairs are sorted, so count changes of image within a set
        first = np.ones(n, bool)
        first[1:] = (set_of[1:] != set_of[:-1]) | (keys[1:, 0] != keys[:-1, 0])
        np.add.at(images, set_of, first.astype(np.int64))
        inconsistent = images < size
        single = images < 2
        keep_set = ~inconsistent & ~single
        keep = keep_set[set_of]
        new_index = np.cumsum(keep_set) - 1
        return Tracks(keys[keep, 0].copy(), keys[keep, 1].copy(), new_index[set_of[keep]],
                      int(np.sum(inconsistent)), int(np.sum(single & ~inconsistent)))
