"""``panoloc ingest DIR``: bulk-upload a folder of panoramas to a running service over HTTP.

Resumable: what was sent is kept in a state file in the working directory, one per data set
(the folder) and service (``--api``), and a re-run skips it: a second service is sent every
file, whatever the first one holds. Each failure is reported with its reason; the first
upload refused for its API key (401, 403) or one that cannot reach the service stops the run,
since every other file would fail the same way. ``--wait`` then follows the panoramas of this
data set on this service (sent by this run, or by an earlier one against the same service)
until each is ready or failed, with one listing request per poll and a progress bar; a
panorama whose image on the service is not the one sent (its database was reset and the id
reused) is not counted, and is sent again by the next run.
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
from urllib.parse import urlsplit

logger = logging.getLogger(__name__)

#: Manifest column names accepted for each field (first match wins).
FILE_COLUMNS = ("file", "path", "image", "filename")
EXTERNAL_ID_COLUMNS = ("external_id", "place_id")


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


#: The state file's format: {"format", "directory", "api", "files": {name: {key, id,
#: status_url, sha256}}}. Files of format 1 (one flat map, for whichever service) are not used.
STATE_FORMAT = 2


def service_key(api_url: str) -> str:
    """The service an ``--api`` URL names, as the state keys it: scheme and host in lower
    case, no trailing slash (``HTTP://Host:8000/`` and ``http://host:8000`` are one)."""
    parts = urlsplit(api_url.strip())
    path = parts.path.rstrip("/")
    return f"{parts.scheme.lower()}://{parts.netloc.lower()}{path}"


def default_state_path(directory: Path, api_url: str) -> Path:
    """The resume state of ``ingest DIR --api URL``: a file in the working directory named
    after DIR and keyed by DIR and the service (the data set's own folder is left untouched;
    it may be shared or read-only)."""
    resolved = directory.resolve()
    tag = hashlib.sha256(f"{resolved}\n{service_key(api_url)}".encode()).hexdigest()[:8]
    return Path.cwd() / f".panoloc-ingest-{resolved.name}-{tag}.json"


def _load_state(path: Path, directory: Path, api_url: str) -> dict[str, Any]:
    """The files already sent from ``directory`` to the service at ``api_url`` (a state file
    of another data set or service, or of the old format, counts for nothing)."""
    try:
        stored = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError):
        logger.warning("ingest state file %s is unreadable: starting afresh", path)
        return {}
    mine = (STATE_FORMAT, str(directory.resolve()), service_key(api_url))
    theirs = (stored.get("format"), stored.get("directory"), stored.get("api")) \
        if isinstance(stored, dict) else None
    if theirs != mine:
        logger.warning("ingest state file %s is not of this data set and service (%s): "
                       "every file is sent again (the service answers 200 for an image it "
                       "already holds)", path, mine[2])
        return {}
    return dict(stored.get("files") or {})


def _save_state(path: Path, directory: Path, api_url: str, files: dict[str, Any]) -> None:
    from app.core.files import atomic_write_bytes

    state = {"format": STATE_FORMAT, "directory": str(directory.resolve()),
             "api": service_key(api_url), "files": files}
    atomic_write_bytes(path, json.dumps(state, indent=1, sort_keys=True).encode())


def _file_key(path: Path) -> str:
    stat = path.stat()
    return f"{stat.st_size}:{int(stat.st_mtime)}"


class _Stop(Exception):
    """Every further upload would fail the same way (refused key, service unreachable)."""


def _upload_all(client, rows, directory: Path, state, state_path: Path, args, failures,
                counts, sent: set[str]) -> None:
    """Upload every row not done before (``state``); the names this run sent (202, or 200
    for an image the service holds already) are added to ``sent``."""
    import httpx
    from tqdm import tqdm

    from app.client import describe_http_error, error_detail, upload_panorama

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
        except httpx.ConnectError as exc:
            failures.append((name, f"request failed: {describe_http_error(exc)}"))
            raise _Stop("the service cannot be reached (--api, or PANOLOC_API_URL)") from None
        except httpx.HTTPError as exc:
            failures.append((name, f"request failed: {describe_http_error(exc)}"))
            continue
        if response.status_code in (200, 202):
            body = response.json()
            counts["existing" if response.status_code == 200 else "uploaded"] += 1
            state[name] = {"key": key, "id": body["id"], "status_url": body["status_url"],
                           "sha256": body.get("sha256")}
            sent.add(name)
            _save_state(state_path, directory, args.api, state)
            continue
        failures.append((name, f"HTTP {response.status_code}: {error_detail(response)}"))
        if response.status_code in (401, 403):
            raise _Stop("the service refused the API key (--api-key, or PANOLOC_API_KEY)")


def cmd_ingest(args: argparse.Namespace) -> int:
    from app.client import connect
    from app.exceptions import ServiceUnavailableError

    directory: Path = args.directory
    if not directory.is_dir():
        print(f"error: {directory} is not a directory", file=sys.stderr)
        return 2
    manifest = args.manifest or directory / "manifest.csv"
    rows = read_manifest(manifest)
    state_path = args.state or default_state_path(directory, args.api)
    state = _load_state(state_path, directory, args.api)
    failures: list[tuple[str, str]] = []
    counts = {"uploaded": 0, "existing": 0, "skipped": 0}
    sent: set[str] = set()
    stopped = None
    with connect(args.api, args.api_key, args.timeout) as client:
        try:
            _upload_all(client, rows, directory, state, state_path, args, failures, counts,
                        sent)
        except _Stop as stop:
            stopped = str(stop)
        if args.wait and stopped is None:
            try:
                failures += _wait_ready(client, state, [r["file"] for r in rows], args)
            except ServiceUnavailableError as exc:
                failures.append(("(--wait)", exc.message))
            _save_state(state_path, directory, args.api, state)
    print(
        f"ingest: {counts['uploaded']} uploaded, {counts['existing']} already in the "
        f"database, {counts['skipped']} skipped (done in an earlier run; state {state_path}), "
        f"{len(failures)} failed",
        file=sys.stderr,
    )
    for name, reason in failures:
        print(f"FAILED {name}: {reason}", file=sys.stderr)
    if stopped is not None:
        print(f"stopped at the first such failure: {stopped}", file=sys.stderr)
    return 1 if failures else 0


def _wait_ready(client, state, names, args) -> list[tuple[str, str]]:
    """Follow the uploaded panoramas until every one is ready or failed (or --wait-timeout),
    with a progress bar of the settled ones; prints the final count."""
    from tqdm import tqdm

    from app.client import PanoramaOutcome, wait_until_settled

    # Only this data set's panoramas on this service (the state is per service).
    waiting = {n: state[n]["id"] for n in names if n in state}
    with tqdm(total=len(waiting), desc="processing", unit="pano",
              disable=args.no_progress) as bar:

        def progress(outcomes) -> None:
            n_ready = sum(o.status == "ready" for o in outcomes.values())
            # failed, or deleted meanwhile: settled, not ready
            bar.set_postfix(ready=n_ready, failed=len(outcomes) - n_ready, refresh=False)
            bar.update(len(outcomes) - bar.n)

        outcomes = wait_until_settled(client, waiting.values(), args.wait_timeout,
                                      poll_s=args.poll, on_progress=progress)
    failures: list[tuple[str, str]] = []
    for name, pano_id in waiting.items():
        outcome = outcomes[pano_id]
        sent_sha256 = state[name].get("sha256")
        if outcome.sha256 and sent_sha256 and outcome.sha256 != sent_sha256:
            # Not the image we sent (the service's database was reset, the id reused): not
            # ours to count; the next run sends the file again.
            outcomes[pano_id] = PanoramaOutcome("other")
            failures.append((name, (f"panorama {pano_id} on the service is another image "
                                    "(its database was reset?); run ingest again to send it")))
            state.pop(name, None)
        elif outcome.status == "deleted":
            failures.append((name, f"panorama {pano_id} was deleted"))
            state.pop(name, None)
        elif outcome.status == "failed":
            failures.append((name, f"processing failed: {outcome.error}"))
        elif outcome.status == "pending":
            failures.append((name, f"panorama {pano_id} not ready after {args.wait_timeout:.0f} s"))
    by_status = {s: sum(o.status == s for o in outcomes.values())
                 for s in ("ready", "failed", "deleted", "pending", "other")}
    other = f", {by_status['other']} another image" if by_status["other"] else ""
    print(f"wait: {by_status['ready']} ready, {by_status['failed']} failed, "
          f"{by_status['deleted']} deleted{other}, {by_status['pending']} still processing "
          f"(of {len(outcomes)})", file=sys.stderr)
    return failures


def add_parser(sub, default_api: str, api_help: str) -> None:
    ingest = sub.add_parser(
        "ingest", help="bulk-upload a folder of panoramas over HTTP",
        description="Upload every file of a manifest CSV to the service at --api. Resumable "
        "(a state file in the working directory, one per data set and service); stops at the "
        "first upload refused for its API key or one that cannot reach the service; --wait "
        "then follows this data set's panoramas on that service until each is ready or "
        "failed.",
    )
    ingest.add_argument("directory", type=Path, help="folder holding the panorama files")
    ingest.add_argument("--manifest", type=Path, default=None,
                        help="CSV with file, lat, lon[, heading_deg, captured_at, external_id]"
                        " (default DIR/manifest.csv)")
    ingest.add_argument("--api", default=default_api, help=api_help)
    ingest.add_argument("--api-key", default=os.environ.get("PANOLOC_API_KEY"),
                        help="X-API-Key (default: $PANOLOC_API_KEY)")
    ingest.add_argument("--state", type=Path, default=None,
                        help="resume state file (default ./.panoloc-ingest-<DIR name>-<hash of "
                        "DIR and --api>.json: one per data set and service)")
    ingest.add_argument("--force", action="store_true", help="re-send files done before")
    ingest.add_argument("--wait", action="store_true",
                        help="then wait until every panorama is ready or failed")
    ingest.add_argument("--wait-timeout", type=float, default=1800.0, help="seconds")
    ingest.add_argument("--poll", type=float, default=1.0,
                        help="seconds between two status requests while waiting")
    ingest.add_argument("--timeout", type=float, default=120.0, help="HTTP timeout, seconds")
    ingest.add_argument("--no-progress", action="store_true")
    ingest.set_defaults(func=cmd_ingest)
