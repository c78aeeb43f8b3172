"""The reconcile: files without a row removed (after a grace period where a race is
possible), ready rows without descriptors requeued, a wrong database never wipes the data."""

from __future__ import annotations

import os
import shutil
import time

import pytest
from sqlalchemy import update

from app.core.db import session_scope
from app.models import Panorama, PanoramaStatus
from app.services.reconcile import MASS_DELETE_MIN_FILES, Reconciler, reconcile
from app.storage import DescriptorStore
from tests.support import run_worker_until_idle


def _age(path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def _row(engine, pid):
    with session_scope(engine) as session:
        return session.get(Panorama, pid)


@pytest.fixture
def two_ready(db_settings, db_engine, queue_panorama):
    ids = [queue_panorama(1), queue_panorama(2)]
    assert run_worker_until_idle(db_settings, engine=db_engine) == 2
    return ids


def test_orphans_are_removed_and_ready_rows_without_descriptors_requeued(
    db_settings, db_engine, two_ready
):
    settings = db_settings.model_copy(update={"orphan_grace_s": 60.0})
    data = settings.data_dir
    keep, lose = two_ready
    store = DescriptorStore(settings.data_dir)
    # A panorama deleted while a worker extracted it: its row is gone, its file is not.
    orphan_descriptor = store.path(9999)
    shutil.copy(store.path(keep), orphan_descriptor)
    # A ready row whose descriptor file went missing.
    store.path(lose).unlink()
    # Stored images without a row: an old one (a failed delete) and a young one (an upload
    # whose row is being committed right now).
    old_image = data / "images" / "ab" / ("ab" + "0" * 62 + ".jpg")
    young_image = data / "images" / "cd" / ("cd" + "0" * 62 + ".jpg")
    for path in (old_image, young_image):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"jpeg bytes")
    _age(old_image, 120)
    # An upload staged by a process killed mid-way, and one in progress.
    dead_upload = settings.uploads_tmp_dir / "upload-dead.part"
    live_upload = settings.uploads_tmp_dir / "upload-live.part"
    for path in (dead_upload, live_upload):
        path.write_bytes(b"partial")
    _age(dead_upload, 120)
    with session_scope(db_engine) as session:
        referenced = [data / session.get(Panorama, pid).image_path for pid in two_ready]
    for path in referenced:
        _age(path, 3600)  # old, but a row references it

    report = reconcile(settings, db_engine)

    assert report.refused is None
    assert report.descriptors_removed == [9999] and not orphan_descriptor.exists()
    assert report.images_removed == [old_image.relative_to(data).as_posix()]
    assert not old_image.exists() and young_image.exists()
    assert report.tmp_removed == ["tmp/upload-dead.part"]
    assert not dead_upload.exists() and live_upload.exists()
    assert all(path.exists() for path in referenced)
    assert store.path(keep).exists()
    assert report.requeued == [lose]
    row = _row(db_engine, lose)
    assert (row.status, row.attempts) == (PanoramaStatus.QUEUED.value, 0)
    assert "descriptor file was missing" in row.error
    assert _row(db_engine, keep).status == PanoramaStatus.READY.value
    # The worker re-extracts it; a second pass then finds nothing to do.
    assert run_worker_until_idle(settings, engine=db_engine) == 1
    assert _row(db_engine, lose).status == PanoramaStatus.READY.value
    again = reconcile(settings, db_engine)
    assert not again.changed and again.refused is None


def test_a_database_that_does_not_match_the_files_is_never_wiped(db_settings, db_engine,
                                                                 two_ready):
    store = DescriptorStore(db_settings.data_dir)
    for pid in range(1000, 1000 + MASS_DELETE_MIN_FILES + 1):
        shutil.copy(store.path(two_ready[0]), store.path(pid))
    before = sorted(os.listdir(db_settings.descriptors_dir))
    report = reconcile(db_settings, db_engine)
    assert report.refused and "DATABASE_URL" in report.refused
    assert report.descriptors_removed == []
    assert sorted(os.listdir(db_settings.descriptors_dir)) == before


def test_requeue_is_guarded_by_the_ready_state(db_settings, db_engine, two_ready):
    """A row that stopped being ready meanwhile (deleted, re-extracted) is left alone."""
    pid = two_ready[0]
    DescriptorStore(db_settings.data_dir).path(pid).unlink()
    with session_scope(db_engine) as session:
        session.execute(update(Panorama).where(Panorama.id == pid).values(
            status=PanoramaStatus.FAILED.value, error="kept"))
    report = reconcile(db_settings, db_engine)
    assert report.requeued == []
    assert _row(db_engine, pid).error == "kept"


def test_reconciler_thread_runs_at_start_and_stops(db_settings, db_engine):
    dead = db_settings.uploads_tmp_dir / "upload-dead.part"
    dead.parent.mkdir(parents=True, exist_ok=True)
    dead.write_bytes(b"partial")
    _age(dead, db_settings.orphan_grace_s + 60)
    reconciler = Reconciler(db_settings, db_engine, interval_s=3600)
    reconciler.start()
    try:
        deadline = time.monotonic() + 10
        while dead.exists():
            assert time.monotonic() < deadline, "the first pass did not run at start"
            time.sleep(0.02)
    finally:
        reconciler.stop()
    assert not reconciler._thread.is_alive()
