"""`panoloc eval run --api URL`: the same evaluation through a running panoloc service.

The panoramas are uploaded (``POST /panoramas``; an image already there returns its id), the
tool waits until every one is ``ready``, then sends each query (``POST /query`` with its FOV
when known). One row: the service's own pipeline, whatever its settings are.

A query's ``exclude_file`` panoramas stay in the service (it has one database for all
queries); they are filtered out of that query's answer instead: a result whose best
panorama is left out is dropped, and so is a left-out member of a merged position. Run the
service with ``PANOLOC_POSITION_MERGE_M=0`` for such a set, or a left-out capture merged
with a neighbour within the merge distance still lifts that position.
"""

from __future__ import annotations

import logging
import time

import httpx
from tqdm import tqdm

from app.client import connect, error_detail, upload_panorama, wait_until_settled
from app.eval.dataset import Dataset
from app.eval.report import QueryOutcome
from app.exceptions import ServiceUnavailableError

logger = logging.getLogger(__name__)

READY_TIMEOUT_S = 3600.0


def _check(resp: httpx.Response, what: str) -> dict:
    if resp.status_code >= 400:
        raise ServiceUnavailableError(
            f"{what} failed with HTTP {resp.status_code}: {error_detail(resp)}"
        )
    return resp.json()


def evaluate_via_api(api_url: str, ds: Dataset, api_key: str | None, max_n: int,
                     progress: bool = True) -> tuple[list[QueryOutcome], float, str]:
    """-> (outcomes per query, seconds per panorama from upload to ready, row name)."""
    with connect(api_url, api_key, timeout_s=120) as client:
        t0 = time.perf_counter()
        id_to_index: dict[str, int] = {}
        for i, p in enumerate(tqdm(ds.panoramas, desc="uploading", unit="pano", disable=not progress)):
            fields = {"lat": p.lat, "lon": p.lon, "heading_deg": p.heading_deg,
                      "captured_at": p.captured_at}
            body = _check(upload_panorama(client, p.path, fields), f"uploading {p.path.name}")
            id_to_index[str(body["id"])] = i
        # The upload time counts against the same limit.
        timeout_s = READY_TIMEOUT_S - (time.perf_counter() - t0)
        outcomes = wait_until_settled(client, id_to_index, timeout_s, poll_s=0.5)
        for pid, outcome in outcomes.items():
            if outcome.status == "failed":
                logger.warning("panorama %s failed: %s", pid, outcome.error)
            elif outcome.status == "deleted":
                raise ServiceUnavailableError(f"panorama {pid} was deleted while waiting for it")
        pending = [pid for pid, outcome in outcomes.items() if outcome.status == "pending"]
        if pending:
            raise ServiceUnavailableError(f"{len(pending)} panoramas not ready after "
                                          f"{READY_TIMEOUT_S:.0f} s")
        extract_s = (time.perf_counter() - t0) / len(ds.panoramas)
        time.sleep(2.0)  # the API refreshes its index from the DB within ~1 s

        outcomes, model = [], "api"
        excluded = ds.excluded_indices()
        for q, exclude in zip(tqdm(ds.queries, desc="querying", unit="query",
                                   disable=not progress), excluded):
            data = {"top_n": min(max_n + len(exclude), 100)}
            if q.fov_deg is not None:
                data["fov_deg"] = q.fov_deg
            t = time.perf_counter()
            body = _check(client.post("/query", files={"image": (q.path.name, q.path.read_bytes())},
                                      data=data), f"query {q.path.name}")
            ms = 1e3 * (time.perf_counter() - t)
            model = body.get("model", model)
            ranked = []
            kept = [r for r in body["results"]
                    if id_to_index.get(str(r["panorama_id"])) not in exclude]
            for r in kept:
                members = [r["panorama_id"], *r.get("member_panorama_ids", [])]
                for m in members:
                    idx = id_to_index.get(str(m))
                    if idx is not None and idx not in ranked and idx not in exclude:
                        ranked.append(idx)
                        break
            heading = kept[0]["heading_deg"] if kept else None
            records = [{"panorama": id_to_index[str(r["panorama_id"])], "score": r["score"],
                        "confidence": r.get("confidence"), "heading_margin": r.get("heading_margin")}
                       for r in kept if str(r["panorama_id"]) in id_to_index]
            outcomes.append(QueryOutcome(ranked, heading, ms, records))
    return outcomes, extract_s, f"service at {api_url} ({model})"
