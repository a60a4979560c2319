"""The relocalisation index kept beside the database (issue 16): a new process reads it instead of decoding
every vector, adds what was stored since, and rebuilds it when it disagrees with the database.

The database is the 10 bundled Karlsruhe pairs, ingested first 6 then all 10; "a new process" is an empty
in-memory cache. The reads of vectors from the database are counted to show what was (not) decoded.
"""

from __future__ import annotations

import json

import pytest
from conftest import KARLSRUHE_MANIFEST

from mri3d.db.store import Store
from mri3d.ingest.drive import ingest
from mri3d.ingest.manifest import load_manifest
from mri3d.relocalize import retrieval
from mri3d.relocalize.retrieval import VOCABULARY_NAME, RetrievalIndex, index_for, saved_paths


def _manifest(tmp_path, pairs: int):
    """The bundled manifest's first ``pairs`` pairs, its image paths made absolute, in tmp_path."""
    m, here = json.loads(KARLSRUHE_MANIFEST.read_text()), KARLSRUHE_MANIFEST.parent
    m["pairs"] = [{**p, "left": str(here / p["left"]), "right": str(here / p["right"])} for p in m["pairs"][:pairs]]
    m["trajectory"]["path"] = str(here / m["trajectory"]["path"])
    m["trajectory"]["geoid_grid"] = str((here / m["trajectory"]["geoid_grid"]).resolve())
    path = tmp_path / f"manifest_{pairs}.json"
    path.write_text(json.dumps(m))
    return path


@pytest.fixture
def store(tmp_path):
    with Store(tmp_path / "k.sqlite") as s:
        ingest(s, load_manifest(_manifest(tmp_path, 6)))
        yield s


def _counting(monkeypatch, store) -> list:
    """Record the image ids of every retrieval_vectors call (None: all of them)."""
    calls, real = [], store.retrieval_vectors

    def spy(vocabulary, image_ids=None):
        calls.append(None if image_ids is None else sorted(int(i) for i in image_ids))
        return real(vocabulary, image_ids)

    monkeypatch.setattr(store, "retrieval_vectors", spy)
    return calls


def _restart():
    retrieval._cache.clear()


def _same_answers(a: RetrievalIndex, b: RetrievalIndex, store) -> None:
    ids, vectors = store.retrieval_vectors(VOCABULARY_NAME)
    assert a.size == b.size == len(ids)
    for v in vectors:
        assert a.search(v, 5) == b.search(v, 5)


def test_a_restart_reads_the_saved_index_and_decodes_no_vector(store, monkeypatch):
    _restart()
    built = index_for(store)                       # first process: built from the database, and saved
    index_path, meta_path = saved_paths(store)
    assert index_path.is_file() and json.loads(meta_path.read_text())["images"] == 12
    _restart()
    calls = _counting(monkeypatch, store)
    loaded = index_for(store)
    assert calls == [sorted({int(i) for i in store.retrieval_ids(VOCABULARY_NAME)[[0, -1]]})]  # 2 probe rows
    monkeypatch.undo()
    _same_answers(loaded, built, store)


def test_vectors_stored_since_are_added_not_rebuilt(store, tmp_path, monkeypatch):
    _restart()
    index_for(store)                                # saved with the first 6 pairs
    before = set(store.retrieval_ids(VOCABULARY_NAME).tolist())
    ingest(store, load_manifest(_manifest(tmp_path, 10)))   # 4 more pairs
    new = sorted(set(store.retrieval_ids(VOCABULARY_NAME).tolist()) - before)
    assert len(new) == 8
    _restart()
    calls = _counting(monkeypatch, store)
    updated = index_for(store)
    assert None not in calls and new in calls      # only the new vectors (and the 2 probes) were read
    monkeypatch.undo()
    _same_answers(updated, RetrievalIndex(*store.retrieval_vectors(VOCABULARY_NAME)), store)
    assert json.loads(saved_paths(store)[1].read_text())["images"] == 20   # and the saved copy updated


@pytest.mark.parametrize("damage", ["truncated file", "vector removed", "vector changed", "other vocabulary",
                                    "exact float copy of an older version"])
def test_a_saved_index_that_disagrees_with_the_database_is_rebuilt(store, monkeypatch, damage):
    _restart()
    index_for(store)
    index_path, meta_path = saved_paths(store)
    ids = store.retrieval_ids(VOCABULARY_NAME)
    if damage == "truncated file":
        index_path.write_bytes(index_path.read_bytes()[:1000])
    elif damage == "vector removed":
        store._db.execute("DELETE FROM retrieval WHERE image_id = ?", [int(ids[3])])
        store._db.conn.commit()
    elif damage == "vector changed":
        _, vectors = store.retrieval_vectors(VOCABULARY_NAME, [int(ids[-1])])
        with store.write() as tx:
            tx.put_vector(int(ids[-1]), VOCABULARY_NAME, -vectors[0])
    elif damage == "other vocabulary":
        meta = json.loads(meta_path.read_text())
        meta_path.write_text(json.dumps({**meta, "vocabulary": "another"}))
    else:   # what mri3d wrote before the one-byte codes: the same ids, float32 vectors, no "codes" in its description
        import faiss

        ids, vectors = store.retrieval_vectors(VOCABULARY_NAME)
        flat = faiss.IndexIDMap2(faiss.IndexFlatIP(vectors.shape[1]))
        flat.add_with_ids(vectors, ids.astype("int64"))
        faiss.write_index(flat, str(index_path))
        meta = json.loads(meta_path.read_text())
        meta.pop("codes")
        meta_path.write_text(json.dumps(meta))
    _restart()
    calls = _counting(monkeypatch, store)
    rebuilt = index_for(store)
    assert None in calls                            # every vector read again
    monkeypatch.undo()
    _same_answers(rebuilt, RetrievalIndex(*store.retrieval_vectors(VOCABULARY_NAME)), store)
    _restart()
    calls = _counting(monkeypatch, store)
    index_for(store)                                # and the rewritten copy is good again
    assert None not in calls


def test_two_databases_sharing_an_image_folder_keep_their_own_index(tmp_path, monkeypatch):
    shared = tmp_path / "images"
    with Store(tmp_path / "a.sqlite", images_dir=shared) as a, Store(tmp_path / "b.sqlite", images_dir=shared) as b:
        ingest(a, load_manifest(_manifest(tmp_path, 3)))
        ingest(b, load_manifest(_manifest(tmp_path, 10)))
        _restart()
        index_for(a), index_for(b)
        assert saved_paths(a) != saved_paths(b) and all(p.is_file() for p in (*saved_paths(a), *saved_paths(b)))
        for store, images in ((a, 6), (b, 20)):
            _restart()
            calls = _counting(monkeypatch, store)
            assert index_for(store).size == images and None not in calls
            monkeypatch.undo()


def test_a_request_adds_new_vectors_in_memory_and_leaves_the_saved_copy_to_ingest(store, tmp_path):
    """index_for(save=False), as a relocalisation request calls it, answers with every stored vector but does not
    rewrite the saved copy; a command (save=True) then brings the copy up to date."""
    _restart()
    index_for(store)                                # saved with the first 6 pairs
    index_path, meta_path = saved_paths(store)
    before = (index_path.read_bytes(), meta_path.read_text())
    ingest(store, load_manifest(_manifest(tmp_path, 10)))   # 4 more pairs, stored by a library call
    index_path.write_bytes(before[0])                # as if that ingest had not refreshed the saved copy
    meta_path.write_text(before[1])
    _restart()
    in_memory = index_for(store, save=False)
    assert in_memory.size == 20
    assert (index_path.read_bytes(), meta_path.read_text()) == before
    _restart()
    assert index_for(store).size == 20 and json.loads(meta_path.read_text())["images"] == 20


def test_the_one_byte_codes_keep_the_cosines_and_the_ranking(store):
    """The index holds each component in one byte (uniform over [-1, 1]): 8 KB + the id per image, and its scores
    are the exact cosines (numpy, float64) within 0.01, about 4 times the quantisation noise's standard deviation
    (step 2/255 over sqrt(12)); where two exact scores differ by more than 0.02, the order is the exact one."""
    import numpy as np

    ids, vectors = store.retrieval_vectors(VOCABULARY_NAME)
    index = RetrievalIndex(ids, vectors)
    assert index.memory_bytes() == len(ids) * (vectors.shape[1] + 8)
    exact = vectors.astype(np.float64) @ vectors.astype(np.float64).T
    worst = 0.0
    for row, v in enumerate(vectors):
        found = index.search(v, len(ids))
        assert sorted(i for i, _ in found) == sorted(ids.tolist())
        truth = {int(i): exact[row, k] for k, i in enumerate(ids)}
        worst = max(worst, max(abs(score - truth[i]) for i, score in found))
        order = [truth[i] for i, _ in found]
        assert all(a > b - 0.02 for a, b in zip(order, order[1:]))
    assert worst < 0.01
    print(f"largest |one-byte score - exact cosine| over {len(ids)} x {len(ids)} Karlsruhe pairs: {worst:.4f}")


def test_a_restart_maps_the_saved_codes_and_copies_them_only_to_add(store, tmp_path):
    """The saved copy is mapped into memory, not read (``MRI3D_INDEX_MMAP``, default on): the index a new process
    gets is the mapping, answers as the built one does, and when vectors stored since are added to it, it becomes
    this process's own copy holding the old and the new ones, again answering as a fresh build does."""
    _restart()
    built = index_for(store)
    _restart()
    loaded = index_for(store)
    assert loaded.mapped
    _same_answers(loaded, built, store)
    ids_before = loaded.ids()
    ingest(store, load_manifest(_manifest(tmp_path, 10)))
    new_ids = store.retrieval_ids(VOCABULARY_NAME)
    added = sorted(set(new_ids.tolist()) - set(ids_before.tolist()))
    loaded.add(*store.retrieval_vectors(VOCABULARY_NAME, added))
    assert not loaded.mapped and loaded.size == 20
    _same_answers(loaded, RetrievalIndex(*store.retrieval_vectors(VOCABULARY_NAME)), store)


def test_mapping_can_be_turned_off(store, monkeypatch):
    _restart()
    built = index_for(store)
    monkeypatch.setenv(retrieval.MAP_VARIABLE, "0")
    _restart()
    loaded = index_for(store)
    assert not loaded.mapped
    _same_answers(loaded, built, store)
