"""The ingestion worker: atomic claims, leases, retries, failures, a SIGKILLed worker."""

from __future__ import annotations

import datetime as dt
import errno
import json
import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from sqlalchemy import update

from app.core.db import make_engine, session_scope
from app.index import PanoramaIndex
from app.index.maintenance import reindex
from app.models import Panorama, PanoramaStatus, utcnow
from app.services.model import VisionModel
from app.storage import DescriptorStore, ImageStore
from app.vision.imageio import decode_image
from tests.support import REPO_ROOT, TEST_SETTINGS, insert_panorama, make_test_settings
from tests.support.processes import worker_command
from workers.ingest import Worker


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return VisionModel.from_settings(make_test_settings(tmp_path_factory.mktemp("m")))


def row_of(engine, pid: int) -> Panorama:
    with session_scope(engine) as session:
        return session.get(Panorama, pid)


def test_run_once_makes_a_panorama_ready(db_settings, db_engine, queue_panorama, model):
    pid = queue_panorama(1)
    worker = Worker(db_settings, worker_id="w1", engine=db_engine, model=model)
    assert worker.run_once() is True
    row = row_of(db_engine, pid)
    assert row.status == PanoramaStatus.READY.value and row.error is None
    assert row.attempts == 1 and row.lease_owner is None and row.lease_expires_at is None
    assert row.model_fingerprint == model.fingerprint_hash
    assert row.descriptor_path == f"descriptors/{pid}.npz"
    stored = DescriptorStore(db_settings).load(pid)
    assert len(stored.windows) > 0 and stored.fingerprint == json.loads(json.dumps(model.fingerprint, default=str))
    assert worker.run_once() is False  # nothing left


def test_two_racing_workers_process_each_panorama_exactly_once(db_settings, db_engine, queue_panorama, model):
    ids = [queue_panorama(seed) for seed in range(8)]
    processed: list[tuple[str, int]] = []
    lock = threading.Lock()

    class Counting(Worker):
        def process_batch(self, panorama_ids):
            with lock:
                processed.extend((self.worker_id, pid) for pid in panorama_ids)
            time.sleep(0.01)  # widen the race window
            return super().process_batch(panorama_ids)

    engines = [make_engine(db_settings) for _ in range(2)]
    # One worker claims batches of 3, the other one job at a time.
    workers = [Counting(db_settings.model_copy(update={"worker_batch_size": 3 - 2 * i}),
                        worker_id=f"w{i}", engine=e, model=model) for i, e in enumerate(engines)]
    threads = [threading.Thread(target=w.run_until_empty) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for e in engines:
        e.dispose()
    assert sorted(pid for _, pid in processed) == ids  # every panorama once, none twice
    for pid in ids:
        row = row_of(db_engine, pid)
        assert (row.status, row.attempts) == (PanoramaStatus.READY.value, 1)
    index = PanoramaIndex(db_settings, model.fingerprint_hash)
    index.rebuild(db_engine)
    assert index.n_panoramas == 8 and len(index) == 8 * len(DescriptorStore(db_settings).load(ids[0]).windows)


def test_expired_lease_is_reclaimed_and_a_live_one_is_not(db_settings, db_engine, queue_panorama, model):
    stale, live = queue_panorama(1), queue_panorama(2)
    now = utcnow()
    with session_scope(db_engine) as session:
        for pid, expires in ((stale, now - dt.timedelta(seconds=5)), (live, now + dt.timedelta(hours=1))):
            session.execute(
                update(Panorama).where(Panorama.id == pid).values(
                    status=PanoramaStatus.PROCESSING.value, lease_owner="dead-worker",
                    lease_expires_at=expires, attempts=1,
                )
            )
    worker = Worker(db_settings, worker_id="w2", engine=db_engine, model=model)
    assert worker.claim() == stale
    assert worker.claim() is None  # the live lease is respected
    row = row_of(db_engine, stale)
    assert row.lease_owner == "w2" and row.attempts == 2
    assert row.lease_expires_at > utcnow()


def test_a_worker_that_lost_its_lease_cannot_overwrite_the_new_owner(db_settings, db_engine, queue_panorama, model):
    pid = queue_panorama(3)
    slow = Worker(db_settings, worker_id="slow", engine=db_engine, model=model)
    fast = Worker(db_settings, worker_id="fast", engine=db_engine, model=model)
    assert slow.claim() == pid
    with session_scope(db_engine) as session:  # slow's lease runs out
        session.execute(update(Panorama).where(Panorama.id == pid).values(
            lease_expires_at=utcnow() - dt.timedelta(seconds=1)))
    assert fast.run_once() is True
    assert slow.process(pid) == "lost"
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts, row.lease_owner) == (PanoramaStatus.READY.value, 2, None)
    assert not slow.renew_lease(pid)


class _Exploding:
    """A model whose extraction fails like a transient bug would (else the real model)."""

    def __init__(self, model):
        self.model = model

    def __getattr__(self, name):
        return getattr(self.model, name)

    def extract_panoramas(self, images, timings_ms=None, cpu_timings_ms=None):
        raise RuntimeError("CUDA out of memory (simulated)")


def test_failures_are_retried_then_recorded_as_failed(db_settings, db_engine, queue_panorama, model):
    settings = db_settings.model_copy(update={"worker_max_attempts": 2})
    pid = queue_panorama(4)
    worker = Worker(settings, worker_id="w", engine=db_engine, model=_Exploding(model))
    assert worker.run_once()
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts) == (PanoramaStatus.QUEUED.value, 1)
    assert "CUDA out of memory" in row.error
    assert worker.run_once()
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts) == (PanoramaStatus.FAILED.value, 2)
    assert row.error.startswith("failed 2 times") and "CUDA out of memory" in row.error
    assert row.lease_owner is None
    assert worker.run_once() is False  # failed is final


def test_a_bad_image_fails_at_once(db_settings, db_engine, model):
    pid = insert_panorama(db_settings, db_engine, b"this is not an image at all", ext="jpg")
    assert Worker(db_settings, engine=db_engine, model=model).run_once()
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts) == (PanoramaStatus.FAILED.value, 1)
    assert row.error


def test_unwritable_descriptor_dir_fails_with_a_clear_reason_and_writes_nothing(
    db_settings, db_engine, queue_panorama, model
):
    pid = queue_panorama(5)
    db_settings.data_dir.joinpath("descriptors").write_bytes(b"")  # a file where a dir should be
    assert Worker(db_settings, engine=db_engine, model=model).run_once()
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts) == (PanoramaStatus.FAILED.value, 1)
    assert "could not write descriptors" in row.error and "writable" in row.error
    assert row.descriptor_path is None
    assert os.listdir(db_settings.uploads_tmp_dir) == []


def test_a_job_whose_workers_keep_dying_ends_failed(db_settings, db_engine, queue_panorama, model):
    pid = queue_panorama(6)
    with session_scope(db_engine) as session:
        session.execute(update(Panorama).where(Panorama.id == pid).values(
            status=PanoramaStatus.PROCESSING.value, lease_owner="dead",
            lease_expires_at=utcnow() - dt.timedelta(seconds=1),
            attempts=db_settings.worker_max_attempts))
    assert Worker(db_settings, engine=db_engine, model=model).run_once() is False
    row = row_of(db_engine, pid)
    assert row.status == PanoramaStatus.FAILED.value and "stopped" in row.error


def test_reindex_re_extracts_other_models_descriptors_and_snapshots(
    db_settings, db_engine, queue_panorama, model
):
    ids = [queue_panorama(seed) for seed in range(3)]
    worker = Worker(db_settings, engine=db_engine, model=model)
    worker.run_until_empty()
    with session_scope(db_engine) as session:
        session.execute(update(Panorama).where(Panorama.id == ids[0]).values(model_fingerprint="old"))
    summary = reindex(db_settings, model.fingerprint_hash, engine=db_engine)
    assert summary["panoramas"] == 2  # the old model's descriptors are not served
    summary = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True,
                      process_queue=worker.run_until_empty)
    assert summary["requeued"] == 1 and summary["processed"] == 1 and summary["panoramas"] == 3
    assert row_of(db_engine, ids[0]).model_fingerprint == model.fingerprint_hash
    loaded = PanoramaIndex(db_settings, model.fingerprint_hash)
    assert loaded.load_or_rebuild(db_engine) == "loaded"


def test_the_worker_stores_local_features_while_geometric_verification_is_on(
    db_settings, db_engine, queue_panorama, model
):
    on, off = queue_panorama(11), queue_panorama(12)
    assert db_settings.geometric_verification  # the default
    assert Worker(db_settings, engine=db_engine, model=model).run_once()
    stored = DescriptorStore(db_settings).load(on)
    assert stored.local_features is not None and len(stored.local_features) > 20
    expected = model.extract_panorama_local(decode_image(
        ImageStore(db_settings).read_bytes(row_of(db_engine, on).image_path), 1 << 26).rgb)
    np.testing.assert_array_equal(stored.local_features.descriptors, expected.descriptors)
    without = db_settings.model_copy(update={"geometric_verification": False})
    assert Worker(without, engine=db_engine, model=model).run_once()
    assert row_of(db_engine, off).status == PanoramaStatus.READY.value
    assert DescriptorStore(db_settings).load(off).local_features is None


def test_reindex_re_extract_adds_missing_local_features_in_place(
    db_settings, db_engine, queue_panorama, model
):
    ids = [queue_panorama(seed) for seed in (21, 22)]
    without = db_settings.model_copy(update={"geometric_verification": False})
    Worker(without, engine=db_engine, model=model).run_until_empty()
    store = DescriptorStore(db_settings)
    before = store.load(ids[0])
    summary = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True,
                      extract_local=model.extract_panorama_local)
    assert summary["requeued"] == 0 and summary["local_features_added"] == 2
    assert summary["local_features_failed"] == 0 and summary["panoramas"] == 2
    for pid in ids:  # still ready (never re-queued), now with local features
        assert row_of(db_engine, pid).status == PanoramaStatus.READY.value
        assert store.has_current_local_features(pid)
    np.testing.assert_array_equal(store.load(ids[0]).windows.descriptors, before.windows.descriptors)
    again = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True,
                    extract_local=model.extract_panorama_local)
    assert again["local_features_added"] == 0  # nothing stale left


def test_reindex_re_extract_upgrades_format_1_descriptor_files(
    db_settings, db_engine, queue_panorama, model
):
    ids = [queue_panorama(seed) for seed in (41, 42)]
    Worker(db_settings, engine=db_engine, model=model).run_until_empty()
    store = DescriptorStore(db_settings)
    stored = store.load(ids[0])
    with np.load(store.path(ids[0])) as data:  # rewrite it as format 1 wrote it
        arrays = {k: data[k] for k in data.files
                  if k not in ("window_codes", "window_scale", "band_codes", "band_scale",
                               "band_channels")}
    arrays.update(format_version=np.int32(1), descriptors=stored.windows.descriptors,
                  band=stored.band.astype(np.float16),
                  fingerprint=np.array(json.dumps(stored.fingerprint, sort_keys=True)))
    np.savez(store.path(ids[0]), **arrays)
    assert reindex(db_settings, model.fingerprint_hash, engine=db_engine)["panoramas"] == 2
    summary = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True)
    assert summary["descriptors_upgraded"] == 1 and summary["descriptors_upgrade_failed"] == 0
    assert summary["requeued"] == 0 and summary["panoramas"] == 2
    with np.load(store.path(ids[0])) as data:
        assert int(data["format_version"]) == 2
    assert store.load(ids[0]).local_features is not None
    again = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True)
    assert again["descriptors_upgraded"] == 0


def test_sigkilled_worker_mid_job_ends_ready_exactly_once(db_settings, db_url, db_engine, queue_panorama, model):
    pid = queue_panorama(7)
    env = {
        **os.environ,
        "PANOLOC_DATA_DIR": str(db_settings.data_dir),
        "PANOLOC_BACKBONE": TEST_SETTINGS["backbone"],
        "PANOLOC_PANO_HEIGHT_PX": str(TEST_SETTINGS["pano_height_px"]),
        "PANOLOC_WORKER_LEASE_S": "1.0",
        "PANOLOC_LOG_LEVEL": "WARNING",
        "OMP_NUM_THREADS": "1",
    }
    env.pop("PANOLOC_DATABASE_URL", None)
    env.pop("DATABASE_URL", None)
    if db_url:
        env["PANOLOC_DATABASE_URL"] = db_url
    proc = subprocess.Popen(
        worker_command(["--worker-id", "doomed", "--poll-s", "0.05"], slow_s=60),
        cwd=REPO_ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 40
        while row_of(db_engine, pid).lease_owner != "doomed":
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the subprocess worker never claimed the job"
            time.sleep(0.1)
        time.sleep(0.5)  # it is now sleeping inside processing, renewing its lease
        assert row_of(db_engine, pid).status == PanoramaStatus.PROCESSING.value
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stderr.close()
    settings = db_settings.model_copy(update={"worker_lease_s": 1.0})
    rescuer = Worker(settings, worker_id="rescuer", engine=db_engine, model=model)
    assert rescuer.claim() is None  # the dead worker's lease has not run out yet
    time.sleep(1.2)
    assert rescuer.run_once() is True
    assert rescuer.run_once() is False
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts, row.lease_owner) == (PanoramaStatus.READY.value, 2, None)
    index = PanoramaIndex(db_settings, model.fingerprint_hash)
    index.rebuild(db_engine)
    assert index.panorama_ids == {pid}
    assert len(index) == len(DescriptorStore(db_settings).load(pid).windows)  # no duplicates
    assert sorted(os.listdir(db_settings.descriptors_dir)) == [f"{pid}.npz"]


# --- storage failures: retried with backoff, never failed -------------------------------------


class _DiskFullFor:
    """``np.savez`` of the descriptor store failing with ENOSPC for the first ``n`` calls
    (half a file written, as a filling disk does), then working."""

    def __init__(self, n: int):
        import app.storage.descriptors as storage

        self.left = n
        self.real = storage.np.savez

    def __call__(self, fh, **arrays):
        if self.left > 0:
            self.left -= 1
            fh.write(b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.real(fh, **arrays)


def test_disk_full_is_retried_with_backoff_and_never_fails_the_panoramas(
    db_settings, db_engine, queue_panorama, model, monkeypatch
):
    import app.storage.descriptors as storage

    settings = db_settings.model_copy(update={
        "worker_max_attempts": 2, "worker_retry_backoff_s": 0.05,
        "worker_retry_backoff_max_s": 0.2,
    })
    ids = [queue_panorama(seed) for seed in range(3)]
    # Full for longer than worker_max_attempts claims of each panorama would allow.
    disk = _DiskFullFor(7)
    monkeypatch.setattr(storage.np, "savez", disk)
    worker = Worker(settings, worker_id="w", engine=db_engine, model=model)

    assert worker.run_once() is True
    row = row_of(db_engine, ids[0])
    assert (row.status, row.attempts) == (PanoramaStatus.QUEUED.value, 0), "no attempt used"
    assert "No space left on device" in row.error and "retry" in row.error
    assert row.lease_owner is None
    # Backing off: nothing is claimed until the pause is over.
    assert worker.run_once() is False
    assert row_of(db_engine, ids[0]).status == PanoramaStatus.QUEUED.value
    pauses = [worker.backoff_until - time.monotonic()]

    deadline = time.monotonic() + 30
    while any(row_of(db_engine, pid).status != PanoramaStatus.READY.value for pid in ids):
        assert time.monotonic() < deadline, [row_of(db_engine, p).error for p in ids]
        if not worker.run_once():
            pauses.append(worker.backoff_until - time.monotonic())
            time.sleep(0.02)
    assert disk.left == 0
    for pid in ids:
        row = row_of(db_engine, pid)
        assert (row.status, row.attempts, row.error) == (PanoramaStatus.READY.value, 1, None)
    assert max(pauses) <= 0.2 + 1e-6, "the pause is capped at worker_retry_backoff_max_s"
    assert os.listdir(db_settings.uploads_tmp_dir) == [], "half-written files left behind"
    # A success resets the backoff: the next storage failure pauses briefly again.
    assert worker._backoff_s == 0.0


def test_permanent_storage_errors_still_fail_at_once(db_settings, db_engine, queue_panorama, model):
    pid = queue_panorama(8)
    with session_scope(db_engine) as session:
        image_path = session.get(Panorama, pid).image_path
    (db_settings.data_dir / image_path).unlink()  # the stored image is gone: nothing to retry
    assert Worker(db_settings, engine=db_engine, model=model).run_once()
    row = row_of(db_engine, pid)
    assert (row.status, row.attempts) == (PanoramaStatus.FAILED.value, 1)
    assert "missing" in row.error and "upload the image again" in row.error


def test_reindex_re_extract_requeues_failed_panoramas(db_settings, db_engine, queue_panorama, model):
    good, failed = queue_panorama(9), queue_panorama(10)
    with session_scope(db_engine) as session:
        session.execute(update(Panorama).where(Panorama.id == failed).values(
            status=PanoramaStatus.FAILED.value, attempts=3,
            error="could not write descriptors: No space left on device"))
    worker = Worker(db_settings, engine=db_engine, model=model)
    summary = reindex(db_settings, model.fingerprint_hash, engine=db_engine, re_extract=True,
                      process_queue=worker.run_until_empty)
    for pid in (good, failed):
        row = row_of(db_engine, pid)
        assert (row.status, row.attempts, row.error) == (PanoramaStatus.READY.value, 1, None)
    assert summary["requeued_failed"] == 1 and summary["processed"] == 2
    assert summary["panoramas"] == 2


def test_panorama_deleted_during_extraction_leaves_no_descriptor_file(
    db_settings, db_engine, queue_panorama, model, monkeypatch
):
    """The API's DELETE lands while the CNN runs: it removes the files it sees (none yet),
    the worker then writes the descriptors, and its final update matches no row."""
    from sqlalchemy.orm import Session

    from app.services import panoramas
    from app.storage import ImageStore

    pid, other = queue_panorama(11), queue_panorama(12)
    index = PanoramaIndex(db_settings, model.fingerprint_hash)

    def extract_then_delete(images, timings_ms=None, cpu_timings_ms=None):
        features = type(model).extract_panoramas(model, images, timings_ms, cpu_timings_ms)
        with Session(db_engine) as session:
            panoramas.delete_panorama(session, pid, index, ImageStore(db_settings),
                                      DescriptorStore(db_settings))
        return features

    worker = Worker(db_settings, worker_id="w", engine=db_engine, model=model)
    monkeypatch.setattr(model, "extract_panoramas", extract_then_delete)
    assert worker.claim() == pid
    assert worker.process(pid) == "lost"
    monkeypatch.undo()
    assert row_of(db_engine, pid) is None
    assert not DescriptorStore(db_settings).path(pid).exists(), "orphaned descriptor file"
    assert worker.run_once() and row_of(db_engine, other).status == PanoramaStatus.READY.value
    assert sorted(os.listdir(db_settings.descriptors_dir)) == [f"{other}.npz"]
def _sample(registry, name: str, outcome: str) -> float:
    return registry.get_sample_value(name, {"outcome": outcome}) or 0.0


def test_each_job_is_counted_and_timed_by_outcome(db_settings, db_engine, queue_panorama, model):
    from prometheus_client import CollectorRegistry

    from app.services.metrics import IngestMetrics

    registry = CollectorRegistry()
    metrics = IngestMetrics(registry)
    queue_panorama(11)
    insert_panorama(db_settings, db_engine, b"not an image", ext="jpg")
    worker = Worker(db_settings, engine=db_engine, model=model, metrics=metrics)
    assert worker.run_until_empty() == 2
    retrying = Worker(db_settings, engine=db_engine, model=_Exploding(model), metrics=metrics)
    queue_panorama(12)
    assert retrying.run_once()
    total = "panoloc_ingest_panoramas_total"
    assert [_sample(registry, total, o) for o in ("ready", "failed", "retry", "lost")] == [1, 1, 1, 0]
    count = "panoloc_ingest_duration_seconds_count"
    assert _sample(registry, count, "ready") == 1 and _sample(registry, count, "failed") == 1
    assert _sample(registry, "panoloc_ingest_duration_seconds_sum", "ready") > 0
    for name in ("panoloc_ingest_stage_seconds_total", "panoloc_ingest_stage_cpu_seconds_total"):
        for stage in ("decode", "cnn", "local", "write"):
            assert (registry.get_sample_value(name, {"stage": stage}) or 0.0) > 0, (name, stage)


def test_a_standalone_worker_serves_its_metrics_when_asked(db_settings, db_url, db_engine,
                                                           queue_panorama, tmp_path):
    """A worker in its own process: the API cannot see its counters, so it serves them."""
    import httpx

    from tests.support.processes import free_port

    pid = queue_panorama(13)
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PANOLOC_")}
    env.pop("DATABASE_URL", None)
    env.update({
        "PANOLOC_DATA_DIR": str(db_settings.data_dir),
        "PANOLOC_BACKBONE": TEST_SETTINGS["backbone"],
        "PANOLOC_PANO_HEIGHT_PX": str(TEST_SETTINGS["pano_height_px"]),
        "PANOLOC_WORKER_METRICS_PORT": str(port), "OMP_NUM_THREADS": "1",
        "PYTHONPATH": str(REPO_ROOT),
    })
    if db_url:
        env["PANOLOC_DATABASE_URL"] = db_url
    log = open(tmp_path / "worker.log", "wb")
    proc = subprocess.Popen(worker_command(["--poll-s", "0.05"]), cwd=tmp_path, env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 60
        text = ""
        while 'panoloc_ingest_panoramas_total{outcome="ready"} 1.0' not in text:
            assert proc.poll() is None, (tmp_path / "worker.log").read_text()
            assert time.monotonic() < deadline, text or (tmp_path / "worker.log").read_text()
            time.sleep(0.2)
            try:
                text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2).text
            except httpx.HTTPError:
                continue
        assert "process_resident_memory_bytes" in text
        assert row_of(db_engine, pid).status == PanoramaStatus.READY.value
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
        log.close()
