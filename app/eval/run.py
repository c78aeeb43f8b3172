"""`panoloc eval run`: every row of the table in ONE run on the same queries, database and
backbone, then the markdown table, the JSON file and the Recall@N plot.

Directly through the vision core (the default) or, with ``api_url``, through a running
panoloc service (ingest over HTTP, query over HTTP: one row, the service's own pipeline).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from app.core.config import Settings, get_settings
from app.eval import methods as M
from app.eval.dataset import (
    CROSS_CAPTURE_LABEL,
    DEFAULT_THRESHOLD_M,
    SANITY_LABEL,
    Dataset,
    load_dataset,
)
from app.eval.make_queries import read_rgb
from app.eval.ranker import Ranker, result_records
from app.eval.report import (
    MethodResult,
    QueryOutcome,
    markdown_table,
    plot_recall,
    score_method,
    write_json,
)
from app.services.learned import PairSet, PanoramaPosition, mine_pairs
from app.services.model import VisionModel
from app.vision.imageio import decode_image
from app.vision.panorama import resize_panorama
from app.vision.query import QueryFeatures, choose_fov
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)

MAX_N = 20


@dataclass
class EvalSummary:
    results: list[MethodResult]
    table_markdown: str
    table_path: Path
    json_path: Path
    plot_path: Path
    wall_s: float


def _settings(backbone: str | None, device: str | None) -> Settings:
    overrides = {k: v for k, v in {"backbone": backbone, "device": device}.items() if v}
    return get_settings().model_copy(update=overrides)


def _describe_queries(model: VisionModel, settings: Settings, ds: Dataset, bar,
                      with_local: bool) -> tuple[list[QueryFeatures], np.ndarray, np.ndarray]:
    """Every query described once (decode + FOV + CNN, and with ``with_local`` its local
    features in ``QueryFeatures.local``) -> (features, CNN ms, local-feature ms per query)."""
    feats, cnn_ms, local_ms = [], [], []
    for q in ds.queries:
        decoded = decode_image(q.path.read_bytes(), settings.max_query_pixels)
        fov, source = choose_fov(q.fov_deg, decoded.exif_fov_deg, settings.default_query_fov_deg)
        t0 = time.perf_counter()
        qf = model.describe_query(decoded.rgb, fov, source, with_local=False)
        t1 = time.perf_counter()
        if with_local:
            qf = replace(qf, local=model.describe_query_local(decoded.rgb, fov))
        feats.append(qf)
        cnn_ms.append(1e3 * (t1 - t0))
        local_ms.append(1e3 * (time.perf_counter() - t1))
        bar.update(1)
    return feats, np.asarray(cnn_ms), np.asarray(local_ms)


def run_evaluation(
    dataset: str | Path,
    out_dir: str | Path,
    methods: list[str] | None = None,
    backbone: str | None = None,
    device: str | None = None,
    threshold_m: float | None = None,
    api_url: str | None = None,
    api_key: str | None = None,
    max_queries: int | None = None,
    progress: bool = True,
    settings: Settings | None = None,
) -> EvalSummary:
    """Run the evaluation of ``dataset`` and write table.md, results.json and recall.png.

    ``threshold_m``: the correct radius; None = the dataset's own (dataset.json), else 25 m.
    Each query's ``exclude_file`` panoramas are left out of the database for that query."""
    t_start = time.perf_counter()
    ds = load_dataset(dataset)
    if max_queries is not None:
        ds.queries = ds.queries[:max_queries]
    if threshold_m is not None:
        threshold_source = "command line"
    elif ds.threshold_m is not None:
        threshold_m, threshold_source = ds.threshold_m, "dataset.json"
    else:
        threshold_m, threshold_source = DEFAULT_THRESHOLD_M, "default"
    excluded = ds.excluded_indices()
    groups = ds.groups
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = settings or _settings(backbone, device)
    pano_latlon = np.array([[p.lat, p.lon] for p in ds.panoramas])
    query_latlon = np.array([[q.lat, q.lon] for q in ds.queries])
    truth_heading = [q.heading_deg for q in ds.queries]

    if api_url:
        from app.eval.api_client import evaluate_via_api

        outcomes, extract_s, name = evaluate_via_api(api_url, ds, api_key, MAX_N, progress)
        notes = f"through the service at {api_url} (its own settings)"
        if any(excluded):
            notes += "; each query's exclude_file panoramas filtered out of its answer"
        results = [score_method(name, outcomes, query_latlon, truth_heading, pano_latlon,
                                extract_s, threshold_m, MAX_N, notes=notes, groups=groups)]
        model_name = name
    else:
        results, model_name = _evaluate_direct(ds, settings, methods, threshold_m, progress,
                                               pano_latlon, query_latlon, truth_heading,
                                               excluded, groups)

    wall_s = time.perf_counter() - t_start
    label = (SANITY_LABEL if ds.sanity_check
             else CROSS_CAPTURE_LABEL if ds.cross_capture else None)
    title = (f"{ds.root.name}: {len(ds.panoramas)} panoramas, {len(ds.queries)} queries, "
             f"backbone {model_name}, correct within {threshold_m:g} m"
             + (f" — {label}" if label else ""))
    banner = None
    if ds.cross_capture:
        banner = (f"**{CROSS_CAPTURE_LABEL}** — each query rendered from one capture, that "
                  "capture left out of the database; correct = another capture of its place "
                  f"(within {threshold_m:g} m).")
    table = markdown_table(results, title, ds.sanity_check, banner=banner)
    meta = {
        "dataset": str(ds.root), "label": ds.label, "sanity_check": ds.sanity_check,
        "cross_capture": ds.cross_capture,
        "n_panoramas": len(ds.panoramas), "n_queries": len(ds.queries),
        "n_queries_with_exclusions": sum(1 for e in excluded if e),
        "backbone": model_name, "threshold_m": threshold_m,
        "threshold_source": threshold_source, "api_url": api_url,
        "date": datetime.now(UTC).isoformat(timespec="seconds"), "wall_s": wall_s,
        "settings": json.loads(settings.model_dump_json(exclude={"api_key", "query_api_key",
                                                                 "database_url"})),
    }
    table_path = out_dir / "table.md"
    table_path.write_text(table)
    json_path = write_json(out_dir / "results.json", results, meta)
    plot_path = plot_recall(out_dir / "recall.png", results, title)
    logger.info("evaluation finished in %.1f s", wall_s)
    return EvalSummary(results, table, table_path, json_path, plot_path, wall_s)


def learned_pairs(ds: Dataset, sets: list, settings: Settings) -> PairSet | None:
    """The learned whitening's pairs of the dataset's panoramas (owners = panorama indices),
    mined as the service mines its database's (`app.services.learned.mine_pairs`)."""
    points = [PanoramaPosition(i, p.lat, p.lon, _date(p.captured_at))
              for i, p in enumerate(ds.panoramas)]
    return mine_pairs(points, lambda i: sets[i], settings.learned_radius_m, settings.learned_pairs,
                      settings.learned_max_panorama_pairs, settings.self_eval_seed)


def _date(text: str | None):
    """A manifest's ``captured_at`` (a date or a date and time) -> its date, None if absent."""
    if not text:
        return None
    try:
        return datetime.fromisoformat(text.strip()).date()
    except ValueError:
        return None


def _evaluate_direct(ds, settings, keys, threshold_m, progress, pano_latlon, query_latlon,
                     truth_heading, excluded, groups) -> tuple[list[MethodResult], str]:
    model = VisionModel.from_settings(settings)
    specs = M.method_specs(model, settings.whitening, tuple(keys) if keys else None)
    passes_needed = sorted({s.feature_pass for s in specs if s.kind == "sliding"})
    views_needed = sorted({s.n_views for s in specs if s.kind == "views"})
    local_needed = any(s.rank_options.geometric_verification for s in specs if s.kind == "sliding")
    n_p, n_q = len(ds.panoramas), len(ds.queries)
    total = n_p * (1 + len(passes_needed) + len(views_needed)) + n_q * (1 + len(specs))
    bar = tqdm(total=total, desc="eval", unit="step", disable=not progress)

    bar.set_postfix_str("loading panoramas" + (" + local features" if local_needed else ""))
    images, local_features, local_s = [], [], 0.0
    for p in ds.panoramas:
        rgb = read_rgb(p.path)
        if local_needed:  # from the original, as the worker does
            t0 = time.perf_counter()
            local_features.append(model.extract_panorama_local(rgb))
            local_s += time.perf_counter() - t0
        images.append(resize_panorama(rgb, model.pano_config.height_px))
        bar.update(1)
    headings = [p.heading_deg for p in ds.panoramas]
    local = M.LocalPass(local_features, local_s / max(n_p, 1)) if local_needed else None

    passes: dict[str, M.SlidingPass] = {}
    for kind in passes_needed:
        bar.set_postfix_str(f"CNN pass ({kind})")
        cfg = M.paper_pano_config(model) if kind == "paper" else model.pano_config
        passes[kind] = M.extract_sliding_pass(model, images, cfg, bar)
    views: dict[int, tuple[list, float]] = {}
    for n in views_needed:
        bar.set_postfix_str(f"{n} views")
        t0 = time.perf_counter()
        sets = []
        for image in images:
            sets.append(M.view_windows(model, image, n))
            bar.update(1)
        views[n] = (sets, (time.perf_counter() - t0) / max(n_p, 1))

    bar.set_postfix_str("query CNN")
    qfeats, q_cnn_ms, q_local_ms = _describe_queries(model, settings, ds, bar, local_needed)

    results = []
    whitenings: dict[tuple, PCAWhitening] = {}
    for spec in specs:
        bar.set_postfix_str(spec.key)
        if spec.kind == "views":
            sets, extract_s = views[spec.n_views]
            sliding = None
        else:
            sliding = passes[spec.feature_pass]
            sets, pool_s = M.windows_for(sliding, model, spec.window_config)
            extract_s = sliding.seconds_per_pano + pool_s
        verifies = spec.kind == "sliding" and spec.rank_options.geometric_verification
        if verifies:
            extract_s += local.seconds_per_pano
        rankers: dict[frozenset[int], Ranker] = {}
        pairs = learned_pairs(ds, sets, settings) if spec.learned else None

        # This row's values bound as defaults: the function cannot see a later row's.
        def ranker_for(exclude: frozenset[int], spec=spec, sets=sets, sliding=sliding,
                       verifies=verifies, rankers=rankers, pairs=pairs) -> Ranker:
            # Whitening is learned from the database, so a left-out panorama must not shape
            # it: one whitening (and ranker) per distinct left-out set. Without whitening one
            # ranker serves every query (its exclusions are applied at ranking).
            key = exclude if spec.whitening or spec.learned else frozenset()
            if key not in rankers:
                whitening = None
                if spec.whitening:
                    wkey = (spec.feature_pass, spec.window_config, key)
                    if wkey not in whitenings:
                        whitenings[wkey] = PCAWhitening.fit(np.concatenate(
                            [s.descriptors for i, s in enumerate(sets) if i not in key]),
                            settings.whitening_dim)
                    whitening = whitenings[wkey]
                learned = None if pairs is None else pairs.fit_for(settings, without=key)
                rankers[key] = Ranker(model, spec, sets, sliding, images, headings, whitening,
                                        local=local if verifies else None,
                                        pano_latlon=pano_latlon, learned_whitening=learned)
            return rankers[key]

        outcomes = []
        for qf, cnn_ms, local_ms, exclude in zip(qfeats, q_cnn_ms, q_local_ms, excluded):
            if not verifies:
                qf, local_ms = replace(qf, local=None), 0.0
            ranker = ranker_for(exclude)
            t0 = time.perf_counter()
            ranked = ranker.rank_results(qf, MAX_N, exclude)
            query_ms = cnn_ms + local_ms + 1e3 * (time.perf_counter() - t0)
            outcomes.append(QueryOutcome([int(r.key) for r in ranked],
                                         ranked[0].heading_deg if ranked else None, query_ms,
                                         result_records(ranked)))
            bar.update(1)
        results.append(score_method(spec.name, outcomes, query_latlon, truth_heading, pano_latlon,
                                    extract_s, threshold_m, MAX_N, spec.notes, groups=groups))
    bar.close()
    return results, model.name
