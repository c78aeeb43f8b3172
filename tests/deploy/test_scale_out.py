"""Scaled out: 2 API processes + 2 worker processes on ONE PostgreSQL (a fresh schema) and one
shared data directory (images, descriptors, index snapshots), as the README's "Scaling out"
describes, once per index backend:

- ``faiss``: each API holds its own in-process FAISS index, synced from the DB every
  ``index_refresh_s``;
- ``milvus-server``: both APIs use one Milvus standalone server (the ``milvus`` package,
  `tests.support.milvus`) through ``PANOLOC_INDEX_URI``; skipped, with the reason, while the
  Milvus backend or the packages are not there.

Twelve small synthetic panoramas are uploaded, alternately through each API, and processed by
the two workers. Then: every panorama was claimed and extracted exactly once (the queue's
leases); both APIs index the same panoramas and vectors, none twice; both give the same answers
(ids, order, scores and headings to 1e-6) to the same queries, every panorama ranked, with and
without a GPS prior; a panorama deleted through API 1 is gone from API 1's next answer and from
API 2's next answer (it syncs with the DB before searching), and another one, with no query to
API 2, from API 2's index within the refresh interval (its refresher; plus scheduling slack);
after both APIs stop at once (both writing their snapshot into the one data directory) a third
API started on it gives the same answers.
"""

from __future__ import annotations

import re
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from typing import NamedTuple

import httpx
import pytest
from sqlalchemy import create_engine, text

from app.vision.projection import render_perspective
from tests.support import (
    PANO_HEIGHT_PX,
    postgres_schema_url,
    postgres_unreachable_reason,
    settings_env,
    settings_kwargs,
    wait_for,
)
from tests.support.images import encode, synthetic_panorama
from tests.support.milvus import milvus_server, milvus_server_unavailable_reason
from tests.support.processes import ServerProcess, WorkerProcess

pytestmark = [pytest.mark.multiprocess, pytest.mark.postgres, pytest.mark.slow]

N_PANORAMAS = 12
#: The APIs poll the DB this often (PANOLOC_INDEX_REFRESH_S).
REFRESH_S = 0.5
#: With no query to it, API 2's refresher must forget a panorama deleted through API 1 within
#: REFRESH_S plus this: one sync pass and the scheduling of 4 busy processes on 2 shared cores
#: (measured 0.3-1.1 s at load average 6-9).
DELETE_SLACK_S = 2.5
#: Scores, headings and confidences of the two APIs agree to this.
TOLERANCE = 1e-6
LAT0, LON0, SPACING_DEG = 47.0, 8.0, 0.001  # panoramas ~111 m apart on a north-south line
#: Queries: (index of the panorama the photo is rendered from, yaw in the panorama, degrees).
QUERIES = [(1, 40.0), (4, 135.0), (7, -100.0), (10, 15.0)]
QUERY_FOV_DEG = 90.0


def _panorama_rgb(i: int):
    return synthetic_panorama(500 + i, PANO_HEIGHT_PX)


def _query_photo(i: int, yaw_deg: float) -> bytes:
    return encode(render_perspective(_panorama_rgb(i), yaw_deg, 0.0, QUERY_FOV_DEG, 192, 144))


class IndexBackend(NamedTuple):
    name: str
    env: dict[str, str]  # added to every process's environment
    milvus_port: int | None = None


@pytest.fixture(params=["faiss", pytest.param("milvus-server", marks=pytest.mark.milvus)])
def index_backend(request, tmp_path) -> Iterator[IndexBackend]:
    """One index backend, its server (if any) running for the test."""
    if request.param == "faiss":
        yield IndexBackend("faiss", {})
        return
    reason = milvus_server_unavailable_reason()
    if reason:
        pytest.skip(reason)
    with milvus_server(tmp_path / "milvus") as port:
        yield IndexBackend("milvus-server", {"PANOLOC_INDEX_URI": f"http://127.0.0.1:{port}"},
                           port)


def _milvus_collections(port: int) -> dict[str, int]:
    """Collection -> rows (strongly consistent ``count(*)``) on the Milvus server: proof that
    the APIs used it, not a FAISS index of their own."""
    from pymilvus import MilvusClient

    client = MilvusClient(uri=f"http://127.0.0.1:{port}")
    try:
        return {name: int(client.query(name, filter="", output_fields=["count(*)"],
                                       consistency_level="Strong")[0]["count(*)"])
                for name in client.list_collections()}
    finally:
        client.close()


@pytest.fixture
def database_url():
    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with postgres_schema_url() as url:
        yield url


def _metric(base_url: str, name: str) -> float:
    body = httpx.get(base_url + "/metrics", timeout=10).text
    match = re.search(rf"^{name} (\S+)$", body, re.MULTILINE)
    assert match, f"{name} missing from {base_url}/metrics"
    return float(match.group(1))


def _index_size(base_url: str) -> tuple[int, int]:
    """(panoramas, vectors) in the API's index, from its /metrics."""
    return (int(_metric(base_url, "panoloc_index_panoramas")),
            int(_metric(base_url, "panoloc_index_vectors")))


def _query(client: httpx.Client, photo: bytes, **fields) -> dict:
    """The API's answer, every panorama ranked (top_n = all of them)."""
    data = {"fov_deg": str(QUERY_FOV_DEG), "top_n": str(N_PANORAMAS),
            **{k: str(v) for k, v in fields.items()}}
    response = client.post("/query", files={"image": ("q.jpg", photo, "image/jpeg")}, data=data)
    assert response.status_code == 200, response.text
    return response.json()


def _ids(answer: dict) -> list[int]:
    return [r["panorama_id"] for r in answer["results"]]


def _assert_same_answers(a: dict, b: dict, what: str) -> None:
    assert a["n_panoramas"] == b["n_panoramas"], what
    ids_a = [(r["panorama_id"], r["member_panorama_ids"]) for r in a["results"]]
    ids_b = [(r["panorama_id"], r["member_panorama_ids"]) for r in b["results"]]
    assert ids_a == ids_b, f"{what}: the APIs ranked differently: {ids_a} vs {ids_b}"
    for ra, rb in zip(a["results"], b["results"]):
        for field in ("score", "heading_deg", "confidence", "heading_margin", "fov_deg"):
            assert abs(ra[field] - rb[field]) <= TOLERANCE, (
                f"{what}: panorama {ra['panorama_id']} {field} {ra[field]} vs {rb[field]}")


def _rows(database_url: str) -> dict[int, dict]:
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text(
                "SELECT id, status, attempts, lease_owner, error FROM panoramas")).mappings()
            return {int(r["id"]): dict(r) for r in rows}
    finally:
        engine.dispose()


def _claims(workers: list[WorkerProcess]) -> dict[str, list[int]]:
    return {w.worker_id: [int(p) for p in re.findall(r"claimed panorama (\d+)", w.log())]
            for w in workers}


def _stop_together(servers: list[ServerProcess]) -> None:
    """SIGTERM every server at once (so their last snapshots are written concurrently)."""
    for server in servers:
        if server.proc.poll() is None:
            server.proc.send_signal(signal.SIGTERM)
    for server in servers:
        try:
            server.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
        server.stop()


@pytest.mark.timeout(300)
def test_two_apis_two_workers_one_database_agree(index_backend, database_url, tmp_path):
    backend = index_backend.name
    started = time.monotonic()
    data_dir = tmp_path / "data"
    overrides = dict(database_url=database_url, index_refresh_s=REFRESH_S,
                     spatial_rescoring=True, worker_lease_s=30.0)
    env = {**settings_env(data_dir, **overrides), **index_backend.env}

    # All four at once: they also race to migrate the empty schema (an advisory lock).
    apis = [ServerProcess(env, log_path=tmp_path / f"api-{i}.log") for i in (1, 2)]
    workers = [WorkerProcess(env, tmp_path / f"worker-{i}.log") for i in (1, 2)]
    extra: list[ServerProcess] = []
    try:
        for api in apis:
            api.wait_ready(timeout_s=120)
        assert wait_for(lambda: all(" started" in w.log() for w in workers), 60), \
            [w.log()[-2000:] for w in workers]
        clients = [httpx.Client(base_url=api.base_url, timeout=60) for api in apis]

        # --- ingest, spread across the two APIs -------------------------------------------
        ids: list[int] = []
        for i in range(N_PANORAMAS):
            response = clients[i % 2].post(
                "/panoramas",
                files={"image": (f"p{i}.jpg", encode(_panorama_rgb(i)), "image/jpeg")},
                data={"lat": str(LAT0 + i * SPACING_DEG), "lon": str(LON0),
                      "heading_deg": str(10.0 * i)})
            assert response.status_code == 202, response.text
            ids.append(response.json()["id"])
        assert len(set(ids)) == N_PANORAMAS

        def all_ready() -> bool:
            return clients[1].get("/panoramas", params={"status": "ready"}).json()["total"] \
                == N_PANORAMAS

        assert wait_for(all_ready, 120, 0.25), [w.log()[-2000:] for w in workers]
        ingested_s = time.monotonic() - started

        # --- nothing processed twice --------------------------------------------------------
        rows = _rows(database_url)
        assert sorted(rows) == sorted(ids)
        for pid, row in rows.items():
            assert (row["status"], row["attempts"], row["lease_owner"], row["error"]) == \
                ("ready", 1, None, None), (pid, row)
        claims = _claims(workers)
        assert Counter(p for c in claims.values() for p in c) == Counter(ids), claims
        assert all(claims.values()), f"one worker did all the work: {claims}"
        descriptor_files = sorted((data_dir / "descriptors").glob("*.npz"))
        assert len(descriptor_files) == N_PANORAMAS, descriptor_files

        from app.core.config import Settings
        from app.storage import DescriptorStore

        store = DescriptorStore(Settings(**settings_kwargs(data_dir, **overrides)).data_dir)
        windows = {pid: len(store.load(pid).windows) for pid in ids}

        # --- both APIs index the same panoramas, each once ------------------------------------
        expected = (N_PANORAMAS, sum(windows.values()))
        assert wait_for(lambda: all(_index_size(a.base_url) == expected for a in apis),
                        10 * REFRESH_S + 10), [_index_size(a.base_url) for a in apis]

        # --- the same answers from both ---------------------------------------------------------
        photos = [_query_photo(i, yaw) for i, yaw in QUERIES]
        prior = dict(lat=LAT0 + 4 * SPACING_DEG, lon=LON0, radius_m=250.0)  # panoramas 2..6

        def answers(client: httpx.Client) -> list[dict]:
            return [_query(client, photo) for photo in photos] + [_query(client, photos[1], **prior)]

        first = [answers(c) for c in clients]
        for k, (a, b) in enumerate(zip(*first)):
            _assert_same_answers(a, b, f"query {k} ({backend})")
            assert a["n_panoramas"] == N_PANORAMAS and a["results"], a
        # The tiny test backbone does not find the right panorama; what matters here is that
        # the answers depend on the query (two APIs agreeing on one constant list is no test).
        rankings = {tuple(_ids(a)) for a in first[0][:len(QUERIES)]}
        assert len(rankings) > 1, rankings
        assert all(len(a["results"]) == N_PANORAMAS for a in first[0][:len(QUERIES)])
        in_prior = set(_ids(first[0][-1]))
        assert in_prior and in_prior <= set(ids[2:7]), in_prior

        # --- DELETEs through API 1 of panoramas uploaded through API 2 --------------------------
        gone = [ids[QUERIES[0][0]], ids[QUERIES[2][0]]]
        assert all(g in _ids(first[1][0]) for g in gone)  # so that "not in" below can fail
        # (a) API 2's very next query: it syncs with the DB before searching (README, "Ready
        # means searchable"); API 1 forgot it at once.
        assert clients[0].delete(f"/panoramas/{gone[0]}").status_code == 204
        assert gone[0] not in _ids(_query(clients[0], photos[0]))
        assert gone[0] not in _ids(_query(clients[1], photos[0]))
        # (b) with no query to API 2: its refresher forgets it within the refresh interval.
        assert clients[0].delete(f"/panoramas/{gone[1]}").status_code == 204
        deleted_at = time.monotonic()
        assert wait_for(lambda: _index_size(apis[1].base_url)[0] == N_PANORAMAS - 2,
                        REFRESH_S + DELETE_SLACK_S, 0.05), \
            f"API 2 still indexes panorama {gone[1]} {REFRESH_S + DELETE_SLACK_S} s after its DELETE"
        delete_lag_s = time.monotonic() - deleted_at
        expected = (N_PANORAMAS - 2, expected[1] - windows[gone[0]] - windows[gone[1]])
        assert wait_for(lambda: all(_index_size(a.base_url) == expected for a in apis), 5), \
            [_index_size(a.base_url) for a in apis]
        after_delete = [answers(c) for c in clients]
        for k, (a, b) in enumerate(zip(*after_delete)):
            _assert_same_answers(a, b, f"query {k} after the delete ({backend})")
            assert a["n_panoramas"] == N_PANORAMAS - 2
            assert not set(gone) & set(_ids(a))
        for c in clients:
            c.close()

        # --- both stop at once; a third API on the same data directory agrees ------------------
        _stop_together(apis)
        third = ServerProcess(env, log_path=tmp_path / "api-3.log")
        extra.append(third)
        third.wait_ready(timeout_s=120)
        with httpx.Client(base_url=third.base_url, timeout=60) as client:
            assert wait_for(lambda: _index_size(third.base_url) == expected, 10), \
                _index_size(third.base_url)
            for k, (a, b) in enumerate(zip(after_delete[0], answers(client))):
                _assert_same_answers(a, b, f"query {k} after a restart ({backend})")
        restart_log = third.log_tail(200_000)
        how = ("loaded its snapshot" if "index snapshot loaded" in restart_log
               else "rebuilt" if "rebuilding the index" in restart_log else None)
        assert how, restart_log[-3000:]
        # -s shows the numbers the README's "Scaling out" section quotes.
        print(f"\n[{backend}] ingest of {N_PANORAMAS} through 2 APIs + 2 workers: "
              f"{ingested_s:.1f} s from start; claims {dict((k, len(v)) for k, v in claims.items())};"
              f" API 2's refresher forgot a delete after {delete_lag_s:.2f} s; API 3 {how}; "
              f"total {time.monotonic() - started:.1f} s")
    finally:
        _stop_together(apis + extra)
        for worker in workers:
            worker.stop()
    logs = {p.name: p.read_text(errors="replace") for p in tmp_path.glob("*.log")}
    for name, log in logs.items():
        assert "Traceback" not in log, f"{name}:\n{log[-3000:]}"
    if index_backend.milvus_port is not None:
        collections = _milvus_collections(index_backend.milvus_port)
        assert collections and any(collections.values()), collections
