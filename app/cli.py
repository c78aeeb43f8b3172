"""``panoloc``: serve | worker | ingest | query | reindex | eval.

``serve`` runs the API (``--with-worker`` adds an in-process ingestion worker); ``worker``
runs a standalone worker; ``ingest`` (`app.cli_ingest`) and ``query`` are HTTP clients of a
running service; ``reindex`` rebuilds the FAISS index from the stored descriptors; ``eval``
is the evaluation harness (`app.eval.cli`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from app.cli_ingest import add_parser as add_ingest_parser

#: ``OPENBLAS_NUM_THREADS`` of ``panoloc serve`` unless the environment sets it (see `main`).
SERVE_BLAS_THREADS = "1"

logger = logging.getLogger(__name__)

FALLBACK_API = "http://127.0.0.1:8000"

EPILOG = """ingest and query talk to a running service: --api URL, default $PANOLOC_API_URL, else
http://127.0.0.1:8000. The other commands read the settings (PANOLOC_* variables or .env in
the working directory; see the README): serve, worker and reindex use PANOLOC_DATA_DIR
(default ./data)."""


def default_api() -> str:
    return os.environ.get("PANOLOC_API_URL") or FALLBACK_API


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("panoloc")
    except PackageNotFoundError:  # run from a checkout that is not installed
        from app import __version__

        return __version__


# --- serve / worker / reindex ----------------------------------------------------------------


def cmd_serve(args: argparse.Namespace) -> int:
    from app.core.config import get_settings
    from app.core.logs import configure_logging
    from app.main import create_app
    from app.server import serve

    settings = get_settings()
    configure_logging(settings.log_level, settings.log_json)
    app = create_app(settings, with_worker=args.with_worker)
    serve(app, settings, args.host, args.port)  # timeouts and limits: app.server
    return 0


def _data_missing(settings) -> str | None:
    """Why there is nothing to reindex here, or None."""
    where = f"{settings.data_dir} (PANOLOC_DATA_DIR)"
    if not settings.data_dir.is_dir():
        return f"no data directory {where}"
    if settings.database_url is None and not (settings.data_dir / "panoloc.db").is_file():
        return f"no database in {where}"
    return None


def cmd_reindex(args: argparse.Namespace) -> int:
    from app.core.config import get_settings
    from app.core.logs import configure_logging
    from app.jobs import default_worker_id
    from app.services.maintenance import reindex
    from workers.ingest import Worker

    settings = get_settings()
    configure_logging(settings.log_level, settings.log_json)
    missing = _data_missing(settings)
    if missing:
        print(f"error: nothing to reindex: {missing}; run it where the service keeps its "
              "data, or set PANOLOC_DATA_DIR", file=sys.stderr)
        return 2
    # Re-extraction runs here, in a worker of this process.
    worker = Worker(settings, worker_id=f"reindex:{default_worker_id()}")
    model = worker.model
    result = reindex(settings, model.fingerprint_hash, engine=worker.engine,
                     re_extract=args.re_extract, process_queue=worker.run_until_empty,
                     extract_local=(model.extract_panorama_local
                                    if settings.geometric_verification else None))
    print(json.dumps(result, default=str) if result is not None else "reindexed")
    return 0


# --- query -------------------------------------------------------------------------------


def cmd_query(args: argparse.Namespace) -> int:
    import httpx

    from app.client import describe_http_error, error_detail

    data: dict[str, str] = {"top_n": str(args.top_n)}
    if args.fov is not None:
        data["fov_deg"] = str(args.fov)
    if args.lat is not None or args.lon is not None or args.radius_m is not None:
        data.update(lat=str(args.lat), lon=str(args.lon), radius_m=str(args.radius_m))
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    try:
        with open(args.image, "rb") as fh:
            response = httpx.post(
                f"{args.api.rstrip('/')}/query", data=data,
                files={"image": (args.image.name, fh)}, headers=headers, timeout=args.timeout,
            )
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except httpx.HTTPError as exc:
        print(f"error: {describe_http_error(exc)} (--api, or PANOLOC_API_URL)", file=sys.stderr)
        return 2
    if response.status_code != 200:
        print(f"error: HTTP {response.status_code}: {error_detail(response)}", file=sys.stderr)
        return 1
    print(json.dumps(response.json(), indent=2))
    return 0


# --- parser ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    api = default_api()
    parser = argparse.ArgumentParser(
        prog="panoloc",
        description="Geolocate photos against a database of 360° panoramas.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"panoloc {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the HTTP API")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--with-worker", action="store_true",
                       help="also run an ingestion worker in this process")
    serve.set_defaults(func=cmd_serve)

    # Listed for --help only: `main` hands `panoloc worker ...` to workers.ingest.main.
    sub.add_parser("worker", help="run an ingestion worker (same as panoloc-worker; "
                   "see panoloc worker --help)", add_help=False)

    api_help = f"service URL (default {api}: $PANOLOC_API_URL, else {FALLBACK_API})"
    add_ingest_parser(sub, api, api_help)

    query = sub.add_parser("query", help="locate one photo (prints the JSON answer)")
    query.add_argument("image", type=Path)
    query.add_argument("--api", default=api, help=api_help)
    query.add_argument("--api-key", default=os.environ.get("PANOLOC_QUERY_API_KEY")
                       or os.environ.get("PANOLOC_API_KEY"), help="X-API-Key if required")
    query.add_argument("--fov", type=float, default=None, help="horizontal FOV in degrees")
    query.add_argument("--top-n", type=int, default=5)
    query.add_argument("--lat", type=float, default=None, help="GPS prior latitude")
    query.add_argument("--lon", type=float, default=None, help="GPS prior longitude")
    query.add_argument("--radius-m", type=float, default=None, help="GPS prior radius (m)")
    query.add_argument("--timeout", type=float, default=120.0, help="HTTP timeout, seconds")
    query.set_defaults(func=cmd_query)

    reindex = sub.add_parser("reindex", help="rebuild the FAISS index from stored descriptors")
    reindex.add_argument("--re-extract", action="store_true",
                         help="first re-run the CNN on panoramas described by another model, "
                         "add missing or stale local features (geometric verification) and "
                         "re-encode descriptor files of an older format (smaller, no CNN run)")
    reindex.set_defaults(func=cmd_reindex)

    _add_eval(sub)
    return parser


def _add_eval(sub) -> None:
    """``panoloc eval ...``: the evaluation harness registers its own subcommands."""
    ev = sub.add_parser("eval", help="evaluation harness (make-queries, make-cross-capture, run, self)")
    try:
        from app.eval import cli as eval_cli

        eval_cli.add_subparsers(ev.add_subparsers(dest="eval_command", required=True))
    except ImportError as exc:  # a broken or absent harness must not break the other commands
        reason = str(exc)
        ev.set_defaults(func=lambda _args: _eval_unavailable(reason))
    else:
        ev.set_defaults(func=eval_cli.run)


def _eval_unavailable(reason: str) -> int:
    print(f"error: the evaluation harness cannot be loaded: {reason}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["worker"]:
        # Everything after `worker` belongs to the worker's own parser (argparse's REMAINDER
        # cannot pass options such as --once through a subcommand).
        from workers.ingest import main as worker_main

        return _refusing_bad_settings(lambda: worker_main(argv[1:]))
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "serve":
        # Before numpy loads (nothing here has imported it yet): numpy's OpenBLAS threads
        # spin-wait between the ranking's small products and take the cores from the CNN and
        # the local features. Measured 2026-12-24 (bench/query_at_scale.py, 10k panoramas, 2
        # cores): one thread cut the server's CPU per query 158 -> 112 ms at the same p50
        # (75.5 -> 74.8 ms), and with the learned whitening in place 220 -> 116 ms (p50 115.6
        # -> 76.7 ms). A value the environment already sets is kept.
        os.environ.setdefault("OPENBLAS_NUM_THREADS", SERVE_BLAS_THREADS)
    if args.command not in ("serve", "worker", "reindex"):
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return _refusing_bad_settings(lambda: args.func(args))


def _refusing_bad_settings(command) -> int:
    """Run ``command``; a bad setting (pydantic's ValidationError of `Settings`) is one
    ``error: invalid settings: ...`` line and exit code 2, not a traceback."""
    try:
        return int(command() or 0)
    except ValueError as exc:
        if type(exc).__name__ != "ValidationError":
            raise
        print(f"error: invalid settings: {_settings_errors(exc)}", file=sys.stderr)
        return 2


def _settings_errors(exc) -> str:
    """A pydantic ValidationError of `Settings` as one line per bad setting."""
    lines = []
    for error in exc.errors():
        name = ".".join(str(part) for part in error.get("loc", ())) or "settings"
        message = str(error.get("msg", "")).removeprefix("Value error, ")
        lines.append(message if message.startswith("PANOLOC_") else f"{name}: {message}")
    return "; ".join(lines)


if __name__ == "__main__":
    sys.exit(main())
