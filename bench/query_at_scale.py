"""Benchmark (not a test): query latency of the default pipeline with N panoramas indexed.

Seeds N READY panoramas whose descriptors are synthetic (one real extraction by the settings'
model, perturbed per panorama; the seeding helper of the reliability tests), starts the real
server on 127.0.0.1 in a subprocess on that data directory, and sends M perspective photos
rendered from a shared panorama (one at a time, FOV given) over HTTP. Prints p50/p95 of the
end-to-end latency and of each stage the server reports (timings_ms).

    python bench/query_at_scale.py --panoramas 10000 --queries 60
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = REPO / ".." / "shared" / "data" / "cc0-panoramas"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--panoramas", type=int, default=10_000)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--data-dir", type=Path, default=None, help="reuse a seeded directory")
    args = parser.parse_args(argv)

    import cv2
    import httpx

    from app.core.config import Settings
    from app.vision.imageio import encode_jpeg
    from app.vision.projection import render_perspective
    from tests.support import seed_synthetic_panoramas

    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="panoloc-scale-"))
    settings = Settings(_env_file=None, data_dir=data_dir)
    if not (data_dir / "panoloc.db").exists():
        t0 = time.perf_counter()
        seed_synthetic_panoramas(settings, args.panoramas)
        print(f"seeded {args.panoramas} panoramas in {time.perf_counter() - t0:.0f} s ({data_dir})")

    port = _free_port()
    env = {**os.environ, "PANOLOC_DATA_DIR": str(data_dir)}
    server = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.perf_counter()
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.perf_counter() - t0 > 900:
                raise SystemExit("server did not become ready")
            time.sleep(1)
        print(f"server ready in {time.perf_counter() - t0:.0f} s")
        pano = cv2.imread(str(SHARED / "ph_potsdamer_platz.jpg"))[:, :, ::-1]
        rng = np.random.default_rng(0)
        photos = [encode_jpeg(render_perspective(pano, float(rng.uniform(-180, 180)), 0.0, 90.0, 640, 480))
                  for _ in range(args.queries)]
        e2e, stages = [], {}
        with httpx.Client(timeout=60) as client:
            for i, jpeg in enumerate(photos):
                t = time.perf_counter()
                r = client.post(f"{url}/query", files={"image": ("q.jpg", jpeg, "image/jpeg")},
                                data={"fov_deg": "90", "top_n": "5"})
                r.raise_for_status()
                if i < 3:  # warm-up (first CNN calls, page cache)
                    continue
                e2e.append(1e3 * (time.perf_counter() - t))
                for k, v in r.json()["timings_ms"].items():
                    stages.setdefault(k, []).append(v)
        n = r.json()["n_panoramas"]
        rows = {"end_to_end": e2e, **stages}
        print(f"\n## Query latency, default pipeline, {n} panoramas indexed, {len(e2e)} queries\n")
        print("| part | p50 ms | p95 ms |\n|---|---:|---:|")
        for k, v in rows.items():
            print(f"| {k} | {np.percentile(v, 50):.1f} | {np.percentile(v, 95):.1f} |")
        out = REPO / "bench" / "results" / f"query_at_scale_{n}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({k: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}
                                   for k, v in rows.items()}, indent=1))
    finally:
        server.terminate()
        server.wait(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
