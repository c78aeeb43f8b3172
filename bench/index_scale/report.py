"""The tables of docs/index-scale.md (markdown), from the results of `experiments.run_size`."""

from __future__ import annotations


def _md(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def print_tables(sizes: list[dict]) -> None:
    """The tables of docs/index-scale.md, from the results of `experiments.run_size`."""
    f1 = lambda v, d=1: "—" if v is None else f"{v:.{d}f}"  # noqa: E731
    rows = []
    for r in sizes:
        ex, rs = r.get("exact_index", {}), r.get("restart", {})
        rows.append([
            f"{r['n']:,}", "virtual" if r["virtual_store"] else "real",
            f"{r['ram_bytes_per_pano']:.0f} ({r['coarse_bytes_per_pano']:.0f} + "
            f"{r.get('fov_rows_bytes', 0) / r['n']:.0f} + {r['tables_bytes'] / r['n']:.0f})",
            f"{ex['ram_bytes_per_pano']:.0f}" if ex else "does not fit",
            f"{r['build_s']:.0f}", f"{ex['build_s']:.0f}" if ex else "—",
            f1(rs.get("write_s")), f"{f1(rs.get('load_cold_s', rs.get('load_s')), 2)} / "
            f"{f1(rs.get('load_warm_s'), 2)}",
            f"{rs.get('coarse_file_bytes', 0) / r['n']:.0f}", f1(r.get("peak_rss_gb")),
            f"{_load_1min(r, 'loadavg_start')} → {_load_1min(r, 'loadavg_end')}"])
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


def _load_1min(result: dict, key: str) -> str:
    """The 1-minute load average of ``os.getloadavg()`` stored under ``key``."""
    return "/".join(f"{v:.1f}" for v in result.get(key, [])[:1]) or "—"


def _pair(k: dict, bench: str, what: str = "pipeline_R@1") -> str:
    a, b = k.get(f"{what}_{bench}_exact"), k.get(f"{what}_{bench}_compact")
    return "—" if a is None else f"{a:.3f} → {b:.3f}"
