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
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._dirty_since: float | None = None
        self._lock = threading.Lock()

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

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.refresh_now()
                self.snapshot_if_due()
            except Exception:
                logger.exception("index refresh failed; retrying in %.1f s", self.interval_s)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="panoloc-index-refresh",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.snapshot_if_due(force=True)
