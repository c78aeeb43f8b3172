"""Benchmark (not a test): query latency and probe latency under concurrent query load.

Seeds N READY panoramas with synthetic descriptors (the seeding helper of the reliability
tests), starts the real server (``panoloc serve``) on 127.0.0.1 in a subprocess, then for each
concurrency level runs that many clients sending ``POST /query`` back to back for a bounded
time (and at most ``--max-requests``), while a separate process asks ``/healthz`` and
``/readyz`` every 0.1 s (so that the clients' threads do not slow the probe down). Prints,
per level: queries answered (200), refused for load (503 + Retry-After; a client then waits
that long, or 50 ms with ``--hammer``), other failures, p50/p95 of the answered queries'
latency, and p50/p95/max of each probe. Both the clients and the server run on this machine.

    nice -n 19 python bench/probe_latency.py                       # tiny-test, 8/48/96, 10 s each
    python bench/probe_latency.py --backbone efficientnet-lite0 --panoramas 200
    python bench/probe_latency.py --server-repo /path/to/other/checkout   # compare a version
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _percentiles_ms(values_s: list[float]) -> str:
    if not values_s:
        return "—"
    ms = np.asarray(values_s) * 1000.0
    return f"{np.percentile(ms, 50):.0f} / {np.percentile(ms, 95):.0f} / {ms.max():.0f}"


def _probe(base_url: str, duration_s: float, out: Path) -> int:
    """``--probe``: ask /healthz and /readyz every 0.1 s for ``duration_s``; write the
    latencies (s) and failures as JSON. Run as a process of its own, so that the query
    clients' threads (and their GIL) do not delay it: it measures the server only."""
    import json

    import httpx

    probes: dict[str, list[float]] = {"/healthz": [], "/readyz": []}
    failures: list[str] = []
    deadline = time.monotonic() + duration_s
    with httpx.Client(base_url=base_url, timeout=15.0) as client:
        while time.monotonic() < deadline:
            for path in probes:
                started = time.perf_counter()
                try:
                    status = client.get(path).status_code
                except httpx.HTTPError as exc:
                    failures.append(f"{path}: {type(exc).__name__}")
                    continue
                probes[path].append(time.perf_counter() - started)
                if status != 200:
                    failures.append(f"{path}: HTTP {status}")
            time.sleep(0.1)
    out.write_text(json.dumps({"probes": probes, "failures": failures}))
    return 0


def _run_level(base_url: str, concurrency: int, photo: bytes, duration_s: float,
               max_requests: int, work_dir: Path, hammer: bool = False) -> dict:
    import json

    import httpx

    lock = threading.Lock()
    answered: list[float] = []
    refused: list[float] = []
    retry_after: list[int] = []
    failures: list[str] = []
    sent = [0]
    # One client for all the query threads (made once: an httpx client costs an SSL context),
    # with a connection per thread.
    client = httpx.Client(base_url=base_url, timeout=30.0,
                          limits=httpx.Limits(max_connections=concurrency + 4,
                                              max_keepalive_connections=concurrency + 4))
    probe_out = work_dir / f"probes-{concurrency}.json"
    prober = subprocess.Popen([sys.executable, __file__, "--probe", base_url,
                               "--duration-s", str(duration_s), "--out", str(probe_out)])
    start_gate = threading.Event()
    deadline = [0.0]

    def client_loop() -> None:
        start_gate.wait()
        while time.monotonic() < deadline[0]:
            with lock:
                if sent[0] >= max_requests:
                    return
                sent[0] += 1
            started = time.perf_counter()
            try:
                r = client.post("/query", files={"image": ("q.jpg", photo, "image/jpeg")})
            except httpx.HTTPError as exc:
                with lock:
                    failures.append(f"{type(exc).__name__}: {exc}"[:120])
                continue
            elapsed = time.perf_counter() - started
            with lock:
                if r.status_code == 200:
                    answered.append(elapsed)
                elif r.status_code == 503 and "Retry-After" in r.headers:
                    refused.append(elapsed)
                    retry_after.append(int(r.headers["Retry-After"]))
                else:
                    failures.append(f"HTTP {r.status_code}: {r.text[:100]}")
            if r.status_code == 503:
                # A well-behaved client waits as told; --hammer: 50 ms, to keep the load on.
                time.sleep(0.05 if hammer else float(r.headers.get("Retry-After", 1)))

    threads = [threading.Thread(target=client_loop, daemon=True) for _ in range(concurrency)]
    for t in threads:
        t.start()
    started = time.monotonic()
    deadline[0] = started + duration_s
    start_gate.set()
    for t in threads:
        t.join(timeout=duration_s + 60)
    wall_s = time.monotonic() - started
    client.close()
    prober.wait(timeout=duration_s + 60)
    probed = json.loads(probe_out.read_text())
    return {
        "concurrency": concurrency, "sent": sent[0], "answered": answered, "refused": refused,
        "retry_after": retry_after, "failures": failures, "probes": probed["probes"],
        "probe_failures": probed["failures"], "wall_s": wall_s,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="tiny-test",
                        help="tiny-test (default) or efficientnet-lite0")
    parser.add_argument("--panoramas", type=int, default=100, help="synthetic ready panoramas")
    parser.add_argument("--levels", default="8,48,96", help="concurrency levels")
    parser.add_argument("--duration-s", type=float, default=10.0, help="per level")
    parser.add_argument("--max-requests", type=int, default=3000, help="queries per level at most")
    parser.add_argument("--max-pending", type=int, default=None,
                        help="PANOLOC_MAX_PENDING_QUERIES of the server (default: its default)")
    parser.add_argument("--server-repo", type=Path, default=REPO,
                        help="checkout whose app the server runs (default: this one)")
    parser.add_argument("--hammer", action="store_true",
                        help="clients retry a 503 after 50 ms instead of its Retry-After")
    parser.add_argument("--probe", metavar="URL", help=argparse.SUPPRESS)
    parser.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe:
        return _probe(args.probe, args.duration_s, args.out)

    import httpx

    from app.core.config import Settings
    from app.core.db import dispose_engines
    from tests.support import seed_synthetic_panoramas
    from tests.support.images import photo_jpeg
    from tests.support.processes import free_port

    data_dir = Path(tempfile.mkdtemp(prefix="panoloc-probes-"))
    model = {"backbone": args.backbone}
    if args.backbone == "tiny-test":
        model["pano_height_px"] = 256
    settings = Settings(_env_file=None, data_dir=data_dir, **model)
    seed_synthetic_panoramas(settings, args.panoramas)
    dispose_engines()

    env = {k: v for k, v in os.environ.items() if not k.startswith("PANOLOC_")}
    env.update({"PANOLOC_DATA_DIR": str(data_dir), "PANOLOC_BACKBONE": args.backbone,
                "PANOLOC_LOG_LEVEL": "WARNING", "PYTHONPATH": str(args.server_repo)})
    if "pano_height_px" in model:
        env["PANOLOC_PANO_HEIGHT_PX"] = str(model["pano_height_px"])
    if args.max_pending is not None:
        env["PANOLOC_MAX_PENDING_QUERIES"] = str(args.max_pending)
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    log = open(data_dir / "server.log", "wb")
    server = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=data_dir, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(base_url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                raise SystemExit(f"server did not start; see {data_dir / 'server.log'}")
            time.sleep(0.25)
        photo = photo_jpeg(seed=7, width=320, height=240)
        httpx.post(base_url + "/query", files={"image": ("q.jpg", photo)}, timeout=60)  # warm
        print(f"server: {args.server_repo}, {args.backbone}, {args.panoramas} panoramas, "
              f"{os.cpu_count()} CPUs, {args.duration_s:.0f} s per level, a 503 retried after "
              f"{'50 ms' if args.hammer else 'its Retry-After'}")
        print("| concurrency | queries 200 | 503 (Retry-After s) | other errors | query p50 / p95 ms "
              "| /healthz p50 / p95 / max ms | /readyz p50 / p95 / max ms | probe failures |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        notes: list[str] = []
        for level in (int(x) for x in args.levels.split(",")):
            r = _run_level(base_url, level, photo, args.duration_s, args.max_requests, data_dir,
                           hammer=args.hammer)
            answered_ms = np.asarray(r["answered"]) * 1000.0
            query = (f"{np.percentile(answered_ms, 50):.0f} / {np.percentile(answered_ms, 95):.0f}"
                     if len(answered_ms) else "—")
            retry = (f" ({statistics.median(r['retry_after']):.0f})" if r["retry_after"] else "")
            print(f"| {level} | {len(r['answered'])} | {len(r['refused'])}{retry} | "
                  f"{len(r['failures'])} | {query} | {_percentiles_ms(r['probes']['/healthz'])} | "
                  f"{_percentiles_ms(r['probes']['/readyz'])} | {len(r['probe_failures'])} |",
                  flush=True)
            notes.extend(f"concurrency {level}: {what} x{n}" for what, n in
                         Counter(r["failures"] + r["probe_failures"]).most_common())
        for note in notes:
            print(note)
    finally:
        server.terminate()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
