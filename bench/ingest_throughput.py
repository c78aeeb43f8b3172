"""Ingestion throughput benchmark (a benchmark, not a test): panoramas per second of 1 and 2
worker processes, and where the time goes.

1. Makes N panoramas of 4096 x 2048 px as JPEG (quality 90) in a temporary folder: the shared
   ``cc0-panoramas`` (1k-2k originals), cycled, upscaled (bicubic) with a little sensor-like
   noise (sigma ``--noise``) so that each file is distinct and has the entropy of a real 8 Mpx
   photo rather than of a smooth upscale. Nothing is written into the repository.
2. For each worker count (and with and without local features, ``--local``): a fresh data
   directory with its SQLite database, the images stored and queued as an upload does
   (`ImageStore`, a ``queued`` row), then that many worker PROCESSES (`workers.ingest.Worker`:
   the real queue, leases, model and descriptor files; the settings' backbone, by default the
   bundled efficientnet-lite0), each with ``--threads`` torch/OpenCV threads (default: that of
   ``PANOLOC_WORKER_THREADS``, 1). Each loads its model and warms it up on one panorama, then all start together
   and run until the queue is empty.
3. Prints panoramas/s (queued -> all ready, wall clock), CPU seconds per panorama (all worker
   processes), and the per-stage split summed over the workers (`workers.extraction.STAGES`:
   decode, resize, CNN, windows = pooling, local = SIFT, write = descriptor file + DB), plus
   the ratio with/without local features (issue 10 asks <= 1.3).

    python bench/ingest_throughput.py [--panoramas 24] [--workers 1 2] [--local both] [--repeat 1]

With CUDA available it also times one worker on the GPU (``--gpu-batch``: batch sizes).
Results go to ``bench/results/ingest_throughput.json``. Run it on a quiet machine: it measures
wall clock; the load average at the start and end is printed with the results.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO / ".." / "shared" / "data" / "cc0-panoramas"
sys.path.insert(0, str(REPO))

WIDTH_PX, HEIGHT_PX = 4096, 2048


def _md(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def make_panoramas(n: int, out_dir: Path, noise: float) -> list[Path]:
    """``n`` distinct 4096 x 2048 JPEGs made from the shared panoramas (module docstring)."""
    import cv2

    from app.eval.dataset import load_manifest
    from app.eval.make_queries import read_rgb
    from app.vision.imageio import encode_jpeg

    records = load_manifest(SHARED)
    rng = np.random.default_rng(0)
    paths = []
    for i in range(n):
        src = read_rgb(records[i % len(records)].path)
        big = cv2.resize(src, (WIDTH_PX, HEIGHT_PX), interpolation=cv2.INTER_CUBIC).astype(np.float32)
        big += rng.normal(0.0, noise, big.shape).astype(np.float32)
        path = out_dir / f"pano_{i:04d}.jpg"
        path.write_bytes(encode_jpeg(np.clip(np.rint(big), 0, 255).astype(np.uint8), quality=90))
        paths.append(path)
    return paths


def queue_panoramas(settings, paths: list[Path]) -> None:
    """Store the images and queue them, as `POST /panoramas` leaves them for the workers."""
    from app.core.db import get_engine, run_migrations, session_scope
    from app.models import Panorama, PanoramaStatus
    from app.storage import ImageStore

    run_migrations(settings)
    store = ImageStore(settings.data_dir)
    with session_scope(get_engine(settings)) as session:
        for i, path in enumerate(paths):
            sha256, relative = store.save_stream(path, "jpg")
            session.add(Panorama(sha256=sha256, status=PanoramaStatus.QUEUED.value,
                                 lat=47.0 + 1e-4 * i, lon=8.0, image_path=relative,
                                 image_format="JPEG", width_px=WIDTH_PX, height_px=HEIGHT_PX))


def _set_threads(n_threads: int) -> None:
    try:
        from workers.extraction import set_worker_threads
    except ImportError:  # a checkout from before it existed: the same two calls
        import cv2
        import torch

        def set_worker_threads(n: int) -> None:
            if n > 0:
                torch.set_num_threads(n)
                cv2.setNumThreads(n)
    set_worker_threads(n_threads)


def _default_threads() -> int:
    from app.core.config import Settings

    field = Settings.model_fields.get("worker_threads")
    return field.default if field is not None else 1  # 1 on a checkout from before it existed


def worker_process(settings_kwargs: dict, n_threads: int, warmup: Path, barrier, results) -> None:
    """One worker process: model loaded and warmed up, then `run_until_empty` from the
    barrier on; puts its counts and times on ``results``."""
    import logging

    from app.core.config import Settings
    from app.vision.imageio import decode_image
    from workers.ingest import Worker

    logging.disable(logging.WARNING)
    _set_threads(n_threads)
    settings = Settings(_env_file=None, **settings_kwargs)
    worker = Worker(settings)
    model = worker.model
    rgb = decode_image(warmup.read_bytes(), settings.max_panorama_pixels).rgb
    for _ in range(2):
        model.extract_panorama(rgb)
        if settings.geometric_verification:
            model.extract_panorama_local(rgb)
    stages = getattr(worker, "stage_times", None)
    if stages is not None:  # the warm-up is not part of the run
        stages.seconds = dict.fromkeys(stages.seconds, 0.0)
        stages.cpu_seconds = dict.fromkeys(stages.cpu_seconds, 0.0)
    barrier.wait()
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    while worker.run_once():
        n += 1
    results.put({"jobs": n, "wall_s": time.perf_counter() - t0, "end": time.time(),
                 "cpu_s": time.process_time() - c0,
                 "stages_s": dict(stages.seconds) if stages is not None else None,
                 "stages_cpu_s": dict(stages.cpu_seconds) if stages is not None else None,
                 "panoramas": stages.panoramas if stages is not None else None})


def run_config(paths: list[Path], n_workers: int, n_threads: int, local: bool, extra: dict) -> dict:
    """Ingest ``paths`` with ``n_workers`` worker processes on a fresh data directory."""
    from app.core.config import Settings

    with tempfile.TemporaryDirectory(prefix="panoloc-ingest-bench-") as tmp:
        kwargs = {"data_dir": Path(tmp), "geometric_verification": local, "log_level": "WARNING",
                  "worker_poll_s": 0.05, **extra}
        settings = Settings(_env_file=None, **kwargs)
        queue_panoramas(settings, paths)
        ctx = mp.get_context("spawn")
        barrier, results = ctx.Barrier(n_workers + 1), ctx.Queue()
        procs = [ctx.Process(target=worker_process, args=(kwargs, n_threads, paths[0], barrier, results))
                 for _ in range(n_workers)]
        for p in procs:
            p.start()
        barrier.wait()
        t0 = time.time()
        outs = [results.get(timeout=3600) for _ in procs]
        for p in procs:
            p.join()
        wall_s = max(o["end"] for o in outs) - t0
        from sqlalchemy import text

        from app.core.db import get_engine

        with get_engine(settings).connect() as conn:
            ready = conn.execute(text("SELECT count(*) FROM panoramas WHERE status = 'ready'")).scalar()
    n = len(paths)
    row = {"workers": n_workers, "threads": n_threads, "local_features": local, "panoramas": n,
           "ready": int(ready), "wall_s": wall_s, "pano_per_s": n / wall_s,
           "cpu_s_per_pano": sum(o["cpu_s"] for o in outs) / n, **extra}
    for key, out_key in (("stages_s", "stage_ms_per_pano"), ("stages_cpu_s", "stage_cpu_ms_per_pano")):
        if all(o[key] is not None for o in outs):
            stages = {}
            for o in outs:
                for k, v in o[key].items():
                    stages[k] = stages.get(k, 0.0) + v
            row[out_key] = {k: 1e3 * v / n for k, v in stages.items()}
    return row


def _print_rows(rows: list[dict]) -> None:
    stage_names = next((list(r["stage_ms_per_pano"]) for r in rows if "stage_ms_per_pano" in r), [])
    headers = ["workers", "threads", "local", "device/batch", "pano/s", "CPU s/pano",
               *[f"{s} ms" for s in stage_names]]
    table = []
    for r in rows:
        wall, cpu = r.get("stage_ms_per_pano", {}), r.get("stage_cpu_ms_per_pano", {})
        table.append([r["workers"], r["threads"], "on" if r["local_features"] else "off",
                      f"{r.get('device', 'cpu')}/{r.get('worker_batch_size', 'default')}",
                      f"{r['pano_per_s']:.2f}", f"{r['cpu_s_per_pano']:.3f}",
                      *[f"{cpu.get(s, float('nan')):.0f} ({wall.get(s, float('nan')):.0f})"
                        for s in stage_names]])
    print(_md(headers, table))
    print("\n(stage ms per panorama: CPU time (wall time) inside each stage, summed over the "
          "workers; pano/s: wall clock from the start to the last ready panorama)")


def _ratios(rows: list[dict]) -> None:
    for w in sorted({r["workers"] for r in rows}):
        on = [r for r in rows if r["workers"] == w and r["local_features"] and r.get("device", "cpu") == "cpu"]
        off = [r for r in rows if r["workers"] == w and not r["local_features"] and r.get("device", "cpu") == "cpu"]
        if on and off:
            cpu = np.mean([r["cpu_s_per_pano"] for r in on]) / np.mean([r["cpu_s_per_pano"] for r in off])
            wall = np.mean([1 / r["pano_per_s"] for r in on]) / np.mean([1 / r["pano_per_s"] for r in off])
            print(f"{w} worker(s): with / without local features: x{cpu:.2f} CPU time, x{wall:.2f} wall time")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--panoramas", type=int, default=24)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=None,
                        help="torch/OpenCV threads per worker (default: PANOLOC_WORKER_THREADS's "
                        "default, 1; 0 = the libraries' default)")
    parser.add_argument("--local", choices=["on", "off", "both"], default="both",
                        help="local features (PANOLOC_GEOMETRIC_VERIFICATION) on, off or both")
    parser.add_argument("--batch-size", type=int, default=None, help="PANOLOC_WORKER_BATCH_SIZE")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--noise", type=float, default=3.0)
    parser.add_argument("--gpu-batch", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "ingest_throughput.json")
    args = parser.parse_args(argv)

    cores = os.cpu_count() or 1
    locals_ = {"on": [True], "off": [False], "both": [True, False]}[args.local]
    extra = {} if args.batch_size is None else {"worker_batch_size": args.batch_size}
    load_start = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="panoloc-ingest-images-") as tmp:
        paths = make_panoramas(args.panoramas, Path(tmp), args.noise)
        mb = np.mean([p.stat().st_size for p in paths]) / 1e6
        print(f"{len(paths)} panoramas {WIDTH_PX}x{HEIGHT_PX} JPEG, {mb:.2f} MB each on average; "
              f"{cores} cores; load average {load_start[0]:.2f}")
        for _ in range(args.repeat):
            for n_workers in args.workers:
                threads = args.threads if args.threads is not None else _default_threads()
                for local in locals_:
                    row = run_config(paths, n_workers, threads, local, extra)
                    rows.append(row)
                    print(f"  {n_workers} worker(s) x {threads} thread(s), local features "
                          f"{'on' if local else 'off'}: {row['pano_per_s']:.2f} panoramas/s, "
                          f"{row['cpu_s_per_pano']:.3f} CPU s/panorama ({row['ready']} ready), "
                          f"load {os.getloadavg()[0]:.2f}", flush=True)
        import torch

        if torch.cuda.is_available():
            print(f"GPU: {torch.cuda.get_device_name(0)}")
            for batch in args.gpu_batch:
                for local in locals_:
                    row = run_config(paths, 1, 0, local, {"device": "cuda", "worker_batch_size": batch})
                    rows.append(row)
                    print(f"  cuda, batch {batch}, local {'on' if local else 'off'}: "
                          f"{row['pano_per_s']:.2f} panoramas/s", flush=True)
    load_end = os.getloadavg()
    print(f"\n## Ingestion throughput, {len(paths)} panoramas {WIDTH_PX}x{HEIGHT_PX}, load average "
          f"{load_start[0]:.2f} at start, {load_end[0]:.2f} at end\n")
    _print_rows(rows)
    print()
    _ratios(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"load_average": [load_start, load_end], "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
