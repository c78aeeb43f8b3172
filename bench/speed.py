"""Speed benchmark of panoloc (a benchmark script, not a test).

1. Ingestion seconds per panorama: sliding window (one CNN pass on the panorama) vs 4 and
   8 gnomonic views (render + CNN), same backbone and resolution (the paper's Table 2); the
   local features of geometric verification alone and with the CNN pass (what the worker
   does by default), wall and CPU (all threads) time; their bytes in the descriptor file.
2. Query latency p50/p95 end-to-end over HTTP: starts the app (API + in-process worker) with
   uvicorn on 127.0.0.1 in a subprocess with a temporary data dir, ingests N panoramas, sends
   M queries with httpx, and splits the time into decode / CNN / search (``timings_ms``).
3. Search latency and memory per panorama at 1k, 10k, 100k panoramas with random unit
   descriptors (windows per panorama as the default config gives), for the exact FAISS index
   (IndexFlatIP) and an IVF-PQ index, with IVF-PQ's Recall@N loss against exact.
4. GPU timings of 1 (and an exact torch search) when ``torch.cuda.is_available()``.

    python bench/speed.py [--quick] [--out bench/results/speed.json]

Prints a markdown table per part and writes JSON.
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
SHARED = REPO / ".." / "shared" / "data" / "cc0-panoramas"
sys.path.insert(0, str(REPO))


def _md(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


# --- 1. ingestion ----------------------------------------------------------------------------


def bench_ingestion(n_panos: int, device: str) -> list[dict]:
    import torch

    from app.core.config import get_settings
    from app.eval import methods as M
    from app.eval.dataset import load_manifest
    from app.eval.make_queries import read_rgb
    from app.services.model import VisionModel
    from app.vision.panorama import resize_panorama

    settings = get_settings().model_copy(update={"device": device})
    model = VisionModel.from_settings(settings)
    records = load_manifest(SHARED)[:n_panos]
    originals = [read_rgb(r.path) for r in records]  # the worker detects local features on these
    images = [resize_panorama(im, model.pano_config.height_px) for im in originals]
    # warm-up (first calls allocate)
    model.extract_panorama(images[0])
    model.extract_panorama_local(originals[0])
    M.view_windows(model, images[0], 4)

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    band = f"band ±{model.pano_config.band_lat_deg:g}°"
    rows = []
    for name, fn in [
        (f"sliding window ({band}, seamless)", lambda i: model.extract_panorama(images[i])),
        ("sliding window (full panorama, paper)",
         lambda i: M.extract_sliding_pass(model, [images[i]], M.paper_pano_config(model))),
        ("4 gnomonic views (cubemap)", lambda i: M.view_windows(model, images[i], 4)),
        ("8 gnomonic views", lambda i: M.view_windows(model, images[i], 8)),
        (f"local features alone (SIFT, {band}, from the original image)",
         lambda i: model.extract_panorama_local(originals[i])),
        ("sliding window + local features (the worker's default)",
         lambda i: (model.extract_panorama(images[i]), model.extract_panorama_local(originals[i]))),
    ]:
        sync()
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(len(images)):
            fn(i)
        sync()
        rows.append({"method": name, "device": device, "backbone": model.name,
                     "pano_px": f"{model.pano_width_px}x{model.pano_config.height_px}",
                     "s_per_pano": (time.perf_counter() - t0) / len(images),
                     "cpu_s_per_pano": (time.process_time() - c0) / len(images)})
    return rows


def local_feature_bytes(n_panos: int) -> dict:
    """Bytes the local features add to a panorama's descriptor file (``DescriptorStore``)."""
    from app.core.config import get_settings
    from app.eval.dataset import load_manifest
    from app.eval.make_queries import read_rgb
    from app.services.model import VisionModel
    from app.storage import DescriptorStore

    settings = get_settings()
    model = VisionModel.from_settings(settings)
    added, counts = [], []
    with tempfile.TemporaryDirectory(prefix="panoloc-bytes-") as tmp:
        store = DescriptorStore(Path(tmp))
        for r in load_manifest(SHARED)[:n_panos]:
            rgb = read_rgb(r.path)
            features, local = model.extract_panorama(rgb), model.extract_panorama_local(rgb)
            store.save(0, features, model.fingerprint)
            without = store.path(0).stat().st_size
            store.save(0, features, model.fingerprint, local)
            added.append(store.path(0).stat().st_size - without)
            counts.append(len(local))
    return {"n_panoramas": len(added), "bytes_mean": float(np.mean(added)), "bytes_max": int(max(added)),
            "keypoints_mean": float(np.mean(counts)), "keypoints_max": int(max(counts))}


# --- 2. HTTP query latency -------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_http(n_panos: int, n_queries: int) -> dict:
    import httpx

    from app.eval.dataset import load_manifest
    from app.eval.make_queries import QueryRenderConfig, read_rgb, render_queries_for_panorama

    records = load_manifest(SHARED)[:n_panos]
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="panoloc-bench-") as tmp:
        env = {**os.environ, "PANOLOC_DATA_DIR": tmp, "PANOLOC_LOG_LEVEL": "WARNING"}
        env.pop("PANOLOC_API_KEY", None)
        env.pop("PANOLOC_QUERY_API_KEY", None)
        code = ("import uvicorn; from app.main import create_app; "
                f"uvicorn.run(create_app(with_worker=True), host='127.0.0.1', port={port}, "
                "log_level='warning')")
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env)
        base = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=base, timeout=120) as client:
                deadline = time.monotonic() + 180
                while True:
                    try:
                        if client.get("/readyz").status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError("the app did not become ready")
                    time.sleep(0.5)
                t0 = time.perf_counter()
                ids = []
                for r in records:
                    with r.path.open("rb") as fh:
                        resp = client.post("/panoramas", files={"image": (r.path.name, fh, "image/jpeg")},
                                           data={"lat": r.lat, "lon": r.lon})
                    resp.raise_for_status()
                    ids.append(resp.json()["id"])
                pending = set(ids)
                while pending:
                    for pid in list(pending):
                        status = client.get(f"/panoramas/{pid}").json()["status"]
                        if status in ("ready", "failed"):
                            pending.discard(pid)
                    if time.perf_counter() - t0 > 600:
                        raise RuntimeError(f"{len(pending)} panoramas still not ready after 600 s")
                    time.sleep(0.2)
                ingest_s = (time.perf_counter() - t0) / len(ids)
                time.sleep(2.5)  # the API sees new panoramas within index_refresh_s
                config = QueryRenderConfig(n_per_pano=max(1, -(-n_queries // n_panos)), seed=1)
                queries = []
                for i, r in enumerate(records):
                    queries += [jpeg for _, jpeg in
                                render_queries_for_panorama(read_rgb(r.path), r, i, config)]
                queries = queries[:n_queries]
                client.post("/query", files={"image": ("q.jpg", queries[0], "image/jpeg")})  # warm-up
                wall, parts = [], {"decode": [], "cnn": [], "search": [], "verify": [], "total": []}
                for jpeg in queries:
                    t = time.perf_counter()
                    resp = client.post("/query", files={"image": ("q.jpg", jpeg, "image/jpeg")},
                                       data={"top_n": 5})
                    wall.append(1e3 * (time.perf_counter() - t))
                    resp.raise_for_status()
                    timings = resp.json()["timings_ms"]
                    for k in parts:
                        if timings.get(k) is not None:
                            parts[k].append(float(timings[k]))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
    pct = lambda xs, q: float(np.percentile(xs, q)) if xs else None  # noqa: E731
    return {
        "n_panoramas": n_panos, "n_queries": len(wall), "ingest_s_per_pano_http": ingest_s,
        "end_to_end_ms": {"p50": pct(wall, 50), "p95": pct(wall, 95)},
        **{f"{k}_ms": {"p50": pct(v, 50), "p95": pct(v, 95)} for k, v in parts.items()},
    }


# --- 3. search scaling -----------------------------------------------------------------------


def _unit(rng, n, d):
    x = rng.standard_normal((n, d), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def _pano_topn(scores: np.ndarray, ids: np.ndarray, windows_per_pano: int, n: int) -> list[list[int]]:
    """Best-first distinct panoramas from window hits (ids = window ids)."""
    out = []
    for row_s, row_i in zip(scores, ids):
        seen = []
        for _score, i in zip(row_s, row_i):
            if i < 0:
                continue
            p = int(i) // windows_per_pano
            if p not in seen:
                seen.append(p)
            if len(seen) == n:
                break
        out.append(seen)
    return out


def _search_one_by_one(index, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Search each query row on its own, as the service does (one query per request): a
    batched search would amortise the scan over the batch and understate the latency."""
    out = [index.search(q[j : j + 1], k) for j in range(len(q))]
    return np.concatenate([s for s, _ in out]), np.concatenate([i for _, i in out])


def bench_search(scales: list[int], dim: int, windows_per_pano: int, n_queries: int,
                 factory: str, nprobe: int, recall_ns=(1, 5, 10), seed: int = 0,
                 max_exact_vectors: int = 500_000, n_fovs: int = 1) -> list[dict]:
    """Search latency / memory for exact and IVF-PQ over random unit window descriptors.

    Queries are noisy copies of random database windows (cosine ~0.8 to their source), so the
    exact search has a meaningful answer. Above ``max_exact_vectors`` windows the exact index
    is searched chunk by chunk over a repeated block (same FLOPs; memory is the analytic
    ``4 * dim`` bytes per window) — labelled "chunked" in the output. With ``n_fovs > 1`` a
    second exact row times a query of known FOV, which `app.index.faiss.exact` searches in the
    nearest FOV's sub-index only: ``1 / n_fovs`` of the windows (no recall: another window set).
    """
    import faiss

    rng = np.random.default_rng(seed)
    rows = []
    k_windows = max(recall_ns) * 4
    for n_panos in scales:
        n_vec = n_panos * windows_per_pano
        block_n = min(n_vec, max_exact_vectors)
        block = _unit(rng, block_n, dim)
        src = rng.integers(0, block_n, n_queries)
        q = block[src] + 0.75 * _unit(rng, n_queries, dim)
        q /= np.linalg.norm(q, axis=1, keepdims=True)

        # exact
        flat = faiss.IndexFlatIP(dim)
        flat.add(block)
        reps = -(-n_vec // block_n)
        t0 = time.perf_counter()
        all_s, all_i = [], []
        for r in range(reps):
            s, i = _search_one_by_one(flat, q, k_windows)
            all_s.append(s)
            all_i.append(np.where(i >= 0, i + r * block_n, -1))
        exact_ms = 1e3 * (time.perf_counter() - t0) / n_queries
        # The first block is the real (non-repeated) content: truth = its exact top panorama.
        truth = _pano_topn(all_s[0], all_i[0], windows_per_pano, 1)
        rows.append({"panoramas": n_panos, "windows": n_vec, "index": "Flat (exact)",
                     "search_ms_per_query": exact_ms,
                     "bytes_per_pano": 4 * dim * windows_per_pano,
                     "note": "" if reps == 1 else f"chunked: {reps} x {block_n} windows",
                     **{f"recall@{n}": 1.0 for n in recall_ns}})
        del flat
        if n_fovs > 1:
            fov_n = -(-n_vec // n_fovs)
            fov_block_n = min(fov_n, block_n)
            reps_fov = -(-fov_n // fov_block_n)
            # float32 Flat, and the service's default: exhaustive inner products over float16.
            for label, exhaustive, bytes_per_dim in (
                ("Flat (exact)", faiss.IndexFlatIP(dim), 4),
                ("SQfp16 (exhaustive, float16; the default)",
                 faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_fp16,
                                            faiss.METRIC_INNER_PRODUCT), 2),
            ):
                exhaustive.add(block[:fov_block_n])
                t0 = time.perf_counter()
                for _ in range(reps_fov):
                    _search_one_by_one(exhaustive, q, k_windows)
                rows.append({"panoramas": n_panos, "windows": fov_n,
                             "index": f"{label}, query FOV known: 1 of {n_fovs} FOVs",
                             "search_ms_per_query": 1e3 * (time.perf_counter() - t0) / n_queries,
                             "bytes_per_pano": bytes_per_dim * dim * windows_per_pano,
                             "note": "" if reps_fov == 1 else f"chunked: {reps_fov} x {fov_block_n} windows"})
                del exhaustive

        # IVF-PQ (trained and filled with the first block only when chunked)
        nlist = int(factory.split(",")[0].removeprefix("IVF")) if factory.startswith("IVF") else 0
        if nlist and block_n < 39 * nlist:
            rows.append({"panoramas": n_panos, "windows": n_vec, "index": factory,
                         "note": f"skipped: {block_n} windows < 39 x nlist"})
            continue
        ivf = faiss.index_factory(dim, factory, faiss.METRIC_INNER_PRODUCT)
        train = block[rng.choice(block_n, min(block_n, 40 * max(nlist, 256)), replace=False)]
        t0 = time.perf_counter()
        ivf.train(train)
        ivf.add(block)
        build_s = time.perf_counter() - t0
        faiss.extract_index_ivf(ivf).nprobe = nprobe if nlist else 1
        t0 = time.perf_counter()
        s2, i2 = _search_one_by_one(ivf, q, k_windows)
        ivf_ms = 1e3 * (time.perf_counter() - t0) / n_queries
        got = _pano_topn(s2, i2, windows_per_pano, max(recall_ns))
        code_bytes = ivf.sa_code_size() if hasattr(ivf, "sa_code_size") else 0
        rows.append({
            "panoramas": n_panos, "windows": n_vec, "index": f"{factory} nprobe={nprobe}",
            "search_ms_per_query": ivf_ms * reps if reps > 1 else ivf_ms,
            "bytes_per_pano": (code_bytes + 8) * windows_per_pano,
            "build_s": build_s,
            "note": "" if reps == 1 else f"on {block_n} windows; time x{reps} extrapolated",
            **{f"recall@{n}": float(np.mean([t[0] in g[:n] for t, g in zip(truth, got)]))
               for n in recall_ns},
        })
        del ivf, block
    return rows


def bench_gpu_search(scales: list[int], dim: int, windows_per_pano: int, n_queries: int) -> list[dict]:
    import torch

    rows = []
    dev = torch.device("cuda")
    for n_panos in scales:
        n_vec = n_panos * windows_per_pano
        if n_vec * dim * 2 > 0.5 * torch.cuda.get_device_properties(dev).total_memory:
            rows.append({"panoramas": n_panos, "note": "skipped: does not fit half the GPU memory"})
            continue
        db = torch.nn.functional.normalize(torch.randn(n_vec, dim, device=dev, dtype=torch.float16), dim=1)
        q = torch.nn.functional.normalize(torch.randn(n_queries, dim, device=dev, dtype=torch.float16), dim=1)
        (q[:1] @ db.T).topk(80)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for j in range(n_queries):
            (q[j : j + 1] @ db.T).topk(80)
        torch.cuda.synchronize()
        rows.append({"panoramas": n_panos, "index": "torch exact fp16 (GPU)",
                     "search_ms_per_query": 1e3 * (time.perf_counter() - t0) / n_queries})
        del db
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "speed.json")
    parser.add_argument("--skip", nargs="*", default=[], choices=["ingest", "http", "search", "gpu"])
    parser.add_argument("--factory", default=None,
                        help="FAISS factory of the compressed index (default IVF1024,PQ32; "
                        "IVF256,PQ32 with --quick)")
    parser.add_argument("--nprobe", type=int, default=16)
    args = parser.parse_args(argv)
    args.factory = args.factory or ("IVF256,PQ32" if args.quick else "IVF1024,PQ32")

    import torch

    from app.core.config import get_settings
    from app.vision.backbones import create_backbone
    from app.vision.windows import width_cells_for_fov  # noqa: F401  (documents the source)

    settings = get_settings()
    map_w = 2 * settings.pano_height_px // 32
    windows_per_pano = len(settings.window_fovs_deg) * -(-map_w // settings.window_stride_cells)
    dim = settings.whitening_dim if settings.whitening else create_backbone(settings.backbone).out_channels
    report: dict = {"quick": args.quick, "backbone": settings.backbone,
                    "windows_per_pano": windows_per_pano, "dim": dim}
    cuda = torch.cuda.is_available()
    if cuda:
        report["gpu"] = torch.cuda.get_device_name(0)
        print(f"GPU: {report['gpu']}")
    n_panos = 3 if args.quick else 20

    if "ingest" not in args.skip:
        rows = bench_ingestion(n_panos, "cpu")
        if cuda and "gpu" not in args.skip:
            rows += bench_ingestion(n_panos, "cuda")
        report["ingestion"] = rows
        print("\n## Ingestion (Table 2)\n")
        print(_md(["method", "device", "backbone", "panorama", "s / pano", "CPU s / pano"],
                  [[r["method"], r["device"], r["backbone"], r["pano_px"], f"{r['s_per_pano']:.3f}",
                    f"{r['cpu_s_per_pano']:.3f}"] for r in rows]))
        b = report["local_feature_bytes"] = local_feature_bytes(n_panos)
        print(f"\nlocal features in the descriptor file: {b['bytes_mean']:,.0f} B per panorama on "
              f"average, at most {b['bytes_max']:,} ({b['keypoints_mean']:.0f} keypoints on average, "
              f"{b['n_panoramas']} panoramas)")
    if "http" not in args.skip:
        h = bench_http(n_panos=3 if args.quick else 10, n_queries=5 if args.quick else 40)
        report["http"] = h
        print(f"\n## Query latency over HTTP ({h['n_queries']} queries, {h['n_panoramas']} panoramas)\n")
        print(_md(["part", "p50 ms", "p95 ms"],
                  [[k.removesuffix("_ms"), f"{v['p50']:.1f}", f"{v['p95']:.1f}"]
                   for k, v in h.items() if k.endswith("_ms") and v["p50"] is not None]))
        print(f"\ningestion over HTTP (upload -> ready): {h['ingest_s_per_pano_http']:.2f} s / panorama")
    if "search" not in args.skip:
        scales = [1000, 10000] if args.quick else [1000, 10000, 100000]
        rows = bench_search(scales, dim, windows_per_pano, n_queries=20 if args.quick else 100,
                            factory=args.factory, nprobe=args.nprobe,
                            n_fovs=len(settings.window_fovs_deg))
        if cuda and "gpu" not in args.skip:
            rows += bench_gpu_search(scales, dim, windows_per_pano, 50)
        report["search"] = rows
        print(f"\n## Search ({windows_per_pano} windows/panorama, dim {dim}, random unit descriptors)\n")
        print(_md(["panoramas", "index", "ms / query", "bytes / pano", "R@1", "R@5", "R@10", "note"],
                  [[r["panoramas"], r.get("index", ""),
                    f"{r['search_ms_per_query']:.2f}" if "search_ms_per_query" in r else "–",
                    r.get("bytes_per_pano", "–"),
                    *[f"{100 * r[k]:.1f}" if k in r else "–" for k in ("recall@1", "recall@5", "recall@10")],
                    r.get("note", "")] for r in rows]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
