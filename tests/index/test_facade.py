"""`PanoramaIndex`: rebuild from the DB and the descriptor files, incremental sync, remove,
whitening, the descriptor cache (`descriptor_cache`)."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import delete, update

from app.core.db import session_scope
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore
from tests.index.support import (
    DIM,
    FOVS,
    FP,
    N_WINDOWS,
    assert_same,
    brute_force,
    make_ready,
    queries,
)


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
    DescriptorStore(db_settings.data_dir).delete(bad)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    assert index.panorama_ids == {good}


def test_descriptor_cache_returns_the_stored_windows(db_settings, db_engine):
    pid = make_ready(db_settings, db_engine, 4)
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    stored = index.descriptor_cache.load(pid)
    assert len(stored.windows) == N_WINDOWS and stored.map_width_cells == 8
    assert index.descriptor_cache.load(pid) is stored  # cached
    index.remove(pid)  # a dropped panorama's descriptors may change (re-extraction): re-read
    assert index.descriptor_cache.load(pid) is not stored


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
    store = DescriptorStore(settings.data_dir)
    wq = index.whitening.apply(q[None])[0]
    best = {p: float((index.whitening.apply(store.load(p).windows.descriptors) @ wq).max()) for p in ids}
    expected = sorted(best.items(), key=lambda kv: -kv[1])[:3]
    assert_same(index.search(q, 3), expected)  # the raw query is whitened by the index
    reloaded = PanoramaIndex(settings, FP)
    assert reloaded.load_or_rebuild(db_engine) == "loaded"
    assert_same(reloaded.search(q, 3), expected)
    # A snapshot without whitening is not served to a service that whitens (and vice versa).
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_removal_and_sync_touch_every_fov(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(4)]
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    ids.append(make_ready(db_settings, db_engine, 4, fovs=FOVS))
    ids.append(make_ready(db_settings, db_engine, 5, fovs=(45.0, 60.0, 90.0)))  # a new FOV, by sync
    assert index.sync(db_engine) is True
    assert index.fovs_deg == [45.0, *FOVS] and len(index) == 6 * N_WINDOWS
    q = queries(1)[0]
    assert_same(index.search(q, 6), brute_force(db_settings, ids, q, 6))
    assert_same(index.search(q, 6, fov_deg=40.0), brute_force(db_settings, [ids[5]], q, 1, 45.0))
    gone = ids[2]
    assert index.remove(gone) is True
    assert len(index) == 5 * N_WINDOWS and gone not in index
    for fov in (None, *FOVS):
        assert gone not in {p for p, _ in index.search(q, 10, fov_deg=fov)}
    assert sum(sub.ntotal for sub in index.backend.sub_indices.values()) == len(index)
    kept = [p for p in ids if p != gone]
    assert_same(index.search(q, 5, fov_deg=90.0), brute_force(db_settings, kept, q, 5, 90.0))
    assert index.remove(ids[5]) is True
    # The 45-degree sub-index is empty now: the nearest FOV that still has windows is used.
    assert_same(index.search(q, 5, fov_deg=40.0), brute_force(db_settings, kept[:-1], q, 5, 60.0))


def test_every_backend_rebuilds_syncs_removes_and_reloads_alike(mode_settings, db_engine):
    """The facade on each backend (`mode_settings`): 24 panoramas, so compact mode serves
    through the compact backend; every panorama is one of its candidates, so the answers are
    brute force's (float16 storage)."""
    ids = [make_ready(mode_settings, db_engine, seed, fovs=FOVS) for seed in range(24)]
    index = PanoramaIndex(mode_settings, FP)
    assert index.load_or_rebuild(db_engine) == "rebuilt"
    assert index.is_compact == (mode_settings.index_mode == "compact")
    assert index.n_panoramas == 24 and len(index) == 24 * N_WINDOWS

    def check(index, ids, q, **kw):
        got = index.search(q, 5, **kw)
        allowed = kw.get("allowed_ids")
        expected = brute_force(mode_settings, sorted(allowed) if allowed else ids, q, 5)
        assert [p for p, _ in got] == [p for p, _ in expected]
        np.testing.assert_allclose([s for _, s in got], [s for _, s in expected], atol=1e-3)

    for q in queries(3):
        check(index, ids, q)
        check(index, ids, q, allowed_ids={ids[1], ids[4], ids[9]})
    gone = ids.pop(3)
    assert index.remove(gone) and gone not in index
    ids.append(make_ready(mode_settings, db_engine, 99, fovs=FOVS))
    assert index.sync(db_engine) is True and index.panorama_ids == set(ids)
    with session_scope(db_engine) as session:
        session.execute(delete(Panorama).where(Panorama.id == gone))
    index.snapshot()
    reloaded = PanoramaIndex(mode_settings, FP)
    assert reloaded.load_or_rebuild(db_engine) == "loaded"
    assert reloaded.is_compact == index.is_compact and reloaded.panorama_ids == set(ids)
    for q in queries(3):
        check(reloaded, ids, q)
        assert reloaded.search(q, 5) == index.search(q, 5)
