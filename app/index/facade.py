"""`PanoramaIndex`: the searchable index over every window of every ready panorama.

Derived data: the descriptor files (`app.storage.DescriptorStore`) are the source of truth and
the DB says which panoramas are ready (`ready_set`), so the index can always be rebuilt
(`rebuild`); it is kept in step with the DB cheaply (`sync`, polled by `refresher`) and
snapshotted to ``<data_dir>/index/`` (`snapshot`) so a restart need not re-read every file.
The vectors and the search live in a backend (`backend.IndexBackend`) picked from the
settings by `backend_choice` (the exact FAISS index, or in compact mode the coarse-to-fine one
once the database is large); the index HOLDS a `serving.ServingIndex`, which keeps it behind
the lock with the PCA whitening, the search and the move to another backend as the database
grows, and forwards those to it. This class adds the DB, the descriptor files (`vectors`:
whitening fitted on rebuild) and the snapshots, and knows no backend by name. A rebuild builds the new backend while the old one serves.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from sqlalchemy import Engine

from app.core.config import Settings
from app.exceptions import StorageError
from app.index import ready_set, snapshot, vectors
from app.index.backend import IndexBackend
from app.index.backend_choice import choose_backends
from app.index.serving import ServingIndex
from app.storage import DescriptorCache, DescriptorStore, StoredDescriptors
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)

#: Descriptor files read per batch by `sync`.
_LOAD_CHUNK = 256


class PanoramaIndex:
    """Thread-safe index of all windows of all ready panoramas of one model.

    ``fingerprint_hash`` is the `VisionModel.fingerprint_hash` of the model serving queries;
    panoramas whose descriptors were made by another model are skipped (with a warning) until
    ``panoloc reindex --re-extract`` has re-extracted them.
    """

    def __init__(self, settings: Settings, fingerprint_hash: str):
        self._serving = ServingIndex(choose_backends(settings))
        self._lock = self._serving.lock
        self.settings = settings
        self.fingerprint_hash = fingerprint_hash
        self.descriptors = DescriptorStore(settings.data_dir)
        self.descriptor_cache = DescriptorCache(self.descriptors)
        self.index_dir = Path(settings.index_dir)
        self._summary: ready_set.ReadySummary | None = None
        #: panorama ids skipped (fingerprint mismatch, unreadable file) at the current summary
        self._skipped: set[int] = set()
        #: ids removed by `remove`, with the generation they were removed at (see `sync`)
        self._generation = 0
        self._tombstones: dict[int, int] = {}

    # --- what the serving index answers ----------------------------------------------------
    def __len__(self) -> int:
        """Number of window vectors in the index."""
        return len(self._serving)

    def __contains__(self, panorama_id: object) -> bool:
        return panorama_id in self._serving

    @property
    def n_panoramas(self) -> int:
        return self._serving.n_panoramas

    @property
    def panorama_ids(self) -> set[int]:
        return self._serving.panorama_ids

    @property
    def dim(self) -> int | None:
        """Dimension of the vectors in the index (after whitening)."""
        return self._serving.dim

    @property
    def is_compact(self) -> bool:
        """True when the backend of a large database (compact mode's) serves the searches."""
        return self._serving.is_compact

    @property
    def fovs_deg(self) -> list[float]:
        """The window FOVs (sub-index keys, degrees) the index holds, ascending."""
        return self._serving.fovs_deg

    @property
    def backend(self) -> IndexBackend:
        """The backend serving now (read it under no assumption that it stays: a rebuild or an
        upgrade replaces it)."""
        return self._serving.backend

    @property
    def whitening(self) -> PCAWhitening | None:
        return self._serving.whitening

    def search(self, query_vec: np.ndarray, top_n: int,
               allowed_ids: set[int] | list[int] | None = None,
               fov_deg: float | None = None) -> list[tuple[int, float]]:
        """`ServingIndex.search`: best-first ``(panorama_id, best_window_score)`` of up to
        ``top_n`` distinct panoramas for the RAW query descriptor."""
        return self._serving.search(query_vec, top_n, allowed_ids, fov_deg)

    def to_search_space(self, X: np.ndarray) -> np.ndarray:
        """Raw descriptors ``(N, D)`` -> the space the index compares in (`ServingIndex`)."""
        return self._serving.to_search_space(X)

    def upgrade_backend_if_due(self) -> bool:
        """Move to the backend the size calls for (`ServingIndex.upgrade_backend_if_due`)."""
        return self._serving.upgrade_backend_if_due()

    # --- building ------------------------------------------------------------------------
    def _add(self, pid: int, stored: StoredDescriptors) -> None:
        """Add (or replace) one panorama's windows (caller holds the lock)."""
        raw_dim = stored.windows.dim
        if not self._serving.admits_dim(raw_dim):
            logger.warning("panorama %d has %d-dim descriptors, the index %d: left out", pid,
                           raw_dim, self._serving.input_dim)
            self._skipped.add(pid)
            return
        # The backend's add replaces a panorama it holds (in place: a shared Milvus collection
        # never lacks it meanwhile); its cached descriptors may have changed (re-extraction).
        self.descriptor_cache.forget(pid)
        self._serving.add_vectors(pid, vectors.index_vectors(stored, self.whitening),
                                  stored.windows.fov_deg)

    def _remove_locked(self, pid: int) -> bool:
        self.descriptor_cache.forget(pid)  # its descriptors may change (re-extraction)
        return self._serving.remove(pid)

    def _usable(self, engine: Engine) -> tuple[dict[int, str | None], list[int], list[int]]:
        """The DB's ready panoramas (id -> fingerprint), and those ``(usable, stale)``."""
        ready = ready_set.ready_fingerprints(engine)
        return (ready, *ready_set.split_by_model(ready, self.fingerprint_hash))

    def _install_synced(self, backend: IndexBackend, input_dim: int | None,
                        whitening: PCAWhitening | None, summary: ready_set.ReadySummary,
                        skipped: set[int]) -> None:
        """Serve a rebuild's or a snapshot's ``backend``, in step with the DB at ``summary``
        (caller holds the lock)."""
        self._serving.install(backend, input_dim, whitening)
        self.descriptor_cache.clear()
        self._summary, self._skipped = summary, skipped
        self._tombstones.clear()

    def rebuild(self, engine: Engine) -> None:
        """Build a fresh index from the DB's ready panoramas and their descriptor files (the
        old index serves until the swap)."""
        summary = ready_set.summary(engine)
        _, usable, stale = self._usable(engine)
        if stale:
            logger.warning(
                "%d ready panorama(s) were described by another model (ids %s...): skipped; run "
                "`panoloc reindex --re-extract`", len(stale), stale[:10],
            )
        kind = self._serving.backends.for_size(len(usable))
        whitening_dim = self.settings.whitening_dim if self.settings.whitening else None
        built = vectors.build_backend(kind, self.descriptors, usable, whitening_dim)
        with self._lock:
            self._install_synced(built.backend, built.input_dim, built.whitening, summary,
                                 set(stale) | built.skipped)
        logger.info("index rebuilt (%s): %d panoramas, %d vectors", kind.name, self.n_panoramas, len(self))

    def sync(self, engine: Engine) -> bool:
        """Bring the index in line with the DB: add newly ready panoramas, drop the ones no
        longer ready. One aggregate query when nothing changed. True when the index changed."""
        summary = ready_set.summary(engine)
        with self._lock:
            if summary == self._summary:
                return False
            generation = self._generation
            indexed = set(self.backend.windows)
            skipped = set(self._skipped)
        ready, usable, stale = self._usable(engine)
        usable_set = set(usable)
        to_add = sorted(usable_set - indexed - skipped)
        for pid in sorted(set(stale) - skipped):
            logger.warning(
                "panorama %d was described by another model: not indexed; run "
                "`panoloc reindex --re-extract`", pid,
            )
        changed = False
        with self._lock:
            for pid in sorted(set(self.backend.windows) - usable_set):
                changed |= self._remove_locked(pid)
        bad: list[int] = []
        # In batches: a large backlog (a first start over a big database) is never all in RAM.
        for lo in range(0, len(to_add), _LOAD_CHUNK):
            loaded, bad_part = vectors.load_many(self.descriptors, to_add[lo:lo + _LOAD_CHUNK])
            bad += bad_part
            with self._lock:
                for pid, stored in loaded.items():
                    # Removed by `remove` (the API deleting it) but the DB we read still had
                    # it: it stays removed until the DB no longer lists it as ready.
                    if pid in self._tombstones:
                        continue
                    self._add(pid, stored)
                    changed = True
        with self._lock:
            self._skipped = (skipped & set(ready)) | set(stale) | set(bad)
            self._tombstones = {
                p: g for p, g in self._tombstones.items() if p in ready or g > generation
            }
            self._summary = summary
        if changed:
            logger.info("index synced: %d panoramas, %d vectors", self.n_panoramas, len(self))
            self.upgrade_backend_if_due()
        return changed

    def remove(self, panorama_id: int) -> bool:
        """Forget a panorama now (its windows stop matching immediately)."""
        with self._lock:
            self._generation += 1
            self._tombstones[int(panorama_id)] = self._generation
            return self._remove_locked(int(panorama_id))

    # --- snapshot ------------------------------------------------------------------------
    @property
    def _snapshot_key(self) -> snapshot.SnapshotKey:
        return snapshot.SnapshotKey(self.fingerprint_hash, self.settings.whitening)

    def snapshot(self) -> None:
        """Write the index to ``<data_dir>/index/`` atomically: staged under the lock, written
        without it (`app.index.snapshot`). `StorageError` when it cannot be written."""
        with self._lock:
            backend = self.backend
            state = snapshot.Snapshot(backend, self._serving.input_dim, self.whitening)
            staged = snapshot.stage(self.index_dir, self._snapshot_key, state,
                                    self._serving.backends.kinds[backend.name])
        snapshot.commit(self.index_dir, staged)

    def _try_load_snapshot(self, engine: Engine) -> str | None:
        """Load the snapshot if it is exactly right for the DB and model; else the reason."""
        summary = ready_set.summary(engine)
        _, usable, _ = self._usable(engine)
        loaded = snapshot.load(self.index_dir, self._snapshot_key, usable, self._serving.backends.kinds)
        if isinstance(loaded, str):
            return loaded
        with self._lock:
            self._install_synced(loaded.backend, loaded.input_dim, loaded.whitening, summary, set())
        return None

    def load_or_rebuild(self, engine: Engine) -> str:
        """On start: load the snapshot when it matches the DB and model and verifies, else
        rebuild and write a new snapshot. Returns ``"loaded"`` or ``"rebuilt"``."""
        snapshot.remove_stale_part_files(self.index_dir)
        reason = self._try_load_snapshot(engine)
        if reason is None:
            logger.info("index snapshot loaded: %d panoramas, %d vectors", self.n_panoramas, len(self))
            # The DB may have moved between the checks and now: catch up.
            self.sync(engine)
            self.upgrade_backend_if_due()  # e.g. an exact snapshot, now in compact mode
            return "loaded"
        logger.info("rebuilding the index from descriptors: %s", reason)
        self.rebuild(engine)
        try:
            self.snapshot()
        except StorageError as exc:
            logger.warning("index built but not snapshotted: %s", exc.message)
        return "rebuilt"
