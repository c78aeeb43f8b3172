"""The FAISS panorama index: rebuild, incremental sync, search, remove, snapshots."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import delete, update

from app.core.db import session_scope
from app.index.store import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore
from tests.test_storage import fake_features

FP = "fp-test"
DIM = 16
N_WINDOWS = 12


def make_ready(settings, engine, seed: int, fingerprint_hash: str = FP, n_windows: int = N_WINDOWS) -> int:
    """A ready panorama row with a descriptor file of random windows."""
    with session_scope(engine) as session:
        row = Panorama(
            sha256=f"{seed:064x}", status=PanoramaStatus.READY.value, lat=0.0, lon=0.0,
            image_path="images/x.png", image_format="png", width_px=256, height_px=128,
            model_fingerprint=fingerprint_hash,
        )
        session.add(row)
        session.flush()
        pid = row.id
    rel = DescriptorStore(settings).save(
        pid, fake_features(n_windows=n_windows, dim=DIM, seed=seed), {"fp": fingerprint_hash}
    )
    with session_scope(engine) as session:
        session.get(Panorama, pid).descriptor_path = rel
    return pid


def brute_force(settings, ids, q, top_n):
    store = DescriptorStore(settings)
    best = {pid: float((store.load(pid).windows.descriptors @ q).max()) for pid in ids}
    return sorted(best.items(), key=lambda kv: -kv[1])[:top_n]


def queries(n: int = 5) -> np.ndarray:
    q = np.random.default_rng(99).normal(size=(n, DIM)).astype(np.float32)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def assert_same(a, b):
    assert [p for p, _ in a] == [p for p, _ in b]
    np.testing.assert_allclose([s for _, s in a], [s for _, s in b], rtol=1e-5, atol=1e-5)


def test_empty_index_returns_nothing(db_settings, db_engine):
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert len(index) == 0 and index.n_panoramas == 0
    assert index.search(queries(1)[0], 5) == []
    assert index.sync(db_engine) is False


def test_rebuild_and_incremental_sync_agree_and_match_brute_force(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(6)]
    rebuilt = PanoramaIndex(db_settings, FP)
    rebuilt.rebuild(db_engine)

    synced = PanoramaIndex(db_settings, FP)
    synced.rebuild(db_engine)
    for seed in range(6, 9):
        ids.append(make_ready(db_settings, db_engine, seed))
        assert synced.sync(db_engine) is True
    assert synced.sync(db_engine) is False  # nothing changed: cheap no-op
    rebuilt.rebuild(db_engine)
    assert len(synced) == len(rebuilt) == 9 * N_WINDOWS
    assert synced.n_panoramas == 9
    for q in queries():
        expected = brute_force(db_settings, ids, q, 4)
        assert_same(synced.search(q, 4), expected)
        assert_same(rebuilt.search(q, 4), expected)


def test_search_returns_distinct_panoramas_best_first_and_respects_allowed_ids(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(5)]
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    q = queries(1)[0]
    results = index.search(q, 100)
    assert len(results) == 5 == len({p for p, _ in results})  # every panorama, once
    scores = [s for _, s in results]
    assert scores == sorted(scores, reverse=True)
    allowed = {ids[1], ids[3], 12345}
    assert_same(index.search(q, 5, allowed_ids=allowed), brute_force(db_settings, [ids[1], ids[3]], q, 5))
    assert index.search(q, 5, allowed_ids=set()) == []


def test_top_n_distinct_even_when_one_panorama_owns_all_best_windows(db_settings, db_engine):
    # Panorama A's 200 windows all equal the query; B and C are worse but must still come back.
    q = queries(1)[0]
    a = make_ready(db_settings, db_engine, 1, n_windows=200)
    store = DescriptorStore(db_settings)
    feats = fake_features(n_windows=200, dim=DIM, seed=1)
    feats.windows.descriptors[:] = q
    store.save(a, feats, {})
    b = make_ready(db_settings, db_engine, 2)
    c = make_ready(db_settings, db_engine, 3)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    results = index.search(q, 3)
    assert [p for p, _ in results][0] == a and {p for p, _ in results} == {a, b, c}


def test_remove_forgets_at_once_and_sync_does_not_bring_it_back(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(3)]
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    gone = ids[1]
    assert index.remove(gone) is True
    assert gone not in {p for p, _ in index.search(queries(1)[0], 10)}
    assert len(index) == 2 * N_WINDOWS
    make_ready(db_settings, db_engine, 10)  # the DB changes while `gone` is still a row
    index.sync(db_engine)
    assert gone not in index.panorama_ids
    with session_scope(db_engine) as session:
        session.execute(delete(Panorama).where(Panorama.id == gone))
    index.sync(db_engine)
    assert index.panorama_ids == {ids[0], ids[2], ids[2] + 1}


def test_sync_drops_panoramas_that_stop_being_ready(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(3)]
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    with session_scope(db_engine) as session:
        session.execute(
            update(Panorama).where(Panorama.id == ids[0]).values(status=PanoramaStatus.QUEUED.value)
        )
    assert index.sync(db_engine) is True
    assert index.panorama_ids == set(ids[1:])


def test_other_models_descriptors_are_skipped(db_settings, db_engine):
    good = make_ready(db_settings, db_engine, 1)
    make_ready(db_settings, db_engine, 2, fingerprint_hash="another-model")
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert index.panorama_ids == {good}


def test_missing_descriptor_file_is_left_out_not_fatal(db_settings, db_engine):
    good = make_ready(db_settings, db_engine, 1)
    bad = make_ready(db_settings, db_engine, 2)
    DescriptorStore(db_settings).delete(bad)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert index.panorama_ids == {good}


def test_windows_of_returns_the_stored_windows(db_settings, db_engine):
    pid = make_ready(db_settings, db_engine, 4)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    stored = index.windows_of(pid)
    assert len(stored.windows) == N_WINDOWS and stored.map_width_cells == 8
    assert index.windows_of(pid) is stored  # cached


def test_snapshot_round_trip_stale_and_corrupt(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(4)]
    first = PanoramaIndex(db_settings, FP)
    assert first.load_or_rebuild(db_engine) == "rebuilt"  # no snapshot yet
    manifest = json.loads((db_settings.index_dir / "manifest.json").read_text())
    assert manifest["panorama_ids"] == sorted(ids) and manifest["vector_count"] == 4 * N_WINDOWS
    assert manifest["fingerprint_hash"] == FP

    loaded = PanoramaIndex(db_settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    for q in queries(3):
        assert_same(loaded.search(q, 3), first.search(q, 3))
    assert loaded.remove(ids[0]) and len(loaded) == 3 * N_WINDOWS  # a loaded index is live

    # Stale: the DB's ready set moved on.
    make_ready(db_settings, db_engine, 50)
    stale = PanoramaIndex(db_settings, FP)
    assert stale.load_or_rebuild(db_engine) == "rebuilt"
    assert stale.n_panoramas == 5

    # Corrupt: flip bytes in the FAISS file (the manifest checksum no longer matches).
    path = db_settings.index_dir / "faiss.index"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    corrupt = PanoramaIndex(db_settings, FP)
    assert corrupt.load_or_rebuild(db_engine) == "rebuilt"
    assert corrupt.n_panoramas == 5

    # Another model: never served.
    other = PanoramaIndex(db_settings, "other-fp")
    assert other.load_or_rebuild(db_engine) == "rebuilt"
    assert other.n_panoramas == 0

    (db_settings.index_dir / "manifest.json").write_text("{not json")
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_ivf_factory_trains_when_enough_vectors_and_falls_back_to_flat(db_settings, db_engine):
    settings = db_settings.model_copy(update={"index_factory": "IVF4,Flat", "index_nprobe": 4})
    small = PanoramaIndex(settings, FP)
    make_ready(settings, db_engine, 0)
    small.rebuild(db_engine)  # 12 vectors: too few to train -> exact Flat
    assert "IVF" not in type(small._index).__name__ and len(small) == N_WINDOWS
    ids = [make_ready(settings, db_engine, seed) for seed in range(1, 30)]
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    assert "IVF" in type(index._index).__name__
    q = queries(1)[0]
    all_ids = [ids[0] - 1, *ids]
    assert_same(index.search(q, 5), brute_force(settings, all_ids, q, 5))  # nprobe = nlist
    assert_same(index.search(q, 3, allowed_ids=set(ids[:4])), brute_force(settings, ids[:4], q, 3))
    index.snapshot()
    reloaded = PanoramaIndex(settings, FP)
    assert reloaded.load_or_rebuild(db_engine) == "loaded"
    assert_same(reloaded.search(q, 5), index.search(q, 5))
    index.remove(ids[0])
    assert ids[0] not in {p for p, _ in index.search(q, 30)}
    assert len(index) == 29 * N_WINDOWS


def test_query_of_the_wrong_dimension_is_a_clear_error(db_settings, db_engine):
    make_ready(db_settings, db_engine, 1)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    with pytest.raises(ValueError, match="dims"):
        index.search(np.ones(DIM + 1, np.float32), 3)


def test_whitening_is_learned_applied_to_queries_and_snapshotted(db_settings, db_engine):
    settings = db_settings.model_copy(update={"whitening": True, "whitening_dim": 8})
    ids = [make_ready(settings, db_engine, seed) for seed in range(6)]
    index = PanoramaIndex(settings, FP)
    assert index.load_or_rebuild(db_engine) == "rebuilt"
    assert index.whitening is not None and index.whitening.dim == 8 and index.dim == 8
    assert (settings.index_dir / "whitening.npz").is_file()
    q = queries(1)[0]
    store = DescriptorStore(settings)
    wq = index.whitening.apply(q[None])[0]
    best = {p: float((index.whitening.apply(store.load(p).windows.descriptors) @ wq).max()) for p in ids}
    expected = sorted(best.items(), key=lambda kv: -kv[1])[:3]
    assert_same(index.search(q, 3), expected)  # the raw query is whitened by the index
    reloaded = PanoramaIndex(settings, FP)
    assert reloaded.load_or_rebuild(db_engine) == "loaded"
    assert_same(reloaded.search(q, 3), expected)
    # A snapshot without whitening is not served to a service that whitens (and vice versa).
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"
