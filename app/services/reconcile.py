"""The reconcile: make the data directory agree with the DB again, after whatever a crash or
a race left behind. The API runs it at start and every ``reconcile_interval_s``
(`Reconciler`, a daemon thread); it is idempotent, so several API processes may all run it.

What it fixes (the DB is the truth for what exists; files follow it):

- ``descriptors/<id>.npz`` without a row: a panorama deleted while a worker was extracting it
  (the worker removes its file itself when it notices; a worker killed in between cannot).
  No grace period is needed: a descriptor file is only written for a row that exists, ids are
  never reused, and the files are listed BEFORE the DB is read.
- ``images/..`` without a row: left by a delete whose file removal failed, or a crash between
  storing an upload and committing its row. Only files older than ``orphan_grace_s`` are
  removed, which spares an upload whose row is about to be committed (`ImageStore.adopt`
  makes a re-used file young again).
- ``tmp/`` files older than ``orphan_grace_s``: an upload staged by a process killed before it
  finished (``upload-*.part``), an atomic write interrupted the same way. Live uploads write
  their file continuously, so its modification time stays young.
- ``ready`` rows whose descriptor file is missing: requeued, so a worker extracts them again
  (until then they are not searchable, as they could not be anyway).

A safety valve: when more than half of the descriptor or image files (and more than
`MASS_DELETE_MIN_FILES`) look orphaned, the DB is probably not the one this data directory
belongs to (a wrong ``DATABASE_URL``): nothing is deleted and an error is logged instead.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import Engine, select

from app import jobs
from app.core.config import Settings
from app.core.periodic import PeriodicThread
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore

logger = logging.getLogger(__name__)

#: Orphans beyond half of the files are deleted only when there are at most this many.
MASS_DELETE_MIN_FILES = 10
#: Ids / paths per ``IN (...)`` query.
_CHUNK = 500


@dataclass
class ReconcileReport:
    """What one pass changed (ids and paths relative to the data directory)."""

    descriptors_removed: list[int] = field(default_factory=list)
    images_removed: list[str] = field(default_factory=list)
    tmp_removed: list[str] = field(default_factory=list)
    requeued: list[int] = field(default_factory=list)
    #: Set when the safety valve held back deletions.
    refused: str | None = None

    @property
    def changed(self) -> bool:
        return bool(self.descriptors_removed or self.images_removed or self.tmp_removed
                    or self.requeued)


def _chunks(items: list, size: int = _CHUNK) -> Iterable[list]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def _older_than(path: Path, cutoff: float) -> bool:
    try:
        return path.stat().st_mtime < cutoff
    except OSError:  # gone meanwhile
        return False


def _unlink(path: Path) -> bool:
    try:
        path.unlink()
        return True
    except FileNotFoundError:
        return False
    except OSError as exc:  # read-only, permissions: try again next pass
        logger.warning("reconcile: could not remove %s: %s", path, exc)
        return False


def _too_many(orphans: int, total: int) -> bool:
    return orphans > MASS_DELETE_MIN_FILES and orphans > total / 2


def reconcile(settings: Settings, engine: Engine, *, now: float | None = None) -> ReconcileReport:
    """One pass (see the module docstring); ``now`` is a ``time.time()`` for the grace."""
    data_dir = Path(settings.data_dir)
    cutoff = (time.time() if now is None else now) - settings.orphan_grace_s
    report = ReconcileReport()

    # Temporary files: never referenced by anything once their writer is gone.
    tmp_dir = Path(settings.uploads_tmp_dir)
    if tmp_dir.is_dir():
        for path in sorted(tmp_dir.iterdir()):
            if path.is_file() and _older_than(path, cutoff) and _unlink(path):
                report.tmp_removed.append(str(path.relative_to(data_dir)))

    # Listed BEFORE reading the DB (see the module docstring).
    descriptor_files: dict[int, Path] = {}
    descriptors_dir = Path(settings.descriptors_dir)
    if descriptors_dir.is_dir():
        for path in descriptors_dir.glob("*.npz"):
            if path.stem.isdigit():
                descriptor_files[int(path.stem)] = path
    images_dir = Path(settings.images_dir)
    image_files: dict[str, Path] = {}
    if images_dir.is_dir():
        for path in images_dir.glob("*/*"):
            if path.is_file():
                image_files[path.relative_to(data_dir).as_posix()] = path
    old_images = {rel for rel, path in image_files.items() if _older_than(path, cutoff)}

    with engine.connect() as conn:
        known_ids: set[int] = set()
        for chunk in _chunks(sorted(descriptor_files)):
            known_ids.update(conn.execute(
                select(Panorama.id).where(Panorama.id.in_(chunk))).scalars())
        used_images: set[str] = set()
        for chunk in _chunks(sorted(old_images)):
            used_images.update(conn.execute(
                select(Panorama.image_path).where(Panorama.image_path.in_(chunk))).scalars())
        ready_ids = list(conn.execute(
            select(Panorama.id).where(Panorama.status == PanoramaStatus.READY.value)).scalars())

    orphan_ids = sorted(set(descriptor_files) - known_ids)
    orphan_images = sorted(old_images - used_images)
    if _too_many(len(orphan_ids), len(descriptor_files)) or _too_many(len(orphan_images),
                                                                      len(image_files)):
        report.refused = (
            f"{len(orphan_ids)} of {len(descriptor_files)} descriptor files and "
            f"{len(orphan_images)} of {len(image_files)} images have no row in the database: "
            "is DATABASE_URL the database of this PANOLOC_DATA_DIR? Nothing was deleted; "
            "remove them by hand if they really are orphans"
        )
        logger.error("reconcile: %s", report.refused)
    else:
        for pid in orphan_ids:
            if _unlink(descriptor_files[pid]):
                report.descriptors_removed.append(pid)
        for rel in orphan_images:
            if _unlink(image_files[rel]):
                report.images_removed.append(rel)

    store = DescriptorStore(settings.data_dir)
    missing = [pid for pid in ready_ids if not store.exists(pid)]
    if missing:
        with engine.begin() as conn:
            for chunk in _chunks(missing):
                # Guarded: only rows still ready (a concurrent delete or re-extraction wins).
                if jobs.requeue_where(
                    conn, Panorama.id.in_(chunk), Panorama.status == PanoramaStatus.READY.value,
                    error="its descriptor file was missing; extracting it again",
                ):
                    report.requeued.extend(chunk)
    if report.changed:
        logger.warning(
            "reconcile: removed %d orphaned descriptor file(s), %d image(s), %d temporary "
            "file(s); requeued %d ready panorama(s) without descriptors",
            len(report.descriptors_removed), len(report.images_removed),
            len(report.tmp_removed), len(report.requeued),
        )
    return report


class Reconciler:
    """A daemon thread: `reconcile` at start, then every ``interval_s``; errors are logged
    and retried at the next interval, never fatal."""

    def __init__(self, settings: Settings, engine: Engine, interval_s: float):
        self.settings = settings
        self.engine = engine
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self._thread = PeriodicThread("panoloc-reconcile", interval_s, self.run_now,
                                      what="reconcile", run_at_start=True, logger=logger)
        self.last_report: ReconcileReport | None = None

    def run_now(self) -> ReconcileReport:
        with self._lock:
            self.last_report = reconcile(self.settings, self.engine)
            return self.last_report

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.stop()
