"""Why the compact top 15 differs from the exact one: list overlap, the real panoramas missed
and by which stage, the coarse codes' score bias, and a diagnostic coarse stage that corrects it."""

from __future__ import annotations

import numpy as np

from app.vision.windows import nearest_fov

from . import SERVICE_TOP_N
from .truth import leave_out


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


def raised_real(index, n_real: int, shift: float):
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
