"""Index at scale (a benchmark script, not a test): the compact coarse-to-fine index
(`app.index.faiss.compact`) against exact search, on REAL descriptors mixed with perturbed
copies of them (bench/index_scale/data.py says exactly how both are made).

For each database size it prints and writes (JSON):

- RAM of the searchable index in bytes per panorama (coarse FAISS codes + ids + centroids, and
  the Python tables), the disk of the window store (int8: the synthetic windows are
  quantised as the descriptor files hold them, `index_scale.data`), build time;
- search p50/p95 (ms) of the compact index, split into coarse and fine (exact re-scoring from
  the memory-mapped windows), warm and with the store's pages evicted from the page cache
  (``posix_fadvise(DONTNEED)`` on our own files), for queries of known and of unknown FOV;
- recall against exact search (the exact search's top-1 panorama is the compact top-1: R@1;
  is in the compact top 10: R@10; the exact top 15 — what the service re-ranks — all there);
- R@1 of the service's whole ranking (`VisionModel.rank` with the service's default stages:
  spatial re-scoring, geometric verification, neighbour fusion) fed by exact and by compact
  search, on the sanity queries (rendered from cc0-panoramas: correct = their panorama) and
  the cross-capture ones (rendered from cc0-series members: correct = another member of the
  series; the member itself and the cc0-panoramas that copy a member left out, the
  cross-capture protocol's rule: `index_scale.data.twin_names`);
- where it fits in RAM (``--exact-index-max``), today's exact index (SQfp16 over every
  window) side by side: RAM, build time, p50/p95;
- the restart: time to write the compact snapshot and to load it back (verified).

The exact ground truth is streamed (every window of every panorama against every query, in
chunks), so it is computed at any size without holding the database in memory; it is cached
in bench/results/cache/index_scale/ (gitignored). At sizes where the 47 KB/panorama window store does not fit on this
disk (``--virtual-store-above``) the fine stage regenerates the candidates' windows from the
synthetic recipe instead of reading them (same scores; its time is then not a disk time and is
reported from the largest size with a real store instead).

    nice -n 19 python bench/index_scale.py --sizes 10000,100000 [--out bench/results/index_scale.json]
    nice -n 19 python bench/index_scale.py --sizes 1000000 --gt-queries 134
    python bench/index_scale.py --band-dims 320,128,64,32     # disk: a lower-dimensional band

Run with ``nice -n 19`` on a shared machine; memory stays bounded by one chunk of windows,
the training sample, the coarse index and (``--exact-index-max``) the exact index.

The work is done by the modules of the package ``bench/index_scale/`` (its docstring lists
them: data, ground truth, the compact index, timing, ranking, diagnostics, experiments,
report); this file is the command line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import faiss  # noqa: E402

from app.index.faiss.compact import DEFAULT_FACTORY  # noqa: E402
from index_scale.data import extract  # noqa: E402
from index_scale.experiments import band_dims, run_size  # noqa: E402
from index_scale.report import print_tables  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,100000")
    ap.add_argument("--sigma", type=float, default=1.0, help="noise of the synthetic copies")
    ap.add_argument("--factory", default=DEFAULT_FACTORY)
    ap.add_argument("--nlist", type=int, default=0)
    ap.add_argument("--nprobe", type=int, default=0, help="0: the service default (auto_nprobe)")
    ap.add_argument("--window-step", type=int, default=6)
    ap.add_argument("--candidates", type=int, default=200)
    ap.add_argument("--gt-queries", type=int, default=10**9, help="queries with exact ground truth")
    ap.add_argument("--exact-index-max", type=int, default=20000, help="largest size for SQfp16")
    ap.add_argument("--virtual-store-above", type=int, default=200000)
    ap.add_argument("--no-pipeline", action="store_true", help="skip the service-ranking R@1")
    ap.add_argument("--sweep", default="", help="nprobe x candidates pairs, e.g. 8x100,16x200")
    ap.add_argument("--sweep-only", action="store_true", help="the sweep, no default-settings pass")
    ap.add_argument("--band-dims", default="", help="e.g. 320,128,64: the band experiment only")
    ap.add_argument("--threads", type=int, default=2, help="FAISS threads (2 = this machine)")
    ap.add_argument("--tmp", default=None, help="where the window store is written")
    ap.add_argument("--reuse-store", type=Path, default=None, metavar="DIR",
                    help="a real window store of this size written by an earlier run (its "
                    "segment files hard-linked into DIR): the build reads it instead of "
                    "writing one (its build time then leaves out the writing)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "index_scale.json"))
    ap.add_argument("--tables", nargs="+", default=None, metavar="JSON",
                    help="only print the tables of earlier runs' JSON files")
    args = ap.parse_args()
    if args.tables:
        print_tables([r for path in args.tables for r in json.loads(Path(path).read_text())["sizes"]])
        return 0
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("faiss.loader").setLevel(logging.WARNING)
    faiss.omp_set_num_threads(args.threads)
    real = extract()
    results: dict = {"args": vars(args), "date": time.strftime("%Y-%m-%d %H:%M"),
                     "n_real": len(real.names), "n_queries": len(real.queries)}
    if args.band_dims:
        results["band"] = band_dims(real, [int(v) for v in args.band_dims.split(",")])
    else:
        results["sizes"] = [run_size(real, int(n), args, not args.no_pipeline)
                            for n in args.sizes.split(",")]
        print_tables(results["sizes"])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1, default=str))
    print(f"\nwritten {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
