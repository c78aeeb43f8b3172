"""Benchmark (not a test): ``panoloc serve`` while N connections hold part of a request.

Starts the real server (``panoloc serve``, tiny-test backbone, a fresh data directory) in a
subprocess, optionally with a lowered soft open-files limit (``--soft-nofile``, as on a system
whose default ``ulimit -n`` is 1024), opens ``--sockets`` connections that each send part of
a request head and then nothing, and meanwhile measures: ``/healthz`` and ``/readyz`` on new
connections (latency p50 / max), one ``POST /query``, the server's open descriptors, and how
much its log grew. Then it waits past the head timeout and counts the held sockets the server
closed. Issue 21's target: with 5,000 held sockets, probes < 100 ms, a query succeeds, the log
grows < 1 MB.

    python bench/held_connections.py                          # 5000 sockets, soft limit 1024
    python bench/held_connections.py --sockets 20000 --soft-nofile 0   # the process's own limit
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sockets", type=int, default=5000)
    parser.add_argument("--soft-nofile", type=int, default=1024,
                        help="the server's soft RLIMIT_NOFILE at its start (0: inherit)")
    parser.add_argument("--header-timeout-s", type=float, default=10.0)
    parser.add_argument("--probes", type=int, default=50)
    args = parser.parse_args(argv)

    import resource

    import httpx

    from tests.support import settings_env
    from tests.support.held_connections import (
        close_all,
        describe_ms,
        hold_partial_requests,
        still_open,
        time_probes,
    )
    from tests.support.images import photo_jpeg
    from tests.support.processes import ServerProcess

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < args.sockets + 100:  # this client needs a descriptor per socket too
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    tmp = Path(tempfile.mkdtemp(prefix="panoloc-held-"))
    env = settings_env(tmp / "data", http_header_timeout_s=args.header_timeout_s)
    log_path = tmp / "server.log"
    with ServerProcess(env, log_path=log_path,
                       open_files_soft_limit=args.soft_nofile or None) as server:
        server.wait_ready(timeout_s=120)
        print(f"server soft open-files limit: {server.open_files_soft_limit()} "
              f"(started with {args.soft_nofile or 'the inherited one'})")
        idle, _ = time_probes(server.port, "/healthz", n=args.probes)
        print(f"idle:          /healthz {describe_ms(idle)}")
        log_before = log_path.stat().st_size
        started = time.monotonic()
        held = hold_partial_requests(server.port, args.sockets)
        print(f"{len(held)} sockets opened, each sent part of a request head "
              f"({time.monotonic() - started:.1f} s); server holds {server.open_files()} "
              f"descriptors, {still_open(held)} of the sockets still open")
        healthz, failures = time_probes(server.port, "/healthz", n=args.probes)
        readyz, ready_failures = time_probes(server.port, "/readyz", n=args.probes)
        print(f"while held:    /healthz {describe_ms(healthz)}; /readyz {describe_ms(readyz)}; "
              f"failures: {len(failures) + len(ready_failures)} {(failures + ready_failures)[:3]}")
        t0 = time.perf_counter()
        try:
            response = httpx.post(f"{server.base_url}/query",
                                  files={"image": ("q.jpg", photo_jpeg(seed=3))}, timeout=60)
            print(f"query:         HTTP {response.status_code} in "
                  f"{(time.perf_counter() - t0) * 1000:.0f} ms")
        except httpx.HTTPError as exc:
            print(f"query:         failed: {exc!r}")
        time.sleep(args.header_timeout_s + 2)
        print(f"after the head timeout ({args.header_timeout_s:.0f} s): {still_open(held)} of the "
              f"sockets still open; server holds {server.open_files()} descriptors")
        close_all(held)
        growth = log_path.stat().st_size - log_before
        print(f"log growth:    {growth} bytes ({growth / 1e6:.3f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
