"""The per-FOV FAISS sub-indices and their search: exact against brute force, distinct
panoramas best first, candidate filters, the query's FOV, IVF training."""

from __future__ import annotations

import numpy as np
import pytest

from app.index import PanoramaIndex
from app.index.faiss_exact import WindowIndex
from app.storage import DescriptorStore
from tests.index.support import (
    DIM,
    FOVS,
    FP,
    N_WINDOWS,
    SCORE_ATOL,
    assert_same,
    brute_force,
    fov_features,
    make_ready,
    queries,
)
from tests.test_storage import fake_features


def test_window_index_alone_adds_removes_and_finds_the_best_window_per_panorama():
    rng = np.random.default_rng(3)
    index = WindowIndex("Flat", nprobe=1)
    fov_deg = np.repeat(np.asarray(FOVS), 4)
    x = {pid: rng.normal(size=(12, DIM)).astype(np.float32) for pid in (3, 5, 8)}
    index.build({3: x[3], 5: x[5]}, {3: fov_deg, 5: fov_deg})
    index.add(8, x[8], fov_deg)
    index.add(8, x[8], fov_deg)  # again: replaced, never twice
    assert len(index) == 36 and index.fovs_deg == list(FOVS) and index.dim == DIM
    q = queries(1)
    expected = sorted(((p, float((x[p] @ q[0]).max())) for p in x), key=lambda kv: -kv[1])
    got = index.search(q, 3)
    assert [h.panorama_id for h in got] == [p for p, _ in expected]
    np.testing.assert_allclose([h.score for h in got], [s for _, s in expected], atol=1e-5)
    assert [h.window for h in got] == [int(np.argmax(x[h.panorama_id] @ q[0])) for h in got]
    only_90 = index.search(q, 1, allowed_ids={5}, fov_deg=95.0)
    assert only_90[0].panorama_id == 5 and np.isclose(only_90[0].score, (x[5][4:8] @ q[0]).max(), atol=1e-5)
    assert only_90[0].window == 4 + int(np.argmax(x[5][4:8] @ q[0]))
    assert index.remove(5) and not index.remove(5)
    assert len(index) == 24 and 5 not in {h.panorama_id for h in index.search(q, 3)}


@pytest.mark.parametrize(("factory", "atol"), [("Flat", 1e-6), ("SQfp16", SCORE_ATOL)])
def test_exhaustive_factories_score_like_brute_force(db_settings, db_engine, factory, atol):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(4)]
    index = PanoramaIndex(db_settings.model_copy(update={"index_factory": factory}), FP)
    index.rebuild(db_engine)
    for q in queries():
        got, expected = index.search(q, 4), brute_force(db_settings, ids, q, 4)
        assert [p for p, _ in got] == [p for p, _ in expected]
        np.testing.assert_allclose([s for _, s in got], [s for _, s in expected], rtol=0, atol=atol)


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


def test_ivf_factory_trains_when_enough_vectors_and_falls_back_to_flat(db_settings, db_engine):
    settings = db_settings.model_copy(update={"index_factory": "IVF4,Flat", "index_nprobe": 4})
    small = PanoramaIndex(settings, FP)
    make_ready(settings, db_engine, 0)
    small.rebuild(db_engine)  # 12 vectors: too few to train -> exact Flat
    assert "IVF" not in type(small.backend.sub_indices[90.0]).__name__ and len(small) == N_WINDOWS
    ids = [make_ready(settings, db_engine, seed) for seed in range(1, 30)]
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    assert "IVF" in type(index.backend.sub_indices[90.0]).__name__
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


def test_known_fov_searches_only_the_nearest_fovs_windows(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(8)]
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert index.fovs_deg == list(FOVS) and len(index) == 8 * N_WINDOWS
    # 75 is as near 60 as 90: the smaller wins, as in localize's `nearest_fov_windows`.
    for query_fov, nearest in [(60.0, 60.0), (75.0, 60.0), (100.0, 90.0), (200.0, 120.0), (10.0, 60.0)]:
        for q in queries(3):
            assert_same(index.search(q, 4, fov_deg=query_fov), brute_force(db_settings, ids, q, 4, nearest))
            allowed = {ids[0], ids[5], ids[6]}
            assert_same(
                index.search(q, 2, allowed_ids=allowed, fov_deg=query_fov),
                brute_force(db_settings, sorted(allowed), q, 2, nearest),
            )
    for q in queries(3):  # unknown FOV: every FOV's windows compete, best window per panorama
        assert_same(index.search(q, 5), brute_force(db_settings, ids, q, 5))
        assert_same(index.search(q, 3, allowed_ids={ids[1], ids[2]}), brute_force(db_settings, ids[1:3], q, 3))


def test_the_query_fov_decides_which_panorama_wins(db_settings, db_engine):
    # A's 120-degree windows equal the query, B's 60-degree ones are close to it.
    q = queries(1)[0]
    a = make_ready(db_settings, db_engine, 1, fovs=FOVS)
    b = make_ready(db_settings, db_engine, 2, fovs=FOVS)
    store = DescriptorStore(db_settings)
    feats = fov_features(1)
    feats.windows.descriptors[feats.windows.fov_deg == 120.0] = q
    store.save(a, feats, {})
    feats = fov_features(2)
    near = q + 0.3 * queries(2)[1]
    feats.windows.descriptors[feats.windows.fov_deg == 60.0] = near / np.linalg.norm(near)
    store.save(b, feats, {})
    for seed in range(3, 7):
        make_ready(db_settings, db_engine, seed, fovs=FOVS)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert index.search(q, 1)[0][0] == a
    assert index.search(q, 1, fov_deg=120.0)[0][0] == a
    assert index.search(q, 1, fov_deg=55.0)[0][0] == b
    assert index.search(q, 8, fov_deg=55.0)[0][1] < 0.999  # A's 120-degree windows not searched
