"""Queries and exact ground truth: the query sets of known and unknown FOV, the exact
best-window score per panorama streamed over the whole database (cached in
``bench/results/cache/index_scale/``), and what counts as a right answer."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .data import CACHE, RECIPE, TWINS, RealData, SyntheticPanoramas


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
