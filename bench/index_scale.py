"""Index at scale (a benchmark script, not a test): the compact coarse-to-fine index
(`app.index.faiss.compact`) against exact search, on REAL descriptors mixed with perturbed
copies of them (bench/index_scale_data.py says exactly how both are made).

For each database size it prints and writes (JSON):

- RAM of the searchable index in bytes per panorama (coarse FAISS codes + ids + centroids, and
  the Python tables), the disk of the window store (int8: the synthetic windows are
  quantised as the descriptor files hold them, `index_scale_data`), build time;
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
  cross-capture protocol's rule: `index_scale_data.twin_names`);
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
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import faiss  # noqa: E402

from app.index.faiss.compact import DEFAULT_FACTORY  # noqa: E402
from app.vision.windows import nearest_fov  # noqa: E402

from index_scale_data import CACHE, RECIPE, TWINS, RealData, SyntheticPanoramas, extract  # noqa: E402

#: What the service asks the index for: max(top_n * 3, rerank_k) with top_n = 5.
SERVICE_TOP_N = 15


def _md(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _pct(a) -> tuple[float, float]:
    a = np.asarray(a, dtype=np.float64) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 95))


# --- queries and exact ground truth --------------------------------------------------------

def query_sets(real: RealData, fovs: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray, list]]:
    """kind -> (descriptors (nq, dim), FOV key searched per query (nan = all), QueryFeatures)."""
    known = np.stack([q.known.descriptor for q in real.queries]).astype(np.float32)
    q_fov = np.array([q.fov_deg for q in real.queries])
    near = fovs[np.abs(fovs[None] - q_fov[:, None]).argmin(1)].astype(np.float64)
    unknown = np.stack([q.unknown.descriptor for q in real.queries]).astype(np.float32)
    return {
        "known": (known, near, [q.known for q in real.queries]),
        "unknown": (unknown, np.full(len(real.queries), np.nan), [q.unknown for q in real.queries]),
    }


def exact_topk(syn: SyntheticPanoramas, Q: np.ndarray, near: np.ndarray, k: int = 40,
               chunk: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """Exact best-window score per panorama (windows of FOV ``near[q]`` only when not nan),
    streamed over the database: ``(ids (nq, k), scores (nq, k))`` best first."""
    nq = len(Q)
    best_s = np.full((nq, 0), -np.inf, np.float32)
    best_i = np.zeros((nq, 0), np.int64)
    groups: dict[float | None, list[int]] = {}
    for qi, f in enumerate(near):
        groups.setdefault(None if np.isnan(f) else float(f), []).append(qi)
    for ids, x in syn.chunks(chunk):
        # The windows are int8 codes times a scale (the recipe): both indices hold them exactly.
        s = (x.reshape(-1, x.shape[2]) @ Q.T).reshape(len(ids), x.shape[1], nq)
        per = np.empty((nq, len(ids)), np.float32)
        for f, qis in groups.items():
            w = slice(None) if f is None else (syn.fov_deg == f)
            per[qis] = s[:, w][:, :, qis].max(1).T
        cat_s = np.concatenate([best_s, per], 1)
        cat_i = np.concatenate([best_i, np.broadcast_to(ids, (nq, len(ids)))], 1)
        top = np.argsort(-cat_s, 1, kind="stable")[:, :k]
        best_s = np.take_along_axis(cat_s, top, 1)
        best_i = np.take_along_axis(cat_i, top, 1)
    return best_i, best_s


def _gt_path(syn, sigma, kind, sel) -> Path:
    return CACHE / f"gt_{RECIPE}_n{syn.n}_s{sigma:g}_{kind}_q{len(sel)}_{hash(tuple(sel)) & 0xffffffff:x}.npz"


def ground_truths(syn, sigma, sets, sel) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """kind -> the exact ``(ids, scores)`` of every query set of ``sets`` (``query_sets``),
    cached per kind; the kinds not cached yet are computed in ONE pass over the database
    (their queries stacked: generating the synthetic windows costs as much as scoring them)."""
    out, todo = {}, []
    for kind in sets:
        path = _gt_path(syn, sigma, kind, sel)
        if path.is_file():
            with np.load(path) as d:
                out[kind] = d["ids"], d["scores"]
        else:
            todo.append(kind)
    if todo:
        t0 = time.perf_counter()
        Q = np.concatenate([sets[kind][0][sel] for kind in todo])
        near = np.concatenate([sets[kind][1][sel] for kind in todo])
        ids, scores = exact_topk(syn, Q, near)
        for i, kind in enumerate(todo):
            part = slice(i * len(sel), (i + 1) * len(sel))
            out[kind] = ids[part], scores[part]
            np.savez(_gt_path(syn, sigma, kind, sel), ids=ids[part], scores=scores[part])
        print(f"    exact ground truth ({', '.join(todo)}; {len(sel)} queries each, n={syn.n}): "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return out


# --- the compact index -----------------------------------------------------------------------

class SyntheticStore:
    """The `WindowStore` interface the compact index reads, regenerating windows from the
    synthetic recipe (for sizes whose window store does not fit on the disk)."""

    def __init__(self, syn: SyntheticPanoramas):
        self.syn = syn
        self.dim = syn.dim
        self.locations = range(syn.n)  # what `from_store` iterates (sorted ids)
        self.segments: list = []

    def windows(self, pid: int):
        return self.syn.windows(np.array([pid]))[0], self.syn.fov_deg

    def best_windows(self, pids, q, fov_key=None, decimals=2):
        x = self.syn.windows(np.asarray(pids))
        rows = np.arange(x.shape[1])
        if fov_key is not None:
            rows = np.flatnonzero(np.round(self.syn.fov_deg, decimals) == fov_key)
            x = x[:, rows]
        scores = x @ np.asarray(q, np.float32).reshape(-1)
        return scores.max(1), rows[scores.argmax(1)]


def reused_store(syn: SyntheticPanoramas, directory: Path):
    """The window store an earlier run of the same size wrote into ``directory`` (its one
    int8 segment of ``n x n_windows`` rows, panorama ``i`` at rows ``i * n_windows``: what
    `write_windows` makes of `SyntheticPanoramas.chunks`), checked against the recipe on a
    sample of panoramas. Hard-link an earlier run's segment files there to keep them."""
    from app.index.faiss.window_segments import INT8, open_segment
    from app.index.faiss.window_store import WindowStore

    (vectors,) = Path(directory).glob("seg-*.i8")
    per = syn.n_windows
    segment = open_segment(Path(directory), vectors.stem, syn.n * per, syn.dim, INT8)
    store = WindowStore(Path(directory), syn.dim)
    store.add_segments([segment], {pid: (0, pid * per, per) for pid in range(syn.n)})
    for pid in np.linspace(0, syn.n - 1, 50).astype(int).tolist():
        if not np.array_equal(store.windows(pid)[0], syn.windows(np.array([pid]))[0]):
            raise SystemExit(f"{directory}: panorama {pid} is not this recipe's (size, sigma?)")
    return store


def build_compact(syn: SyntheticPanoramas, config, directory: Path, virtual: bool,
                  reuse: Path | None = None):
    from app.index.faiss.compact_build import auto_nlist, build, from_store
    from app.index.faiss.compact import coarse_rows

    t0 = time.perf_counter()
    if not virtual and reuse is None:
        def items():
            for ids, x in syn.chunks(1000):
                for pid, xi in zip(ids.tolist(), x):
                    yield pid, xi, syn.fov_deg
        index = build(items(), syn.n, config, directory)
        return index, time.perf_counter() - t0
    # Virtual (or reused) store: the same two phases, training sample drawn the same way.
    from app.index.faiss.compact_build import _TRAIN_PER_LIST

    groups = coarse_rows(syn.fov_deg, config.window_step)
    per_pano = sum(len(r) for r in groups.values())
    nlist = config.nlist or auto_nlist(syn.n * per_pano // len(groups))
    rng = np.random.default_rng(0)
    n_pick = min(syn.n, int(np.ceil(_TRAIN_PER_LIST * nlist / per_pano)))
    pick = np.sort(rng.choice(syn.n, size=n_pick, replace=False))
    rows = np.concatenate(list(groups.values()))
    train = np.concatenate([syn.windows(pick[i:i + 1000])[:, rows].reshape(-1, syn.dim)
                            for i in range(0, len(pick), 1000)])
    store = SyntheticStore(syn) if reuse is None else reused_store(syn, reuse)
    index = from_store(store, train, nlist, config)
    return index, time.perf_counter() - t0


def python_table_bytes(index) -> int:
    """Estimate of the Python tables of a compact index (``windows`` and the store's
    ``locations`` dicts: entries, keys, tuples)."""
    n = len(index.windows)
    per_entry = 2 * 100 + 3 * 28  # two dict slots+keys+ints, one 3-tuple of ints
    return int(sys.getsizeof(index.windows) + n * per_entry)


def store_files(store) -> list[Path]:
    """Every file of the window store's segments (none for a `SyntheticStore`)."""
    from app.index.faiss.window_segments import segment_paths

    return [path for seg in getattr(store, "segments", [])
            for path in segment_paths(store.directory, seg.name, seg.encoding)]


def evict(index) -> None:
    """Drop the window store's pages from the page cache (our own files only)."""
    _evict_files(store_files(index.store))


def time_search(index, Q, near, top_n: int, cold: bool,
                candidates: list | None = None) -> tuple[list, list, list, list]:
    """Per query: the compact answer, total wall seconds, coarse wall seconds, total CPU
    seconds of the searching thread (FAISS on this one thread: what the query costs on an
    otherwise idle core, whatever the other processes of this shared machine do).
    ``candidates``: receives each query's coarse candidates (panorama ids)."""
    answers, total, coarse, cpu = [], [], [], []
    keys_all = index.fovs_deg
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    for q, f in zip(Q, near):
        if cold:
            evict(index)
        fov = None if np.isnan(f) else float(f)
        c0, t0 = time.thread_time(), time.perf_counter()
        ans = index.search(q[None], top_n, fov_deg=fov)
        c1, t1 = time.thread_time(), time.perf_counter()
        keys = keys_all if fov is None else [fov]
        cands = index._coarse(q[None], keys, max(index.config.candidates, top_n), None)
        t2 = time.perf_counter()
        if candidates is not None:
            candidates.append(cands)
        answers.append(ans)
        total.append(t1 - t0)
        coarse.append(t2 - t1)
        cpu.append(c1 - c0)
    faiss.omp_set_num_threads(threads)
    return answers, total, coarse, cpu


# --- the service's ranking after the search ----------------------------------------------------

class PipelineRanker:
    """The service's ranking after the search (`VisionModel.rank` with `Settings()`'s stages:
    spatial re-scoring, geometric verification, neighbour fusion) over real and synthetic
    candidates, built as `app.services.search` builds them. A synthetic candidate is its base
    panorama turned by its shift: windows as `SyntheticPanoramas` makes them, band rolled by
    as many columns with noise like the windows' (sigma x the per-channel spread), the base's
    local features with their keypoint positions shuffled (its SIFT descriptors match like its
    base's, the geometry does not fit: a look-alike, not the same place), no position (fusion
    neither counts it nor lets it count). Real candidates carry their manifest positions; the
    fusion radius follows their spacing (`app.services.spacing`'s rule)."""

    def __init__(self, real: RealData, syn: SyntheticPanoramas, sigma: float):
        from dataclasses import replace

        from app.core.config import Settings
        from app.services.model import VisionModel
        from app.storage import DescriptorStore
        from app.vision.ranking.fusion import fusion_radius_from_positions

        self.settings = Settings(data_dir=real.descriptors_dir.parent)
        self.model = VisionModel.from_settings(self.settings)
        self.real = real
        self.syn = syn
        store = DescriptorStore(self.settings.data_dir)
        self.stored = [store.load(i) for i in range(len(real.names))]
        bands = np.stack([s.band for s in self.stored])
        self.band_spread = bands.std(axis=(0, 2, 3)).astype(np.float32)[:, None, None]
        # Band columns per window column (the synthetic shift turns the band as many).
        self.band_cols_per_shift = bands.shape[3] // min(len(b) for b in syn.blocks)
        self.sigma = sigma
        self.meta = self.stored[0].windows
        self.options = self.model.rank_options
        if self.options.neighbour_fusion:
            self.options = replace(self.options, fusion_radius_m=fusion_radius_from_positions(
                real.lat.tolist(), real.lon.tolist()))

    def candidate(self, pid: int):
        from dataclasses import replace

        from app.vision.local.features import PanoramaLocalFeatures
        from app.vision.ranking.candidates import candidate_from
        from app.vision.windows import WindowSet

        syn = self.syn
        base, shift = int(syn.base[pid]), int(syn.shift[pid])
        stored = self.stored[base]
        w = self.meta
        windows = WindowSet(syn.windows(np.array([pid]))[0], w.yaw_deg, w.fov_deg, w.width_cells,
                            w.start_cell)
        # The synthetic windows are the index's vectors already (no whitening here).
        if pid < syn.n_real:
            return candidate_from(pid, windows, None, band=stored,
                                  local_features=stored.local_features,
                                  position=(self.real.lat[pid], self.real.lon[pid]))
        rng = np.random.default_rng(pid)
        band = np.roll(stored.band, -shift * self.band_cols_per_shift, axis=2)
        band = band + self.sigma * self.band_spread * rng.standard_normal(band.shape, np.float32)
        local = stored.local_features
        if local is not None:
            local = PanoramaLocalFeatures(local.lonlat_deg[rng.permutation(len(local))],
                                          local.descriptors)
        return candidate_from(pid, windows, None, band=replace(stored, band=band),
                              local_features=local)

    def top1(self, query, hits: list[int]) -> int | None:
        if not hits:
            return None
        ranked = self.model.rank(query, [self.candidate(p) for p in hits], self.options)
        return int(ranked[0].key)


def pipeline_scores(real, ranker, sel, src, feats, lists) -> tuple[dict, list]:
    """The service's ranking fed by ``lists`` (one search answer per query, leave-outs dropped,
    its top 15): R@1 and "right answer in the top 15" per benchmark, and per query
    ``[query, benchmark, top-1, right]``."""
    hit: dict[str, list] = {"sanity": [], "cross": []}
    inside: dict[str, list] = {"sanity": [], "cross": []}
    per_query = []
    for qi, s, hits in zip(sel, src, lists):
        drop = leave_out(real, int(s))
        hits = [p for p in hits if p not in drop][:SERVICE_TOP_N]
        top1 = ranker.top1(feats[qi], hits)
        ok = correct(real, int(s), top1)
        bench = "cross" if real.series[s] else "sanity"
        hit[bench].append(ok)
        inside[bench].append(any(correct(real, int(s), p) for p in hits))
        per_query.append([int(qi), bench, top1, bool(ok)])
    out = {}
    for bench in hit:
        out[f"pipeline_R@1_{bench}"] = float(np.mean(hit[bench])) if hit[bench] else None
        out[f"right_in_top15_{bench}"] = float(np.mean(inside[bench])) if inside[bench] else None
    return out, per_query


class NumpyScorer:
    """The fine stage's scores as the store computed them before its block-wise `RowScorer`:
    every candidate row copied into one float32 block (numpy's conversion), one product (then
    the int8 rows' scales)."""

    def __init__(self, dim: int):
        self.dim = dim

    def scores(self, parts, q):
        lengths = [len(x) for x, _ in parts]
        block = np.empty((sum(lengths), self.dim), dtype=np.float32)
        start = 0
        for x, _ in parts:
            block[start:start + len(x)] = x
            start += len(x)
        out = block @ np.asarray(q, np.float32).reshape(-1)
        if any(scale is not None for _, scale in parts):
            out *= np.concatenate([np.ones(len(x), np.float32) if scale is None else scale
                                   for x, scale in parts])
        return out


def time_fine(index, Q, near, cands, rounds: int = 2) -> dict:
    """The fine stage alone (`WindowStore.best_windows` of each query's coarse candidates),
    p50/p95 wall and CPU ms, with the store's `RowScorer` and with `NumpyScorer` (the
    previous code): whole passes over the queries, alternated ``rounds`` times (A B A B), so
    both see the same drift of this shared machine's load. (Alternating query by query made
    the float16 path erratic: the float32 path's 37 MB allocations and multi-threaded
    products disturbed the call after them.)"""
    store = index.store
    if not hasattr(store, "_scorer"):
        return {}
    mine = store._scorer
    scorers = {"block_scorer": mine, "numpy_copy": NumpyScorer(store.dim)}
    wall: dict[str, list] = {name: [] for name in scorers}
    cpu: dict[str, list] = {name: [] for name in scorers}
    keys = index.fovs_deg
    fov_keys = [None if np.isnan(f) else float(nearest_fov(keys, float(f))) for f in near]
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    for _ in range(rounds):
        for name, scorer in scorers.items():
            store._scorer = scorer
            for q, fov_key, c in zip(Q, fov_keys, cands):
                c0, t0 = time.thread_time(), time.perf_counter()
                store.best_windows(c, q, fov_key)
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.thread_time() - c0)
    store._scorer = mine
    faiss.omp_set_num_threads(threads)
    out = {}
    for name in scorers:
        out[f"{name}_p50_ms"], out[f"{name}_p95_ms"] = _pct(wall[name])
        out[f"{name}_cpu_p50_ms"], out[f"{name}_cpu_p95_ms"] = _pct(cpu[name])
    return out


def list_diagnostics(real, syn, src, gt_ids, gt_scores, top, cands) -> dict:
    """Why the compact top 15 differs from the exact one: per query, the share of the exact
    top 15 (the service's list, leave-outs dropped) the compact top 15 holds; of the exact top
    15's REAL panoramas (the only ones a query can be right with), how many the compact list
    misses and whether the coarse stage had them (a coarse miss) or not (then the fine stage
    ranked them otherwise: it scores as the exact search does, so only a score tie can); how
    far apart the exact 15th and 16th scores are (the look-alike copies' density)."""
    overlap, real_in, real_missed, missed_in_coarse, gap_15_16 = [], 0, 0, 0, []
    syn_missed_in_coarse = syn_missed = 0
    for s, g, gs, t, c in zip(src, gt_ids, gt_scores, top, cands):
        drop = leave_out(real, int(s))
        keep = [i for i, p in enumerate(g.tolist()) if p not in drop]
        e15 = [int(g[i]) for i in keep[:SERVICE_TOP_N]]
        if len(keep) > SERVICE_TOP_N:
            gap_15_16.append(float(gs[keep[SERVICE_TOP_N - 1]] - gs[keep[SERVICE_TOP_N]]))
        c15 = set([p for p in t if p not in drop][:SERVICE_TOP_N])
        cset = set(c)
        overlap.append(len(c15 & set(e15)) / SERVICE_TOP_N)
        for p in e15:
            if p < syn.n_real:
                real_in += 1
            if p in c15:
                continue
            if p < syn.n_real:
                real_missed += 1
                missed_in_coarse += p in cset
            else:
                syn_missed += 1
                syn_missed_in_coarse += p in cset
    return {"top15_overlap": float(np.mean(overlap)),
            "exact_top15_real": real_in, "real_missed": real_missed,
            "real_missed_but_in_coarse": missed_in_coarse,
            "synthetic_missed": syn_missed, "synthetic_missed_but_in_coarse": syn_missed_in_coarse,
            "score_gap_15_16_p50": float(np.median(gap_15_16)) if gap_15_16 else None}


def coarse_bias(index, syn, Q, near, gt_ids) -> dict:
    """The coarse stage's score error on the exact top 15, real and synthetic panoramas apart:
    per (query, panorama), its best coarse score (its coarse vectors as the IVF-PQ codes
    reconstruct them, `sa_encode` + `sa_decode`) minus the exact score of the same vectors.
    Candidates are chosen by the coarse score: a group whose error is lower loses its places
    to the other."""
    from app.index.faiss.compact import coarse_rows

    groups = coarse_rows(syn.fov_deg, index.config.window_step)
    errors: dict[str, list] = {"real": [], "synthetic": []}
    for q, f, g in zip(Q, near, gt_ids):
        keys = list(groups) if np.isnan(f) else [float(nearest_fov(list(groups), float(f)))]
        ids = g[:SERVICE_TOP_N]
        x = syn.windows(ids)  # int8 codes times a scale: as both indices hold them
        coarse = np.full(len(ids), -np.inf, np.float32)
        exact = np.full(len(ids), -np.inf, np.float32)
        for key in keys:
            rows = groups[key]
            v = x[:, rows].reshape(-1, syn.dim)
            sub = index.sub_indices[key]
            rec = sub.sa_decode(sub.sa_encode(v))
            coarse = np.maximum(coarse, (rec @ q).reshape(len(ids), -1).max(1))
            exact = np.maximum(exact, (v @ q).reshape(len(ids), -1).max(1))
        for p, c, e in zip(ids.tolist(), coarse.tolist(), exact.tolist()):
            errors["real" if p < syn.n_real else "synthetic"].append(c - e)
    return {f"coarse_minus_exact_{k}_mean": float(np.mean(v)) if v else None
            for k, v in errors.items()} | {f"n_{k}": len(v) for k, v in errors.items()}


def correct(real: RealData, source: int, top1: int | None) -> bool:
    if top1 is None:
        return False
    if real.series[source] is None:  # sanity: its own panorama
        return top1 == source
    n_real = len(real.names)  # a synthetic panorama is never right
    return top1 != source and top1 < n_real and real.series[top1] == real.series[source]


def leave_out(real: RealData, source: int) -> set[int]:
    """Panoramas a cross-capture query must not be answered with (its member, the twins)."""
    if real.series[source] is None:
        return set()
    twins = {i for i, n in enumerate(real.names) if n in TWINS}
    return {source} | twins


# --- one size --------------------------------------------------------------------------------

def run_size(real, n, args, pipeline: bool) -> dict:
    from app.index.faiss.compact import CompactConfig

    print(f"\n== {n} panoramas (sigma {args.sigma:g}), load average {os.getloadavg()} ==",
          flush=True)
    load_start = os.getloadavg()
    syn = SyntheticPanoramas(real, n, args.sigma)
    fovs = np.unique(real.fov_deg)
    sets = query_sets(real, fovs)
    n_q = len(real.queries)
    sel = np.arange(n_q) if args.gt_queries >= n_q else np.linspace(0, n_q - 1, args.gt_queries).astype(int)
    config = CompactConfig(factory=args.factory, nlist=args.nlist, nprobe=args.nprobe,
                           window_step=args.window_step, candidates=args.candidates)
    reuse = args.reuse_store
    virtual = n > args.virtual_store_above and reuse is None
    work = Path(tempfile.mkdtemp(prefix="index_scale_", dir=args.tmp))
    out: dict = {"n": n, "sigma": args.sigma, "config": vars(config) | {"key": config.key},
                 "virtual_store": virtual, "n_queries": int(len(sel))}
    try:
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        index, build_s = build_compact(syn, config, work, virtual, reuse)
        coarse = index.coarse_bytes()
        tables = python_table_bytes(index)
        # The store keeps each segment's per-row FOV array in RAM (the vectors stay mapped).
        fov_rows = (n * syn.n_windows * 4 if virtual else
                    sum(int(seg.fov_deg.nbytes) for seg in index.store.segments))
        out.update(build_s=build_s, nlist=index.nlist, coarse_bytes=coarse, tables_bytes=tables,
                   fov_rows_bytes=fov_rows,
                   ram_bytes_per_pano=(coarse + tables + fov_rows) / n,
                   coarse_bytes_per_pano=coarse / n,
                   store_disk_bytes_per_pano=(0 if virtual else sum(
                       p.stat().st_size for p in store_files(index.store)) / n),
                   peak_rss_growth_mb=(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024)
        print(f"  compact: built in {build_s:.0f} s, nlist {index.nlist}, RAM "
              f"{out['ram_bytes_per_pano']:.0f} B/panorama (coarse {coarse / n:.0f})", flush=True)
        ranker = PipelineRanker(real, syn, args.sigma) if pipeline else None
        if args.sweep:
            out["sweep"] = sweep(index, real, syn, sets, sel, args, ranker)
        truths = ground_truths(syn, args.sigma, sets, sel.tolist())
        for kind, (Q, near, feats) in (() if args.sweep_only else sets.items()):
            gt_ids, gt_scores = truths[kind]
            cands: list = []
            answers, total, coarse_s, cpu = time_search(index, Q[sel], near[sel], SERVICE_TOP_N + 6,
                                                        cold=False, candidates=cands)
            fine_s = np.asarray(total) - np.asarray(coarse_s)
            fine_cpu = time_fine(index, Q[sel], near[sel], cands)  # the store's pages warm
            res = {"p50_ms": _pct(total)[0], "p95_ms": _pct(total)[1],
                   "coarse_p50_ms": _pct(coarse_s)[0], "coarse_p95_ms": _pct(coarse_s)[1],
                   "fine_p50_ms": _pct(fine_s)[0], "fine_cpu": fine_cpu,
                   "cpu_p50_ms": _pct(cpu)[0], "cpu_p95_ms": _pct(cpu)[1]}
            if not virtual:
                _, cold_t, _, _ = time_search(index, Q[sel], near[sel], SERVICE_TOP_N + 6, cold=True)
                res.update(cold_p50_ms=_pct(cold_t)[0], cold_p95_ms=_pct(cold_t)[1])
            top = [[hit.panorama_id for hit in a] for a in answers]
            res["R@1_vs_exact"] = float(np.mean([t[:1] == [g[0]] for t, g in zip(top, gt_ids)]))
            res["R@10_vs_exact"] = float(np.mean([g[0] in t[:10] for t, g in zip(top, gt_ids)]))
            res["top15_same"] = float(np.mean([set(t[:SERVICE_TOP_N]) == set(g[:SERVICE_TOP_N].tolist())
                                                for t, g in zip(top, gt_ids)]))
            src = np.array([real.queries[i].pano for i in sel])
            res["exact_top1_is_source"] = float(np.mean(gt_ids[:, 0] == src))
            res["lists"] = list_diagnostics(real, syn, src, gt_ids, gt_scores, top, cands)
            res["lists"].update(coarse_bias(index, syn, Q[sel], near[sel], gt_ids))
            if ranker is not None:
                per_query = {}
                for name, lists in (("exact", [g.tolist() for g in gt_ids]), ("compact", top)):
                    scores, per_query[name] = pipeline_scores(real, ranker, sel, src, feats, lists)
                    res.update({f"{k}_{name}": v for k, v in scores.items()})
                res["pipeline_per_query"] = per_query
            out[kind] = res
            print(f"  {kind:7s} FOV: p50 {res['p50_ms']:.1f} ms (CPU {res['cpu_p50_ms']:.1f}, coarse "
                  f"{res['coarse_p50_ms']:.1f}"
                  + (f", cold {res['cold_p50_ms']:.1f}" if 'cold_p50_ms' in res else "")
                  + f"), p95 {res['p95_ms']:.1f}; R@1 vs exact {res['R@1_vs_exact']:.3f}, R@10 "
                  f"{res['R@10_vs_exact']:.3f}, top-15 same {res['top15_same']:.3f}; lists "
                  f"{json.dumps(res['lists'])}" + "".join(
                      f"; {k} {v:.3f}" for k, v in res.items()
                      if k.startswith(("pipeline_R@1", "right_in")) and v is not None), flush=True)
        if args.sweep_only:
            pass
        elif not virtual:
            out["restart"] = time_restart(index, reuse or work)
            print(f"  snapshot write {out['restart']['write_s']:.1f} s, load cold "
                  f"{out['restart']['load_cold_s']:.2f} s, warm {out['restart']['load_warm_s']:.2f} s",
                  flush=True)
        else:
            out["restart"] = time_sparse_restart(index, syn, work)
            print(f"  snapshot (sparse window store) write {out['restart']['write_s']:.1f} s, "
                  f"load cold {out['restart']['load_cold_s']:.2f} s, warm "
                  f"{out['restart']['load_warm_s']:.2f} s", flush=True)
        del index
        if n <= args.exact_index_max and not args.sweep_only:
            out["exact_index"] = run_exact_index(syn, sets, sel)
        out["loadavg_start"], out["loadavg_end"] = load_start, os.getloadavg()
        out["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def sweep(index, real, syn, sets, sel, args, ranker) -> list[dict]:
    """Recall, list diagnostics, the service ranking's R@1 and latency for every (nprobe,
    candidates) of ``args.sweep`` (search-time knobs: one build)."""
    from dataclasses import replace

    base = index.config
    rows = []
    truths = ground_truths(syn, args.sigma, sets, sel.tolist())
    for item in args.sweep.split(","):
        # Diagnostic suffixes: "d" the coarse stage asks FAISS 4x deeper; "b" deeper and the
        # real panoramas' coarse scores raised by the measured bias (`_raised_real`).
        corrected, deeper = item.endswith("b"), item.endswith(("b", "d"))
        nprobe, cand = (int(v) for v in item.rstrip("bd").split("x"))
        index.config = replace(base, nprobe=nprobe, candidates=cand)
        row = {"nprobe": nprobe, "candidates": cand, "bias_corrected": corrected,
               "deeper": deeper}
        for kind, (Q, near, feats) in sets.items():
            gt_ids, gt_scores = truths[kind]
            if deeper:
                shift = 0.0
                if corrected:
                    bias = coarse_bias(index, syn, Q[sel], near[sel], gt_ids)
                    shift = (bias["coarse_minus_exact_synthetic_mean"]
                             - bias["coarse_minus_exact_real_mean"])
                index._coarse_one = _raised_real(index, syn.n_real, shift)
            cands: list = []
            answers, total, coarse_s, cpu = time_search(index, Q[sel], near[sel], SERVICE_TOP_N + 6,
                                                        cold=False, candidates=cands)
            top = [[hit.panorama_id for hit in a] for a in answers]
            src = np.array([real.queries[i].pano for i in sel])
            row[kind] = {
                "p50_ms": _pct(total)[0], "p95_ms": _pct(total)[1], "coarse_p50_ms": _pct(coarse_s)[0],
                "cpu_p50_ms": _pct(cpu)[0], "cpu_p95_ms": _pct(cpu)[1],
                "R@1_vs_exact": float(np.mean([t[:1] == [g[0]] for t, g in zip(top, gt_ids)])),
                "R@10_vs_exact": float(np.mean([g[0] in t[:10] for t, g in zip(top, gt_ids)])),
                "top15_same": float(np.mean([set(t[:SERVICE_TOP_N]) == set(g[:SERVICE_TOP_N].tolist())
                                             for t, g in zip(top, gt_ids)])),
                "lists": list_diagnostics(real, syn, src, gt_ids, gt_scores, top, cands),
            }
            if deeper:
                del index._coarse_one  # the class's own again
                row[kind]["real_raised_by"] = shift
            if ranker is not None:
                scores, _ = pipeline_scores(real, ranker, sel, src, feats, top)
                row[kind].update({f"{k}_compact": v for k, v in scores.items()})
        rows.append(row)
        print(f"  sweep nprobe {nprobe:3d} candidates {cand:4d}{' deeper' if deeper else ''}{' bias-corrected' if corrected else ''}: "
              + "; ".join(
            f"{kind} R@1 {r['R@1_vs_exact']:.3f} top15 {r['top15_same']:.3f} p50 {r['p50_ms']:.1f} ms "
            f"(CPU {r['cpu_p50_ms']:.1f}, coarse {r['coarse_p50_ms']:.1f}) overlap "
            f"{r['lists']['top15_overlap']:.3f} real missed {r['lists']['real_missed']}/"
            f"{r['lists']['exact_top15_real']} pipeline sanity "
            f"{r.get('pipeline_R@1_sanity_compact') or float('nan'):.3f} cross "
            f"{r.get('pipeline_R@1_cross_compact') or float('nan'):.3f}"
            for kind, r in row.items() if isinstance(r, dict)),
            flush=True)
    index.config = base
    return rows


def _raised_real(index, n_real: int, shift: float):
    """A diagnostic coarse stage (never the service's): `CompactIndex._coarse_one` with the
    real panoramas' coarse scores raised by ``shift``, the measured mean by which the coarse
    codes (trained on a sample that is almost all synthetic copies) under-score real
    panoramas relative to the copies (`coarse_bias`)."""
    cls_one = type(index)._coarse_one

    def one(sub, q, n_candidates, selector):
        # 4x the vectors first: a raised real panorama may lie beyond the usual depth.
        labels, scores = cls_one(index, sub, q, 4 * n_candidates, selector)
        scores = scores + np.float32(shift) * (labels < n_real)
        order = np.argsort(-scores, kind="stable")
        return labels[order], scores[order]

    return one


def _evict_files(paths) -> None:
    """Drop these files' pages from the page cache (our own files only)."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def time_restart(index, work: Path) -> dict:
    """The compact snapshot through the service's own path (`snapshot.stage` + `commit`, the
    compact kind's files), then `snapshot.load` (every coarse file and the locations verified
    by SHA-256, segment sizes checked), cold (the snapshot's files and the window store's FOV
    files evicted from the page cache) and warm."""
    from app.index import snapshot
    from app.index.faiss.kinds import CompactKind

    key = snapshot.SnapshotKey("bench", False)
    kind = CompactKind(index.config, work)
    state = snapshot.Snapshot(index, index.dim, None)
    t0 = time.perf_counter()
    snapshot.commit(work, snapshot.stage(work, key, state, kind))
    t1 = time.perf_counter()
    ids = sorted(index.windows)
    _evict_files([p for p in work.iterdir() if p.suffix in (".index", ".npz", ".fov", ".json")])
    t2 = time.perf_counter()
    loaded = snapshot.load(work, key, ids, {kind.name: kind})
    t3 = time.perf_counter()
    assert not isinstance(loaded, str), loaded
    del loaded
    t4 = time.perf_counter()
    loaded = snapshot.load(work, key, ids, {kind.name: kind})
    t5 = time.perf_counter()
    assert not isinstance(loaded, str), loaded
    return {"write_s": t1 - t0, "load_s": t3 - t2, "load_cold_s": t3 - t2, "load_warm_s": t5 - t4,
            "coarse_file_bytes": sum(p.stat().st_size for p in work.glob("compact-*"))}


def time_sparse_restart(index, syn: SyntheticPanoramas, work: Path) -> dict:
    """At virtual-store sizes: the service's own restart (`time_restart`: the snapshot staged,
    committed, loaded back verified, cold and warm) with an int8 window store whose code and
    scale files are SPARSE -- their sizes right (46 GB + 0.6 GB at 1M), their blocks never
    written, so this disk need not hold them -- and whose FOV file is real. A load checks the
    files' sizes and maps the codes and scales without reading them, as it does a real
    store's, so the load time is a real one; only the search keeps regenerating the windows
    (`SyntheticStore`)."""
    from app.index.faiss.window_segments import INT8, SEGMENT_PREFIX, open_segment, segment_paths
    from app.index.faiss.window_store import WindowStore

    per = syn.n_windows
    rows = syn.n * per
    name = SEGMENT_PREFIX + "benchsparse"
    vec_path, scale_path, fov_path = segment_paths(work, name, INT8)
    for path, size in ((vec_path, rows * syn.dim), (scale_path, rows * 4)):
        with open(path, "wb") as fh:
            fh.truncate(size)
    block = np.tile(syn.fov_deg.astype("<f4"), 10000)
    with open(fov_path, "wb") as fh:
        for lo in range(0, syn.n, 10000):
            fh.write(block[: min(10000, syn.n - lo) * per].tobytes())
    store = WindowStore(work, syn.dim)
    store.segments.append(open_segment(work, name, rows, syn.dim, INT8))
    store.locations = {pid: (0, pid * per, per) for pid in range(syn.n)}
    virtual, index.store = index.store, store
    try:
        out = time_restart(index, work)
    finally:
        index.store = virtual
    del store
    out.update(sparse_store=True,
               store_apparent_bytes=vec_path.stat().st_size + scale_path.stat().st_size,
               store_allocated_bytes=(vec_path.stat().st_blocks + scale_path.stat().st_blocks) * 512,
               fov_file_bytes=fov_path.stat().st_size)
    return out


def run_exact_index(syn, sets, sel) -> dict:
    """Today's index (SQfp16 over every window) at this size: RAM, build, p50/p95."""
    from app.index.faiss.exact import WindowIndex

    t0 = time.perf_counter()
    index = WindowIndex("SQfp16", 16)
    for ids, x in syn.chunks(1000):
        for pid, xi in zip(ids.tolist(), x):
            index.add(pid, xi, syn.fov_deg)
    build_s = time.perf_counter() - t0
    ram = sum(i.ntotal * (i.sa_code_size() + 8) for i in index.sub_indices.values())
    out = {"build_s": build_s, "ram_bytes_per_pano": ram / syn.n}
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    for kind, (Q, near, _) in sets.items():
        times, cpu = [], []
        for q, f in zip(Q[sel], near[sel]):
            c, t = time.thread_time(), time.perf_counter()
            index.search(q[None], SERVICE_TOP_N, fov_deg=None if np.isnan(f) else float(f))
            times.append(time.perf_counter() - t)
            cpu.append(time.thread_time() - c)
        out[kind] = {"p50_ms": _pct(times)[0], "p95_ms": _pct(times)[1], "cpu_p50_ms": _pct(cpu)[0],
                     "cpu_p95_ms": _pct(cpu)[1]}
    faiss.omp_set_num_threads(threads)
    print(f"  exact (SQfp16): built in {build_s:.0f} s, RAM {ram / syn.n:.0f} B/panorama, p50 "
          f"known {out['known']['p50_ms']:.1f} (CPU {out['known']['cpu_p50_ms']:.1f}) / unknown "
          f"{out['unknown']['p50_ms']:.1f} (CPU {out['unknown']['cpu_p50_ms']:.1f}) ms", flush=True)
    return out


# --- disk: a lower-dimensional band ----------------------------------------------------------------

def band_dims(real: RealData, dims: list[int]) -> list[dict]:
    """R@1 of the service's ranking on the REAL panoramas (exact search) with the band and the
    query feature maps projected to ``k`` dimensions (uncentred PCA of the band cells, so
    cosines are kept as well as k dimensions can), stored float16: disk per panorama vs R@1."""
    from dataclasses import replace

    syn = SyntheticPanoramas(real, len(real.names), 0.0)
    ranker = PipelineRanker(real, syn, 0.0)
    bands = np.stack([s.band for s in ranker.stored])  # P x K x Hb x W
    cells = bands.transpose(0, 2, 3, 1).reshape(-1, bands.shape[1]).astype(np.float64)
    _, _, vt = np.linalg.svd(cells / np.linalg.norm(cells, axis=1, keepdims=True), full_matrices=False)
    fovs = np.unique(real.fov_deg)
    rows = []
    for k in dims:
        proj = vt[:k].astype(np.float32)  # k x K
        stored = ranker.stored
        if k < bands.shape[1]:
            ranker.stored = [replace(s, band=np.einsum("kc,chw->khw", proj, s.band).astype(np.float16)
                                     .astype(np.float32)) for s in stored]
        res = {"band_dims": k, "band_bytes": int(k * bands.shape[2] * bands.shape[3] * 2)}
        for kind, (Q, near, feats) in query_sets(real, fovs).items():
            gt_ids, _ = exact_topk(syn, Q, near)
            hit = {"sanity": [], "cross": []}
            for qi, q in enumerate(real.queries):
                feat = feats[qi]
                if k < bands.shape[1]:
                    feat = replace(feat, fmap=np.einsum("kc,chw->khw", proj, feat.fmap))
                drop = leave_out(real, q.pano)
                hits = [p for p in gt_ids[qi].tolist() if p not in drop][:SERVICE_TOP_N]
                hit["cross" if real.series[q.pano] else "sanity"].append(
                    correct(real, q.pano, ranker.top1(feat, hits)))
            for bench, oks in hit.items():
                res[f"R@1_{bench}_{kind}"] = float(np.mean(oks))
        ranker.stored = stored
        rows.append(res)
        print(f"  band {k} dims ({res['band_bytes'] / 1024:.0f} KB): " + ", ".join(
            f"{key[4:]} {v:.3f}" for key, v in res.items() if key.startswith("R@1")), flush=True)
    return rows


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


def print_tables(sizes: list[dict]) -> None:
    """The tables of docs/index-scale.md, from the results of `run_size`."""
    f1 = lambda v, d=1: "—" if v is None else f"{v:.{d}f}"  # noqa: E731
    rows = []
    for r in sizes:
        ex, rs = r.get("exact_index", {}), r.get("restart", {})
        la = lambda k: "/".join(f"{v:.1f}" for v in r.get(k, [])[:1]) or "—"  # noqa: E731
        rows.append([
            f"{r['n']:,}", "virtual" if r["virtual_store"] else "real",
            f"{r['ram_bytes_per_pano']:.0f} ({r['coarse_bytes_per_pano']:.0f} + "
            f"{r.get('fov_rows_bytes', 0) / r['n']:.0f} + {r['tables_bytes'] / r['n']:.0f})",
            f"{ex['ram_bytes_per_pano']:.0f}" if ex else "does not fit",
            f"{r['build_s']:.0f}", f"{ex['build_s']:.0f}" if ex else "—",
            f1(rs.get("write_s")), f"{f1(rs.get('load_cold_s', rs.get('load_s')), 2)} / "
            f"{f1(rs.get('load_warm_s'), 2)}",
            f"{rs.get('coarse_file_bytes', 0) / r['n']:.0f}", f1(r.get("peak_rss_gb")),
            f"{la('loadavg_start')} → {la('loadavg_end')}"])
    print("\n" + _md(["panoramas", "window store", "compact RAM B/pano (coarse + FOV rows + tables)",
                      "exact RAM B/pano", "compact build s", "exact build s", "snapshot write s",
                      "snapshot load cold / warm s", "coarse files B/pano", "peak RSS GB",
                      "load avg (1 min) start → end"], rows))
    rows = []
    for r in sizes:
        for kind in ("known", "unknown") if "known" in r else ():
            k, ex = r[kind], r.get("exact_index", {})
            fc = k.get("fine_cpu", {})
            rows.append([
                f"{r['n']:,}", kind, f"{k['p50_ms']:.1f} / {k['p95_ms']:.1f}",
                f"{k['cpu_p50_ms']:.1f} / {k['cpu_p95_ms']:.1f}", f"{k['coarse_p50_ms']:.1f}",
                f1(k.get("fine_p50_ms")),
                f"{f1(fc.get('block_scorer_p50_ms', fc.get('fp16_scorer_p50_ms')))} / "
                f"{f1(fc.get('numpy_copy_p50_ms'))}",
                f"{f1(k.get('cold_p50_ms'))} / {f1(k.get('cold_p95_ms'))}",
                f"{ex[kind]['p50_ms']:.1f} / {ex[kind]['p95_ms']:.1f}" if ex else "—",
                f"{k['R@1_vs_exact']:.3f}", f"{k['R@10_vs_exact']:.3f}", f"{k['top15_same']:.3f}",
                f"{k['lists']['top15_overlap']:.3f}", _pair(k, "sanity"), _pair(k, "cross"),
                _pair(k, "cross", "right_in_top15")])
    print("\n" + _md(["panoramas", "query FOV", "compact p50 / p95 ms", "compact CPU p50 / p95 ms",
                      "coarse p50 ms", "fine p50 ms", "fine alone p50 ms: block scorer / float32 copy",
                      "cold store p50 / p95 ms", "exact p50 / p95 ms", "R@1 vs exact",
                      "R@10 vs exact", "top-15 same", "top-15 overlap",
                      "pipeline R@1 sanity exact → compact", "pipeline R@1 cross exact → compact",
                      "right answer in top 15, cross exact → compact"], rows))
    rows = []
    for r in sizes:
        for kind in ("known", "unknown") if "known" in r else ():
            li = r[kind]["lists"]
            rows.append([
                f"{r['n']:,}", kind, f"{li['real_missed']} / {li['exact_top15_real']}",
                li["real_missed_but_in_coarse"],
                f"{li['synthetic_missed']} / {15 * r['n_queries'] - li['exact_top15_real']}",
                f"{li['coarse_minus_exact_real_mean']:+.4f}",
                f"{li['coarse_minus_exact_synthetic_mean']:+.4f}",
                f"{li['score_gap_15_16_p50']:.4f}"])
    print("\n" + _md(["panoramas", "query FOV", "real panoramas of the exact top 15 missed",
                      "of them among the coarse candidates", "synthetic ones missed",
                      "coarse − exact score, real", "coarse − exact score, synthetic",
                      "exact 15th − 16th score p50"], rows))
    rows = []
    for r in sizes:
        for row in r.get("sweep", []):
            name = f"{row['nprobe']}x{row['candidates']}" + (
                " deeper, real raised" if row.get("bias_corrected") else
                " deeper" if row.get("deeper") else "")
            for kind in ("known", "unknown"):
                k = row[kind]
                rows.append([
                    f"{r['n']:,}", name, kind, f"{k['p50_ms']:.1f}", f"{k['coarse_p50_ms']:.1f}",
                    f"{k['lists']['top15_overlap']:.3f}",
                    f"{k['lists']['real_missed']} / {k['lists']['exact_top15_real']}",
                    f1(k.get("pipeline_R@1_sanity_compact"), 3), f1(k.get("pipeline_R@1_cross_compact"), 3),
                    f1(k.get("right_in_top15_cross_compact"), 3)])
    if rows:
        print("\n" + _md(["panoramas", "nprobe x candidates", "query FOV", "p50 ms", "coarse p50 ms",
                          "top-15 overlap", "real missed", "pipeline R@1 sanity",
                          "pipeline R@1 cross", "right answer in top 15, cross"], rows))


def _pair(k: dict, bench: str, what: str = "pipeline_R@1") -> str:
    a, b = k.get(f"{what}_{bench}_exact"), k.get(f"{what}_{bench}_compact")
    return "—" if a is None else f"{a:.3f} → {b:.3f}"


if __name__ == "__main__":
    raise SystemExit(main())
