"""The experiments the entry point runs: one database size (`run_size`: build, search,
recall, ranking, restart, exact baseline), the (nprobe, candidates) sweep, and the band of
fewer dimensions (`band_dims`)."""

from __future__ import annotations

import json
import os
import resource
import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import SERVICE_TOP_N
from .compact import build_compact, python_table_bytes, store_files
from .data import RealData, SyntheticPanoramas
from .diagnostics import coarse_bias, list_diagnostics, raised_real
from .ranking import PipelineRanker, pipeline_scores
from .timing import (
    p50_p95_ms,
    run_exact_index,
    time_fine,
    time_restart,
    time_search,
    time_sparse_restart,
)
from .truth import correct, exact_topk, ground_truths, leave_out, query_sets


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
            res = {"p50_ms": p50_p95_ms(total)[0], "p95_ms": p50_p95_ms(total)[1],
                   "coarse_p50_ms": p50_p95_ms(coarse_s)[0], "coarse_p95_ms": p50_p95_ms(coarse_s)[1],
                   "fine_p50_ms": p50_p95_ms(fine_s)[0], "fine_cpu": fine_cpu,
                   "cpu_p50_ms": p50_p95_ms(cpu)[0], "cpu_p95_ms": p50_p95_ms(cpu)[1]}
            if not virtual:
                _, cold_t, _, _ = time_search(index, Q[sel], near[sel], SERVICE_TOP_N + 6, cold=True)
                res.update(cold_p50_ms=p50_p95_ms(cold_t)[0], cold_p95_ms=p50_p95_ms(cold_t)[1])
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
        # real panoramas' coarse scores raised by the measured bias (`raised_real`).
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
                index._coarse_one = raised_real(index, syn.n_real, shift)
            cands: list = []
            answers, total, coarse_s, cpu = time_search(index, Q[sel], near[sel], SERVICE_TOP_N + 6,
                                                        cold=False, candidates=cands)
            top = [[hit.panorama_id for hit in a] for a in answers]
            src = np.array([real.queries[i].pano for i in sel])
            row[kind] = {
                "p50_ms": p50_p95_ms(total)[0], "p95_ms": p50_p95_ms(total)[1], "coarse_p50_ms": p50_p95_ms(coarse_s)[0],
                "cpu_p50_ms": p50_p95_ms(cpu)[0], "cpu_p95_ms": p50_p95_ms(cpu)[1],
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
