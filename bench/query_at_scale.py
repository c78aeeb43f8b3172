"""Benchmark (not a test): query latency of the default pipeline with N panoramas indexed.

Seeds N READY panoramas whose descriptors are synthetic (one real extraction by the settings'
model, perturbed per panorama; the seeding helper of the reliability tests), starts the real
server on 127.0.0.1 in a subprocess on that data directory, and sends M perspective photos
rendered from a shared panorama (one at a time, FOV given) over HTTP. Prints p50/p95 of the
end-to-end latency and of each stage the server reports (timings_ms), and the server's CPU
time per query (all its threads, from /proc: steadier than wall time on a shared machine).

So that geometric verification does its real work, the seeded panoramas carry REAL local
features (``--local-features``): ``real`` (default) those of the shared cc0-panoramas, panorama
``i`` the ``i % 49``-th, so the queries' own panorama (ph_potsdamer_platz) is among them and a
query's top 10 holds it about as often as chance gives (one in five queries): mostly wrong
candidates, as in a real database; ``same``: every panorama carries the queries' panorama's,
so every candidate matches and is fitted (the stage's worst case); ``none``: none stored.
Run with ``PANOLOC_GEOMETRIC_VERIFICATION=false`` on the same ``--data-dir`` for the baseline.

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


def _local_features(kind: str):
    """The real local features the seeded panoramas carry (see the module docstring)."""
    if kind == "none":
        return None
    from app.eval.dataset import load_manifest
    from app.eval.make_queries import read_rgb
    from app.vision.local.detection import extract_panorama_local

    names = ["ph_potsdamer_platz.jpg"] if kind == "same" else [r.path.name for r in load_manifest(SHARED)]
    return [extract_panorama_local(read_rgb(SHARED / name)) for name in names]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _install_learned_fit(settings, n_pairs: int = 200) -> None:
    """A learned whitening of the seeded database in its data directory, in use: matching
    window pairs of panoramas ``i`` and ``i + 1`` (the seeded copies are perturbations of one
    extraction, so every pair matches), the mean and rotation from their windows. For its
    COST in the ranking; its accuracy is measured by ``panoloc eval learn`` on real data."""
    import numpy as np

    from app.services.learned_state import LearnedStore
    from app.storage import DescriptorStore
    from app.vision.learned_whitening import LearnedWhitening, matching_window_pairs

    store = DescriptorStore(settings.data_dir)
    windows = [store.load(pid).windows for pid in range(1, n_pairs + 2)]
    pairs = [matching_window_pairs(a, b) for a, b in zip(windows, windows[1:])]
    fit = LearnedWhitening.fit(np.concatenate([w.descriptors for w in windows]),
                               np.concatenate([a for a, _ in pairs]),
                               np.concatenate([b for _, b in pairs]), settings.learned_shrinkage,
                               provenance={"source": "bench/query_at_scale.py --learned"})
    learned = LearnedStore(settings.data_dir)
    learned.commit(learned.save_fit(fit), {"reason": "bench: in use for its cost"}, use_new=True,
                   n_ready=0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--panoramas", type=int, default=10_000)
    parser.add_argument("--queries", type=int, default=60)
    parser.add_argument("--data-dir", type=Path, default=None, help="reuse a seeded directory")
    parser.add_argument("--local-features", choices=["real", "same", "none"], default="real",
                        help="local features stored with the seeded panoramas (see above)")
    parser.add_argument("--learned", action="store_true",
                        help="rank with a learned whitening in place (PANOLOC_LEARNED_WHITENING=on; "
                        "a fit of the seeded windows, see _install_learned_fit): its cost")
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
        seed_synthetic_panoramas(settings, args.panoramas,
                                 local_features=_local_features(args.local_features))
        print(f"seeded {args.panoramas} panoramas ({args.local_features} local features) in "
              f"{time.perf_counter() - t0:.0f} s ({data_dir})")

    port = _free_port()
    env = {**os.environ, "PANOLOC_DATA_DIR": str(data_dir), "PANOLOC_LEARNED_CHECK_S": "0"}
    if args.learned:
        _install_learned_fit(settings)
        env["PANOLOC_LEARNED_WHITENING"] = "on"
    else:
        env["PANOLOC_LEARNED_WHITENING"] = "off"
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
        learned = httpx.get(f"{url}/readyz", timeout=5).json().get("learned_whitening") or {}
        if bool(learned.get("in_use")) != args.learned:
            raise SystemExit(f"the learned whitening is not as asked: {learned}")
        pano = cv2.imread(str(SHARED / "ph_potsdamer_platz.jpg"))[:, :, ::-1]
        rng = np.random.default_rng(0)
        photos = [encode_jpeg(render_perspective(pano, float(rng.uniform(-180, 180)), 0.0, 90.0, 640, 480))
                  for _ in range(args.queries)]
        e2e, stages = [], {}
        with httpx.Client(timeout=60) as client:
            for i, jpeg in enumerate(photos):
                if i == 3:
                    cpu0 = _cpu_s(server.pid)
                t = time.perf_counter()
                r = client.post(f"{url}/query", files={"image": ("q.jpg", jpeg, "image/jpeg")},
                                data={"fov_deg": "90", "top_n": "5"})
                r.raise_for_status()
                if i < 3:  # warm-up (first CNN calls, page cache)
                    continue
                e2e.append(1e3 * (time.perf_counter() - t))
                for k, v in r.json()["timings_ms"].items():
                    if v is not None:
                        stages.setdefault(k, []).append(v)
        cpu_ms = 1e3 * (_cpu_s(server.pid) - cpu0) / len(e2e)
        n = r.json()["n_panoramas"]
        rows = {"end_to_end": e2e, **stages}
        verifying = "verify" in stages
        print(f"\n## Query latency, default pipeline (geometric verification "
              f"{'on' if verifying else 'off'}, {args.local_features} local features), {n} "
              f"panoramas indexed, {len(e2e)} queries\n")
        print("| part | p50 ms | p95 ms |\n|---|---:|---:|")
        for k, v in rows.items():
            print(f"| {k} | {np.percentile(v, 50):.1f} | {np.percentile(v, 95):.1f} |")
        print(f"\nserver CPU time per query (all threads): {cpu_ms:.0f} ms")
        suffix = ("" if verifying else "_noverify") + ("_learned" if args.learned else "")
        out = REPO / "bench" / "results" / f"query_at_scale_{n}{suffix}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        result = {k: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95))}
                  for k, v in rows.items()}
        result["server_cpu_ms_per_query"] = cpu_ms
        out.write_text(json.dumps(result, indent=1))
    finally:
        server.terminate()
        server.wait(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
