"""Index maintenance: ``panoloc reindex`` rebuilds the FAISS snapshot from the stored
descriptors (the descriptors are the source of truth; the index is derived from them)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine, select

from app.core.config import Settings
from app import jobs
from app.core.db import get_engine, run_migrations, session_scope
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore

logger = logging.getLogger(__name__)


def requeue_stale(engine: Engine, descriptors: DescriptorStore, fingerprint_hash: str) -> int:
    """Queue again every ready panorama whose descriptors were made by another model (not
    ``fingerprint_hash``) or whose descriptor file is missing; returns how many. Until a
    worker has re-extracted them they are not searchable."""
    requeued = 0
    with session_scope(engine) as session:
        rows = session.scalars(
            select(Panorama).where(Panorama.status == PanoramaStatus.READY.value)
        ).all()
        for row in rows:
            if row.model_fingerprint != fingerprint_hash or not descriptors.exists(row.id):
                row.status = PanoramaStatus.QUEUED.value
                row.attempts = 0
                row.error = None
                requeued += 1
    return requeued


def requeue_failed(engine: Engine) -> int:
    """Queue every failed panorama again, as new (their attempts reset); returns how many.
    Re-extraction is the moment to retry them: the model or the code may have changed, and
    those that failed for a cause fixed since (a full disk, before storage errors were
    retried) then succeed; a bad image fails again with its reason."""
    with session_scope(engine) as session:
        return jobs.requeue_where(session, Panorama.status == PanoramaStatus.FAILED.value)


def reindex(settings: Settings, fingerprint_hash: str, engine: Engine | None = None,
            re_extract: bool = False,
            process_queue: Callable[[], int] | None = None) -> dict[str, Any]:
    """Rebuild the index of the model ``fingerprint_hash`` from the stored descriptors and
    write its snapshot; returns counts for the operator.

    With ``re_extract`` first re-queue the stale and the failed panoramas (`requeue_stale`,
    `requeue_failed`) and run ``process_queue`` (a worker's ``run_until_empty``: returns how
    many it processed), so the new index holds them.
    """
    engine = engine or get_engine(settings)
    run_migrations(settings, engine)
    requeued = requeued_failed = processed = 0
    if re_extract:
        requeued = requeue_stale(engine, DescriptorStore(settings), fingerprint_hash)
        requeued_failed = requeue_failed(engine)
        if process_queue is not None:
            processed = process_queue()
    index = PanoramaIndex(settings, fingerprint_hash)
    index.rebuild(engine)
    index.snapshot()
    summary = {
        "requeued": requeued,
        "requeued_failed": requeued_failed,
        "processed": processed,
        "panoramas": index.n_panoramas,
        "vectors": len(index),
    }
    logger.info("reindex done: %s", summary)
    return summary
