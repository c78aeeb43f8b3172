"""An HTTP client of a running panoloc service: upload panoramas with their metadata, then wait
until each is ready or failed. ``panoloc ingest --wait`` and ``panoloc eval run --api`` use it."""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import httpx

from app.exceptions import ServiceUnavailableError

#: The most ids one ``GET /panoramas?id=...`` may name (the service's page size limit).
IDS_PER_LISTING = 500


def connect(api_url: str, api_key: str | None = None, timeout_s: float = 120.0) -> httpx.Client:
    """A client of the service at ``api_url`` (sending ``X-API-Key`` when a key is given)."""
    headers = {"X-API-Key": api_key} if api_key else {}
    return httpx.Client(base_url=api_url.rstrip("/"), headers=headers, timeout=timeout_s)


def error_detail(response: httpx.Response) -> str:
    """The service's ``detail`` of an error response (else the start of its body)."""
    try:
        return str(response.json().get("detail", response.text))
    except ValueError:
        return response.text[:500]


def describe_http_error(exc: httpx.HTTPError) -> str:
    """A failed request in words, naming the URL that was tried (``[Errno 111] Connection
    refused`` alone does not say which service was meant)."""
    try:
        url = str(exc.request.url)
    except RuntimeError:  # an error raised before any request was made
        return str(exc) or type(exc).__name__
    reason = str(exc) or type(exc).__name__
    if isinstance(exc, httpx.ConnectError):
        return f"cannot connect to {url}: {reason}"
    if isinstance(exc, httpx.TimeoutException):
        return f"no answer from {url} in time ({type(exc).__name__})"
    return f"{url}: {reason}"


def upload_panorama(client: httpx.Client, path: Path, fields: Mapping[str, object]) -> httpx.Response:
    """``POST /panoramas`` with the image at ``path`` and its metadata (``lat``, ``lon``,
    ``heading_deg``, ...; a field that is None or ``""`` is left out). The response as it came:
    202 for a new panorama, 200 for an image the service already holds, else an error."""
    data = {k: v for k, v in fields.items() if v is not None and v != ""}
    with open(path, "rb") as fh:
        return client.post("/panoramas", data=data, files={"image": (path.name, fh)})


@dataclass(frozen=True)
class PanoramaOutcome:
    #: ``ready`` or ``failed`` (settled), ``deleted`` (404), ``pending`` (timed out).
    status: str
    #: The service's reason for a failure.
    error: str | None = None
    #: The SHA-256 of the image the service holds under this id (when listed).
    sha256: str | None = None


def _statuses(client: httpx.Client, ids: list[int]) -> dict[int, dict]:
    """``GET /panoramas?id=..`` for up to `IDS_PER_LISTING` ids -> the listed ones by id."""
    response = client.get("/panoramas", params={"id": ids, "limit": len(ids)})
    if response.status_code >= 400:
        raise ServiceUnavailableError(
            f"listing panoramas failed with HTTP {response.status_code}: {error_detail(response)}"
        )
    return {int(item["id"]): item for item in response.json()["items"]}


def wait_until_settled(
    client: httpx.Client,
    panorama_ids: Iterable[Hashable],
    timeout_s: float,
    poll_s: float = 1.0,
    on_progress: Callable[[Mapping[Hashable, PanoramaOutcome]], None] | None = None,
) -> dict[Hashable, PanoramaOutcome]:
    """Every ``poll_s``, one listing request (``GET /panoramas?id=...``, per 500 ids) for the
    panoramas not settled yet, until each is ready, failed or gone, or ``timeout_s`` has
    passed; returns the outcome per id (the ids as given: ints or their strings).
    ``on_progress(outcomes so far)`` is called after each poll. An HTTP error of the service
    raises ServiceUnavailableError."""
    keys = {int(key): key for key in dict.fromkeys(panorama_ids)}  # type: ignore[call-overload]
    pending = sorted(keys)
    outcomes: dict[Hashable, PanoramaOutcome] = {}
    deadline = time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline:
        still = []
        for start in range(0, len(pending), IDS_PER_LISTING):
            chunk = pending[start:start + IDS_PER_LISTING]
            listed = _statuses(client, chunk)
            for pid in chunk:
                item = listed.get(pid)
                if item is None:
                    outcomes[keys[pid]] = PanoramaOutcome("deleted")
                elif item.get("status") in ("ready", "failed"):
                    outcomes[keys[pid]] = PanoramaOutcome(item["status"], item.get("error"),
                                                          item.get("sha256"))
                else:
                    still.append(pid)
        pending = still
        if on_progress is not None:
            on_progress(outcomes)
        if pending:
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))
    outcomes.update({keys[pid]: PanoramaOutcome("pending") for pid in pending})
    return outcomes
