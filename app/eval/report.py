"""Metrics and reports of an evaluation run: Recall@N, heading error, the markdown table,
the JSON file and the Recall@N plot (like the paper's Figure 7)."""

from __future__ import annotations

import json
import logging
import textwrap
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from app.common.geo import haversine_m
from app.eval.dataset import SANITY_LABEL, heading_error_deg

logger = logging.getLogger(__name__)

RECALL_NS = (1, 5, 10, 20)
#: Recall@N reported per query kind (``kind`` column).
GROUP_RECALL_NS = (1, 5, 10)
HEADING_OK_DEG = 10.0


#: Per-result records kept in the JSON for this many top results (confidence calibration).
RESULTS_KEPT = 10


@dataclass
class QueryOutcome:
    """What one method answered for one query."""

    ranked_panorama_indices: list[int]  # best first
    heading_deg: float | None  # compass heading of the top-1 answer
    query_ms: float
    #: Per-result records of the first results, best first: ``{"panorama": index, "score",
    #: "confidence", "heading_margin"}`` and, ranked here (not through the API), "verified",
    #: "fusion" and the confidence model's "features" (``bench/calibrate_confidence.py``).
    results: list[dict] = field(default_factory=list)


@dataclass
class MethodResult:
    name: str
    recall_at: dict[int, float]  # N -> fraction in [0, 1]
    recall_curve: list[float]  # recall at N = 1..len
    median_heading_error_deg: float | None
    heading_within_10_deg: float | None  # fraction of measured queries
    heading_measured: int  # correct top-1 answers with a known truth heading
    extraction_s_per_pano: float
    query_ms: float  # mean per query
    n_queries: int
    notes: str = ""
    per_query: list[dict] = field(default_factory=list)
    #: kind -> {"n_queries": n, "recall_at": {N: fraction}} (queries with a ``kind`` only).
    recall_by_group: dict[str, dict] = field(default_factory=dict)


def score_method(
    name: str,
    outcomes: list[QueryOutcome],
    query_latlon: np.ndarray,
    query_heading_deg: list[float | None],
    pano_latlon: np.ndarray,
    extraction_s_per_pano: float,
    threshold_m: float = 25.0,
    max_n: int = 20,
    notes: str = "",
    groups: list[str] | None = None,
) -> MethodResult:
    """Recall@N (a top-N panorama within ``threshold_m``) and heading error on correct top-1
    answers whose truth heading is known (circular difference in degrees); with ``groups``
    (one kind per query, "" = none), Recall@N per kind as well."""
    if len(outcomes) != len(query_latlon):
        raise ValueError(f"{len(outcomes)} outcomes for {len(query_latlon)} queries")
    first_hit = np.full(len(outcomes), np.inf)  # rank (1-based) of the first correct panorama
    errors = []
    per_query = []
    for i, out in enumerate(outcomes):
        ranked = np.asarray(out.ranked_panorama_indices[:max_n], dtype=int)
        if len(ranked):
            dist_m = haversine_m(query_latlon[i, 0], query_latlon[i, 1],
                                 pano_latlon[ranked, 0], pano_latlon[ranked, 1])
            hits = np.flatnonzero(dist_m <= threshold_m)
            if len(hits):
                first_hit[i] = hits[0] + 1
        results = [dict(r) for r in out.results[:RESULTS_KEPT]]
        if results:
            idx = np.array([r["panorama"] for r in results], dtype=int)
            dist_m = haversine_m(query_latlon[i, 0], query_latlon[i, 1],
                                 pano_latlon[idx, 0], pano_latlon[idx, 1])
            for r, d in zip(results, dist_m):
                r["correct"] = bool(d <= threshold_m)
        err = None
        if first_hit[i] == 1 and query_heading_deg[i] is not None and out.heading_deg is not None:
            err = float(heading_error_deg(out.heading_deg, query_heading_deg[i]))
            errors.append(err)
        per_query.append({
            "top": [int(x) for x in ranked[:5]],
            "first_correct_rank": None if np.isinf(first_hit[i]) else int(first_hit[i]),
            "heading_deg": out.heading_deg,
            "heading_error_deg": err,
            "query_ms": round(out.query_ms, 3),
            "results": results,
        })
    curve = [float(np.mean(first_hit <= n)) for n in range(1, max_n + 1)]
    by_group = {}
    if groups is not None:
        if len(groups) != len(outcomes):
            raise ValueError(f"{len(groups)} groups for {len(outcomes)} queries")
        for i, g in enumerate(groups):
            per_query[i]["kind"] = g
        for g in sorted({g for g in groups if g}):
            sel = first_hit[np.asarray(groups) == g]
            by_group[g] = {"n_queries": int(len(sel)),
                           "recall_at": {n: float(np.mean(sel <= n)) for n in GROUP_RECALL_NS
                                         if n <= max_n}}
    errors_arr = np.asarray(errors)
    return MethodResult(
        name=name,
        recall_at={n: curve[n - 1] for n in RECALL_NS if n <= max_n},
        recall_curve=curve,
        median_heading_error_deg=float(np.median(errors_arr)) if len(errors) else None,
        heading_within_10_deg=float(np.mean(errors_arr <= HEADING_OK_DEG)) if len(errors) else None,
        heading_measured=len(errors),
        extraction_s_per_pano=extraction_s_per_pano,
        query_ms=float(np.mean([o.query_ms for o in outcomes])) if outcomes else 0.0,
        n_queries=len(outcomes),
        notes=notes,
        per_query=per_query,
        recall_by_group=by_group,
    )


# --- output ----------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def markdown_table(results: list[MethodResult], title: str, sanity: bool = False,
                   banner: str | None = None) -> str:
    """The results table (and R@N per kind when the queries carry one); a same-capture set
    is labelled as the sanity check it is, another set by its ``banner`` line."""
    lines = []
    if sanity:
        banner = (f"**{SANITY_LABEL}** — queries rendered from the database panoramas; "
                  "not an accuracy of long-term localization.")
    if banner:
        lines.append(banner)
        lines.append("")
    lines.append(f"{title}")
    lines.append("")
    ns = [n for n in RECALL_NS if results and n in results[0].recall_at]
    header = (["Method"] + [f"R@{n}" for n in ns]
              + ["med. heading err (°)", "heading ≤10° (%)", "extract s/pano", "query ms"])
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
    for r in results:
        med = "–" if r.median_heading_error_deg is None else f"{r.median_heading_error_deg:.1f}"
        row = ([r.name] + [_pct(r.recall_at[n]) for n in ns]
               + [med, _pct(r.heading_within_10_deg), f"{r.extraction_s_per_pano:.3f}",
                  f"{r.query_ms:.1f}"])
        lines.append("| " + " | ".join(row) + " |")
    lines += _group_table(results)
    notes = [f"- {r.name}: {r.notes}" for r in results if r.notes]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def _group_table(results: list[MethodResult]) -> list[str]:
    """Recall@N per query kind, one row per method (empty when no query has a kind)."""
    kinds = sorted({g for r in results for g in r.recall_by_group})
    if not kinds:
        return []
    first = results[0].recall_by_group
    ns = [n for n in GROUP_RECALL_NS if n in first.get(kinds[0], {}).get("recall_at", {})]
    counts = ", ".join(f"{k}: {first[k]['n_queries']}" for k in kinds if k in first)
    header = ["Method"] + [f"{k} R@{n}" for k in kinds for n in ns]
    lines = ["", f"Recall@N per query kind (queries: {counts}):", "",
             "| " + " | ".join(header) + " |",
             "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for r in results:
        cells = [_pct(r.recall_by_group[k]["recall_at"][n]) if k in r.recall_by_group else "–"
                 for k in kinds for n in ns]
        lines.append("| " + " | ".join([r.name] + cells) + " |")
    return lines


def write_json(path: Path, results: list[MethodResult], meta: dict) -> Path:
    payload = {"meta": meta, "methods": [asdict(r) for r in results]}
    path.write_text(json.dumps(payload, indent=2, default=str))
    return path


def plot_recall(path: Path, results: list[MethodResult], title: str) -> Path:
    """Recall@N curves of every method (the paper's Figure 7), PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=110)
    markers = "os^vD<>ph*x+"
    for i, r in enumerate(results):
        ns = np.arange(1, len(r.recall_curve) + 1)
        ax.plot(ns, 100 * np.asarray(r.recall_curve), marker=markers[i % len(markers)],
                markersize=3.5, linewidth=1.3, label=r.name)
    ax.set_xlabel("N (number of top retrieved panoramas)")
    ax.set_ylabel("Recall@N (%)")
    # Wrapped: the dataset's label comes last in the title and must not be cut off.
    ax.set_title("\n".join(textwrap.wrap(title, 95)), fontsize=9)
    ax.set_xlim(1, max(len(r.recall_curve) for r in results) if results else 20)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
