"""The API's index refresher: sync on demand or on its timer, snapshot once the index has
been quiet for the debounce time after a change, and at stop."""

from __future__ import annotations

import time

from app.index import PanoramaIndex
from app.services.index_refresher import IndexRefresher
from tests.index.support import FP, make_ready


def test_refresh_syncs_and_snapshots_after_the_debounce_and_at_stop(db_settings, db_engine):
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    refresher = IndexRefresher(index, db_engine, interval_s=60.0, snapshot_debounce_s=60.0)
    manifest = db_settings.index_dir / "manifest.json"
    pid = make_ready(db_settings, db_engine, 1)
    assert refresher.refresh_now() is True and pid in index
    assert refresher.refresh_now() is False
    refresher.snapshot_if_due()
    assert not manifest.exists()  # changed less than the debounce time ago
    refresher.snapshot_if_due(force=True)
    assert manifest.exists()
    manifest.unlink()
    refresher.snapshot_if_due(force=True)
    assert not manifest.exists()  # nothing changed since the last snapshot
    refresher.mark_dirty()  # e.g. the API removed a panorama itself
    refresher.start()
    refresher.stop()
    assert manifest.exists() and PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"


def test_the_thread_syncs_on_its_timer(db_settings, db_engine):
    index = PanoramaIndex(db_settings, FP)
    index.rebuild(db_engine)
    refresher = IndexRefresher(index, db_engine, interval_s=0.05, snapshot_debounce_s=0.0)
    refresher.start()
    try:
        pid = make_ready(db_settings, db_engine, 2)
        deadline = time.monotonic() + 10
        while pid not in index and time.monotonic() < deadline:
            time.sleep(0.02)
        assert pid in index
    finally:
        refresher.stop()
