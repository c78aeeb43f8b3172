"""An HTTP client of a running panoloc service: upload panoramas with their metadata, then wait
until each is ready or failed. ``panoloc ingest --wait`` and ``panoloc eval run --api`` use it."""

from __future__ import annotations

import time
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import httpx

from app.exceptions import ServiceUnavailableError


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


def wait_until_settled(client: httpx.Client, panorama_ids: Iterable[Hashable], timeout_s: float,
                       poll_s: float = 1.0) -> dict[Hashable, PanoramaOutcome]:
    """Poll ``GET /panoramas/{id}`` every ``poll_s`` until each panorama is ready, failed or
    gone, or ``timeout_s`` has passed; returns the outcome per id. Any other answer of the
    service (an HTTP error) raises ServiceUnavailableError."""
    pending = list(dict.fromkeys(panorama_ids))
    outcomes: dict[Hashable, PanoramaOutcome] = {}
    deadline = time.monotonic() + timeout_s
    while pending and time.monotonic() < deadline:
        for pid in list(pending):
            response = client.get(f"/panoramas/{pid}")
            if response.status_code == 404:
                outcomes[pid] = PanoramaOutcome("deleted")
            elif response.status_code >= 400:
                raise ServiceUnavailableError(
                    f"panorama {pid} status failed with HTTP {response.status_code}: "
                    f"{error_detail(response)}"
                )
            else:
                body = response.json()
                if body.get("status") not in ("ready", "failed"):
                    continue
                outcomes[pid] = PanoramaOutcome(body["status"], body.get("error"))
            pending.remove(pid)
        if pending:
            time.sleep(poll_s)
    outcomes.update({pid: PanoramaOutcome("pending") for pid in pending})
    return outcomes
