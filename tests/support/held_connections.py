"""Clients that open connections, send part of a request and stop (issue 21, item 2), and
probes timed while they hold them: for `tests/test_server.py` and `bench/held_connections.py`."""

from __future__ import annotations

import socket
import statistics
import time

#: A request head cut in the middle: the server waits for the rest.
PARTIAL_HEAD = b"POST /query HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; bo"


def hold_partial_requests(port: int, n: int, payload: bytes = PARTIAL_HEAD,
                          timeout_s: float = 60.0) -> list[socket.socket]:
    """``n`` connections to 127.0.0.1:``port``, each having sent ``payload`` and then
    nothing; connections the server refused or closed are included (closed by then)."""
    held = []
    deadline = time.monotonic() + timeout_s
    for _ in range(n):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.settimeout(max(0.1, deadline - time.monotonic()))
        try:
            sock.connect(("127.0.0.1", port))
            sock.sendall(payload)
        except OSError:
            pass
        held.append(sock)
    return held


def still_open(sockets: list[socket.socket]) -> int:
    """How many of ``sockets`` the server has not closed (a closed one reads EOF)."""
    n_open = 0
    for sock in sockets:
        try:
            sock.setblocking(False)
            sock.recv(1)  # b"": closed; bytes: the server answered something
        except BlockingIOError:
            n_open += 1  # nothing to read: still open, still waiting
        except OSError:
            pass
    return n_open


def close_all(sockets: list[socket.socket]) -> None:
    for sock in sockets:
        try:
            sock.close()
        except OSError:
            pass


def timed_get(port: int, path: str, timeout_s: float = 5.0) -> tuple[float, int]:
    """One ``GET path`` on a NEW connection (as a load balancer's probe), read to the end:
    (seconds, HTTP status); raises OSError (a timeout included) when there is no answer."""
    started = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
                     .encode())
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
    if not answer.startswith(b"HTTP/1.1 "):
        raise OSError(f"no HTTP answer: {answer[:80]!r}")
    return time.perf_counter() - started, int(answer.split(b" ", 2)[1])


def time_probes(port: int, path: str = "/healthz", n: int = 20,
                timeout_s: float = 5.0) -> tuple[list[float], list[str]]:
    """``n`` `timed_get` of ``path``: the latencies (s) of the 200s, and the failures."""
    latencies, failures = [], []
    for _ in range(n):
        try:
            elapsed_s, status = timed_get(port, path, timeout_s)
        except OSError as exc:
            failures.append(f"{path}: {type(exc).__name__}: {exc}")
            continue
        if status == 200:
            latencies.append(elapsed_s)
        else:
            failures.append(f"{path}: HTTP {status}")
    return latencies, failures


def describe_ms(latencies_s: list[float]) -> str:
    if not latencies_s:
        return "none answered"
    ms = sorted(x * 1000 for x in latencies_s)
    return (f"p50 {statistics.median(ms):.1f} ms, max {ms[-1]:.1f} ms "
            f"({len(ms)} answered)")
