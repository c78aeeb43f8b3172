"""``panoloc eval self``: the self-evaluation over the configured data directory and database
(the settings of ``panoloc serve``), beside a live service: one torch/OpenCV/FAISS thread, a
lower priority (``--nice``), the index loaded from its snapshot (or rebuilt in memory; the
service's snapshot is never written), a progress bar, resumable."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from app.exceptions import PanolocError

logger = logging.getLogger(__name__)


def limit_cpu(nice: int) -> None:
    """One thread for torch, OpenCV and FAISS in this process, and ``nice`` lower priority."""
    import cv2
    import faiss
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)


def load_index(settings, engine, fingerprint_hash: str):
    """The index of the data directory: its snapshot when it matches the DB, else rebuilt in
    memory from the descriptors (nothing written: the service owns the snapshot)."""
    from app.index import PanoramaIndex

    index = PanoramaIndex(settings, fingerprint_hash)
    reason = index._try_load_snapshot(engine)
    if reason is not None:
        logger.info("index rebuilt in memory for the self-evaluation: %s", reason)
        index.rebuild(engine)
    else:
        index.sync(engine)
    return index


def _prepare(args: argparse.Namespace, variants: list[str]):
    """-> (settings, config, engine, model, index), or an exit code after an error message."""
    from app.core.config import get_settings
    from app.core.db import make_engine
    from app.eval.self_eval import learn  # noqa: F401 - registers the "learned" variant
    from app.eval.self_eval.run import SelfEvalConfig
    from app.eval.self_eval.variants import variant_names
    from app.services.model import VisionModel

    settings = get_settings()
    where = f"{settings.data_dir} (PANOLOC_DATA_DIR)"
    if settings.database_url is None and not (settings.data_dir / "panoloc.db").is_file():
        print(f"error: no database in {where}: run it where the service keeps its data",
              file=sys.stderr)
        return 2
    unknown = [name for name in variants if name not in variant_names()]
    if unknown:
        print(f"error: unknown ranking variant(s) {unknown}; known: {variant_names()}",
              file=sys.stderr)
        return 2
    try:
        config = SelfEvalConfig.from_settings(
            settings, max_panoramas=args.max_panoramas, crops_per_size=args.crops_per_size,
            seed=args.seed, neighbour_radius_m=args.radius_m)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    limit_cpu(args.nice)
    engine = make_engine(settings)
    model = VisionModel.from_settings(settings)
    model.run(__import__("torch").set_num_threads, 1)  # the model's own thread too
    index = load_index(settings, engine, model.fingerprint_hash)
    if index.n_panoramas == 0:
        engine.dispose()
        print(f"error: no ready panorama in {where}: nothing to evaluate", file=sys.stderr)
        return 2
    return settings, config, engine, model, index


def _print_report(report) -> None:
    db = report.database
    print(f"self-evaluation of {db['n_sampled']} panoramas (of {db['n_with_neighbours']} with a "
          f"neighbour within {report.parameters['neighbour_radius_m_used']:g} m, "
          f"{report.parameters['neighbour_radius_source']}; {db['n_indexed']} indexed) and "
          f"{db.get('n_absent_sampled', 0)} without one (absent-place), "
          f"{db['n_evaluated_now']} evaluated now, {db['n_resumed']} resumed, "
          f"{report.wall_s:.1f} s")
    print(report.table_markdown)
    for decision in report.decisions:
        print(f"decision ({decision.variant} against {decision.baseline}): {decision.reason}")


def run_self_command(args: argparse.Namespace) -> int:
    from app.eval.self_eval.report import write_report
    from app.eval.self_eval.run import run_self_eval

    prepared = _prepare(args, args.variants)
    if isinstance(prepared, int):
        return prepared
    settings, config, engine, model, index = prepared
    try:
        report = run_self_eval(settings, engine, model, index, config,
                               variant_names=args.variants, progress=not args.no_progress)
        paths = write_report(report, settings.data_dir)
    except ValueError as exc:  # a variant that cannot be built (e.g. too few pairs)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except PanolocError as exc:
        print(f"error: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    _print_report(report)
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


def run_learn_command(args: argparse.Namespace) -> int:
    """``panoloc eval learn``: `app.eval.self_eval.learn.learn` now, whatever is due."""
    from app.eval.self_eval.learn import learn

    prepared = _prepare(args, [])
    if isinstance(prepared, int):
        return prepared
    settings, config, engine, model, index = prepared
    try:
        outcome = learn(settings, engine, model, index, config, progress=not args.no_progress)
    except PanolocError as exc:
        print(f"error: {exc.message}", file=sys.stderr)
        return 2
    finally:
        engine.dispose()
    _print_report(outcome.report)
    state = outcome.state
    print(f"learned whitening: {outcome.n_pairs} matching window pairs; "
          f"{(state.decision or {}).get('reason')}")
    in_use = state.active_fit or "none (today's ranking)"
    print(f"in use: {in_use} (state: {settings.data_dir / 'learned' / 'state.json'})")
    return 0
