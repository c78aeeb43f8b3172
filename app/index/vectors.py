"""From descriptor files to the vectors the index holds: load them, fit the PCA whitening (when
``Settings.whitening``) and apply it. The index stores whitened vectors and whitens every
query with the same `PCAWhitening`, so the two stay comparable."""

from __future__ import annotations

import logging

import numpy as np

from app.exceptions import StorageError
from app.storage import DescriptorStore, StoredDescriptors
from app.vision.whitening import PCAWhitening

logger = logging.getLogger(__name__)


def load_many(store: DescriptorStore, ids: list[int]) -> tuple[dict[int, StoredDescriptors], list[int]]:
    """``(loaded, bad)``: the readable descriptor files of ``ids``, and the ids whose file is
    missing or unreadable (left out of the index, with a warning)."""
    loaded: dict[int, StoredDescriptors] = {}
    bad: list[int] = []
    for pid in ids:
        try:
            loaded[pid] = store.load(pid)
        except StorageError as exc:
            logger.warning("panorama %d left out of the index: %s", pid, exc.message)
            bad.append(pid)
    return loaded, bad


def fit_whitening(loaded: dict[int, StoredDescriptors], dim: int) -> PCAWhitening | None:
    """A PCA whitening to ``dim`` dimensions learned from every window of ``loaded``; None when
    there are too few descriptors to learn one."""
    if not loaded:
        return None
    x = np.concatenate([s.windows.descriptors for s in loaded.values()])
    dim = min(dim, x.shape[1], len(x) - 1)
    if dim < 2:
        logger.warning("too few descriptors (%d) to learn a whitening; not whitening", len(x))
        return None
    whitening = PCAWhitening.fit(x, dim)
    logger.info("learned PCA whitening %d -> %d from %d descriptors", x.shape[1], dim, len(x))
    return whitening


def to_search_space(X: np.ndarray, whitening: PCAWhitening | None) -> np.ndarray:
    """Raw descriptors ``(N, D)`` -> the space the index's vectors are in: ``(N, dim)``
    float32, whitened when ``whitening`` is given. The ONE place the whitening is applied
    (index vectors, queries, and the windows the ranking compares)."""
    if whitening is not None:
        X = whitening.apply(X)
    return np.ascontiguousarray(X, dtype=np.float32)


def index_vectors(stored: StoredDescriptors, whitening: PCAWhitening | None) -> np.ndarray:
    """A panorama's window descriptors as the index stores them (`to_search_space`)."""
    return to_search_space(stored.windows.descriptors, whitening)
