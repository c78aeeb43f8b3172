"""Timings: the compact search (coarse and fine, warm and with the window store's pages
evicted), the fine stage alone with two scorers, the snapshot's write and load (real and
sparse window store), and today's exact index at the same size."""

from __future__ import annotations

import os
import time
from pathlib import Path

import faiss
import numpy as np

from app.vision.windows import nearest_fov

from . import SERVICE_TOP_N
from .compact import store_files
from .data import SyntheticPanoramas


def p50_p95_ms(a) -> tuple[float, float]:
    a = np.asarray(a, dtype=np.float64) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 95))


def evict_files(paths) -> None:
    """Drop these files' pages from the page cache (our own files only)."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def evict(index) -> None:
    """Drop the window store's pages from the page cache (our own files only)."""
    evict_files(store_files(index.store))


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
        out[f"{name}_p50_ms"], out[f"{name}_p95_ms"] = p50_p95_ms(wall[name])
        out[f"{name}_cpu_p50_ms"], out[f"{name}_cpu_p95_ms"] = p50_p95_ms(cpu[name])
    return out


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
    evict_files([p for p in work.iterdir() if p.suffix in (".index", ".npz", ".fov", ".json")])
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
        out[kind] = {"p50_ms": p50_p95_ms(times)[0], "p95_ms": p50_p95_ms(times)[1], "cpu_p50_ms": p50_p95_ms(cpu)[0],
                     "cpu_p95_ms": p50_p95_ms(cpu)[1]}
    faiss.omp_set_num_threads(threads)
    print(f"  exact (SQfp16): built in {build_s:.0f} s, RAM {ram / syn.n:.0f} B/panorama, p50 "
          f"known {out['known']['p50_ms']:.1f} (CPU {out['known']['cpu_p50_ms']:.1f}) / unknown "
          f"{out['unknown']['p50_ms']:.1f} (CPU {out['unknown']['cpu_p50_ms']:.1f}) ms", flush=True)
    return out
