"""The CNN's precision (``PANOLOC_CNN_DTYPE``): what bfloat16 changes against float32.

1. How close the descriptors are: every panorama of ``--panoramas`` extracted in both
   precisions; the cosine of each window with its float32 twin, and of each band cell (next
   to what the stored int8 windows and 4-bit band round off anyway).
2. The default pipeline's R@1/5/10 on evaluation datasets (``panoloc eval`` folders) with the
   database panoramas extracted in one precision and the queries described in the other, all
   four pairs: float32/float32 (today's databases), bfloat16/bfloat16 (a machine with native
   bfloat16, ``auto``), float32 database + bfloat16 queries (an existing database searched by
   an upgraded API) and the reverse (a mixed fleet) -- the precision is not in the
   descriptors' fingerprint, so they are searched together.

    python bench/cnn_dtype.py --datasets bench/results/cc0-cross-capture-640 \
        bench/results/cc0-cross-capture-250 bench/results/cc0-sanity --out bench/results/cnn_dtype.json

Timings of the two precisions: bench/ingest_throughput.py (``PANOLOC_CNN_DTYPE``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.core.config import Settings  # noqa: E402
from app.vision.backbones.base import native_bfloat16  # noqa: E402

DTYPES = ("float32", "bfloat16")


def _cos(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    return (a * b).sum(axis) / (np.linalg.norm(a, axis=axis) * np.linalg.norm(b, axis=axis))


def _stats(v: np.ndarray) -> dict:
    v = v[np.isfinite(v)]
    return {"median": float(np.median(v)), "p1": float(np.percentile(v, 1)), "min": float(v.min())}


def descriptor_agreement(panorama_dir: Path, limit: int) -> dict:
    """Cosines of the bfloat16 windows and band cells with the float32 ones, and of the stored
    roundings (int8 windows, 4-bit band) with float32, over ``limit`` panoramas."""
    import cv2

    from app.services.model import VisionModel
    from app.storage.quantize import dequantize_band, dequantize_windows, quantize_band, quantize_windows

    models = {d: VisionModel.from_settings(Settings(_env_file=None, cnn_dtype=d)) for d in DTYPES}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (
        "window_bfloat16", "window_int8", "band_bfloat16", "band_4bit")}
    files = sorted(p for p in panorama_dir.rglob("*.jpg"))[:limit]
    for path in files:
        rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        f32, b16 = (models[d].extract_panorama(rgb) for d in DTYPES)
        w32 = f32.windows.descriptors
        parts["window_bfloat16"].append(_cos(w32, b16.windows.descriptors, 1))
        parts["window_int8"].append(_cos(w32, dequantize_windows(*quantize_windows(w32)), 1))
        k = f32.band.shape[0]
        parts["band_bfloat16"].append(_cos(f32.band, b16.band, 0).ravel())
        parts["band_4bit"].append(
            _cos(f32.band, dequantize_band(*quantize_band(f32.band), k), 0).ravel())
    out = {"panoramas": len(files)} | {k: _stats(np.concatenate(v)) for k, v in parts.items()}
    for key, s in out.items():
        if key != "panoramas":
            print(f"  {key:16s} cosine with float32: median {s['median']:.5f}, 1% {s['p1']:.5f}, "
                  f"min {s['min']:.5f}", flush=True)
    return out


def evaluate_pair(dataset: Path, db_dtype: str, query_dtype: str, work: Path) -> dict:
    """R@1/5/10 of the default pipeline, panoramas in ``db_dtype``, queries in ``query_dtype``
    (`app.eval.run.run_evaluation`, its query pass given a model of the other precision)."""
    import app.eval.run as run
    from app.services.model import VisionModel

    settings = Settings(_env_file=None, cnn_dtype=db_dtype)
    original = run._describe_queries
    query_model = VisionModel.from_settings(settings.model_copy(update={"cnn_dtype": query_dtype}))
    run._describe_queries = lambda _model, *args, **kw: original(query_model, *args, **kw)
    try:
        t0 = time.perf_counter()
        summary = run.run_evaluation(dataset, work / f"{dataset.name}-{db_dtype}-{query_dtype}",
                                     methods=["default"], progress=False, settings=settings)
    finally:
        run._describe_queries = original
    result = summary.results[0]
    return {"db": db_dtype, "queries": query_dtype, "wall_s": time.perf_counter() - t0,
            **{f"R@{n}": float(result.recall_at[n]) for n in (1, 5, 10)}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--panoramas", type=Path, default=REPO.parent / "shared" / "data" / "cc0-series")
    ap.add_argument("--limit", type=int, default=12, help="panoramas for the cosines")
    ap.add_argument("--datasets", type=Path, nargs="*", default=[])
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "cnn_dtype.json")
    args = ap.parse_args()
    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M"), "native_bfloat16": native_bfloat16()}
    print(f"native bfloat16 on this CPU: {results['native_bfloat16']}")
    results["agreement"] = descriptor_agreement(args.panoramas, args.limit)
    work = args.out.parent / "cnn_dtype"
    results["eval"] = {}
    for dataset in args.datasets:
        rows = results["eval"][dataset.name] = []
        for db in DTYPES:
            for q in DTYPES:
                rows.append(evaluate_pair(dataset, db, q, work))
                r = rows[-1]
                print(f"  {dataset.name}: database {db:8s} queries {q:8s} R@1/5/10 "
                      f"{100 * r['R@1']:.1f} / {100 * r['R@5']:.1f} / {100 * r['R@10']:.1f} "
                      f"({r['wall_s']:.0f} s)", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
