"""A bounded load test against a real server on 127.0.0.1: 1,000 indexed panoramas (synthetic
descriptors), 300 queries at concurrency 8 while 20 real panoramas are ingested by the
server's in-process worker. Zero errors; every ingestion ends ready; p50/p95 printed.

It stops by itself (pytest-timeout and per-request timeouts); loopback only.
"""

from __future__ import annotations

import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from tests.support import seed_synthetic_panoramas, settings_env, wait_for
from tests.support.images import pano_jpeg, photo_jpeg
from tests.support.processes import ServerProcess

N_PANORAMAS = 1_000
N_QUERIES = 300
CONCURRENCY = 8
N_INGESTIONS = 20


def _percentile_ms(values_s: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values_s) * 1000.0, q))


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_queries_under_load_with_concurrent_ingestion(make_settings, data_dir, tmp_path) -> None:
    settings = make_settings()
    seeded = seed_synthetic_panoramas(settings, N_PANORAMAS, seed=42)
    assert len(seeded) == N_PANORAMAS
    from app.core.db import dispose_engines

    dispose_engines()
    env = settings_env(data_dir, worker_poll_s=0.05, index_refresh_s=0.5)
    photos = [photo_jpeg(seed=500 + i, width=160 + 8 * (i % 5), height=120) for i in range(16)]
    panoramas = [pano_jpeg(seed=2000 + i) for i in range(N_INGESTIONS)]

    latencies_s: list[float] = []
    errors: list[str] = []
    ingested_ids: list[int] = []
    lock = threading.Lock()

    with ServerProcess(env, with_worker=True, log_path=tmp_path / "server.log") as server:
        server.wait_ready(timeout_s=120)
        limits = httpx.Limits(max_connections=CONCURRENCY + 2)
        with httpx.Client(base_url=server.base_url, timeout=60, limits=limits) as client:
            first = client.post("/query", files={"image": ("q.jpg", photos[0])}).json()
            assert first["n_panoramas"] == N_PANORAMAS, first

            def one_query(i: int) -> None:
                started = time.perf_counter()
                try:
                    response = client.post(
                        "/query", files={"image": (f"q{i}.jpg", photos[i % len(photos)])},
                        data={"top_n": "5"},
                    )
                    elapsed = time.perf_counter() - started
                    if response.status_code != 200:
                        raise RuntimeError(f"{response.status_code}: {response.text[:200]}")
                    body = response.json()
                    if len(body["results"]) != 5:
                        raise RuntimeError(f"{len(body['results'])} results")
                    with lock:
                        latencies_s.append(elapsed)
                except Exception as exc:  # noqa: BLE001 - every failure is counted
                    with lock:
                        errors.append(f"query {i}: {exc!r}")

            def ingest_all() -> None:
                for i, data in enumerate(panoramas):
                    try:
                        response = client.post(
                            "/panoramas", files={"image": (f"p{i}.jpg", data)},
                            data={"lat": str(46.0 + i * 1e-3), "lon": "7.0"},
                        )
                        if response.status_code != 202:
                            raise RuntimeError(f"{response.status_code}: {response.text[:200]}")
                        with lock:
                            ingested_ids.append(response.json()["id"])
                    except Exception as exc:  # noqa: BLE001
                        with lock:
                            errors.append(f"upload {i}: {exc!r}")
                    time.sleep(0.05)

            started = time.perf_counter()
            uploader = threading.Thread(target=ingest_all, name="uploader")
            uploader.start()
            with ThreadPoolExecutor(max_workers=CONCURRENCY) as pool:
                list(pool.map(one_query, range(N_QUERIES)))
            uploader.join(timeout=300)
            wall_s = time.perf_counter() - started

            def statuses() -> dict[int, str]:
                return {pid: client.get(f"/panoramas/{pid}").json()["status"]
                        for pid in ingested_ids}

            all_ready = wait_for(lambda: set(statuses().values()) == {"ready"}, 180, 0.5)
            final_statuses = statuses()
            searchable = wait_for(
                lambda: client.post("/query", files={"image": ("q.jpg", photos[1])}).json()[
                    "n_panoramas"] == N_PANORAMAS + N_INGESTIONS, 10, 0.3)
        log_tail = server.log_tail(5000)

    p50, p95 = _percentile_ms(latencies_s, 50), _percentile_ms(latencies_s, 95)
    print(
        f"\nload: {N_QUERIES} queries at concurrency {CONCURRENCY} against {N_PANORAMAS} "
        f"panoramas (+{N_INGESTIONS} ingested meanwhile) in {wall_s:.1f} s: "
        f"p50 {p50:.1f} ms, p95 {p95:.1f} ms, max {max(latencies_s) * 1000:.1f} ms, "
        f"mean {statistics.mean(latencies_s) * 1000:.1f} ms, "
        f"{len(latencies_s) / wall_s:.1f} queries/s, errors {len(errors)}"
    )
    assert not errors, errors[:10]
    assert len(latencies_s) == N_QUERIES
    assert len(ingested_ids) == N_INGESTIONS and len(set(ingested_ids)) == N_INGESTIONS
    assert all_ready, final_statuses
    assert searchable, "the ingested panoramas did not all become searchable"
    assert "Traceback" not in log_tail, log_tail
