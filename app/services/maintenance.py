"""Index maintenance: ``panoloc reindex`` rebuilds the FAISS snapshot from the stored
descriptors (the descriptors are the source of truth; the index is derived from them), and
with ``--re-extract`` first brings stale descriptors up to date: another model's are
re-extracted (queued again), missing or stale local features are added in place
(`backfill_local_features`: the panorama stays searchable meanwhile), and descriptor files of
an older format are re-encoded in the current one (`upgrade_descriptor_formats`, no CNN run)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
from sqlalchemy import Engine, select

from app import jobs
from app.core.config import Settings
from app.core.db import get_engine, run_migrations, session_scope
from app.exceptions import PanolocError
from app.index import PanoramaIndex
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore, ImageStore
from app.vision.local.features import PanoramaLocalFeatures

logger = logging.getLogger(__name__)


def requeue_stale(engine: Engine, descriptors: DescriptorStore, fingerprint_hash: str) -> int:
    """Queue again every ready panorama whose descriptors were made by another model (not
    ``fingerprint_hash``) or whose descriptor file is missing; returns how many. Until a
    worker has re-extracted them they are not searchable. One guarded requeue
    (`app.jobs.requeue_where`): a row that stopped being ready meanwhile is left alone."""
    with session_scope(engine) as session:
        rows = session.execute(
            select(Panorama.id, Panorama.model_fingerprint)
            .where(Panorama.status == PanoramaStatus.READY.value)
        ).all()
        stale = [pid for pid, fp in rows if fp != fingerprint_hash or not descriptors.exists(pid)]
        # In chunks: a model change makes every panorama stale, and SQLite binds at most
        # 32766 parameters per statement.
        return sum(
            jobs.requeue_where(session, Panorama.id.in_(stale[i:i + 500]),
                               Panorama.status == PanoramaStatus.READY.value)
            for i in range(0, len(stale), 500)
        )


def requeue_failed(engine: Engine) -> int:
    """Queue every failed panorama again, as new (their attempts reset); returns how many.
    Re-extraction is the moment to retry them: the model or the code may have changed, and
    those that failed for a cause fixed since (a full disk, before storage errors were
    retried) then succeed; a bad image fails again with its reason."""
    with session_scope(engine) as session:
        return jobs.requeue_where(session, Panorama.status == PanoramaStatus.FAILED.value)


def backfill_local_features(
    settings: Settings, engine: Engine, fingerprint_hash: str,
    extract_local: Callable[[np.ndarray], PanoramaLocalFeatures],
) -> tuple[int, int]:
    """Add current local features to every ready panorama of the model ``fingerprint_hash``
    whose descriptor file lacks them (ingested while geometric verification was off or before
    it existed) or holds ones of another `LocalFeatureConfig`. ``extract_local``: the vision
    model's ``extract_panorama_local``. The file is rewritten atomically in place; the panorama
    stays ready and searchable. Returns ``(added, failed)``; failures are logged, not fatal.

    A running API holds recently read descriptors in memory: restart it to verify against the
    backfilled ones at once (otherwise they are read as its cache turns over).
    """
    from app.vision.imageio import decode_image

    store, images = DescriptorStore(settings.data_dir), ImageStore(settings.data_dir)
    with session_scope(engine) as session:
        rows = session.execute(
            select(Panorama.id, Panorama.image_path).where(
                Panorama.status == PanoramaStatus.READY.value,
                Panorama.model_fingerprint == fingerprint_hash,
            )
        ).all()
    added = failed = 0
    for pid, image_path in rows:
        if not store.exists(pid) or store.has_current_local_features(pid):
            continue
        try:
            rgb = decode_image(images.read_bytes(image_path), settings.max_panorama_pixels).rgb
            store.add_local_features(pid, extract_local(rgb))
            added += 1
        except (OSError, PanolocError) as exc:  # image gone, file unreadable: skip this one
            logger.warning("panorama %d: local features not added: %s", pid,
                           getattr(exc, "message", exc))
            failed += 1
    return added, failed


def upgrade_descriptor_formats(settings: Settings, engine: Engine,
                               fingerprint_hash: str) -> tuple[int, int]:
    """Re-encode in the current format the descriptor file of every ready panorama of the
    model ``fingerprint_hash`` that is in an older one (`DescriptorStore.upgrade_format`;
    format 1 -> 2 takes a file from ~740 KB to ~236 KB). Returns ``(upgraded, failed)``;
    failures are logged, not fatal: such a file stays as it was, still readable."""
    store = DescriptorStore(settings.data_dir)
    with session_scope(engine) as session:
        ids = session.scalars(select(Panorama.id).where(
            Panorama.status == PanoramaStatus.READY.value,
            Panorama.model_fingerprint == fingerprint_hash,
        )).all()
    upgraded = failed = 0
    for pid in ids:
        try:
            upgraded += store.upgrade_format(pid)
        except PanolocError as exc:
            logger.warning("panorama %d: descriptor file not upgraded: %s", pid, exc.message)
            failed += 1
    return upgraded, failed


def reindex(settings: Settings, fingerprint_hash: str, engine: Engine | None = None,
            re_extract: bool = False,
            process_queue: Callable[[], int] | None = None,
            extract_local: Callable[[np.ndarray], PanoramaLocalFeatures] | None = None,
            ) -> dict[str, Any]:
    """Rebuild the index of the model ``fingerprint_hash`` from the stored descriptors and
    write its snapshot; returns counts for the operator.

    With ``re_extract`` first re-queue the stale and the failed panoramas (`requeue_stale`,
    `requeue_failed`) and run ``process_queue`` (a worker's ``run_until_empty``: returns how
    many it processed), so the new index holds them; then, with ``extract_local`` (given while
    geometric verification is on), `backfill_local_features`; then
    `upgrade_descriptor_formats`.
    """
    engine = engine or get_engine(settings)
    run_migrations(settings, engine)
    requeued = requeued_failed = processed = local_added = local_failed = 0
    upgraded = upgrade_failed = 0
    if re_extract:
        requeued = requeue_stale(engine, DescriptorStore(settings.data_dir), fingerprint_hash)
        requeued_failed = requeue_failed(engine)
        if process_queue is not None:
            processed = process_queue()
        if extract_local is not None:
            local_added, local_failed = backfill_local_features(
                settings, engine, fingerprint_hash, extract_local)
        upgraded, upgrade_failed = upgrade_descriptor_formats(settings, engine, fingerprint_hash)
    index = PanoramaIndex(settings, fingerprint_hash)
    index.rebuild(engine)
    index.snapshot()
    summary = {
        "requeued": requeued,
        "requeued_failed": requeued_failed,
        "processed": processed,
        "local_features_added": local_added,
        "local_features_failed": local_failed,
        "descriptors_upgraded": upgraded,
        "descriptors_upgrade_failed": upgrade_failed,
        "panoramas": index.n_panoramas,
        "vectors": len(index),
    }
    logger.info("reindex done: %s", summary)
    return summary
