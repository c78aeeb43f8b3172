"""`PanoramaIndex`: the searchable index over every window of every ready panorama.

Derived data: the descriptor files (`app.storage.DescriptorStore`) are the source of truth and
the DB says which panoramas are ready (`ready_set`), so the index can always be rebuilt
(`rebuild`); it is kept in step with the DB cheaply (`sync`, polled by `refresher`) and
snapshotted to ``<data_dir>/index/`` (`snapshot`) so a restart need not re-read every file.
The vectors and the search live in `faiss_index.WindowIndex` (every window in RAM, exact) or,
with ``index_mode=compact`` once the database holds ``index_compact_min_panoramas``, in
`compact_index.CompactIndex` (a coarse index in RAM, exact re-scoring from memory-mapped
windows); this class adds the lock, the DB, the descriptor files and the PCA whitening
(`vectors`: fitted on rebuild, applied to the stored vectors and to every query).

Compact mode: a rebuild of at least the threshold builds the compact index straight from the
descriptor files (streamed, never all in RAM); an exact index that grows past the threshold
(`sync`) or is loaded past it is converted: its windows are written to the store under the
lock (seconds), the coarse index is trained and filled without it while the exact index keeps
serving, and the changes made meanwhile are replayed before the swap.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np
from sqlalchemy import Engine

from app.core.config import Settings
from app.exceptions import StorageError
from app.index import ready_set, snapshot, vectors
from app.index.compact_index import CompactConfig, CompactIndex, iter_window_index
from app.index.faiss_index import WindowIndex
from app.storage import DescriptorCache, DescriptorStore, StoredDescriptors
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)

#: Compact-mode rebuilds fit the whitening on at most this many panoramas (all, in exact mode).
WHITENING_SAMPLE_PANORAMAS = 2000
#: Descriptor files read per batch by a streamed (compact) rebuild.
_LOAD_CHUNK = 256


def compact_config(settings: Settings) -> CompactConfig:
    return CompactConfig(
        factory=settings.index_compact_factory,
        nlist=settings.index_compact_nlist,
        nprobe=settings.index_compact_nprobe,
        window_step=settings.index_compact_window_step,
        candidates=settings.index_compact_candidates,
    )


class PanoramaIndex:
    """Thread-safe index of all windows of all ready panoramas of one model.

    ``fingerprint_hash`` is the `VisionModel.fingerprint_hash` of the model serving queries;
    panoramas whose descriptors were made by another model are skipped (with a warning) until
    ``panoloc reindex --re-extract`` has re-extracted them.
    """

    def __init__(self, settings: Settings, fingerprint_hash: str):
        self.settings = settings
        self.fingerprint_hash = fingerprint_hash
        self.descriptors = DescriptorStore(settings)
        self.descriptor_cache = DescriptorCache(self.descriptors)
        self.index_dir = Path(settings.index_dir)
        self.factory = settings.index_factory
        self.whitening: PCAWhitening | None = None  # when enabled and learned
        self.mode = settings.index_mode
        self.compact_config = compact_config(settings)
        self.windows_index: WindowIndex | CompactIndex = WindowIndex(self.factory, settings.index_nprobe)
        self._input_dim: int | None = None  # raw descriptors (and queries)
        self._lock = threading.RLock()
        self._summary: ready_set.ReadySummary | None = None
        #: panorama ids skipped (fingerprint mismatch, unreadable file) at the current summary
        self._skipped: set[int] = set()
        #: ids removed by `remove`, with the generation they were removed at (see `sync`)
        self._generation = 0
        self._tombstones: dict[int, int] = {}
        #: While an exact index is being converted to compact: the adds and removes since.
        self._changes: list[tuple[int, np.ndarray | None, np.ndarray | None]] | None = None

    # --- sizes -------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of window vectors in the index."""
        return len(self.windows_index)

    @property
    def n_panoramas(self) -> int:
        return len(self.windows_index.windows)

    @property
    def panorama_ids(self) -> set[int]:
        with self._lock:
            return set(self.windows_index.windows)

    def __contains__(self, panorama_id: object) -> bool:
        return panorama_id in self.windows_index.windows

    @property
    def dim(self) -> int | None:
        """Dimension of the vectors in the index (after whitening)."""
        return self.windows_index.dim

    @property
    def is_compact(self) -> bool:
        """True when the compact (coarse-to-fine) index serves the searches."""
        return isinstance(self.windows_index, CompactIndex)

    @property
    def fovs_deg(self) -> list[float]:
        """The window FOVs (sub-index keys, degrees) the index holds, ascending."""
        with self._lock:
            return self.windows_index.fovs_deg

    # --- building ------------------------------------------------------------------------
    def _add(self, pid: int, stored: StoredDescriptors) -> None:
        """Add (or replace) one panorama's windows (caller holds the lock)."""
        raw_dim = stored.windows.dim
        if self._input_dim is not None and raw_dim != self._input_dim:
            logger.warning(
                "panorama %d has %d-dim descriptors, the index %d: left out", pid, raw_dim, self._input_dim
            )
            self._skipped.add(pid)
            return
        self._remove_locked(pid)  # never twice: replace
        if self._input_dim is None:
            self._input_dim = raw_dim
        x = vectors.index_vectors(stored, self.whitening)
        self.windows_index.add(pid, x, stored.windows.fov_deg)
        if self._changes is not None:
            self._changes.append((pid, x, np.asarray(stored.windows.fov_deg)))

    def _remove_locked(self, pid: int) -> bool:
        self.descriptor_cache.forget(pid)
        if self._changes is not None:
            self._changes.append((pid, None, None))
        return self.windows_index.remove(pid)

    def _wants_compact(self, n_panoramas: int) -> bool:
        return self.mode == "compact" and n_panoramas >= self.settings.index_compact_min_panoramas

    def rebuild(self, engine: Engine) -> None:
        """Build a fresh index from the DB's ready panoramas and their descriptor files."""
        ready_summary = ready_set.summary(engine)
        ready = ready_set.ready_fingerprints(engine)
        usable, stale = ready_set.split_by_model(ready, self.fingerprint_hash)
        if stale:
            logger.warning(
                "%d ready panorama(s) were described by another model (ids %s...): skipped; run "
                "`panoloc reindex --re-extract`", len(stale), stale[:10],
            )
        if self._wants_compact(len(usable)):
            self._rebuild_compact(ready_summary, usable, stale)
            return
        loaded, bad = vectors.load_many(self.descriptors, usable)
        with self._lock:
            self._changes = None
            self.whitening = None
            if self.settings.whitening:
                self.whitening = vectors.fit_whitening(loaded, self.settings.whitening_dim)
            self.windows_index = WindowIndex(self.factory, self.settings.index_nprobe)
            self._input_dim = None
            self.descriptor_cache.clear()
            self._skipped = set(stale) | set(bad)
            if loaded:
                self._input_dim = loaded[min(loaded)].windows.dim
                xs = {pid: vectors.index_vectors(s, self.whitening)
                      for pid, s in loaded.items() if s.windows.dim == self._input_dim}
                self.windows_index.build(xs, {p: loaded[p].windows.fov_deg for p in xs})
                for pid in sorted(set(loaded) - set(xs)):
                    self._add(pid, loaded[pid])  # descriptors of another dim: warned, skipped
            self._summary = ready_summary
            self._tombstones.clear()
        logger.info("index rebuilt: %d panoramas, %d vectors", self.n_panoramas, len(self))

    def _rebuild_compact(self, ready_summary, usable: list[int], stale: list[int]) -> None:
        """`rebuild` in compact mode: the descriptor files are read once, in batches, and
        streamed into a new `CompactIndex` (the old index serves until the swap)."""
        whitening = None
        if self.settings.whitening:
            rng = np.random.default_rng(0)
            sample = sorted(rng.choice(usable, size=min(len(usable), WHITENING_SAMPLE_PANORAMAS),
                                       replace=False).tolist())
            whitening = vectors.fit_whitening(vectors.load_many(self.descriptors, sample)[0],
                                              self.settings.whitening_dim)
        skipped: set[int] = set(stale)
        input_dim: list[int] = []

        def items():
            for lo in range(0, len(usable), _LOAD_CHUNK):
                loaded, bad = vectors.load_many(self.descriptors, usable[lo:lo + _LOAD_CHUNK])
                skipped.update(bad)
                for pid, stored in loaded.items():
                    if not input_dim:
                        input_dim.append(stored.windows.dim)
                    if stored.windows.dim != input_dim[0]:
                        logger.warning("panorama %d has %d-dim descriptors, the index %d: left "
                                       "out", pid, stored.windows.dim, input_dim[0])
                        skipped.add(pid)
                        continue
                    yield pid, vectors.index_vectors(stored, whitening), stored.windows.fov_deg

        built = CompactIndex.build(items(), len(usable), self.compact_config, self.index_dir)
        with self._lock:
            self._changes = None
            self.whitening = whitening
            self.windows_index = built
            self._input_dim = input_dim[0] if input_dim else None
            self.descriptor_cache.clear()
            self._skipped = skipped
            self._summary = ready_summary
            self._tombstones.clear()
        logger.info("compact index rebuilt: %d panoramas, %d windows", self.n_panoramas, len(self))

    def convert_to_compact_if_due(self) -> bool:
        """In compact mode, turn an exact index that has reached the threshold into a compact
        one (see the module docstring); True when it did. Searches go on meanwhile."""
        with self._lock:
            if (self.is_compact or self._changes is not None
                    or not self._wants_compact(self.n_panoramas)):
                return False
            items = iter_window_index(self.windows_index)
            if items is None:
                logger.warning("index factory %r cannot be read back: the compact index will be "
                               "built by the next rebuild (`panoloc reindex`)", self.factory)
                return False
            store, train, nlist = CompactIndex.write_windows(
                items, self.n_panoramas, self.compact_config, self.index_dir)
            changes: list = []
            self._changes = changes
        try:
            built = CompactIndex.from_store(store, train, nlist, self.compact_config)
        except BaseException:
            with self._lock:
                if self._changes is changes:
                    self._changes = None
            raise
        with self._lock:
            if self._changes is not changes:  # a rebuild replaced the index meanwhile
                return False
            self._changes = None
            for pid, x, fov in changes:  # in order: an add replaces, a remove forgets
                if x is None:
                    built.remove(pid)
                else:
                    built.add(pid, x, fov)
            self.windows_index = built
        logger.info("index converted to compact: %d panoramas (%d changes replayed)",
                    self.n_panoramas, len(changes))
        return True

    def sync(self, engine: Engine) -> bool:
        """Bring the index in line with the DB: add newly ready panoramas, drop the ones no
        longer ready. One aggregate query when nothing changed. True when the index changed."""
        summary = ready_set.summary(engine)
        with self._lock:
            if summary == self._summary:
                return False
            generation = self._generation
            indexed = set(self.windows_index.windows)
            skipped = set(self._skipped)
        ready = ready_set.ready_fingerprints(engine)
        usable, stale = ready_set.split_by_model(ready, self.fingerprint_hash)
        usable_set = set(usable)
        to_add = sorted(usable_set - indexed - skipped)
        for pid in sorted(set(stale) - skipped):
            logger.warning(
                "panorama %d was described by another model: not indexed; run "
                "`panoloc reindex --re-extract`", pid,
            )
        changed = False
        with self._lock:
            for pid in sorted(set(self.windows_index.windows) - usable_set):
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
            self.convert_to_compact_if_due()
        return changed

    def remove(self, panorama_id: int) -> bool:
        """Forget a panorama now (its windows stop matching immediately)."""
        with self._lock:
            self._generation += 1
            self._tombstones[int(panorama_id)] = self._generation
            return self._remove_locked(int(panorama_id))

    # --- searching -----------------------------------------------------------------------
    def search(
        self,
        query_vec: np.ndarray,
        top_n: int,
        allowed_ids: set[int] | list[int] | None = None,
        fov_deg: float | None = None,
    ) -> list[tuple[int, float]]:
        """Best-first ``(panorama_id, best_window_score)`` for up to ``top_n`` DISTINCT
        panoramas (restricted to ``allowed_ids`` when given). ``query_vec``: the raw
        (L2-normalised) query descriptor; the index applies its whitening itself. ``fov_deg``
        (the query's horizontal FOV, degrees, when known): only the windows of the FOV nearest
        to it (`nearest_fov`) are searched, as the ranking scores only those; None: every FOV's
        windows, each panorama scored by its best one (`WindowIndex.search`)."""
        if top_n <= 0:
            return []
        q = np.asarray(query_vec, dtype=np.float32).reshape(1, -1)
        with self._lock:
            if len(self.windows_index) == 0:
                return []
            if q.shape[1] != self._input_dim:
                raise ValueError(
                    f"query descriptor has {q.shape[1]} dims, the index holds {self._input_dim}"
                )
            q = vectors.to_search_space(q, self.whitening)
            return self.windows_index.search(q, top_n, allowed_ids, fov_deg)

    def to_search_space(self, X: np.ndarray) -> np.ndarray:
        """Raw descriptors ``(N, D)`` -> the space the index compares in (whitened when the
        index whitens), float32: what the ranking's windows and query must be in too."""
        return vectors.to_search_space(X, self.whitening)

    # --- snapshot ------------------------------------------------------------------------
    @property
    def _snapshot_key(self) -> snapshot.SnapshotKey:
        return snapshot.SnapshotKey(self.fingerprint_hash, self.factory, self.settings.whitening,
                                    self.mode, self.compact_config.key)

    def snapshot(self) -> None:
        """Write the index to ``<data_dir>/index/`` atomically (`app.index.snapshot.write`, or
        `stage_compact` + `commit_compact` for a compact index)."""
        with self._lock:
            state = snapshot.Snapshot(self.windows_index, self._input_dim, self.whitening)
            compact = self.is_compact
            if compact:
                try:
                    staged = snapshot.stage_compact(self.index_dir, self._snapshot_key, state)
                except OSError as exc:
                    raise StorageError(f"could not write the index snapshot to "
                                       f"{self.index_dir}: {exc}") from exc
            else:
                manifest, blobs = snapshot.serialise(self._snapshot_key, state)
        if compact:
            snapshot.commit_compact(self.index_dir, staged)
        else:
            snapshot.write(self.index_dir, manifest, blobs, state.whitening)

    def _try_load_snapshot(self, engine: Engine) -> str | None:
        """Load the snapshot if it is exactly right for the DB and model; else the reason."""
        summary = ready_set.summary(engine)
        usable, _ = ready_set.split_by_model(ready_set.ready_fingerprints(engine), self.fingerprint_hash)
        loaded = snapshot.load(self.index_dir, self._snapshot_key, usable, self.settings.index_nprobe,
                               self.compact_config)
        if isinstance(loaded, str):
            return loaded
        with self._lock:
            self._changes = None
            self.windows_index = loaded.windows
            self._input_dim = loaded.input_dim
            self.whitening = loaded.whitening
            self.descriptor_cache.clear()
            self._summary = summary
            self._skipped = set()
            self._tombstones.clear()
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
            self.convert_to_compact_if_due()  # an exact snapshot, now in compact mode
            return "loaded"
        logger.info("rebuilding the index from descriptors: %s", reason)
        self.rebuild(engine)
        try:
            self.snapshot()
        except StorageError as exc:
            logger.warning("index built but not snapshotted: %s", exc.message)
        return "rebuilt"
