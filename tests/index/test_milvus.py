"""The Milvus backend's own promises, on milvus-lite (each test its own ``.db``): the GPS prior
is a filter in the engine (an id list, or the lat/lon box then the exact id check), writes are
seen at once by another client, top n distinct without the engine's group-by, a replaced
panorama leaves no stale rows, a snapshot that does not match the collection is rebuilt, and
clear 503 errors when the engine cannot be used. The contract every backend keeps is
`test_backend_contract.py` (there as ``milvus-lite`` and ``milvus-server``)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("milvus_lite")

from app.api.errors import http_status_for  # noqa: E402
from app.exceptions import ConfigurationError, IndexBackendUnavailableError  # noqa: E402
from app.index import PanoramaIndex  # noqa: E402
from app.index.backend_choice import choose_backends  # noqa: E402
from app.index.milvus_client import MilvusCollection, supports_group_by  # noqa: E402
from tests.index.support import FOVS, FP, make_ready, milvus_lite_kind, milvus_lite_settings  # noqa: E402
from tests.index.test_backend_contract import FOV_DEG, N_WINDOWS, assert_exact_hits, query_from, unit  # noqa: E402


@pytest.fixture
def windows():
    rng = np.random.default_rng(5)
    return {10 + i: unit(rng.normal(size=(N_WINDOWS, 16))) for i in range(30)}


def build(directory, windows, **config):
    kind = milvus_lite_kind(directory, **config)
    return kind, kind.prepare(((p, x, FOV_DEG) for p, x in windows.items()), len(windows))()


def spy_on_filters(backend, monkeypatch) -> list[tuple[str, list[int]]]:
    """Record each engine search's filter and the panoramas the engine returned."""
    calls: list[tuple[str, list[int]]] = []
    search = backend.collection.search

    def recording(q, limit, expr, group_by):
        found = search(q, limit, expr, group_by)
        calls.append((expr, [pid for pid, _, _ in found]))
        return found

    monkeypatch.setattr(backend.collection, "search", recording)
    return calls


def test_the_gps_prior_is_pushed_into_the_engine(tmp_path, windows, monkeypatch):
    _, backend = build(tmp_path, windows, in_list_max=4)
    calls = spy_on_filters(backend, monkeypatch)
    q = query_from(windows[20], 5)
    small = {12, 20, 31}
    hits = backend.search(q, 3, allowed_ids=small)
    assert calls[-1][0] == "panorama_id in [12, 20, 31]" and set(calls[-1][1]) <= small
    assert [h.panorama_id for h in hits][0] == 20 and {h.panorama_id for h in hits} == small
    # A larger prior: the box of its positions (FakeCatalog: panorama p at (p/1000, -p/500)) is
    # the engine's filter, so the engine returns nothing outside it; the ids are checked after.
    large = {14, 16, 20, 24, 30}
    hits = backend.search(q, 4, allowed_ids=large | {99_999}, fov_deg=88.0)
    expr, returned = calls[-1]
    assert expr == ("fov_cdeg == 9000 and lat >= 0.014 and lat <= 0.03 and lon >= -0.06 and "
                    "lon <= -0.028")
    assert returned and all(14 <= p <= 30 for p in returned)
    assert len(hits) == 4 and {h.panorama_id for h in hits} <= large
    assert_exact_hits(hits, {p: windows[p] for p in large}, q, 90.0)
    assert hits[0].panorama_id == 20


def test_writes_are_seen_at_once_by_another_client(tmp_path, windows):
    kind, backend = build(tmp_path, windows)
    other = MilvusCollection(kind.config)  # another connection to the same engine
    x = unit(np.random.default_rng(1).normal(size=(N_WINDOWS, 16)))
    backend.add(500, x, FOV_DEG)  # not flushed: milvus-lite holds it in memory
    assert other.count("panorama_id == 500") == N_WINDOWS
    assert backend.search(query_from(x, 2), 1)[0][:1] == (500,)
    backend.remove(500)
    assert other.count("panorama_id == 500") == 0
    assert 500 not in {h.panorama_id for h in backend.search(query_from(x, 2), 40)}
    # A panorama another process wrote is deleted too (this process does not hold it).
    other.upsert([{"pk": 600 << 20, "panorama_id": 600, "window": 0, "n_windows": 1,
                   "fov_cdeg": 9000, "lat": 0.0, "lon": 0.0, "vector": x[0]}])
    assert backend.remove(600) is False and other.count("panorama_id == 600") == 0


def test_rows_it_does_not_hold_are_dropped_and_the_limit_grows(tmp_path, windows, monkeypatch):
    """Rows another process wrote (panorama 700, not synced here) best match the query: they
    are left out, with and without the engine's group-by (a 2.3 server has none)."""
    _, backend = build(tmp_path, windows)
    assert backend.collection.group_by  # milvus-lite 3 groups by panorama
    q = query_from(windows[15], 7)
    cases = ((5, None), (30, None), (8, 60.0))
    expected = [backend.search(q, n, fov_deg=fov) for n, fov in cases]
    near = unit(q + 0.01 * np.random.default_rng(3).normal(size=(200, 16)))
    backend.collection.upsert([
        {"pk": (700 << 20) | w, "panorama_id": 700, "window": w, "n_windows": 200,
         "fov_cdeg": 6000, "lat": 0.0, "lon": 0.0, "vector": near[w]} for w in range(200)
    ])
    calls = spy_on_filters(backend, monkeypatch)
    for group_by in (True, False):
        monkeypatch.setattr(backend.collection, "group_by", group_by)
        calls.clear()
        assert [backend.search(q, n, fov_deg=fov) for n, fov in cases] == expected
        assert len(calls) > len(cases)  # the first limit held panorama 700 only: it grew
    assert len(expected[1]) == 30 and 700 in calls[0][1]


def test_a_replaced_panorama_leaves_no_stale_rows(tmp_path, windows):
    kind, backend = build(tmp_path, windows)
    fewer = unit(np.random.default_rng(2).normal(size=(6, 16)))
    backend.add(11, fewer, FOV_DEG[:6])
    assert backend.collection.count("panorama_id == 11") == 6 and backend.windows[11] == 6
    # A rebuild where a panorama has fewer windows than the collection holds for it.
    windows[12] = fewer
    rebuilt = kind.prepare(((p, x, FOV_DEG[:len(x)]) for p, x in windows.items() if p != 13), 29)()
    assert rebuilt.collection.count("panorama_id == 12") == 6
    # 13 was held before and the ready set is unknown (FakeCatalog): deleted.
    assert rebuilt.collection.count("panorama_id == 13") == 0
    assert rebuilt.collection.count() == 28 * N_WINDOWS + 6


def test_a_snapshot_that_does_not_match_the_collection_is_rebuilt(db_settings, db_engine):
    settings = db_settings.model_copy(update=milvus_lite_settings(db_settings))
    ids = [make_ready(settings, db_engine, seed, fovs=FOVS) for seed in range(5)]
    assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "rebuilt"
    index = PanoramaIndex(settings, FP)
    assert index.load_or_rebuild(db_engine) == "loaded"  # the collection matches: no rebuild
    collection = index.backend.collection
    collection.delete(f"panorama_id == {ids[2]}")  # lost behind the index's back
    stray = {"pk": 9999 << 20, "panorama_id": 9999, "window": 0, "n_windows": 1, "fov_cdeg": 9000,
             "lat": 0.0, "lon": 0.0, "vector": np.ones(16, np.float32) / 4}
    collection.upsert([stray])  # a panorama the DB does not have
    again = PanoramaIndex(settings, FP)
    assert again.load_or_rebuild(db_engine) == "rebuilt"
    assert collection.count(f"panorama_id == {ids[2]}") == N_WINDOWS
    assert collection.count("panorama_id == 9999") == 0  # not ready: deleted by the rebuild
    assert again.panorama_ids == set(ids) and collection.count() == 5 * N_WINDOWS
    collection.client.drop_collection(collection.config.collection)
    assert PanoramaIndex(settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_an_unreachable_server_is_a_503_that_says_what_to_do(db_settings):
    settings = db_settings.model_copy(update={"index_uri": "http://127.0.0.1:1", "index_timeout_s": 1.0})
    with pytest.raises(IndexBackendUnavailableError) as caught:
        PanoramaIndex(settings, FP)
    message = caught.value.message
    assert message.startswith("index backend unavailable: connecting (Milvus at http://127.0.0.1:1")
    assert "unset PANOLOC_INDEX_URI" in message and http_status_for(caught.value) == 503


def test_a_milvus_lite_file_open_in_another_process_is_a_503(db_settings, tmp_path):
    """E.g. `panoloc reindex` while the API runs on the same milvus-lite file."""
    settings = db_settings.model_copy(update=milvus_lite_settings(db_settings))
    settings.index_dir.mkdir(parents=True, exist_ok=True)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from pymilvus import MilvusClient; "
         "MilvusClient(sys.argv[1]); print('open', flush=True); time.sleep(60)", settings.index_uri],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(IndexBackendUnavailableError, match="serves one process at a time"):
            PanoramaIndex(settings, FP)
    finally:
        holder.kill()
        holder.wait()


def test_without_pymilvus_the_error_says_what_to_install(db_settings, monkeypatch):
    monkeypatch.setitem(sys.modules, "pymilvus", None)  # import pymilvus -> ImportError
    settings = db_settings.model_copy(update=milvus_lite_settings(db_settings))
    with pytest.raises(IndexBackendUnavailableError, match=r"pip install 'panoloc\[milvus\]'"):
        PanoramaIndex(settings, FP)


def test_whitening_is_refused_with_a_shared_server(db_settings):
    settings = db_settings.model_copy(update={"index_uri": "http://milvus:19530", "whitening": True})
    with pytest.raises(ConfigurationError, match="PANOLOC_WHITENING"):
        choose_backends(settings)


@pytest.mark.parametrize("version, grouped", [
    ("v2.3.5-lite", False), ("v2.3.21", False), ("v2.4.0", True), ("v2.5.4", True),
    ("milvus_lite-3.2.2", True), ("unknown", False),
])
def test_group_by_is_used_where_the_engine_has_it(version, grouped):
    assert supports_group_by(version) is grouped
