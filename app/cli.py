"""``panoloc``: serve | worker | ingest | query | reindex | eval.

``serve`` runs the API (``--with-worker`` adds an in-process ingestion worker); ``worker``
runs a standalone worker; ``ingest`` and ``query`` are HTTP clients of a running service;
``reindex`` rebuilds the FAISS index from the stored descriptors; ``eval`` is the evaluation
harness (`app.eval.cli`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

DEFAULT_API = os.environ.get("PANOLOC_API_URL", "http://127.0.0.1:8000")
#: Manifest column names accepted for each field (first match wins).
FILE_COLUMNS = ("file", "path", "image", "filename")
EXTERNAL_ID_COLUMNS = ("external_id", "place_id")


def _configure_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    # Their INFO lines (which SIMD build loaded, alembic plugins) are noise to an operator.
    for name in ("faiss.loader", "alembic.runtime.plugins"):
        logging.getLogger(name).setLevel(logging.WARNING)


# --- serve / worker / reindex ----------------------------------------------------------------


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.core.config import get_settings
    from app.main import create_app

    settings = get_settings()
    _configure_logging(settings.log_level)
    app = create_app(settings, with_worker=args.with_worker)
    uvicorn.run(app, host=args.host, port=args.port, log_level=settings.log_level.lower())
    return 0


def cmd_reindex(args: argparse.Namespace) -> int:
    from app.core.config import get_settings
    from app.index.maintenance import reindex
    from app.jobs import default_worker_id
    from workers.ingest import Worker

    settings = get_settings()
    _configure_logging(settings.log_level)
    # Re-extraction runs here, in a worker of this process.
    worker = Worker(settings, worker_id=f"reindex:{default_worker_id()}")
    model = worker.model
    result = reindex(settings, model.fingerprint_hash, engine=worker.engine,
                     re_extract=args.re_extract, process_queue=worker.run_until_empty,
                     extract_local=(model.extract_panorama_local
                                    if settings.geometric_verification else None))
    print(json.dumps(result, default=str) if result is not None else "reindexed")
    return 0


# --- ingest ------------------------------------------------------------------------------


def read_manifest(path: Path) -> list[dict[str, Any]]:
    """Rows of a manifest CSV: ``file`` (or path/image/filename), ``lat``, ``lon`` and
    optionally ``heading_deg``, ``captured_at``, ``external_id`` (or ``place_id``). A row
    without a file is skipped; the values are checked by the service."""
    from app.core.manifest import first_value, read_manifest_csv
    from app.exceptions import InvalidInputError

    try:
        table = read_manifest_csv(path, (FILE_COLUMNS, "lat", "lon"))
    except InvalidInputError as exc:
        raise SystemExit(f"error: manifest {exc.message}") from None
    rows = []
    for line_no, row in table.rows:
        file = first_value(row, FILE_COLUMNS)
        if not file:
            continue
        rows.append({
            "line": line_no,
            "file": file,
            "fields": {
                "lat": row.get("lat", ""),
                "lon": row.get("lon", ""),
                "heading_deg": row.get("heading_deg", ""),
                "captured_at": row.get("captured_at", ""),
                "external_id": first_value(row, EXTERNAL_ID_COLUMNS) or "",
            },
        })
    return rows


def default_state_path(directory: Path) -> Path:
    """The resume state of ``ingest DIR``: a file in the working directory named after DIR
    (the data set's own folder is left untouched; it may be shared or read-only)."""
    resolved = directory.resolve()
    tag = hashlib.sha256(str(resolved).encode()).hexdigest()[:8]
    return Path.cwd() / f".panoloc-ingest-{resolved.name}-{tag}.json"


def _load_state(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError):
        logger.warning("ingest state file %s is unreadable: starting afresh", path)
        return {}


def _save_state(path: Path, state: dict[str, Any]) -> None:
    from app.core.files import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(state, indent=1, sort_keys=True).encode())


def _file_key(path: Path) -> str:
    stat = path.stat()
    return f"{stat.st_size}:{int(stat.st_mtime)}"


def cmd_ingest(args: argparse.Namespace) -> int:
    import httpx
    from tqdm import tqdm

    from app.client import connect, error_detail, upload_panorama
    from app.exceptions import ServiceUnavailableError

    directory: Path = args.directory
    if not directory.is_dir():
        print(f"error: {directory} is not a directory", file=sys.stderr)
        return 2
    manifest = args.manifest or directory / "manifest.csv"
    rows = read_manifest(manifest)
    state_path = args.state or default_state_path(directory)
    state = _load_state(state_path)
    failures: list[tuple[str, str]] = []
    counts = {"uploaded": 0, "existing": 0, "skipped": 0}
    with connect(args.api, args.api_key, args.timeout) as client:
        for row in tqdm(rows, desc="ingest", unit="pano", disable=args.no_progress):
            file_path = directory / row["file"]
            name = row["file"]
            if not file_path.is_file():
                failures.append((name, f"manifest line {row['line']}: file not found"))
                continue
            key = _file_key(file_path)
            done = state.get(name)
            if done and done.get("key") == key and not args.force:
                counts["skipped"] += 1
                continue
            try:
                response = upload_panorama(client, file_path, row["fields"])
            except httpx.HTTPError as exc:
                failures.append((name, f"request failed: {exc}"))
                continue
            if response.status_code in (200, 202):
                body = response.json()
                counts["existing" if response.status_code == 200 else "uploaded"] += 1
                state[name] = {"key": key, "id": body["id"], "status_url": body["status_url"]}
                _save_state(state_path, state)
            else:
                failures.append((name, f"HTTP {response.status_code}: {error_detail(response)}"))
        if args.wait:
            try:
                failures += _wait_ready(client, state, [r["file"] for r in rows], args)
            except ServiceUnavailableError as exc:
                failures.append(("(--wait)", exc.message))
    print(
        f"ingest: {counts['uploaded']} uploaded, {counts['existing']} already in the "
        f"database, {counts['skipped']} skipped (done in an earlier run; state {state_path}), "
        f"{len(failures)} failed",
        file=sys.stderr,
    )
    for name, reason in failures:
        print(f"FAILED {name}: {reason}", file=sys.stderr)
    return 1 if failures else 0


def _wait_ready(client, state, names, args) -> list[tuple[str, str]]:
    """Poll the uploaded panoramas until every one is ready or failed (or --wait-timeout)."""
    from app.client import wait_until_settled

    waiting = {n: state[n]["id"] for n in names if n in state}
    outcomes = wait_until_settled(client, waiting.values(), args.wait_timeout, poll_s=1.0)
    failures: list[tuple[str, str]] = []
    for name, pano_id in waiting.items():
        outcome = outcomes[pano_id]
        if outcome.status == "deleted":
            failures.append((name, f"panorama {pano_id} was deleted"))
            state.pop(name, None)
        elif outcome.status == "failed":
            failures.append((name, f"processing failed: {outcome.error}"))
        elif outcome.status == "pending":
            failures.append((name, f"panorama {pano_id} not ready after {args.wait_timeout:.0f} s"))
    return failures


# --- query -------------------------------------------------------------------------------


def cmd_query(args: argparse.Namespace) -> int:
    import httpx

    from app.client import error_detail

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
    except (OSError, httpx.HTTPError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if response.status_code != 200:
        print(f"error: HTTP {response.status_code}: {error_detail(response)}", file=sys.stderr)
        return 1
    print(json.dumps(response.json(), indent=2))
    return 0


# --- parser ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="panoloc",
        description="Geolocate photos against a database of 360° panoramas.",
    )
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

    ingest = sub.add_parser("ingest", help="bulk-upload a folder of panoramas over HTTP")
    ingest.add_argument("directory", type=Path, help="folder holding the panorama files")
    ingest.add_argument("--manifest", type=Path, default=None,
                        help="CSV with file, lat, lon[, heading_deg, captured_at, external_id]"
                        " (default DIR/manifest.csv)")
    ingest.add_argument("--api", default=DEFAULT_API, help=f"service URL (default {DEFAULT_API})")
    ingest.add_argument("--api-key", default=os.environ.get("PANOLOC_API_KEY"),
                        help="X-API-Key (default: $PANOLOC_API_KEY)")
    ingest.add_argument("--state", type=Path, default=None,
                        help="resume state file (default ./.panoloc-ingest-<DIR name>-<hash>.json)")
    ingest.add_argument("--force", action="store_true", help="re-send files done before")
    ingest.add_argument("--wait", action="store_true",
                        help="then wait until every panorama is ready or failed")
    ingest.add_argument("--wait-timeout", type=float, default=1800.0, help="seconds")
    ingest.add_argument("--timeout", type=float, default=120.0, help="HTTP timeout, seconds")
    ingest.add_argument("--no-progress", action="store_true")
    ingest.set_defaults(func=cmd_ingest)

    query = sub.add_parser("query", help="locate one photo (prints the JSON answer)")
    query.add_argument("image", type=Path)
    query.add_argument("--api", default=DEFAULT_API, help=f"service URL (default {DEFAULT_API})")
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
                         "and add missing or stale local features (geometric verification)")
    reindex.set_defaults(func=cmd_reindex)

    _add_eval(sub)
    return parser


def _add_eval(sub) -> None:
    """``panoloc eval ...``: the evaluation harness registers its own subcommands."""
    ev = sub.add_parser("eval", help="evaluation harness (make-queries, run)")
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

        return int(worker_main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command != "serve" and args.command != "worker":
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
