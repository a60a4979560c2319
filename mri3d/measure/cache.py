"""Per-process caches of what a point measurement rereads on every request: decoded images, rectified pairs.

A measurement in a stored pair needs both images in grey, rectified. Decoding
two 1344 x 372 PNGs takes ~10 ms and the rectification ~1 ms, against about a
millisecond for the match itself, so a server keeps them here:

- :data:`GRAY_IMAGES`: the decoded grey image of a stored file, keyed by the
  file's path (content-addressed: the path holds the blob's SHA-256, so a key
  never names two contents);
- :data:`RECTIFIED_PAIRS`: a pair's :class:`~mri3d.vision.rectification.PairRectification`
  and both rectified images, keyed by the store's location and both images' camera
  ids, pose ids and files. Poses are append-only rows: an adjusted, resected or
  restored pose is a new pose id, so the key changes and the next measurement
  uses the new pose;
- :data:`MATCH_SUMS`: a pair's :class:`~mri3d.vision.stereo_match.PairSums` (the window means and sums of
  both rectified images that make a match a dozen small correlations), same key, about 36 bytes a
  rectified pixel (19 MB for a 1344 x 391 pair).

- :data:`CAMERAS`: a stored image's camera and current pose as the measurement reads them, keyed by the
  database's location, the image, pose and camera row ids and the pose's creation time (read with the
  pair in one query; pose and camera rows never change, so a new pose is a new key).

All are LRU caches bounded by bytes (numpy ``nbytes``; a rectification's maps
counted when built), thread-safe, and per process (a gunicorn worker fills its own
after the fork). Sizes: ``$MRI3D_IMAGE_CACHE_MB`` (default 256) and
``$MRI3D_RECTIFIED_CACHE_MB`` (default 256) and ``$MRI3D_MATCH_CACHE_MB`` (default 256); 0 disables a
cache.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from typing import Callable, Hashable

import numpy as np


class ByteLRU:
    """A thread-safe least-recently-used mapping bounded by the total size of its values in bytes.

    ``size_of(value)`` gives a value's size in bytes. A value larger than the whole budget is
    returned but not kept. Concurrent misses of one key may compute it twice (the last one is kept);
    nothing is computed under the lock.
    """

    def __init__(self, max_bytes: int, size_of: Callable[[object], int]):
        self.max_bytes = int(max_bytes)
        self._size_of = size_of
        self._items: OrderedDict[Hashable, tuple[object, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get_or_compute(self, key: Hashable, compute: Callable[[], object]):
        """The value cached under ``key``, else ``compute()`` (cached when it fits)."""
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return item[0]
            self.misses += 1
        value = compute()
        self.put(key, value)
        return value

    def put(self, key: Hashable, value) -> None:
        size = int(self._size_of(value))
        if size > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._items[key] = (value, size)
            self._bytes += size
            while self._bytes > self.max_bytes:
                _, (_, freed) = self._items.popitem(last=False)
                self._bytes -= freed

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0

    @property
    def bytes(self) -> int:
        """Total size of the cached values, bytes."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key) -> bool:
        return key in self._items


def _nbytes(value) -> int:
    """Bytes of a numpy array, or of the arrays in a tuple (an array seen twice counted once)."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    seen: dict[int, int] = {}
    for v in value if isinstance(value, tuple) else ():
        if isinstance(v, np.ndarray):
            seen[id(v)] = v.nbytes
        elif hasattr(v, "memory_bytes"):
            seen[id(v)] = int(v.memory_bytes())
    return sum(seen.values()) + 1024


def _budget(variable: str, default_mb: int) -> int:
    try:
        return int(float(os.environ.get(variable, default_mb)) * 1024 * 1024)
    except ValueError:
        return default_mb * 1024 * 1024


GRAY_IMAGES = ByteLRU(_budget("MRI3D_IMAGE_CACHE_MB", 256), _nbytes)
RECTIFIED_PAIRS = ByteLRU(_budget("MRI3D_RECTIFIED_CACHE_MB", 256), _nbytes)
CAMERAS = ByteLRU(16 * 1024 * 1024, lambda camera: 2048)
MATCH_SUMS = ByteLRU(_budget("MRI3D_MATCH_CACHE_MB", 256), lambda sums: sums.memory_bytes())


def clear_all() -> None:
    """Empty every measurement cache of this process (tests; after a fork that should not share them)."""
    GRAY_IMAGES.clear()
    RECTIFIED_PAIRS.clear()
    MATCH_SUMS.clear()
    CAMERAS.clear()
