"""The ingestion worker: claim queued panoramas, extract their descriptors, mark them ready.

Run it as ``python -m workers.ingest``, ``panoloc worker`` or ``panoloc-worker``; several may
run at once, on one SQLite file or one PostgreSQL database. The queue's SQL (atomic claims,
leases, guarded state changes) is `app.jobs`; this module is its consumer, and
`workers.extraction` what happens between a claim and its result:

- A worker claims up to ``batch_size`` jobs (``PANOLOC_WORKER_BATCH_SIZE``; by default 1 on
  the CPU, 8 on a GPU) and describes them with one CNN call; each job keeps its own lease,
  renewed by a background thread, and its own outcome: a bad panorama fails only its job, and
  a worker that lost a lease drops that result (its successor's stands), so each panorama
  ends ``ready`` once. Descriptor files are keyed by panorama id and replaced atomically.
- Failures are retried (back to ``queued``) until ``Settings.worker_max_attempts`` claims, then
  recorded as ``failed`` with the reason; a bad image (or a stored image gone missing) fails
  at once, since retrying cannot help.
- A failure of the storage itself (disk full, quota, read-only or unreachable data directory:
  a `StorageError` marked ``transient``) is not the panorama's fault: it goes back to
  ``queued`` WITHOUT using up an attempt, and the worker pauses before its next claim
  (``worker_retry_backoff_s``, doubling up to ``worker_retry_backoff_max_s``, reset by a
  success), so a full disk delays the queue instead of failing it. The same holds when the
  DATABASE cannot be written (its disk is full too: `app.core.db.is_storage_failure`),
  whichever write fails (the claim, the descriptor file, the commit of the result): a result
  or a requeue the database refused is kept by the worker and written before its next claim,
  so the panorama's ``error`` says why it waits once the database takes writes again, and a
  storage failure is logged as one warning per pause, never a traceback per poll.
- A panorama deleted while it was being extracted leaves no descriptor file behind: when the
  final update finds the row gone, the worker removes the file it wrote.
- ``PANOLOC_WORKER_THREADS``: torch's and OpenCV's threads in a standalone worker process
  (N workers on C cores: C / N each).
- Each panorama is counted and timed by outcome, and each stage's time summed
  (`IngestMetrics`): in the API's registry for the in-process worker (``panoloc serve
  --with-worker``: its ``/metrics``); a standalone worker serves its own on
  ``PANOLOC_WORKER_METRICS_PORT`` when that is set.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from sqlalchemy import Engine

from app.core.config import Settings
from app.core.db import get_engine, is_storage_failure
from app.jobs import JobQueue, default_worker_id
from app.models import PanoramaStatus
from app.storage import DescriptorStore, ImageStore
from workers.extraction import (
    Extracted,
    LeaseKeeper,
    LeaseLost,
    StageTimes,
    describe_claimed,
    local_features_pool,
)
from workers.failures import PERMANENT_ERRORS, describe_failure, is_transient

if TYPE_CHECKING:  # types only: the model loads torch, lazily (`Worker.model`)
    from app.services.metrics import IngestMetrics
    from app.services.model import VisionModel

logger = logging.getLogger(__name__)

class Worker:
    """One ingestion worker. ``run_once`` claims and processes at most `batch_size`
    panoramas."""

    def __init__(self, settings: Settings, worker_id: str | None = None, engine: Engine | None = None,
                 model: VisionModel | None = None, metrics: IngestMetrics | None = None):
        self.settings = settings
        #: `app.services.metrics.IngestMetrics` to record each job in, or None.
        self.metrics = metrics
        self.worker_id = worker_id or default_worker_id()
        self.engine = engine or get_engine(settings)
        self.jobs = JobQueue(self.engine, self.worker_id, settings.worker_lease_s,
                             settings.worker_max_attempts)
        self.images = ImageStore(settings.data_dir)
        self.descriptors = DescriptorStore(settings.data_dir)
        self._model = model
        self._model_lock = threading.Lock()
        #: After a storage failure: no claim before this ``time.monotonic()``.
        self.backoff_until = 0.0
        self._backoff_s = 0.0
        self._storage_failed = False
        #: Outcomes the database refused to record (its storage failed), by panorama id: the
        #: values of `JobQueue.finish`, written before the next claim (`_record_deferred`).
        self.deferred: dict[int, dict] = {}
        #: Seconds per stage over every panorama this worker processed.
        self.stage_times = StageTimes()

    @property
    def batch_size(self) -> int:
        """Panoramas claimed and described together: ``worker_batch_size``, or when that is 0,
        1 on the CPU (a batch is slower there per panorama: +21% at 2, +29% at 4, measured on
        Lite0 with one thread) and 8 on a GPU."""
        size = self.settings.worker_batch_size
        return size or (1 if self.settings.device == "cpu" else 8)

    @property
    def model(self):
        """The `VisionModel`, built on first use (so an idle worker starts fast)."""
        with self._model_lock:
            if self._model is None:
                from app.services.model import VisionModel

                self._model = VisionModel.from_settings(self.settings)
            return self._model

    def claim(self) -> int | None:
        """Take one claimable panorama (see `JobQueue.claim`); its id or None."""
        return self.jobs.claim()

    def renew_lease(self, panorama_id: int) -> bool:
        """Extend our lease; False when it is no longer ours."""
        return self.jobs.renew(panorama_id)

    # --- processing ----------------------------------------------------------------------
    def _extract_batch(self, ids: list[int], leases: LeaseKeeper,
                       outcomes: dict[int, str]) -> dict[int, Extracted]:
        """`describe_claimed`; a job that failed there gets its outcome in ``outcomes``."""
        extracted = {}
        for pid, result in describe_claimed(self.engine, self.images, self.model, ids, self.settings,
                                            self.stage_times, local_features_pool()).items():
            if isinstance(result, Exception):
                outcomes[pid] = self._outcome_of_failure(pid, result, leases)
            else:
                extracted[pid] = result
        return extracted

    def process(self, panorama_id: int) -> str:
        """Process a claimed panorama; returns its new status (or ``"lost"``)."""
        return self.process_batch([panorama_id])[panorama_id]

    def process_batch(self, panorama_ids: list[int]) -> dict[int, str]:
        """Process claimed panoramas together (one CNN call); returns each one's new status
        (or ``"lost"``). Each job keeps its own outcome: a failure fails only its job."""
        outcomes: dict[int, str] = {}
        self._storage_failed = False
        renew_every_s = max(0.05, self.settings.worker_lease_s / 3)
        with LeaseKeeper(self.jobs, panorama_ids, renew_every_s) as leases:
            for pid, extracted in self._extract_batch(panorama_ids, leases, outcomes).items():
                try:
                    with self.stage_times.timed("write"):
                        outcomes[pid] = self._store(pid, extracted, leases)
                except Exception as exc:
                    outcomes[pid] = self._outcome_of_failure(pid, exc, leases)
        self.stage_times.panoramas += len(panorama_ids)
        if self._storage_failed:
            self._back_off()
        elif PanoramaStatus.READY.value in outcomes.values():
            self._backoff_s = 0.0
        return {pid: outcomes[pid] for pid in panorama_ids}

    def _outcome_of_failure(self, panorama_id: int, exc: Exception, leases: LeaseKeeper) -> str:
        leases.release(panorama_id)
        if isinstance(exc, LeaseLost):
            logger.warning("%s; leaving it to its new owner", exc)
            return "lost"
        return self._record_failure(panorama_id, exc)

    def _store(self, panorama_id: int, extracted: Extracted, leases: LeaseKeeper) -> str:
        """Write the descriptor file, then mark the job ready (guarded by our lease)."""
        if leases.lost(panorama_id):
            raise LeaseLost(f"lease on panorama {panorama_id} lost during extraction")
        model = self.model
        descriptor_path = self.descriptors.save(panorama_id, extracted.features, model.fingerprint,
                                                extracted.local)
        leases.release(panorama_id)
        if self.jobs.finish(
            panorama_id,
            status=PanoramaStatus.READY.value,
            error=None,
            descriptor_path=descriptor_path,
            model_fingerprint=model.fingerprint_hash,
        ):
            logger.info("panorama %d ready", panorama_id)
            return PanoramaStatus.READY.value
        if not self.jobs.exists(panorama_id):
            # Deleted while we extracted: the DELETE removed the files it saw, not the one we
            # wrote after it. (A panorama id is never reused, so the file is ours alone.)
            self.descriptors.delete(panorama_id)
            logger.info("panorama %d was deleted during extraction; result dropped", panorama_id)
            return "lost"
        # Another worker re-claimed it after our lease expired; its result stands. The file we
        # wrote has the same name and content kind, so nothing is left over.
        logger.warning("panorama %d: lease lost before marking it ready", panorama_id)
        return "lost"

    def _record_failure(self, panorama_id: int, exc: Exception) -> str:
        message = describe_failure(exc)
        if is_transient(exc):
            return self._retry_later(panorama_id, message)
        attempts = self.jobs.attempts(panorama_id)
        permanent = isinstance(exc, PERMANENT_ERRORS)
        if permanent or attempts >= self.settings.worker_max_attempts:
            status = PanoramaStatus.FAILED.value
            if not permanent:
                message = f"failed {attempts} times; last error: {message}"
        else:
            status = PanoramaStatus.QUEUED.value
        if permanent:
            logger.warning("panorama %d failed: %s", panorama_id, message)
        else:
            logger.error("panorama %d attempt %d failed: %s", panorama_id, attempts, message,
                         exc_info=exc)
        if not self._finish_or_defer(panorama_id, status=status, error=message[:4000]):
            logger.warning("panorama %d: lease lost before recording the failure", panorama_id)
            return "lost"
        return status

    def _finish_or_defer(self, panorama_id: int, **values) -> bool:
        """`JobQueue.finish`; when the database's storage refuses the commit, the values are
        kept in `deferred` (written before the next claim) and the worker backs off. False
        when the lease was no longer ours."""
        try:
            return self.jobs.finish(panorama_id, **values)
        except Exception as exc:
            if not is_storage_failure(exc):
                raise
            self._storage_failed = True
            self.deferred[panorama_id] = values
            logger.warning("panorama %d: %s; its outcome is written once the database takes "
                           "writes again", panorama_id, describe_failure(exc))
            return True

    def _record_deferred(self) -> bool:
        """Write the outcomes the database refused earlier (`deferred`); False when it still
        refuses (the worker backs off again, claiming nothing)."""
        for panorama_id, values in list(self.deferred.items()):
            try:
                recorded = self.jobs.finish(panorama_id, **values)
            except Exception as exc:
                if not is_transient(exc):
                    raise
                logger.warning("%d outcome(s) still not written: %s", len(self.deferred),
                               describe_failure(exc))
                return False
            del self.deferred[panorama_id]
            if not recorded:
                logger.warning("panorama %d: lease lost before its outcome was written",
                               panorama_id)
        return True

    def _retry_later(self, panorama_id: int, message: str) -> str:
        """A storage failure: requeue without using an attempt; the worker then backs off
        (`_back_off`, module docstring)."""
        self._storage_failed = True
        logger.warning("panorama %d: storage failed (%s); requeued", panorama_id, message)
        error = f"waiting to retry after a storage error: {message}"[:4000]
        if not self._finish_or_defer(panorama_id, **self.jobs.retry_values(error)):
            logger.warning("panorama %d: lease lost before requeueing it", panorama_id)
            return "lost"
        return PanoramaStatus.QUEUED.value

    def _back_off(self, reason: str | None = None) -> None:
        """No claim for a while after a storage failure (doubling, module docstring)."""
        s = self.settings
        self._backoff_s = min(s.worker_retry_backoff_max_s,
                              max(s.worker_retry_backoff_s, 2 * self._backoff_s))
        self.backoff_until = time.monotonic() + self._backoff_s
        logger.warning("worker %s pauses %.1f s after a storage error%s", self.worker_id,
                       self._backoff_s, f" ({reason})" if reason else "")

    # --- loops ---------------------------------------------------------------------------
    def run_once(self) -> bool:
        """Claim up to `batch_size` panoramas and process them; False when there was nothing
        to do, or while backing off after a storage failure (nothing is claimed then). A
        storage failure outside a job (the claim's own commit) backs off too."""
        try:
            return self._run_batch() > 0
        except Exception as exc:
            if not is_transient(exc):
                raise
            self._back_off(describe_failure(exc))
            return False

    def _run_batch(self) -> int:
        """`run_once`; returns how many panoramas it processed."""
        if time.monotonic() < self.backoff_until:
            return 0
        if self.deferred and not self._record_deferred():
            self._back_off()
            return 0
        ids = []
        while len(ids) < self.batch_size and (pid := self.claim()) is not None:
            logger.info("worker %s claimed panorama %d", self.worker_id, pid)
            ids.append(pid)
        if not ids:
            return 0
        times = self.stage_times
        started, before = time.monotonic(), (dict(times.seconds), dict(times.cpu_seconds))
        statuses = self.process_batch(ids)
        logger.info("%d panorama(s) in %.2f s", len(ids), time.monotonic() - started)
        if self.metrics is not None:
            elapsed_s = time.monotonic() - started
            for status in statuses.values():  # each job waited for the whole batch
                self.metrics.observe("retry" if status == PanoramaStatus.QUEUED.value else status,
                                     elapsed_s)
            self.metrics.observe_stages(*({k: v - old.get(k, 0.0) for k, v in new.items()}
                                          for new, old in zip((times.seconds, times.cpu_seconds), before)))
        return len(ids)

    def run_until_empty(self) -> int:
        """Process until no panorama is claimable; returns how many were processed."""
        n = 0
        while done := self._run_batch():
            n += done
        return n

    def run_forever(self, stop_event: threading.Event) -> None:
        """Process jobs until ``stop_event`` is set; polls every ``worker_poll_s`` when idle.
        A DB outage is logged and retried, never fatal."""
        logger.info("worker %s started", self.worker_id)
        while not stop_event.is_set():
            try:
                worked = self.run_once()
            except Exception:
                logger.exception("worker %s: unexpected error, retrying", self.worker_id)
                worked = False
            if not worked:
                pause_s = max(self.settings.worker_poll_s, self.backoff_until - time.monotonic())
                stop_event.wait(pause_s)
        logger.info("worker %s stopped", self.worker_id)


def main(argv: list[str] | None = None, make_worker: Callable[..., Worker] | None = None) -> int:
    """``panoloc-worker`` (`workers.cli.main`); ``make_worker(settings, worker_id=...)``
    builds the worker (default `Worker`)."""
    from workers.cli import main as cli_main

    return cli_main(argv, make_worker or Worker)


if __name__ == "__main__":
    raise SystemExit(main())
