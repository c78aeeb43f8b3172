"""Benchmark (not a test): peak memory per request kind, measured on a real server process.

Starts ``python -m app.cli serve`` (the default model unless ``--backbone``) on 127.0.0.1 in a
subprocess on a fresh data directory, uploads a few large panoramas (not processed: views
need only the stored image), warms the server up with one small query, then for each request
kind resets the server's peak RSS (``/proc/<pid>/clear_refs``, Linux) and reads it back
(``VmHWM``) after the request: the figure is the peak RSS above the RSS just before it. Kinds:
``POST /query`` with 6000 x 6000 photos as JPEG, PNG 8-bit, PNG 16-bit grey, PNG RGBA, WebP
RGB and RGBA (the largest the default ``PANOLOC_MAX_QUERY_PIXELS`` admits), cold views of an
8192 x 4096 16-bit PNG panorama at widths 640 and 2048 (each at a new panorama, so the
decode is in the figure) and a warm one; then the same 16-bit PNG query sent by 16 clients
at once, and 16 clients asking ``view?width=2048`` of 8 cold panoramas with a query among
them (peak RSS above idle, and the query's latency).

    nice -n 10 python bench/request_memory.py
    python bench/request_memory.py --server-repo /path/to/other/checkout   # compare a version

The images are synthetic gradients (small files, large pixels: the shape of the attack in
issue 21). The server and the clients share this machine. The server runs with glibc's mmap
threshold fixed (``MALLOC_MMAP_THRESHOLD_``) so that each request's large buffers show in
its own peak instead of reusing what an earlier request freed.
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.processes import free_port  # noqa: E402

SIDE_PX = 6000


def _kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def _encode(img: Image.Image, fmt: str, **kwargs) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kwargs)
    return buf.getvalue()


def photos() -> dict[str, tuple[bytes, str]]:
    y, x = np.mgrid[0:SIDE_PX, 0:SIDE_PX]
    rgb = np.stack([x % 256, y % 256, (x + y) % 256], -1).astype(np.uint8)
    rgba = Image.fromarray(np.dstack([rgb, ((x // 10) % 256).astype(np.uint8)]), "RGBA")
    out = {
        "JPEG 6000x6000": (_encode(Image.fromarray(rgb), "JPEG", quality=80), "image/jpeg"),
        "PNG 8-bit RGB": (_encode(Image.fromarray(rgb), "PNG"), "image/png"),
        "PNG 16-bit grey": (_encode(Image.fromarray(((x * 7 + y * 3) % 65536).astype(np.uint16)),
                                    "PNG"), "image/png"),
        "PNG RGBA": (_encode(rgba, "PNG"), "image/png"),
        "WebP RGB": (_encode(Image.fromarray(rgb), "WEBP", quality=50, method=0), "image/webp"),
        "WebP RGBA": (_encode(rgba, "WEBP", quality=50, method=0), "image/webp"),
    }
    return out


def panorama_png16(seed: int) -> bytes:
    y, x = np.mgrid[0:4096, 0:8192]
    grey = ((x * (5 + seed) + y * 3) % 65536).astype(np.uint16)
    return _encode(Image.fromarray(grey), "PNG")


class Server:
    def __init__(self, repo: Path, data_dir: Path, backbone: str | None):
        env = {k: v for k, v in os.environ.items() if not k.startswith("PANOLOC_")}
        env.update({"PANOLOC_DATA_DIR": str(data_dir), "PANOLOC_LOG_LEVEL": "WARNING",
                    "PYTHONPATH": str(repo),
                    # A fixed mmap threshold: glibc's grows after large frees, and the next
                    # request's buffers then reuse the heap without raising RSS (the peaks
                    # would read ~0 MB). Fixed, every large buffer is mapped and unmapped.
                    "MALLOC_MMAP_THRESHOLD_": "131072", "MALLOC_TRIM_THRESHOLD_": "131072"})
        if backbone:
            env["PANOLOC_BACKBONE"] = backbone
        self.base_url = f"http://127.0.0.1:{free_port()}"
        port = self.base_url.rsplit(":", 1)[1]
        self.log = open(data_dir / "server.log", "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", port],
            cwd=data_dir, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 180
        while True:
            try:
                if httpx.get(self.base_url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise SystemExit(f"server did not start; see {data_dir / 'server.log'}")
            time.sleep(0.25)

    def rss_mb(self) -> float:
        return _kib(self.proc.pid, "VmRSS") / 1024

    def peak_of(self, fn) -> tuple[float, object]:
        """Peak RSS (MB) above the RSS before ``fn()``, and its result."""
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")
        before = _kib(self.proc.pid, "VmRSS")
        result = fn()
        return (_kib(self.proc.pid, "VmHWM") - before) / 1024, result

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server-repo", type=Path, default=REPO,
                        help="checkout whose code the server runs (default: this one)")
    parser.add_argument("--backbone", default=None, help="default: the service's default")
    parser.add_argument("--concurrent", type=int, default=16)
    args = parser.parse_args()

    print("making the images ...", flush=True)
    kinds = photos()
    n_panoramas = 3 + 8
    panoramas = [panorama_png16(i) for i in range(n_panoramas)]
    with tempfile.TemporaryDirectory(prefix="panoloc-memory-") as tmp:
        server = Server(args.server_repo, Path(tmp), args.backbone)
        client = httpx.Client(base_url=server.base_url, timeout=300)
        try:
            ids = []
            for i, png in enumerate(panoramas):
                r = client.post("/panoramas", files={"image": (f"p{i}.png", png, "image/png")},
                                data={"lat": str(i * 0.001), "lon": "0"})
                r.raise_for_status()
                ids.append(r.json()["id"])
            small = _encode(Image.new("RGB", (640, 480), (90, 120, 150)), "JPEG")
            client.post("/query", files={"image": ("w.jpg", small, "image/jpeg")}).raise_for_status()
            idle = server.rss_mb()
            print(f"server: {args.server_repo}; idle RSS after a warm-up query {idle:.0f} MB")
            print(f"{'request':38s} {'bytes':>10s} {'status':>6s} {'peak above before':>18s} {'s':>6s}")
            for name, (data, mime) in kinds.items():
                def query(data=data, mime=mime):
                    return client.post("/query", files={"image": ("q", data, mime)},
                                       data={"fov_deg": "60"})
                t0 = time.perf_counter()
                peak, r = server.peak_of(query)
                print(f"{'query ' + name:38s} {len(data):10d} {r.status_code:6d} "
                      f"{peak:15.0f} MB {time.perf_counter() - t0:6.2f}")
            for label, pano_id, width in (("view w=640, cold 8192x4096 PNG16", ids[0], 640),
                                          ("view w=2048, cold 8192x4096 PNG16", ids[1], 2048),
                                          ("view w=2048, warm", ids[1], 2048)):
                t0 = time.perf_counter()
                peak, r = server.peak_of(lambda p=pano_id, w=width: client.get(
                    f"/panoramas/{p}/view", params={"width": w, "heading_deg": 17}))
                print(f"{label:38s} {'':10s} {r.status_code:6d} {peak:15.0f} MB "
                      f"{time.perf_counter() - t0:6.2f}")

            data, mime = kinds["PNG 16-bit grey"]

            def together(jobs):
                results: list = [None] * len(jobs)

                def run(i, job):
                    with httpx.Client(base_url=server.base_url, timeout=300) as c:
                        t0 = time.perf_counter()
                        r = job(c)
                        results[i] = (r.status_code, time.perf_counter() - t0)

                threads = [threading.Thread(target=run, args=(i, job)) for i, job in enumerate(jobs)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                return results

            before = server.rss_mb()
            Path(f"/proc/{server.proc.pid}/clear_refs").write_text("5")
            results = together([lambda c: c.post("/query", files={"image": ("q", data, mime)},
                                                 data={"fov_deg": "60"})] * args.concurrent)
            peak = _kib(server.proc.pid, "VmHWM") / 1024
            codes = sorted(code for code, _ in results)
            print(f"{args.concurrent} x query PNG 16-bit at once: peak RSS {peak:.0f} MB "
                  f"({peak - idle:+.0f} MB above idle, {peak - before:+.0f} above before); "
                  f"statuses {codes}")
            Path(f"/proc/{server.proc.pid}/clear_refs").write_text("5")
            cold = ids[3:]
            def view_job(pid):
                return lambda c: c.get(f"/panoramas/{pid}/view", params={"width": 2048})

            jobs = [view_job(cold[i % len(cold)]) for i in range(args.concurrent)]
            small_query = kinds["JPEG 6000x6000"]
            jobs.append(lambda c: c.post("/query", files={"image": ("q", *small_query)},
                                         data={"fov_deg": "60"}))
            results = together(jobs)
            peak = _kib(server.proc.pid, "VmHWM") / 1024
            codes = sorted(code for code, _ in results[:-1])
            print(f"{args.concurrent} x view w=2048 over {len(cold)} cold panoramas + 1 query: "
                  f"peak RSS {peak:.0f} MB ({peak - idle:+.0f} MB above idle); view statuses "
                  f"{codes}; the query {results[-1][0]} in {results[-1][1]:.2f} s")
        finally:
            client.close()
            server.stop()


if __name__ == "__main__":
    main()
