"""Helpers of the index tests: ready panoramas with random window descriptors, brute-force
search to compare the index with."""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path

import numpy as np
import pytest

from app.core.db import session_scope
from app.models import Panorama, PanoramaStatus
from app.storage import DescriptorStore
from tests.test_storage import fake_features

FP = "fp-test"
DIM = 16
N_WINDOWS = 12
FOVS = (60.0, 90.0, 120.0)


def fov_features(seed: int, fovs=FOVS, n_windows: int = N_WINDOWS):
    """Random windows split evenly over ``fovs`` (in blocks, as `compute_windows` orders them)."""
    feats = fake_features(n_windows=n_windows, dim=DIM, seed=seed)
    feats.windows.fov_deg[:] = np.repeat(np.asarray(fovs, dtype=float), n_windows // len(fovs))
    return feats


def make_ready(settings, engine, seed: int, fingerprint_hash: str = FP, n_windows: int = N_WINDOWS,
               fovs=(90.0,)) -> int:
    """A ready panorama row with a descriptor file of random windows of ``fovs``."""
    with session_scope(engine) as session:
        row = Panorama(
            sha256=f"{seed:064x}", status=PanoramaStatus.READY.value, lat=0.0, lon=0.0,
            image_path="images/x.png", image_format="png", width_px=256, height_px=128,
            model_fingerprint=fingerprint_hash,
        )
        session.add(row)
        session.flush()
        pid = row.id
    rel = DescriptorStore(settings.data_dir).save(
        pid, fov_features(seed, fovs, n_windows), {"fp": fingerprint_hash}
    )
    with session_scope(engine) as session:
        session.get(Panorama, pid).descriptor_path = rel
    return pid


def brute_force(settings, ids, q, top_n, fov_deg=None):
    """Best window per panorama over all its windows, or only those of FOV ``fov_deg``."""
    store = DescriptorStore(settings.data_dir)
    best = {}
    for pid in ids:
        windows = store.load(pid).windows
        x = windows.descriptors if fov_deg is None else windows.descriptors[windows.fov_deg == fov_deg]
        best[pid] = float((x @ q).max())
    return sorted(best.items(), key=lambda kv: -kv[1])[:top_n]


def queries(n: int = 5) -> np.ndarray:
    q = np.random.default_rng(99).normal(size=(n, DIM)).astype(np.float32)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


#: The default index (SQfp16) stores vectors at float16: its exact inner products differ from
#: float32 brute force by < 1e-4 on unit vectors (the ranking is the same).
SCORE_ATOL = 2e-4


def assert_same(a, b):
    assert [p for p, _ in a] == [p for p, _ in b]
    np.testing.assert_allclose([s for _, s in a], [s for _, s in b], rtol=0, atol=SCORE_ATOL)


# --- the backends every backend-contract test runs on -------------------------------------------

def faiss_exact_kind(directory):
    from app.index.faiss.kinds import ExactKind

    return ExactKind("SQfp16", nprobe=16)


def faiss_compact_kind(directory):
    """Small coarse codes, every window coarse, few candidates and no exact shortcut for a
    prior: the coarse stage (and its id selector) decides what the fine stage sees."""
    from app.index.faiss.compact import CompactConfig
    from app.index.faiss.kinds import CompactKind

    config = CompactConfig(factory="IVF{nlist},PQ8x4", window_step=1, candidates=8,
                           exact_max_panoramas=0)
    return CompactKind(config, directory)


class FakeCatalog:
    """A `milvus.backend.Catalog` without a DB: panorama ``p`` stands at ``(p/1000, -p/500)``
    degrees; the ready set is unknown."""

    def positions(self, ids):
        return {int(p): (p / 1000, -p / 500) for p in ids}

    def ready_ids(self):
        return None


def milvus_lite_kind(directory, **config):
    """A Milvus kind on a milvus-lite file of its own in ``directory``."""
    pytest.importorskip("milvus_lite")
    from app.index.milvus.client import MilvusConfig
    from app.index.milvus.kind import MilvusKind

    return MilvusKind(MilvusConfig(uri=str(directory / "milvus.db"), **config), FakeCatalog())


#: The Milvus server this test session started (`milvus_server_uri`), once, stopped at exit.
_SESSION_SERVER: dict[str, str] = {}


def milvus_server_uri() -> str:
    """``PANOLOC_TEST_MILVUS_URI`` (a throwaway server: every test makes a collection of its
    own and leaves it); when unset, a real Milvus standalone server started once for the
    session from the ``milvus`` package of the test extra (`tests.support.milvus`: ~10-15 s);
    the test is skipped when neither is available."""
    uri = os.environ.get("PANOLOC_TEST_MILVUS_URI")
    if uri:
        return uri
    if "uri" not in _SESSION_SERVER:
        from tests.support.milvus import milvus_server, milvus_server_unavailable_reason

        reason = milvus_server_unavailable_reason()
        if reason is not None:
            pytest.skip(f"needs a Milvus server: set PANOLOC_TEST_MILVUS_URI=http://host:19530 ({reason})")
        base = tempfile.mkdtemp(prefix="panoloc-milvus-")
        stack = contextlib.ExitStack()
        port = stack.enter_context(milvus_server(Path(base)))
        atexit.register(shutil.rmtree, base, True)
        atexit.register(stack.close)  # runs first: the server stops before its folder goes
        _SESSION_SERVER["uri"] = f"http://127.0.0.1:{port}"
    return _SESSION_SERVER["uri"]


def milvus_server_kind(directory):
    """A Milvus kind on the test server, exact (FLAT) so the contract's scores hold."""
    from app.index.milvus.client import MilvusConfig
    from app.index.milvus.kind import MilvusKind

    config = MilvusConfig(uri=milvus_server_uri(), collection=f"panoloc_test_{uuid.uuid4().hex[:12]}",
                          index_type="FLAT")
    return MilvusKind(config, FakeCatalog())


def milvus_lite_settings(settings):
    return {"index_uri": str(settings.data_dir / "index" / "milvus.db")}


def milvus_server_settings(settings):
    return {"index_uri": milvus_server_uri(), "index_milvus_index_type": "FLAT",
            "index_collection": f"panoloc_test_{uuid.uuid4().hex[:12]}"}


#: Param id -> ``kind(directory)`` (`app.index.backend.BackendKind`; ``directory``: a folder of
#: its own). A new backend is one more entry (skipping when its client is not installed).
#: ``milvus-server`` (marked ``milvus_server``) runs on PANOLOC_TEST_MILVUS_URI, else on a server
#: the session starts (`milvus_server_uri`).
BACKEND_KINDS = {
    "faiss-exact": faiss_exact_kind,
    "faiss-compact": faiss_compact_kind,
    "milvus-lite": milvus_lite_kind,
    "milvus-server": milvus_server_kind,
}

#: Param id -> the settings overrides that make `PanoramaIndex` serve through that backend
#: (at 20 panoramas and more for the compact one; the facade tests use 24), or a function of
#: the test's settings that returns them.
MODE_SETTINGS = {
    "faiss-exact": {"index_mode": "exact"},
    "faiss-compact": {"index_mode": "compact", "index_compact_min_panoramas": 20,
                      "index_compact_factory": "IVF{nlist},PQ8x4",
                      "index_compact_window_step": 1},
    "milvus-lite": milvus_lite_settings,
    "milvus-server": milvus_server_settings,
}
