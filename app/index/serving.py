"""`ServingIndex`: the in-memory part of `facade.PanoramaIndex` (which holds one), knowing
neither the DB nor the descriptor files: the serving backend (`backend.IndexBackend`) behind one lock, the PCA
whitening it compares in (applied to every query: `vectors.to_search_space`), the sizes, the
search, and the move to another backend while searches go on (`upgrade_backend_if_due`).

An upgrade (`BackendChoice.upgrade_for`: in compact mode, an exact index that reached the
threshold) reads the windows back from the serving backend into the new one under the lock
(seconds), trains the new one without it while the old keeps serving, and replays the adds
and removes made meanwhile before the swap.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from app.index import vectors
from app.index.backend import IndexBackend
from app.index.backend_choice import BackendChoice
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)


class ServingIndex:
    """Thread-safe: every call takes the (re-entrant) lock, which a holder takes too (`lock`)
    to make several calls one step. ``backends`` says which backend kinds may serve; an index
    starts with an empty one of the base kind."""

    def __init__(self, backends: BackendChoice):
        self.backends = backends
        self.backend: IndexBackend = backends.base.empty()
        self.whitening: PCAWhitening | None = None  # when enabled and learned
        self._input_dim: int | None = None  # raw descriptors (and queries)
        self._lock = threading.RLock()
        #: While the backend is being upgraded: the adds and removes since.
        self._changes: list[tuple[int, np.ndarray | None, np.ndarray | None]] | None = None

    @property
    def lock(self) -> threading.RLock:
        """The lock every call takes (re-entrant)."""
        return self._lock

    @property
    def input_dim(self) -> int | None:
        """Dimension of the raw descriptors (and queries) the index takes; None while empty."""
        return self._input_dim

    # --- sizes -------------------------------------------------------------------------
    def __len__(self) -> int:
        """Number of window vectors in the index."""
        return len(self.backend)

    @property
    def n_panoramas(self) -> int:
        return len(self.backend.windows)

    @property
    def panorama_ids(self) -> set[int]:
        with self._lock:
            return set(self.backend.windows)

    def __contains__(self, panorama_id: object) -> bool:
        return panorama_id in self.backend.windows

    @property
    def dim(self) -> int | None:
        """Dimension of the vectors in the index (after whitening)."""
        return self.backend.dim

    @property
    def is_compact(self) -> bool:
        """True when the backend of a large database (compact mode's) serves the searches."""
        return self.backends.upgrade is not None and self.backend.name == self.backends.upgrade.name

    @property
    def fovs_deg(self) -> list[float]:
        """The window FOVs (sub-index keys, degrees) the index holds, ascending."""
        with self._lock:
            return self.backend.fovs_deg

    # --- changing ------------------------------------------------------------------------
    def install(self, backend: IndexBackend, input_dim: int | None,
                whitening: PCAWhitening | None) -> None:
        """Serve ``backend`` from now on; an upgrade under way is void."""
        with self._lock:
            self._changes = None
            self.backend, self._input_dim, self.whitening = backend, input_dim, whitening

    def admits_dim(self, raw_dim: int) -> bool:
        """Whether raw descriptors of ``raw_dim`` fit the index (the first added sets it)."""
        with self._lock:
            if self._input_dim is None:
                self._input_dim = raw_dim
            return raw_dim == self._input_dim

    def add_vectors(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        """Add (or replace) one panorama's windows, already in the search space."""
        with self._lock:
            self.backend.add(pid, x, fov_deg)
            if self._changes is not None:
                self._changes.append((pid, x, np.asarray(fov_deg)))

    def remove(self, pid: int) -> bool:
        """Forget one panorama's windows; True when the index held it."""
        with self._lock:
            if self._changes is not None:
                self._changes.append((pid, None, None))
            return self.backend.remove(pid)

    def upgrade_backend_if_due(self) -> bool:
        """Move the index to the backend its size calls for (see the module docstring); True
        when it did."""
        with self._lock:
            kind = None if self._changes is not None else self.backends.upgrade_for(self.backend)
            if kind is None:
                return False
            items = self.backend.export_windows()
            if items is None:
                logger.warning("the %s index cannot be read back: the %s index will be built by "
                               "the next rebuild (`panoloc reindex`)", self.backend.name, kind.name)
                return False
            finish = kind.prepare(items, self.n_panoramas)
            changes: list = []
            self._changes = changes
        try:
            built = finish()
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
            self.backend = built
        logger.info("index converted to %s: %d panoramas (%d changes replayed)", kind.name,
                    self.n_panoramas, len(changes))
        return True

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
        windows, each panorama scored by its best one (`IndexBackend.search`)."""
        if top_n <= 0:
            return []
        q = np.asarray(query_vec, dtype=np.float32).reshape(1, -1)
        with self._lock:
            if len(self.backend) == 0:
                return []
            if q.shape[1] != self._input_dim:
                raise ValueError(
                    f"query descriptor has {q.shape[1]} dims, the index holds {self._input_dim}"
                )
            q = vectors.to_search_space(q, self.whitening)
            hits = self.backend.search(q, top_n, allowed_ids, fov_deg)
        return [(hit.panorama_id, hit.score) for hit in hits]

    def to_search_space(self, X: np.ndarray) -> np.ndarray:
        """Raw descriptors ``(N, D)`` -> the space the index compares in (whitened when the
        index whitens), float32: what the ranking's windows and query must be in too."""
        return vectors.to_search_space(X, self.whitening)
