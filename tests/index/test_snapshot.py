"""Index snapshots: one FAISS file per FOV and a manifest, each verified on load; stale,
corrupt, old-format or partial snapshots are rebuilt, never served."""

from __future__ import annotations

import json
import os
import time

from app.index import PanoramaIndex
from app.storage import DescriptorStore
from tests.index.support import DIM, FOVS, FP, N_WINDOWS, assert_same, make_ready, queries


def test_snapshot_round_trip_stale_and_corrupt(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed) for seed in range(4)]
    first = PanoramaIndex(db_settings, FP)
    assert first.load_or_rebuild(db_engine) == "rebuilt"  # no snapshot yet
    manifest = json.loads((db_settings.index_dir / "manifest.json").read_text())
    assert manifest["panorama_ids"] == sorted(ids) and manifest["vector_count"] == 4 * N_WINDOWS
    assert manifest["fingerprint_hash"] == FP

    loaded = PanoramaIndex(db_settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    for q in queries(3):
        assert_same(loaded.search(q, 3), first.search(q, 3))
    assert loaded.remove(ids[0]) and len(loaded) == 3 * N_WINDOWS  # a loaded index is live

    # Stale: the DB's ready set moved on.
    make_ready(db_settings, db_engine, 50)
    stale = PanoramaIndex(db_settings, FP)
    assert stale.load_or_rebuild(db_engine) == "rebuilt"
    assert stale.n_panoramas == 5

    # Corrupt: flip bytes in the FAISS file (the manifest checksum no longer matches).
    path = db_settings.index_dir / "faiss-fov90.00.index"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    corrupt = PanoramaIndex(db_settings, FP)
    assert corrupt.load_or_rebuild(db_engine) == "rebuilt"
    assert corrupt.n_panoramas == 5

    # Another model: never served.
    other = PanoramaIndex(db_settings, "other-fp")
    assert other.load_or_rebuild(db_engine) == "rebuilt"
    assert other.n_panoramas == 0

    (db_settings.index_dir / "manifest.json").write_text("{not json")
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_snapshot_has_one_file_per_fov_and_each_is_verified(db_settings, db_engine):
    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(5)]
    first = PanoramaIndex(db_settings, FP)
    assert first.load_or_rebuild(db_engine) == "rebuilt"
    index_dir = db_settings.index_dir
    manifest = json.loads((index_dir / "manifest.json").read_text())
    assert [e["fov_deg"] for e in manifest["fovs"]] == list(FOVS)
    assert sorted(p.name for p in index_dir.glob("faiss*.index")) == [
        "faiss-fov120.00.index", "faiss-fov60.00.index", "faiss-fov90.00.index"
    ]
    assert all(e["vector_count"] == 5 * N_WINDOWS // 3 for e in manifest["fovs"])

    loaded = PanoramaIndex(db_settings, FP)
    assert loaded.load_or_rebuild(db_engine) == "loaded"
    assert loaded.fovs_deg == list(FOVS)
    for q in queries(3):
        for fov in (None, 60.0, 90.0, 130.0):
            assert_same(loaded.search(q, 3, fov_deg=fov), first.search(q, 3, fov_deg=fov))
    assert loaded.remove(ids[0]) and len(loaded) == 4 * N_WINDOWS  # from every loaded sub-index
    assert ids[0] not in {p for p, _ in loaded.search(queries(1)[0], 10, fov_deg=120.0)}

    # One FOV file damaged (the others intact): rebuilt, never served.
    path = index_dir / "faiss-fov120.00.index"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    rebuilt = PanoramaIndex(db_settings, FP)
    assert rebuilt.load_or_rebuild(db_engine) == "rebuilt"
    assert rebuilt.n_panoramas == 5 and rebuilt.fovs_deg == list(FOVS)
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"  # repaired

    # One FOV file missing.
    (index_dir / "faiss-fov60.00.index").unlink()
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "rebuilt"


def test_an_old_single_file_snapshot_is_rebuilt_not_fatal(db_settings, db_engine):
    import hashlib

    import faiss

    from app.index.backend import labels_for

    ids = [make_ready(db_settings, db_engine, seed, fovs=FOVS) for seed in range(3)]
    index_dir = db_settings.index_dir
    index_dir.mkdir(parents=True, exist_ok=True)
    # What version 1 wrote: every FOV's windows in one faiss.index, and a manifest that matches it.
    flat = faiss.IndexIDMap2(faiss.IndexFlatIP(DIM))
    store = DescriptorStore(db_settings.data_dir)
    for pid in ids:
        flat.add_with_ids(store.load(pid).windows.descriptors, labels_for(pid, N_WINDOWS))
    data = faiss.serialize_index(flat).tobytes()
    (index_dir / "faiss.index").write_bytes(data)
    (index_dir / "manifest.json").write_text(json.dumps({
        "version": 1, "fingerprint_hash": FP, "index_factory": db_settings.index_factory,
        "whitening": False, "panorama_ids": sorted(ids), "window_counts": [N_WINDOWS] * 3,
        "vector_count": 3 * N_WINDOWS, "dim": DIM, "input_dim": DIM,
        "faiss_sha256": hashlib.sha256(data).hexdigest(),
    }))
    index = PanoramaIndex(db_settings, FP)
    assert index.load_or_rebuild(db_engine) == "rebuilt"
    assert index.fovs_deg == list(FOVS) and len(index) == 3 * N_WINDOWS
    assert not (index_dir / "faiss.index").exists()  # the new snapshot cleared the old file
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"


def test_old_partial_snapshot_files_are_removed_on_start_recent_ones_kept(db_settings, db_engine):
    make_ready(db_settings, db_engine, 0)
    PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine)
    old = db_settings.index_dir / ".faiss-fov90.00.index.dead.part"
    recent = db_settings.index_dir / ".manifest.json.live.part"
    old.write_bytes(b"\0" * 100)
    recent.write_bytes(b"\0" * 100)
    an_hour_ago = time.time() - 3600
    os.utime(old, (an_hour_ago, an_hour_ago))
    assert PanoramaIndex(db_settings, FP).load_or_rebuild(db_engine) == "loaded"
    assert not old.exists()  # left by a killed writer: cleaned up
    assert recent.exists()  # may be another process's snapshot in progress
