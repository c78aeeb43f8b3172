"""`panoloc eval make-queries | make-cross-capture | run | self | learn` — the evaluation
harness on the command line (``self``: the database measures itself, `app.eval.self_eval`;
``learn``: the learned whitening, switched on by that evidence, `app.eval.self_eval.learn`).

`app/cli.py` hooks this in for `panoloc eval ...`: it creates the `eval` command and passes
that command's subparsers to `add_subparsers`, then calls `run(args)` for it. Standalone:
`python -m app.eval.cli make-queries ...` / `python -m app.eval.cli run DATASET ...`.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from app.exceptions import PanolocError

logger = logging.getLogger(__name__)


def add_subparsers(subparsers: argparse._SubParsersAction) -> None:
    """Register `make-queries` and `run` on ``subparsers`` (those of the `eval` command)."""
    from app.eval.method_keys import METHOD_KEYS

    mq = subparsers.add_parser(
        "make-queries",
        help="render perspective queries with ground truth from panoramas",
        description="Render perspective queries (random yaw, pitch ±10°, FOV 60-100°, "
        "photometric change) with ground truth, into a dataset folder.",
    )
    mq.add_argument("--panoramas", required=True, type=Path,
                    help="the database: a panoramas.csv (or a folder with one, or manifest.csv)")
    mq.add_argument("--out", required=True, type=Path, help="output dataset folder")
    mq.add_argument("--render-from", type=Path, default=None,
                    help="render the queries from these panoramas (another capture of the "
                    "same places) instead of the database")
    mq.add_argument("--sanity", action="store_true",
                    help="render from the database panoramas themselves: labelled "
                    "'SANITY CHECK (same capture)'")
    mq.add_argument("--n-per-pano", type=int, default=2)
    mq.add_argument("--seed", type=int, default=0)
    mq.add_argument("--width-px", type=int, default=640)
    mq.add_argument("--no-progress", action="store_true")
    mq.set_defaults(eval_command="make-queries")

    cc = subparsers.add_parser(
        "make-cross-capture",
        help="the CROSS-CAPTURE dataset: queries from one capture of a place, that capture "
        "left out, another capture to be found",
        description="Render queries from every member of every series (random yaw, pitch "
        "±10°, FOV 60-100°, photometric change); each query leaves its own member out of "
        "the database (exclude_file); database = all members + the distractors; correct = "
        "the same series (the dataset carries its radius, dataset.json).",
    )
    cc.add_argument("--series", required=True, type=Path,
                    help="folder of panorama series with a manifest.csv (e.g. "
                    "../shared/data/cc0-series)")
    cc.add_argument("--distractors", type=Path, default=None,
                    help="folder of distractor panoramas with a manifest.csv (e.g. "
                    "../shared/data/cc0-panoramas)")
    cc.add_argument("--out", required=True, type=Path, help="output dataset folder")
    cc.add_argument("--n-per-member", type=int, default=6)
    cc.add_argument("--seed", type=int, default=0)
    cc.add_argument("--width-px", type=int, default=640)
    cc.add_argument("--threshold-m", type=float, default=None,
                    help="correct radius written to dataset.json (default 100 m)")
    cc.add_argument("--keep-distractor-copies", action="store_true",
                    help="keep distractors that are copies of a series member (left out by "
                    "default: the same capture at a wrong position)")
    cc.add_argument("--leave-out", choices=("capture", "series"), default="capture",
                    help="what each query leaves out of the database: its own capture "
                    "(default), or its whole series (the ABSENT-PLACE variant: every result "
                    "wrong, its best scores the database's background for confidence)")
    cc.add_argument("--no-progress", action="store_true")
    cc.set_defaults(eval_command="make-cross-capture")

    rn = subparsers.add_parser(
        "run",
        help="evaluate the paper's baselines and our pipeline on a dataset",
        description="Ingest the panoramas, localize every query with each method, and report "
        "Recall@N, heading error and costs in one table (markdown, JSON, PNG plot).",
    )
    rn.add_argument("dataset", type=Path, help="folder with panoramas.csv and queries.csv")
    rn.add_argument("--out", type=Path, default=None,
                    help="output folder (default bench/results/eval-<dataset name>)")
    rn.add_argument("--api", default=None, metavar="URL",
                    help="evaluate the running service at URL (its own pipeline) instead")
    rn.add_argument("--api-key", default=None, help="X-API-Key for --api")
    rn.add_argument("--methods", nargs="+", default=None, choices=METHOD_KEYS, metavar="METHOD",
                    help=f"rows to run (default all): {' '.join(METHOD_KEYS)}")
    rn.add_argument("--backbone", default=None, help="backbone name (default: the setting)")
    rn.add_argument("--device", default=None, help="torch device (default: the setting)")
    rn.add_argument("--threshold-m", type=float, default=None,
                    help="a retrieved panorama is correct within this distance (m); default: "
                    "the dataset's own (dataset.json), else 25")
    rn.add_argument("--max-queries", type=int, default=None, help="use only the first N queries")
    rn.add_argument("--no-progress", action="store_true")
    rn.set_defaults(eval_command="run")

    se = subparsers.add_parser(
        "self",
        help="the database measures itself: crops of held-out panoramas queried against the rest",
        description="Self-evaluation on the configured database (the settings of `panoloc "
        "serve`: PANOLOC_DATA_DIR, ...): crops of sampled panoramas with a neighbour, queried "
        "same-capture (the panorama stays), cross-time and cross-position (it is left out); "
        "prints R@1/R@5 per kind, width and variant and writes <data_dir>/stats/accuracy.json. "
        "Resumable; one thread, low priority.",
    )
    _add_self_eval_arguments(se)
    se.add_argument("--variants", nargs="+", default=["default"], metavar="NAME",
                    help="ranking variants, the first the baseline (default: default, the "
                    "service's ranking)")
    se.set_defaults(eval_command="self")

    ln = subparsers.add_parser(
        "learn",
        help="learn the database's whitening from neighbouring captures; use it only if the "
        "self-evaluation shows it wins",
        description="Fit the learned whitening on matching window pairs of neighbouring "
        "panoramas (PANOLOC_LEARNED_*), run the self-evaluation with and without it on the "
        "same crops (each held-out panorama's crops ranked with a fit made without it), and "
        "switch it on only where it wins beyond noise and loses nowhere (the decision, its "
        "numbers and date in <data_dir>/learned/state.json; a running service picks it up "
        "within PANOLOC_LEARNED_CHECK_S).",
    )
    _add_self_eval_arguments(ln)
    ln.set_defaults(eval_command="learn")


def _add_self_eval_arguments(parser: argparse.ArgumentParser) -> None:
    """The options `self` and `learn` share (the self-evaluation's sample, crops, priority)."""
    parser.add_argument("--max-panoramas", type=int, default=None,
                    help="held-out panoramas (default PANOLOC_SELF_EVAL_MAX_PANORAMAS)")
    parser.add_argument("--crops-per-size", type=int, default=None,
                    help="crops per panorama and width (default PANOLOC_SELF_EVAL_CROPS_PER_SIZE)")
    parser.add_argument("--seed", type=int, default=None, help="default PANOLOC_SELF_EVAL_SEED")
    parser.add_argument("--radius-m", type=float, default=None,
                    help="neighbour radius in metres, 0 = auto (default "
                    "PANOLOC_SELF_EVAL_NEIGHBOUR_RADIUS_M)")
    parser.add_argument("--nice", type=int, default=10,
                    help="lower this process's priority by this much (default 10)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    """Execute a parsed `eval` command; returns the process exit code."""
    try:
        if args.eval_command == "make-queries":
            return _make_queries(args)
        if args.eval_command == "make-cross-capture":
            return _make_cross_capture(args)
        if args.eval_command == "run":
            return _run(args)
        if args.eval_command == "self":
            return _self(args)
        if args.eval_command == "learn":
            from app.eval.self_eval.cli import run_learn_command

            return run_learn_command(args)
    except PanolocError as exc:
        print(f"error: {exc.message}", file=sys.stderr)
        return 2
    print(f"error: unknown eval command {args.eval_command!r}", file=sys.stderr)
    return 2


def _make_queries(args: argparse.Namespace) -> int:
    from app.eval.make_queries import QueryRenderConfig, make_queries

    config = QueryRenderConfig(n_per_pano=args.n_per_pano, seed=args.seed, width_px=args.width_px)
    path = make_queries(args.panoramas, args.out, config, sanity=args.sanity,
                        render_from=args.render_from, progress=not args.no_progress)
    print(f"wrote {path}")
    return 0


def _make_cross_capture(args: argparse.Namespace) -> int:
    from app.eval.cross_capture import CROSS_CAPTURE_THRESHOLD_M, make_cross_capture
    from app.eval.make_queries import QueryRenderConfig

    config = QueryRenderConfig(n_per_pano=args.n_per_member, seed=args.seed,
                               width_px=args.width_px)
    threshold_m = CROSS_CAPTURE_THRESHOLD_M if args.threshold_m is None else args.threshold_m
    path = make_cross_capture(args.series, args.distractors, args.out, config,
                              threshold_m=threshold_m,
                              keep_distractor_copies=args.keep_distractor_copies,
                              progress=not args.no_progress, leave_out=args.leave_out)
    print(f"wrote {path}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from app.eval.run import run_evaluation

    out = args.out or Path("bench/results") / f"eval-{args.dataset.resolve().name}"
    summary = run_evaluation(
        args.dataset, out, methods=args.methods, backbone=args.backbone, device=args.device,
        threshold_m=args.threshold_m, api_url=args.api, api_key=args.api_key,
        max_queries=args.max_queries, progress=not args.no_progress,
    )
    print(summary.table_markdown)
    print(f"wrote {summary.table_path}, {summary.json_path}, {summary.plot_path}")
    return 0


def _self(args: argparse.Namespace) -> int:
    from app.eval.self_eval.cli import run_self_command

    return run_self_command(args)


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = argparse.ArgumentParser(prog="python -m app.eval.cli", description=__doc__)
    add_subparsers(parser.add_subparsers(dest="eval_command", required=True))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
