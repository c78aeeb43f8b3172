"""``panoloc serve``'s HTTP guard (`app.server`): held connections, stalled bodies, the
connection limit, the open-files limit, Content-Length with Transfer-Encoding (issue 21,
items 2 and 7). A real ``panoloc serve`` in a subprocess where the process's limits are what
is tested, else uvicorn in a thread served the same way."""

from __future__ import annotations

import socket
import time

import httpx
import pytest

from app.main import create_app
from tests.support import make_api_settings, settings_env, wait_for
from tests.support.held_connections import (
    close_all,
    describe_ms,
    hold_partial_requests,
    still_open,
    time_probes,
)
from tests.support.images import photo_jpeg
from tests.support.processes import ServerProcess, ThreadedServer


def _read_until_closed(sock: socket.socket, timeout_s: float) -> tuple[bytes, bool]:
    """What the server sends until it closes the connection: (bytes, closed in time)."""
    sock.settimeout(timeout_s)
    data = b""
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            chunk = sock.recv(65536)
            if not chunk:
                return data, True
            data += chunk
    except TimeoutError:
        return data, False
    except ConnectionResetError:
        return data, True
    return data, False


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_held_connections_leave_probes_and_queries_answering(tmp_path):
    """600 connections that send part of a request head and stop, on a server started with
    a soft open-files limit of 256 (today's code: every descriptor taken, probes time out,
    hundreds of MB of accept tracebacks): the limit is raised, probes answer in
    milliseconds, a query succeeds, the log barely grows, and the held sockets are closed
    after the head timeout."""
    env = settings_env(tmp_path / "data", http_max_connections=200, http_header_timeout_s=3)
    log_path = tmp_path / "server.log"
    with ServerProcess(env, log_path=log_path, open_files_soft_limit=256) as server:
        server.wait_ready(timeout_s=120)
        assert server.open_files_soft_limit() > 256, "the soft limit is raised to the hard one"
        log_before = log_path.stat().st_size
        held = hold_partial_requests(server.port, 600)
        try:
            time.sleep(0.3)
            assert server.open_files() < 256 + 50, "at most http_max_connections are kept"
            latencies, failures = time_probes(server.port, "/healthz", n=20)
            ready_latencies, ready_failures = time_probes(server.port, "/readyz", n=5)
            assert failures == [] and ready_failures == [], failures + ready_failures
            print(f"600 held: /healthz {describe_ms(latencies)}, /readyz "
                  f"{describe_ms(ready_latencies)}")
            # Generous for a loaded 2-core machine; bench/held_connections.py reports the figure.
            assert max(latencies + ready_latencies) < 1.0, describe_ms(latencies)
            photo = photo_jpeg(seed=3)
            response = httpx.post(f"{server.base_url}/query", files={"image": ("q.jpg", photo)},
                                  timeout=30)
            assert response.status_code == 200, response.text
            time.sleep(3 + 1.5)  # the head timeout, and some slack
            assert still_open(held) == 0, "held connections are closed after the head timeout"
        finally:
            close_all(held)
        growth = log_path.stat().st_size - log_before
        assert growth < 100_000, f"the log grew by {growth} bytes"


def _guarded_server(tmp_path, **overrides) -> ThreadedServer:
    settings = make_api_settings(tmp_path / "data", **overrides)
    return ThreadedServer(create_app(settings), settings=settings)


def test_a_stalled_body_is_cut_and_a_slow_head_too(tmp_path):
    server = _guarded_server(tmp_path, http_header_timeout_s=1.0, http_body_timeout_s=1.0)
    try:
        # A head that never ends.
        head = socket.create_connection(("127.0.0.1", server.port))
        head.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        # A body that stops after 10 of its 100,000 bytes.
        body = socket.create_connection(("127.0.0.1", server.port))
        body.sendall(b"POST /query HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; "
                     b"boundary=b\r\nContent-Length: 100000\r\n\r\n--b\r\nContent")
        started = time.monotonic()
        for sock in (head, body):
            _, closed = _read_until_closed(sock, timeout_s=6.0)
            assert closed, "the server closes a connection that stalls"
            sock.close()
        assert time.monotonic() - started < 6.0
        # A client that sends its request in time is served as before, keep-alive included.
        with httpx.Client(base_url=server.base_url) as client:
            assert client.get("/healthz").status_code == 200
            time.sleep(0.3)
            assert client.get("/healthz").status_code == 200
    finally:
        server.stop()


def test_beyond_the_connection_limit_the_longest_waiting_connection_goes(tmp_path):
    server = _guarded_server(tmp_path, http_max_connections=16, http_header_timeout_s=60)
    try:
        held = hold_partial_requests(server.port, 40)
        assert wait_for(lambda: still_open(held) <= 16, timeout_s=10), still_open(held)
        assert still_open(held[-8:]) == 8, "the newest are kept, the oldest closed"
        latencies, failures = time_probes(server.port, "/healthz", n=5)
        assert failures == [] and len(latencies) == 5
        close_all(held)
    finally:
        server.stop()


def test_content_length_with_transfer_encoding_closes_the_connection(tmp_path):
    """RFC 9112 §6.1: a request with both is answered (its body read by the
    Transfer-Encoding), then the connection is closed (h11 alone keeps it open)."""
    server = _guarded_server(tmp_path)
    try:
        sock = socket.create_connection(("127.0.0.1", server.port))
        sock.sendall(b"POST /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\n"
                     b"Transfer-Encoding: chunked\r\n\r\n0\r\n\r\n")
        answer, closed = _read_until_closed(sock, timeout_s=5.0)
        sock.close()
        assert answer.startswith(b"HTTP/1.1 "), answer[:100]
        assert b"connection: close" in answer.lower()
        assert closed, "the connection is closed after the answer"
        # Without the conflict, the connection stays open for the next request.
        sock = socket.create_connection(("127.0.0.1", server.port))
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        answer, closed = _read_until_closed(sock, timeout_s=1.0)
        sock.close()
        assert answer.startswith(b"HTTP/1.1 200") and not closed
    finally:
        server.stop()


def test_max_connections_is_capped_by_the_open_files_limit(caplog):
    from app.server import RESERVED_FDS, connection_limits

    settings = make_api_settings(__import__("pathlib").Path("unused"), http_max_connections=5000)
    limits = connection_limits(settings, open_files=1024)
    assert limits.max_connections == 1024 - RESERVED_FDS
    assert "PANOLOC_HTTP_MAX_CONNECTIONS=5000" in caplog.text
