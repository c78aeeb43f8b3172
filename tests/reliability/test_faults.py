"""Faults: a worker killed mid-job, the API killed while writing the index snapshot, a full or
unwritable data directory, SQLite under many concurrent writers. Real subprocesses and real
signals where that is what the case is about."""

from __future__ import annotations

import errno
import hashlib
import io
import random
import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from tests.support import (
    assert_error,
    open_client,
    run_worker_until_idle,
    seed_synthetic_panoramas,
    settings_env,
    wait_for,
)
from tests.support.images import pano_jpeg, photo_jpeg
from tests.support.processes import ServerProcess, WorkerProcess

pytestmark = pytest.mark.slow


def _row(settings, panorama_id: int):
    from sqlalchemy.orm import Session

    from app.core.db import get_engine
    from app.models import Panorama

    with Session(get_engine(settings)) as session:
        row = session.get(Panorama, panorama_id)
        session.expunge_all()
        return row


def _upload_one(settings, seed: int = 1) -> int:
    with open_client(settings) as client:
        response = client.post("/panoramas", files={"image": ("p.jpg", pano_jpeg(seed=seed))},
                               data={"lat": "47.0", "lon": "8.0"})
        assert response.status_code == 202, response.text
        return response.json()["id"]


def _fresh_index(settings):
    from app.core.db import get_engine
    from app.index import PanoramaIndex
    from app.services.model import VisionModel

    index = PanoramaIndex(settings, VisionModel.from_settings(settings).fingerprint_hash)
    how = index.load_or_rebuild(get_engine(settings))
    return index, how


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- worker killed mid-job ---------------------------------------------------------------------


@pytest.mark.timeout(240)
def test_worker_sigkilled_mid_job_is_reclaimed_and_ready_once(make_settings, data_dir, tmp_path):
    settings = make_settings(worker_lease_s=2.0, worker_poll_s=0.1)
    pid = _upload_one(settings)
    env = settings_env(data_dir, worker_lease_s=2.0, worker_poll_s=0.1)

    victim = WorkerProcess(env, tmp_path / "worker-a.log", slow_s=120)
    survivor = None
    try:
        assert wait_for(lambda: _row(settings, pid).status == "processing", 90), victim.log()
        time.sleep(0.5)  # inside the slow processing step, lease renewed meanwhile
        victim.kill(signal.SIGKILL)
        victim.proc.wait(timeout=10)
        row = _row(settings, pid)
        assert row.status == "processing" and row.attempts == 1
        assert row.lease_owner == "worker-a"
        assert not (data_dir / "descriptors" / f"{pid}.npz").exists()

        survivor = WorkerProcess(env, tmp_path / "worker-b.log")
        assert wait_for(lambda: _row(settings, pid).status == "ready", 120), survivor.log()
    finally:
        victim.stop()
        if survivor is not None:
            survivor.stop()
    row = _row(settings, pid)
    assert row.status == "ready" and row.error is None and row.lease_owner is None
    assert row.attempts == 2, "claimed once by the killed worker, once by the survivor"
    assert "claimed panorama" in survivor.log()
    assert list((data_dir / "descriptors").glob("*.npz")) == [data_dir / "descriptors" / f"{pid}.npz"]

    index, _ = _fresh_index(settings)
    from app.storage import DescriptorStore

    n_windows = len(DescriptorStore(settings.data_dir).load(pid).windows)
    assert index.n_panoramas == 1 and len(index) == n_windows, "duplicate vectors in the index"
    with open_client(settings) as client:
        assert len(client.app.state.index) == n_windows
        body = client.post("/query", files={"image": ("q.jpg", photo_jpeg())}).json()
        assert [r["panorama_id"] for r in body["results"]] == [pid]


@pytest.mark.timeout(240)
def test_frozen_worker_that_lost_its_lease_cannot_overwrite(make_settings, data_dir, tmp_path):
    """SIGSTOP a worker mid-job past its lease; another finishes the job; SIGCONT the first:
    its late result is dropped, the row and the descriptor file stay as the survivor left them."""
    settings = make_settings(worker_lease_s=1.5, worker_poll_s=0.1)
    pid = _upload_one(settings, seed=2)
    env = settings_env(data_dir, worker_lease_s=1.5, worker_poll_s=0.1)

    frozen = WorkerProcess(env, tmp_path / "worker-frozen.log", slow_s=4)
    other = None
    try:
        assert wait_for(lambda: _row(settings, pid).status == "processing", 90), frozen.log()
        frozen.kill(signal.SIGSTOP)
        other = WorkerProcess(env, tmp_path / "worker-other.log")
        assert wait_for(lambda: _row(settings, pid).status == "ready", 120), other.log()
        other.stop()
        done = _row(settings, pid)
        descriptor = data_dir / "descriptors" / f"{pid}.npz"
        digest = _sha256(descriptor)
        frozen.kill(signal.SIGCONT)
        # Its sleep ends, it extracts, finds its lease gone and drops the result.
        assert wait_for(lambda: "lost" in frozen.log() or "lease" in frozen.log().lower(), 60), \
            frozen.log()
        time.sleep(1.0)
    finally:
        frozen.stop()
        if other is not None:
            other.stop()
    after = _row(settings, pid)
    assert (after.status, after.attempts, after.lease_owner) == ("ready", 2, None)
    assert after.updated_at == done.updated_at
    assert _sha256(descriptor) == digest
    index, _ = _fresh_index(settings)
    assert index.n_panoramas == 1


# --- API killed while writing the index snapshot ------------------------------------------------

_SNAPSHOT_LOOP = textwrap.dedent("""
    import sys
    from app.core.config import Settings
    from app.core.db import get_engine
    from app.index import PanoramaIndex
    from app.services.model import VisionModel

    settings = Settings()
    engine = get_engine(settings)
    fp = VisionModel.from_settings(settings).fingerprint_hash
    full = PanoramaIndex(settings, fp); full.rebuild(engine)
    partial = PanoramaIndex(settings, fp); partial.rebuild(engine)
    partial.remove(int(sys.argv[1]))   # a state the DB does not agree with
    print("looping", flush=True)
    i = 0
    while True:
        (full if i % 2 else partial).snapshot()
        i += 1
""")


def _assert_index_matches_db(settings, ids: list[int], n_windows: int) -> str:
    index, how = _fresh_index(settings)
    assert index.n_panoramas == len(ids), how
    assert index.panorama_ids == set(ids)
    assert len(index) == len(ids) * n_windows, f"{len(index)} vectors ({how})"
    return how


@pytest.mark.timeout(300)
def test_snapshot_writer_killed_at_random_moments(make_settings, data_dir, tmp_path):
    settings = make_settings()
    ids = seed_synthetic_panoramas(settings, 300, seed=5)
    from app.storage import DescriptorStore

    n_windows = len(DescriptorStore(settings.data_dir).load(ids[0]).windows)
    env = settings_env(data_dir)
    rng = random.Random(1234)
    outcomes = []
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", _SNAPSHOT_LOOP, str(ids[7])],
                                cwd=data_dir.parent, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT)
        line = proc.stdout.readline().decode()
        assert "looping" in line, line + proc.stdout.read().decode()
        time.sleep(rng.uniform(0.05, 0.6))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
        outcomes.append(_assert_index_matches_db(settings, ids, n_windows))
    leftovers = sorted(p.name for p in (data_dir / "index").glob(".*.part"))
    print(f"snapshot writer killed 5 times: restarts {outcomes}; leftover temp files {leftovers}")
    # The restart either verified a snapshot equal to the DB or rebuilt: never served wrong.
    assert set(outcomes) <= {"loaded", "rebuilt"}
    assert "rebuilt" in outcomes or "loaded" in outcomes


@pytest.mark.timeout(240)
@pytest.mark.parametrize("damage", ["truncated index file", "index newer than manifest",
                                    "garbage manifest", "manifest missing", "leftover part file"])
def test_damaged_snapshot_is_rebuilt_on_start(make_settings, data_dir, damage: str):
    settings = make_settings()
    ids = seed_synthetic_panoramas(settings, 40, seed=6)
    from app.storage import DescriptorStore

    n_windows = len(DescriptorStore(settings.data_dir).load(ids[0]).windows)
    index, _ = _fresh_index(settings)
    index.snapshot()
    index_file = data_dir / "index" / "faiss-fov90.00.index"  # one file per window FOV
    manifest = data_dir / "index" / "manifest.json"
    if damage == "truncated index file":
        data = index_file.read_bytes()
        index_file.write_bytes(data[: len(data) // 3])
    elif damage == "index newer than manifest":
        # Crash between the two renames: the index file of a different state, old manifest.
        index.remove(ids[3])
        import faiss

        index_file.write_bytes(faiss.serialize_index(index.backend.sub_indices[90.0]).tobytes())
    elif damage == "garbage manifest":
        manifest.write_bytes(b'{"version": 1, "panorama_ids": [1, 2')
    elif damage == "manifest missing":
        manifest.unlink()
    else:
        (data_dir / "index" / ".faiss.index.abc123.part").write_bytes(b"\x00" * 1000)
    how = _assert_index_matches_db(settings, ids, n_windows)
    expected = "loaded" if damage == "leftover part file" else "rebuilt"
    assert how == expected
    # The rebuilt snapshot is good again: the next start loads it.
    with open_client(settings) as client:
        assert client.app.state.index.n_panoramas == len(ids)
        response = client.post("/query", files={"image": ("q.jpg", photo_jpeg())})
        assert response.status_code == 200 and response.json()["results"]
    assert _fresh_index(settings)[1] == "loaded"


# --- full or unwritable data directory ------------------------------------------------------------


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fault", ["ENOSPC while writing descriptors", "descriptors dir is a file"])
def test_unwritable_descriptors_leave_nothing_half_written(make_settings, data_dir, monkeypatch,
                                                           fault: str):
    """A full disk is transient: the panorama waits, queued, and is extracted once there is
    space again. A file where the descriptors folder should be is a broken installation:
    the panorama fails at once with the reason. Either way nothing half-written is left."""
    settings = make_settings(worker_retry_backoff_s=0.05)
    good = _upload_one(settings, seed=3)
    assert run_worker_until_idle(settings) == 1
    bad = _upload_one(settings, seed=4)
    import app.storage.descriptors as storage

    if fault.startswith("ENOSPC"):
        real_savez = storage.np.savez

        def savez_then_disk_full(fh, **arrays):
            buf = io.BytesIO()
            real_savez(buf, **arrays)
            fh.write(buf.getvalue()[: len(buf.getvalue()) // 2])  # half of it made it
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(storage.np, "savez", savez_then_disk_full)
    else:
        descriptors = data_dir / "descriptors"
        for f in descriptors.glob("*.npz"):
            f.rename(data_dir / f.name)
        descriptors.rmdir()
        descriptors.write_bytes(b"not a directory")
    assert run_worker_until_idle(settings) == 1
    monkeypatch.undo()
    row = _row(settings, bad)
    assert row.error and "could not write descriptors" in row.error, row.error
    if fault.startswith("ENOSPC"):
        assert (row.status, row.attempts) == ("queued", 0), "waits, no attempt used"
        assert "No space left" in row.error and "retry" in row.error, row.error
    else:
        assert (row.status, row.attempts) == ("failed", 1), (row.status, row.error)
        assert "File exists" in row.error and "PANOLOC_DATA_DIR" in row.error, row.error
    assert not (data_dir / "descriptors" / f"{bad}.npz").exists()
    leftovers = [p for p in (data_dir / "tmp").rglob("*") if p.is_file()]
    assert leftovers == [], f"half-written files left behind: {leftovers}"
    if fault.startswith("ENOSPC"):  # space again: extracted after the worker's pause
        time.sleep(0.1)
        assert run_worker_until_idle(settings) == 1
        assert _row(settings, bad).status == "ready"
        return
    if fault == "descriptors dir is a file":  # repair, so the good panorama's file is back
        (data_dir / "descriptors").unlink()
        (data_dir / "descriptors").mkdir()
        (data_dir / f"{good}.npz").rename(data_dir / "descriptors" / f"{good}.npz")
    with open_client(settings) as client:
        body = client.get(f"/panoramas/{bad}").json()
        assert body["status"] == "failed" and body["error"]
        index = client.app.state.index
        assert index.panorama_ids == {good}, "the failed panorama must not be in the index"
        response = client.post("/query", files={"image": ("q.jpg", photo_jpeg())})
        assert [r["panorama_id"] for r in response.json()["results"]] == [good]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("broken", ["tmp", "images"])
def test_unwritable_data_dir_at_upload_is_a_clear_error(settings, data_dir, broken: str):
    """The API cannot stage or store the upload: a clear 503 that names the data directory,
    nothing recorded; once repaired, the same upload works."""
    with open_client(settings) as client:
        target = data_dir / broken
        if target.exists():
            for p in sorted(target.rglob("*"), reverse=True):
                p.unlink() if p.is_file() else p.rmdir()
            target.rmdir()
        target.write_bytes(b"a file where a directory should be")
        response = client.post("/panoramas", files={"image": ("p.jpg", pano_jpeg(seed=5))},
                               data={"lat": "1", "lon": "2"})
        detail = assert_error(response, 503)
        assert "PANOLOC_DATA_DIR" in detail or "writable" in detail or "disk" in detail, detail
        assert client.get("/panoramas").json()["total"] == 0
        target.unlink()
        target.mkdir()
        again = client.post("/panoramas", files={"image": ("p.jpg", pano_jpeg(seed=5))},
                            data={"lat": "1", "lon": "2"})
        assert again.status_code == 202, again.text


# --- orphans: a server killed mid-upload -------------------------------------------------------


@pytest.mark.timeout(240)
def test_server_killed_mid_upload_leaves_a_part_file_that_the_next_start_removes(
    make_settings, data_dir, tmp_path
):
    """SIGKILL while an upload is being staged leaves ``tmp/upload-*.part`` (no row); the
    next start's reconcile removes it once it is older than PANOLOC_ORPHAN_GRACE_S."""
    from tests.support.processes import free_port, importable_env

    env = settings_env(data_dir, orphan_grace_s=1.0)
    port = free_port()
    log = open(tmp_path / "slow-server.log", "wb")
    slow = subprocess.Popen([sys.executable, "-m", "tests.support.slow_server", "0.3", str(port)],
                            cwd=data_dir.parent, env=importable_env(env), stdout=log,
                            stderr=subprocess.STDOUT)
    base_url = f"http://127.0.0.1:{port}"
    upload_body = pano_jpeg(seed=21) + b"\0" * (1 << 20)  # staged in 17 slow chunks

    def post() -> None:
        try:
            httpx.post(base_url + "/panoramas", files={"image": ("p.jpg", upload_body)},
                       data={"lat": "47", "lon": "8"}, timeout=60)
        except httpx.HTTPError:
            pass  # the server dies under it

    try:
        assert wait_for(lambda: _ready(base_url), 60), (tmp_path / "slow-server.log").read_text()
        import threading

        sender = threading.Thread(target=post, daemon=True)
        sender.start()
        tmp_dir = data_dir / "tmp"
        assert wait_for(lambda: any(p.stat().st_size > 0 for p in tmp_dir.glob("upload-*.part")),
                        30, 0.02), "the upload was never staged"
        slow.send_signal(signal.SIGKILL)
        slow.wait(timeout=10)
        sender.join(timeout=30)
    finally:
        if slow.poll() is None:
            slow.kill()
            slow.wait(timeout=10)
        log.close()
    orphans = list(tmp_dir.glob("upload-*.part"))
    assert len(orphans) == 1 and 0 < orphans[0].stat().st_size < len(upload_body), orphans
    time.sleep(1.2)  # older than the grace period
    with ServerProcess(env, log_path=tmp_path / "server.log") as server:
        server.wait_ready()
        assert wait_for(lambda: not orphans[0].exists(), 15), server.log_tail()
        assert "removed 0 orphaned descriptor file(s), 0 image(s), 1 temporary" in \
            server.log_tail(100_000)
        with httpx.Client(base_url=server.base_url, timeout=60) as client:
            assert client.get("/panoramas").json()["total"] == 0
            again = client.post("/panoramas", files={"image": ("p.jpg", upload_body)},
                                data={"lat": "47", "lon": "8"})
            assert again.status_code == 202, again.text
    assert list(tmp_dir.glob("upload-*.part")) == []


def _ready(base_url: str) -> bool:
    try:
        return httpx.get(base_url + "/readyz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


# --- SQLite under concurrent writers ------------------------------------------------------------


@pytest.mark.timeout(400)
def test_concurrent_uploads_and_workers_lose_nothing(data_dir, tmp_path):
    """A real server (no in-process worker), two worker processes, 8 client threads
    uploading 40 distinct panoramas and hammering the same image at once: every upload is
    recorded exactly once and ends ready; no request fails."""
    env = settings_env(data_dir, worker_poll_s=0.05)
    n_uploads = 40
    images = [pano_jpeg(seed=1000 + i) for i in range(n_uploads)]
    same = pano_jpeg(seed=999)
    errors: list[str] = []
    with ServerProcess(env, log_path=tmp_path / "server.log") as server:
        server.wait_ready()
        workers = [WorkerProcess(env, tmp_path / f"worker-{i}.log") for i in range(2)]
        try:
            def post(i: int, data: bytes) -> httpx.Response:
                with httpx.Client(base_url=server.base_url, timeout=120) as client:
                    return client.post("/panoramas", files={"image": (f"{i}.jpg", data)},
                                       data={"lat": str(47 + i * 1e-3), "lon": "8"})

            with ThreadPoolExecutor(max_workers=8) as pool:
                distinct = list(pool.map(lambda i: post(i, images[i]), range(n_uploads)))
                dupes = list(pool.map(lambda i: post(100 + i, same), range(8)))
            for r in distinct + dupes:
                if r.status_code not in (200, 202):
                    errors.append(f"{r.status_code}: {r.text[:300]}")
            assert not errors, errors
            assert all(r.status_code == 202 for r in distinct)
            assert sorted(r.status_code for r in dupes) == [200] * 7 + [202]
            assert len({r.json()["id"] for r in dupes}) == 1
            ids = {r.json()["id"] for r in distinct}
            assert len(ids) == n_uploads

            def all_ready() -> bool:
                with httpx.Client(base_url=server.base_url, timeout=30) as client:
                    body = client.get("/panoramas", params={"status": "ready", "limit": 500}).json()
                    return body["total"] == n_uploads + 1

            assert wait_for(all_ready, 240, 0.5), [w.log()[-2000:] for w in workers]
            with httpx.Client(base_url=server.base_url, timeout=30) as client:
                listing = client.get("/panoramas", params={"limit": 500}).json()
                assert listing["total"] == n_uploads + 1
                assert {p["status"] for p in listing["items"]} == {"ready"}
                assert all(p["attempts"] == 1 for p in listing["items"])
                assert wait_for(lambda: client.post(
                    "/query", files={"image": ("q.jpg", photo_jpeg())}, data={"top_n": "100"}
                ).json()["n_panoramas"] == n_uploads + 1, 15)
        finally:
            for w in workers:
                w.stop()
    logs = "".join(w.log_path.read_text() for w in workers) + server.log_tail(100_000)
    assert "database is locked" not in logs, "SQLite busy surfaced as an error"
    assert "Traceback" not in logs, logs[-3000:]
