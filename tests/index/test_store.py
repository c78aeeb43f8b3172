"""The FAISS panorama index: rebuild, incremental sync, search (all FOVs or the query's),
remove, snapshots (one FAISS file per FOV)."""

from __future__ import annotations

import json
import os
import time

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
FOVS = (60.0, 90.0, 120.0)


def fov_features(seed: int, fovs=FOVS, n_windows: int = N_WINDOWS):
    """Random windows split evenly over ``fovs`` (in blocks, as `compute_windows` orders them)."""
    feats = fake_features(n_windows=n_windows, dim=DIM, seed=seed)
    feats.windows.fov_deg[:] = np.repeat(np.asarray(fovs, dtype=float), n_windows // len(fovs))
    return feats


def make_ready(settings, engine, seed: int, fingerprint_hash: str = FP, n_windows: int = N_WINDOWS,
               fovs=(90.0,)) -> int:
    """A ready panorama row with a descriptor file of random windows of ``fovs``."""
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
        pid, fov_features(seed, fovs, n_windows), {"fp": fingerprint_hash}
    )
    with session_scope(engine) as session:
        session.get(Panorama, pid).descriptor_path = rel
    return pid


def brute_force(settings, ids, q, top_n, fov_deg=None):
    """Best window per panorama over all its windows, or only those of FOV ``fov_deg``."""
    store = DescriptorStore(settings)
    best = {}
    for pid in ids:
        windows = store.load(pid).windows
        x = windows.descriptors if fov_deg is None else windows.descriptors[windows.fov_deg == fov_deg]
        best[pid] = float((x @ q).max())
    return sorted(best.items(), key=lambda kv: -kv[1])[:top_n]


def queries(n: int = 5) -> np.ndarray:
    q = np.random.default_rng(99).normal(size=(n, DIM)).astype(np.float32)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


#: The default index (SQfp16) stores vectors at float16: its exact inner products differ from
#: float32 brute force by < 1e-4 on unit vectors (the ranking is the same).
SCORE_ATOL = 2e-4


def assert_same(a, b):
    assert [p for p, _ in a] == [p for p, _ in b]
    np.testing.assert_allclose([s for _, s in a], [s for _, s in b], rtol=0, atol=SCORE_ATOL)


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
    path = db_settings.index_dir / "faiss-fov90.00.index"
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
    assert "IVF" not in type(small._indices[90.0]).__name__ and len(small) == N_WINDOWS
    ids = [make_ready(settings, db_engine, seed) for seed in range(1, 30)]
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    assert "IVF" in type(index._indices[90.0]).__name__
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


# --- one sub-index per window FOV --------------------------------------------------------------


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
    assert sum(sub.ntotal for sub in index._indices.values()) == len(index)
    kept = [p for p in ids if p != gone]
    assert_same(index.search(q, 5, fov_deg=90.0), brute_force(db_settings, kept, q, 5, 90.0))
    assert index.remove(ids[5]) is True
    # The 45-degree sub-index is empty now: the nearest FOV that still has windows is used.
    assert_same(index.search(q, 5, fov_deg=40.0), brute_force(db_settings, kept[:-1], q, 5, 60.0))


def test_snapshot_has_one_file_per_fov_and_each_is_verified(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(5)]
    first = PanoramaIndex(db_settings, FP)
    assert first.load_or_rebuild(db_engine) == "rebuilt"
    index_dir = db_settings.index_dir
    manifest = json.loads((index_dir / "manifest.json").read_text())
    assert [e["fov_deg"] for e in manifest["fovs"]] == list(FOVS)
    assert sorted(p.name for p in index_dir.glob("faiss*.index")) == [
        "faiss-fov120.00.index", "faiss-fov60.00.index", "faiss-fov90.00.index"
    ]
    assert all(e["vector_count"] == 5 * N_WINDOWS // 3 for e in manifest["fovs"])

    loaded = PanoramaIndex(db_settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    assert loaded.fovs_deg == list(FOVS)
    for q in queries(3):
        for fov in (None, 60.0, 90.0, 130.0):
            assert_same(loaded.search(q, 3, fov_deg=fov), first.search(q, 3, fov_deg=fov))
    assert loaded.remove(ids[0]) and len(loaded) == 4 * N_WINDOWS  # from every loaded sub-index
    assert ids[0] not in {p for p, _ in loaded.search(queries(1)[0], 10, fov_deg=120.0)}

    # One FOV file damaged (the others intact): rebuilt, never served.
    path = index_dir / "faiss-fov120.00.index"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    rebuilt = PanoramaIndex(db_settings, FP)
    assert rebuilt.load_or_rebuild(db_engine) == "rebuilt"
    assert rebuilt.n_panoramas == 5 and rebuilt.fovs_deg == list(FOVS)
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"  # repaired

    # One FOV file missing.
    (index_dir / "faiss-fov60.00.index").unlink()
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_an_old_single_file_snapshot_is_rebuilt_not_fatal(db_settings, db_engine):
    import hashlib

    import faiss

    from app.index.store import labels_for

    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(3)]
    index_dir = db_settings.index_dir
    index_dir.mkdir(parents=True, exist_ok=True)
    # What version 1 wrote: every FOV's windows in one faiss.index, and a manifest that matches it.
    flat = faiss.IndexIDMap2(faiss.IndexFlatIP(DIM))
    store = DescriptorStore(db_settings)
    for pid in ids:
        flat.add_with_ids(store.load(pid).windows.descriptors, labels_for(pid, N_WINDOWS))
    data = faiss.serialize_index(flat).tobytes()
    (index_dir / "faiss.index").write_bytes(data)
    (index_dir / "manifest.json").write_text(json.dumps({
        "version": 1, "fingerprint_hash": FP, "index_factory": db_settings.index_factory,
        "whitening": False, "panorama_ids": sorted(ids), "window_counts": [N_WINDOWS] * 3,
        "vector_count": 3 * N_WINDOWS, "dim": DIM, "input_dim": DIM,
        "faiss_sha256": hashlib.sha256(data).hexdigest(),
    }))
    index = PanoramaIndex(db_settings, FP)
    assert index.load_or_rebuild(db_engine) == "rebuilt"
    assert index.fovs_deg == list(FOVS) and len(index) == 3 * N_WINDOWS
    assert not (index_dir / "faiss.index").exists()  # the new snapshot cleared the old file
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"


def test_old_partial_snapshot_files_are_removed_on_start_recent_ones_kept(db_settings, db_engine):
    make_ready(db_settings, db_engine, 0)
    PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine)
    old = db_settings.index_dir / ".faiss-fov90.00.index.dead.part"
    recent = db_settings.index_dir / ".manifest.json.live.part"
    old.write_bytes(b"\0" * 100)
    recent.write_bytes(b"\0" * 100)
    an_hour_ago = time.time() - 3600
    os.utime(old, (an_hour_ago, an_hour_ago))
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"
    assert not old.exists()  # left by a killed writer: cleaned up
    assert recent.exists()  # may be another process's snapshot in progress
