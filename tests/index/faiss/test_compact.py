"""The compact (coarse-to-fine) index: the same top panorama as exact search, exact scores,
GPS prior, known FOV, remove, incremental adds after training, the conversion from exact at
the threshold, snapshot round trip and rebuild on mismatch, a snapshot of float16 segments
(before int8 ones) restarting without a rebuild. The window store: test_window_store.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.index import PanoramaIndex
from app.index.faiss.compact import CompactConfig, auto_nprobe, coarse_rows
from app.index.faiss.compact_build import auto_nlist, build
from app.index.faiss.window_segments import FLOAT16, INT8, SegmentWriter, open_segment
from app.storage import DescriptorStore
from tests.index.support import DIM, FOVS, FP, N_WINDOWS, SCORE_ATOL, brute_force, make_ready

#: Few candidates, so the coarse stage decides what the fine stage sees (with 200 every
#: panorama of these small databases would be a candidate).
COMPACT = {
    "index_mode": "compact", "index_compact_min_panoramas": 20,
    "index_compact_factory": "IVF{nlist},PQ8x4fs", "index_compact_window_step": 1,
    "index_compact_candidates": 4,
}


def compact_settings(db_settings, **overrides):
    return db_settings.model_copy(update={**COMPACT, **overrides})


def window_queries(settings, ids, n: int, seed: int = 5, noise: float = 0.05, with_fov=False):
    """``(source panorama, query[, FOV of its window])``: a stored window of a random
    panorama, slightly perturbed."""
    rng = np.random.default_rng(seed)
    store = DescriptorStore(settings.data_dir)
    out = []
    for _ in range(n):
        pid = int(rng.choice(ids))
        windows = store.load(pid).windows
        w = rng.integers(len(windows.descriptors))
        q = windows.descriptors[w] + noise * rng.normal(size=DIM).astype(np.float32)
        q /= np.linalg.norm(q)
        out.append((pid, q, float(windows.fov_deg[w])) if with_fov else (pid, q))
    return out


def assert_exact_scores(settings, got, q, fov_deg=None):
    """Every returned score is the panorama's exact best window score (float16 storage)."""
    for pid, score in got:
        expected = brute_force(settings, [pid], q, 1, fov_deg)[0][1]
        assert abs(score - expected) < SCORE_ATOL
    assert [s for _, s in got] == sorted((s for _, s in got), reverse=True)


@pytest.fixture
def compact_db(db_settings, db_engine):
    """24 ready panoramas of 12 windows at three FOVs, and a compact index over them."""
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(24)]
    settings = compact_settings(db_settings)
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    return settings, ids, index


def test_compact_finds_the_exact_top_panorama_with_exact_scores(compact_db, db_engine):
    settings, ids, index = compact_db
    assert index.is_compact and index.n_panoramas == 24 and len(index) == 24 * N_WINDOWS
    exact = PanoramaIndex(settings.model_copy(update={"index_mode": "exact"}), FP)
    exact.rebuild(db_engine)
    assert not exact.is_compact
    for source, q in window_queries(settings, ids, 20):
        got = index.search(q, 3)
        assert got[0][0] == exact.search(q, 1)[0][0] == source
        assert_exact_scores(settings, got, q)


def test_compact_honours_allowed_ids_and_the_query_fov(compact_db):
    settings, ids, index = compact_db
    for source, q, window_fov in window_queries(settings, ids, 10, seed=7, with_fov=True):
        small = {ids[0], ids[5], source}  # a small prior: scored exactly, no coarse stage
        expected = brute_force(settings, sorted(small), q, 3)
        got = index.search(q, 3, allowed_ids=small | {99999})
        assert [p for p, _ in got] == [p for p, _ in expected]
        # The query's FOV known (a bit off its window's): only that FOV's windows are scored.
        got = index.search(q, 2, fov_deg=window_fov + 7.0)
        assert got[0][0] == source == brute_force(settings, ids, q, 1, window_fov)[0][0]
        assert_exact_scores(settings, got, q, window_fov)
        for fov in FOVS:  # another FOV: still that FOV's exact scores
            assert_exact_scores(settings, index.search(q, 2, fov_deg=fov), q, fov)
    assert index.search(q, 3, allowed_ids=set()) == []


def test_a_large_prior_goes_through_the_coarse_stage_with_a_selector(tmp_path):
    rng = np.random.default_rng(0)
    fov = np.repeat(np.asarray(FOVS), 4)
    x = rng.normal(size=(60, 12, DIM)).astype(np.float32)
    x /= np.linalg.norm(x, axis=2, keepdims=True)
    config = CompactConfig(factory="IVF{nlist},PQ8x4", window_step=1, candidates=3,
                           exact_max_panoramas=0)
    index = build(((p, x[p], fov) for p in range(60)), 60, config, tmp_path)
    even = set(range(0, 60, 2))
    for p in range(0, 60, 5):
        q = x[p, p % 12]  # a stored window: an even panorama is found, an odd one never
        got = index.search(q[None], 3, allowed_ids=even)
        assert len(got) == 3 and {hit.panorama_id for hit in got} <= even
        assert (got[0].panorama_id == p) == (p % 2 == 0)
        if p % 2 == 0:
            assert got[0].window == p % 12


def test_remove_forgets_at_once_and_adds_after_training_are_found(compact_db, db_engine):
    settings, ids, index = compact_db
    source, q = window_queries(settings, ids, 1, seed=11)[0]
    assert index.search(q, 1)[0][0] == source
    assert index.remove(source) and not index.remove(source)
    assert source not in {p for p, _ in index.search(q, 30)}
    assert len(index) == 23 * N_WINDOWS
    new = [make_ready(settings, db_engine, seed, fovs=FOVS) for seed in range(100, 104)]
    assert index.sync(db_engine) is True  # added to the trained index: no retraining
    assert index.is_compact and set(new) <= index.panorama_ids and source not in index.panorama_ids
    for pid, q in window_queries(settings, new, 8, seed=12):
        got = index.search(q, 2)
        assert got[0][0] == pid
        assert_exact_scores(settings, got, q)


def test_exact_index_converts_to_compact_when_it_reaches_the_threshold(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(18)]
    settings = compact_settings(db_settings)
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    assert not index.is_compact  # 18 < 20: exact
    exact_answers = [index.search(q, 3) for _, q in window_queries(settings, ids, 6)]
    ids += [make_ready(settings, db_engine, seed, fovs=FOVS) for seed in range(18, 22)]
    assert index.sync(db_engine) is True
    assert index.is_compact and index.n_panoramas == 22 and len(index) == 22 * N_WINDOWS
    for (source, q), before in zip(window_queries(settings, ids[:18], 6), exact_answers):
        got = index.search(q, 3)
        assert got[0][0] == before[0][0] == source
        assert_exact_scores(settings, got, q)
    # The windows read back from the exact index are the ones the descriptor files hold.
    store = DescriptorStore(settings.data_dir)
    x, fov = index.backend.store.windows(ids[3])
    np.testing.assert_allclose(np.asarray(x, np.float32), store.load(ids[3]).windows.descriptors,
                               atol=1e-3)


def test_compact_snapshot_round_trip_and_rebuild_on_mismatch(compact_db, db_engine):
    settings, ids, index = compact_db
    index.remove(ids[0])
    index.snapshot()
    index_dir = settings.index_dir
    manifest = json.loads((index_dir / "manifest.json").read_text())
    assert manifest["backend"] == "faiss-compact" and len(manifest["coarse"]) == len(FOVS)
    # The snapshot lists 23 panoramas, the DB has 24 ready: stale, rebuilt (then snapshotted).
    fresh = PanoramaIndex(settings, FP)
    assert fresh.load_or_rebuild(db_engine) == "rebuilt" and fresh.n_panoramas == 24

    loaded = PanoramaIndex(settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    assert loaded.is_compact and loaded.n_panoramas == 24 and len(loaded) == len(fresh)
    for _, q in window_queries(settings, ids, 8, seed=3):
        for fov in (None, 90.0):
            assert loaded.search(q, 3, fov_deg=fov) == fresh.search(q, 3, fov_deg=fov)
    # A loaded index is live: remove and add work on the restored coarse indices and store.
    assert loaded.remove(ids[1]) and ids[1] not in loaded.panorama_ids
    new = make_ready(settings, db_engine, 200, fovs=FOVS)
    loaded.sync(db_engine)
    (pid, q), = window_queries(settings, [new], 1)
    assert loaded.search(q, 1)[0][0] == new

    # Mismatch: other compact settings, exact mode, a corrupt coarse file, a missing segment.
    assert PanoramaIndex(compact_settings(settings, index_compact_window_step=2), FP) \
        .load_or_rebuild(db_engine) == "rebuilt"
    assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "rebuilt"  # step 2's
    assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "loaded"
    exact = PanoramaIndex(settings.model_copy(update={"index_mode": "exact"}), FP)
    assert exact.load_or_rebuild(db_engine) == "rebuilt" and not exact.is_compact
    # An exact snapshot: a compact-mode start loads it and converts it (25 >= 20 panoramas).
    converted = PanoramaIndex(settings, FP)
    assert converted.load_or_rebuild(db_engine) == "loaded" and converted.is_compact
    converted.snapshot()
    manifest = json.loads((index_dir / "manifest.json").read_text())
    path = index_dir / manifest["coarse"][0]["file"]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "rebuilt"
    for suffix in (".scale", ".i8"):  # a segment's file missing
        manifest = json.loads((index_dir / "manifest.json").read_text())
        (segment,) = manifest["store"]["segments"]
        assert segment["encoding"] == "int8"  # the descriptor files' windows: held exactly
        (index_dir / f"{segment['name']}{suffix}").unlink()
        assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_a_snapshot_with_float16_segments_restarts_without_a_rebuild(compact_db, db_engine):
    """A snapshot written before int8 segments: its float16 segment loads and scores as the
    int8 one of the same windows; the next snapshot keeps it; compacting it writes int8."""
    settings, ids, index = compact_db
    index.snapshot()
    index_dir = settings.index_dir
    manifest = json.loads((index_dir / "manifest.json").read_text())
    (entry,) = manifest["store"]["segments"]
    assert entry.pop("encoding") == "int8"  # the entry as it was written before int8 segments
    name, rows = entry["name"], entry["rows"]
    int8 = open_segment(index_dir, name, rows, DIM, INT8)
    writer = SegmentWriter(index_dir, DIM, FLOAT16)  # the same windows, as float16 held them
    writer.write(int8.values(0, rows).astype(np.float16), int8.fov_deg)
    legacy = writer.close()
    for suffix in (".i8", ".scale", ".fov"):
        (index_dir / f"{name}{suffix}").unlink()
    for suffix in (".f16", ".fov"):
        (index_dir / f"{legacy.name}{suffix}").rename(index_dir / f"{name}{suffix}")
    (index_dir / "manifest.json").write_text(json.dumps(manifest))

    loaded = PanoramaIndex(settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    assert [s.encoding for s in loaded.backend.store.segments] == [FLOAT16]
    for _, q in window_queries(settings, ids, 8, seed=4):
        for fov in (None, 60.0):
            got, expected = loaded.search(q, 3, fov_deg=fov), index.search(q, 3, fov_deg=fov)
            assert [p for p, _ in got] == [p for p, _ in expected]
            np.testing.assert_allclose([s for _, s in got], [s for _, s in expected], rtol=0, atol=1e-6)
    for pid in ids[:20]:  # most of the float16 segment dead: compacted into int8
        loaded.remove(pid)
    loaded.snapshot()
    manifest = json.loads((index_dir / "manifest.json").read_text())
    assert [s["encoding"] for s in manifest["store"]["segments"]] == ["float16"]  # kept as it is
    assert loaded.backend.store.compact() == 1
    assert [s.encoding for s in loaded.backend.store.segments] == [INT8]
    for pid, q in window_queries(settings, ids[20:], 4, seed=5):
        assert loaded.search(q, 1)[0][0] == pid


def test_coarse_rows_take_every_step_th_window_per_fov_and_nlist_grows_with_size():
    fov = np.repeat(np.asarray(FOVS), 6)
    rows = coarse_rows(fov, 3)
    assert {k: v.tolist() for k, v in rows.items()} == {60.0: [0, 3], 90.0: [6, 9], 120.0: [12, 15]}
    assert auto_nlist(100) == 16 and auto_nlist(1_600_000) == 1024 and auto_nlist(10**9) == 1024
    assert auto_nlist(160_000) == 512


def test_auto_nprobe_visits_the_same_share_of_lists_at_every_size():
    assert [auto_nprobe(n) for n in (8, 16, 128, 256, 512, 1024)] == [8, 16, 16, 16, 32, 64]
    assert CompactConfig().nprobe == 0  # the default is the automatic one


def test_compact_with_whitening_scores_as_the_exact_whitened_index(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(24)]
    settings = compact_settings(db_settings, whitening=True, whitening_dim=8)
    index = PanoramaIndex(settings, FP)
    index.rebuild(db_engine)
    exact = PanoramaIndex(settings.model_copy(update={"index_mode": "exact"}), FP)
    exact.rebuild(db_engine)
    assert index.is_compact and index.whitening is not None and index.dim == 8
    for _source, q in window_queries(settings, ids, 10, seed=21, noise=0.02):
        got, expected = index.search(q, 2), exact.search(q, 2)
        assert got[0][0] == expected[0][0]
        assert abs(got[0][1] - expected[0][1]) < SCORE_ATOL


def test_fast_scan_codes_added_after_removals_find_their_own_vectors(tmp_path, monkeypatch):
    """FAISS 1.16's fast-scan lists keep a removed code's moved copy in the freed slot and
    pack new codes over it by XOR: without `_clear_stale_slots` some of the vectors added
    after removals no longer find themselves (5% here)."""
    from app.index.faiss import compact as faiss_compact

    rng = np.random.default_rng(3)
    dim, n = 32, 600
    x = rng.normal(size=(n, 1, dim)).astype(np.float32)
    x /= np.linalg.norm(x, axis=2, keepdims=True)
    fov = np.array([90.0])
    config = CompactConfig(factory="IVF4,PQ16x4fs", window_step=1, candidates=1,
                           exact_max_panoramas=0)

    def run() -> tuple[float, float]:
        index = build(((p, x[p], fov) for p in range(n // 2)), n // 2, config,
                      tmp_path / str(len(list(tmp_path.iterdir()))))
        index.config = CompactConfig(**{**vars(config), "nprobe": 4})  # every list
        removed = list(range(0, n // 2, 7))
        for p in removed:
            assert index.remove(p)
        for p in range(n // 2, n):
            index.add(p, x[p], fov)
        found = [index.search(x[p], 1)[0].panorama_id == p
                 for p in range(n) if p not in removed]
        late = np.mean(found[-(n // 2):])  # the panoramas added after the removals
        gone = [h.panorama_id for p in removed for h in index.search(x[p], 3)]
        assert not set(gone) & set(removed)
        return float(np.mean(found)), float(late)

    assert run() == (1.0, 1.0)
    monkeypatch.setattr(faiss_compact, "_clear_stale_slots", lambda index, before: None)
    assert run()[1] < 0.99  # the FAISS behaviour the fix works around
