"""Under query load the probes still answer at once, and queries past
``max_pending_queries`` get 503 + Retry-After instead of piling up: against a real uvicorn
server on 127.0.0.1 whose model thread is held busy by the test (so that no query can finish
until it lets go). The latency figures are in ``bench/probe_latency.py``, not here."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from tests.support import wait_for
from tests.support.images import photo_jpeg
from tests.support.processes import ThreadedServer

#: More than the 40 threads of the server's thread pool, where the queries wait for the model.
MANY_QUERIES = 48
#: A probe "answers at once": generous for two shared CPU cores, far below a blocked probe.
PROBE_DEADLINE_S = 1.0


class _BusyModel:
    """Holds the model's single torch thread until `release` (a long CNN call, in effect)."""

    def __init__(self, model):
        self.release = threading.Event()
        started = threading.Event()

        def hold() -> None:
            started.set()
            self.release.wait(60)

        self.thread = threading.Thread(target=model.run, args=(hold,), daemon=True)
        self.thread.start()
        assert started.wait(10)

    def __enter__(self) -> _BusyModel:
        return self

    def __exit__(self, *exc) -> None:
        self.release.set()
        self.thread.join(10)


@pytest.fixture
def server(make_settings):
    servers: list[ThreadedServer] = []

    def start(**overrides) -> ThreadedServer:
        from app.main import create_app

        servers.append(ThreadedServer(create_app(make_settings(**overrides))))
        return servers[-1]

    yield start
    for s in servers:
        s.stop()


def _post_query(base_url: str, image: bytes, timeout_s: float = 60.0) -> httpx.Response:
    return httpx.post(f"{base_url}/query", files={"image": ("q.jpg", image, "image/jpeg")},
                      timeout=timeout_s)


def _timed(method: str, url: str) -> tuple[int, float]:
    started = time.perf_counter()
    response = httpx.request(method, url, timeout=10.0)
    return response.status_code, time.perf_counter() - started


@pytest.mark.timeout(180)
def test_probes_answer_while_queries_wait_for_a_busy_model(server):
    srv = server(max_pending_queries=MANY_QUERIES + 10)  # all admitted: only the probes matter
    gate = srv.server.config.app.state.query_gate
    image = photo_jpeg(seed=1, width=160, height=120)
    # The pool outside: it waits for its queries, which wait for the model to be released.
    with ThreadPoolExecutor(MANY_QUERIES) as pool, _BusyModel(srv.server.config.app.state.model):
        futures = [pool.submit(_post_query, srv.base_url, image) for _ in range(MANY_QUERIES)]
        assert wait_for(lambda: gate.pending == MANY_QUERIES, 30), gate.pending
        time.sleep(0.5)  # every query that can now sits in a thread, waiting for the model
        for method, path in (("GET", "/healthz"), ("HEAD", "/healthz"), ("GET", "/readyz"),
                             ("HEAD", "/readyz")):
            status, elapsed_s = _timed(method, srv.base_url + path)
            assert status == 200 and elapsed_s < PROBE_DEADLINE_S, (method, path, elapsed_s)
        assert httpx.get(srv.base_url + "/readyz", timeout=10).json()["status"] == "ready"
    statuses = [f.result().status_code for f in futures]
    assert statuses == [200] * MANY_QUERIES  # released: every waiting query was answered


@pytest.mark.timeout(120)
def test_queries_past_the_bound_get_503_with_retry_after(server):
    srv = server(max_pending_queries=2)
    app = srv.server.config.app
    image = photo_jpeg(seed=2, width=160, height=120)
    with ThreadPoolExecutor(2) as pool, _BusyModel(app.state.model):
        admitted = [pool.submit(_post_query, srv.base_url, image) for _ in range(2)]
        assert wait_for(lambda: app.state.query_gate.pending == 2, 30)
        with httpx.Client(base_url=srv.base_url, timeout=10.0) as client:
            started = time.perf_counter()
            refused = client.post("/query", files={"image": ("q.jpg", image, "image/jpeg")})
            elapsed_s = time.perf_counter() - started
            assert refused.status_code == 503 and elapsed_s < PROBE_DEADLINE_S, elapsed_s
            assert int(refused.headers["Retry-After"]) >= 1
            assert "PANOLOC_MAX_PENDING_QUERIES" in refused.json()["detail"]
            assert refused.headers["X-Request-ID"]
            # The refused upload was drained: the same keep-alive connection serves on.
            assert client.get("/healthz").status_code == 200
    assert [f.result().status_code for f in admitted] == [200, 200]
    metrics = httpx.get(srv.base_url + "/metrics", timeout=10).text
    assert "panoloc_queries_rejected_total 1.0" in metrics
    assert "panoloc_queries_pending 0.0" in metrics
    assert _post_query(srv.base_url, image).status_code == 200  # room again
