"""`IndexRefresher`: the API's background thread that keeps the index in step with the DB.

Every ``interval_s`` it runs `PanoramaIndex.sync` (new ``ready`` panoramas become searchable;
panoramas deleted by another process disappear) and writes a snapshot once the index has been
unchanged for ``snapshot_debounce_s`` after a change, and a last one at stop.
"""

from __future__ import annotations

import logging
import threading
import time

from sqlalchemy import Engine

from app.core.periodic import PeriodicThread
from app.index.facade import PanoramaIndex

logger = logging.getLogger(__name__)


class IndexRefresher:
    """A daemon thread: ``index.sync(engine)`` every ``interval_s``; a snapshot once the index
    has been unchanged for ``snapshot_debounce_s`` after a change, and at stop."""

    def __init__(self, index: PanoramaIndex, engine: Engine, interval_s: float,
                 snapshot_debounce_s: float = 5.0):
        self.index = index
        self.engine = engine
        self.interval_s = interval_s
        self.snapshot_debounce_s = snapshot_debounce_s
        self._dirty_since: float | None = None
        self._lock = threading.Lock()
        self._thread = PeriodicThread("panoloc-index-refresh", interval_s, self._step,
                                      what="index refresh", logger=logger)

    def refresh_now(self) -> bool:
        """One sync pass (also called by tests and after DELETE); True when it changed."""
        with self._lock:
            changed = bool(self.index.sync(self.engine))
            if changed and self._dirty_since is None:
                self._dirty_since = time.monotonic()
            return changed

    def mark_dirty(self) -> None:
        with self._lock:
            if self._dirty_since is None:
                self._dirty_since = time.monotonic()

    def snapshot_if_due(self, force: bool = False) -> None:
        with self._lock:
            if self._dirty_since is None:
                return
            if not force and time.monotonic() - self._dirty_since < self.snapshot_debounce_s:
                return
            self._dirty_since = None
        try:
            self.index.snapshot()
        except Exception:
            logger.exception("writing the index snapshot failed (the index will be rebuilt "
                             "from the descriptors at next start if needed)")

    def _step(self) -> None:
        self.refresh_now()
        self.snapshot_if_due()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._thread.stop()
        self.snapshot_if_due(force=True)
