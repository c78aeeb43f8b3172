"""The ingestion job queue: the ``panoramas`` table is the queue, a row's status its state.

queued -> processing (claimed, leased) -> ready | failed, or back to queued for a retry. The
worker process (`workers.ingest`) is the only consumer; this module holds its SQL, so the rules
below are written once:

- Claiming is atomic: PostgreSQL ``SELECT ... FOR UPDATE SKIP LOCKED`` then ``UPDATE``; SQLite
  one guarded ``UPDATE ... RETURNING`` (SQLite lets one writer at a time in, so the guard is
  re-checked by whoever wins). A claim takes a lease (``lease_owner``, ``lease_expires_at``)
  that the worker renews while the job runs, and counts one more attempt.
- A job whose worker died (its lease expired) is claimed again by another worker, unless it
  has used up ``max_attempts``: then it is failed instead of being claimed forever.
- Every state change after the claim is guarded by ``lease_owner = me``: a worker that lost
  its lease cannot overwrite the result of the one that took over.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import socket
import uuid
from typing import Any

from sqlalchemy import Connection, Engine, and_, or_, select, update
from sqlalchemy.orm import Session

from app.models import Panorama, PanoramaStatus, utcnow

logger = logging.getLogger(__name__)

_table = Panorama.__table__


def default_worker_id() -> str:
    """``host:pid:random``: unique per worker process, readable in ``lease_owner``."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def requeued_values(error: str | None = None) -> dict[str, Any]:
    """The columns of a panorama put back in the queue as if new (no attempt used, no lease):
    what every requeue writes (a retry, a re-upload of a failed image, the reconcile, a
    re-extraction)."""
    return dict(status=PanoramaStatus.QUEUED.value, attempts=0, error=error, lease_owner=None,
                lease_expires_at=None, updated_at=utcnow())


def requeue_where(conn: Connection | Session, *conditions: Any, error: str | None = None) -> int:
    """Requeue (`requeued_values`) every panorama matching ``conditions`` in ONE guarded
    ``UPDATE`` (e.g. ``Panorama.status == "failed"``, so a concurrent change is never
    overwritten); returns how many. The caller commits."""
    result = conn.execute(update(_table).where(*conditions).values(**requeued_values(error)))
    return int(result.rowcount or 0)


def _claimable(now: dt.datetime):
    return or_(
        Panorama.status == PanoramaStatus.QUEUED.value,
        and_(Panorama.status == PanoramaStatus.PROCESSING.value, Panorama.lease_expires_at < now),
    )


class JobQueue:
    """The queue as seen by one worker (``worker_id`` owns the leases it takes)."""

    def __init__(self, engine: Engine, worker_id: str, lease_s: float, max_attempts: int):
        self.engine = engine
        self.worker_id = worker_id
        self.lease_s = lease_s
        self.max_attempts = max_attempts

    def _lease_until(self) -> dt.datetime:
        return utcnow() + dt.timedelta(seconds=self.lease_s)

    def fail_exhausted_stale(self, now: dt.datetime) -> None:
        """Jobs whose worker died on every allowed attempt (e.g. an image that crashes the
        process) are failed instead of being claimed forever."""
        with self.engine.begin() as conn:
            result = conn.execute(
                update(_table)
                .where(
                    Panorama.status == PanoramaStatus.PROCESSING.value,
                    Panorama.lease_expires_at < now,
                    Panorama.attempts >= self.max_attempts,
                )
                .values(
                    status=PanoramaStatus.FAILED.value,
                    error=f"the worker processing it stopped {self.max_attempts} "
                    "times without finishing (crashed or was killed)",
                    lease_owner=None,
                    lease_expires_at=None,
                    updated_at=now,
                )
            )
            if result.rowcount:
                logger.warning("%d panorama(s) failed after their workers died repeatedly", result.rowcount)

    def claim(self) -> int | None:
        """Atomically take one claimable panorama (queued, or processing with an expired
        lease); returns its id or None."""
        now = utcnow()
        self.fail_exhausted_stale(now)
        values = dict(
            status=PanoramaStatus.PROCESSING.value,
            lease_owner=self.worker_id,
            lease_expires_at=self._lease_until(),
            attempts=Panorama.attempts + 1,
            updated_at=now,
        )
        with self.engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                pid = conn.execute(
                    select(Panorama.id)
                    .where(_claimable(now))
                    .order_by(Panorama.id)
                    .limit(1)
                    .with_for_update(skip_locked=True)
                ).scalar()
                if pid is None:
                    return None
                conn.execute(update(_table).where(Panorama.id == pid).values(**values))
                return int(pid)
            candidate = (
                select(Panorama.id).where(_claimable(now)).order_by(Panorama.id).limit(1)
            ).scalar_subquery()
            pid = conn.execute(
                update(_table)
                .where(Panorama.id == candidate, _claimable(now))
                .values(**values)
                .returning(Panorama.id)
            ).scalar()
            return int(pid) if pid is not None else None

    def _update_while_leased(self, panorama_id: int, **values: Any) -> bool:
        """Apply ``values`` in one transaction only while we still hold the lease; True when
        it applied (a worker that lost its lease can never overwrite its successor)."""
        with self.engine.begin() as conn:
            result = conn.execute(
                update(_table)
                .where(
                    Panorama.id == panorama_id,
                    Panorama.lease_owner == self.worker_id,
                    Panorama.status == PanoramaStatus.PROCESSING.value,
                )
                .values(**values)
            )
            return result.rowcount == 1

    def renew(self, panorama_id: int) -> bool:
        """Extend our lease; False when it is no longer ours."""
        return self._update_while_leased(panorama_id, lease_expires_at=self._lease_until())

    def finish(self, panorama_id: int, **values: Any) -> bool:
        """One guarded transaction: apply ``values`` (the new status and its columns) and
        release the lease, only while we still hold it; False when it was no longer ours."""
        return self._update_while_leased(
            panorama_id, lease_owner=None, lease_expires_at=None, updated_at=utcnow(), **values
        )

    def exists(self, panorama_id: int) -> bool:
        """Whether the panorama's row is still there (False once it was deleted)."""
        with self.engine.connect() as conn:
            return conn.execute(
                select(Panorama.id).where(Panorama.id == panorama_id)
            ).scalar() is not None

    def release_for_retry(self, panorama_id: int, error: str) -> bool:
        """Give our job back to the queue WITHOUT using up an attempt (the claim's count is
        undone), recording ``error``: for failures of the storage (disk full), not of the
        panorama, which must not fail it however long they last. False when the lease was
        no longer ours."""
        return self.finish(panorama_id, **self.retry_values(error))

    @staticmethod
    def retry_values(error: str) -> dict[str, Any]:
        """The `finish` values of `release_for_retry`."""
        return dict(status=PanoramaStatus.QUEUED.value, error=error,
                    attempts=Panorama.attempts - 1)

    def attempts(self, panorama_id: int) -> int:
        """How many times the panorama was claimed (0 when it was deleted)."""
        with self.engine.connect() as conn:
            attempts = conn.execute(
                select(Panorama.attempts).where(Panorama.id == panorama_id)
            ).scalar()
        return int(attempts) if attempts is not None else 0
