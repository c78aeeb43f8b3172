"""The FAISS side of the index: one sub-index per window FOV, and the search over them.

FAISS ids encode both keys: ``label = panorama_id << WINDOW_BITS | window_index`` (the index of
the window in the panorama's whole `WindowSet`, whatever its FOV), so removing a panorama is one
id range and a panorama can never be in the index twice. Scores are inner products of
L2-normalised descriptors (cosine), higher is better.

Every panorama has windows at several FOVs (``WindowConfig.fovs_deg``). Each FOV (rounded to
``FOV_KEY_DECIMALS``) has its own FAISS sub-index of the configured factory: a query of known
FOV searches only the sub-index of the nearest FOV (`app.vision.windows.nearest_fov`, the rule
the ranking uses to pick the windows it scores), a third of the work at the default three
FOVs; a query of unknown FOV searches them all and keeps each panorama's best window.
"""

from __future__ import annotations

import logging

import faiss
import numpy as np

from app.vision.windows import nearest_fov

logger = logging.getLogger(__name__)

#: Low bits of a FAISS label hold the window index (up to ~1M windows per panorama).
WINDOW_BITS = 20
#: Sub-indices are keyed by the window FOV rounded to this many decimals (degrees).
FOV_KEY_DECIMALS = 2
#: An IVF index needs this many training vectors per list before it is worth training.
_MIN_TRAIN_PER_LIST = 39


def labels_for(panorama_id: int, n_windows: int) -> np.ndarray:
    return (np.int64(panorama_id) << WINDOW_BITS) + np.arange(n_windows, dtype=np.int64)


def fov_key(fov_deg: float) -> float:
    """The sub-index key of a window FOV (degrees, rounded to ``FOV_KEY_DECIMALS``)."""
    return round(float(fov_deg), FOV_KEY_DECIMALS)


def fov_groups(fov_deg: np.ndarray) -> dict[float, np.ndarray]:
    """FOV key -> indices (ascending) of the windows of that FOV."""
    keys = np.round(np.asarray(fov_deg, dtype=np.float64), FOV_KEY_DECIMALS)
    return {float(k): np.flatnonzero(keys == k) for k in np.unique(keys)}


def new_faiss_index(factory: str, dim: int, train: np.ndarray | None, nprobe: int) -> faiss.Index:
    """An empty inner-product index of ``factory`` with ids (trained on ``train`` when it needs
    training); falls back to exact ``Flat`` when there are too few vectors to train on."""
    metric = faiss.METRIC_INNER_PRODUCT
    if factory.strip().lower() in ("flat", "idmap,flat", "idmap2,flat"):
        return faiss.index_factory(dim, "IDMap2,Flat", metric)
    index = faiss.index_factory(dim, factory, metric)
    ivf = faiss.try_extract_index_ivf(index)
    if not index.is_trained:
        n_needed = max(256, (ivf.nlist if ivf is not None else 1) * _MIN_TRAIN_PER_LIST)
        if train is None or len(train) < n_needed:
            logger.warning(
                "index factory %r needs >= %d training vectors, have %d: using exact Flat "
                "until `panoloc reindex` with more panoramas",
                factory, n_needed, 0 if train is None else len(train),
            )
            return faiss.index_factory(dim, "IDMap2,Flat", metric)
        index.train(np.ascontiguousarray(train, dtype=np.float32))
    if ivf is None:
        index = faiss.IndexIDMap2(index)
    else:
        ivf.nprobe = nprobe
    return index


class WindowIndex:
    """The window vectors of many panoramas in one FAISS sub-index per window FOV.

    Not thread-safe: the owner (`app.index.facade.PanoramaIndex`) serialises every call.
    ``sub_indices``: FOV key (degrees) -> FAISS index; ``fov_windows``: FOV key -> panorama id
    -> number of its windows in that sub-index; ``windows``: panorama id -> its window count
    over all FOVs.
    """

    def __init__(self, factory: str, nprobe: int, dim: int | None = None):
        self.factory = factory
        self.nprobe = nprobe
        self.dim = dim  # of the vectors held (after whitening); set by the first add
        self.sub_indices: dict[float, faiss.Index] = {}
        self.fov_windows: dict[float, dict[int, int]] = {}
        self.windows: dict[int, int] = {}
        self.n_vectors = 0

    def __len__(self) -> int:
        return self.n_vectors

    @property
    def fovs_deg(self) -> list[float]:
        return sorted(self.sub_indices)

    def build(self, vectors: dict[int, np.ndarray], fov_deg: dict[int, np.ndarray]) -> None:
        """Fill an empty index with ``vectors`` (panorama id -> its window vectors, FOV of each
        in ``fov_deg``); each FOV's sub-index is first trained (when its factory needs it) on
        all the windows of that FOV, then the panoramas are added in id order."""
        by_fov: dict[float, list[np.ndarray]] = {}
        for pid in sorted(vectors):
            if self.dim is None:
                self.dim = vectors[pid].shape[1]
            for key, rows in fov_groups(fov_deg[pid]).items():
                by_fov.setdefault(key, []).append(vectors[pid][rows])
        for key in sorted(by_fov):
            train = np.concatenate(by_fov[key])
            self.sub_indices[key] = new_faiss_index(self.factory, self.dim, train, self.nprobe)
        del by_fov
        for pid in sorted(vectors):
            self.add(pid, vectors[pid], fov_deg[pid])

    def add(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        """Add one panorama's window vectors ``x (N, dim)``, each to the sub-index of its FOV
        (``fov_deg (N,)``); a panorama already present is replaced."""
        if pid in self.windows:  # never twice
            self.remove(pid)
        if self.dim is None:
            self.dim = x.shape[1]
        labels = labels_for(pid, len(x))
        for key, rows in fov_groups(fov_deg).items():
            part = np.ascontiguousarray(x[rows])
            index = self.sub_indices.get(key)
            if index is None:  # a FOV first seen after the build: trained on this panorama
                index = self.sub_indices[key] = new_faiss_index(self.factory, self.dim, part, self.nprobe)
            index.add_with_ids(part, labels[rows])
            self.fov_windows.setdefault(key, {})[pid] = len(rows)
        self.windows[pid] = len(x)
        self.n_vectors += len(x)

    def remove(self, pid: int) -> bool:
        """Drop every window of a panorama from every sub-index; False when it was not in."""
        if self.windows.pop(pid, None) is None:
            return False
        lo = int(pid) << WINDOW_BITS
        for key, index in self.sub_indices.items():
            if self.fov_windows.get(key, {}).pop(pid, None) is None:
                continue
            removed = index.remove_ids(faiss.IDSelectorRange(lo, lo + (1 << WINDOW_BITS)))
            self.n_vectors -= int(removed)
        return True

    def search(
        self, q: np.ndarray, top_n: int, allowed_ids=None, fov_deg: float | None = None
    ) -> list[tuple[int, float]]:
        """Best-first ``(panorama_id, best_window_score)`` for up to ``top_n`` distinct
        panoramas; ``q (1, dim)`` float32 in the space of the stored vectors. ``fov_deg``:
        only the sub-index of the nearest FOV (None: all). See `PanoramaIndex.search`."""
        keys = [key for key, index in self.sub_indices.items() if index.ntotal > 0]
        if not keys or self.n_vectors == 0 or top_n <= 0:
            return []
        if fov_deg is not None:
            keys = [float(nearest_fov(keys, float(fov_deg)))]
        allowed = selector = None
        if allowed_ids is not None:
            allowed = sorted(int(p) for p in allowed_ids if int(p) in self.windows)
            if not allowed:
                return []
            # Labels of every window of the allowed panoramas: valid in every sub-index.
            selector = faiss.IDSelectorBatch(
                np.concatenate([labels_for(p, self.windows[p]) for p in allowed])
            )
        best: dict[int, float] = {}
        for key in sorted(keys):
            for pid, score in self._search_one(key, q, top_n, allowed, selector).items():
                if pid not in best or score > best[pid]:
                    best[pid] = score
        return sorted(best.items(), key=lambda kv: -kv[1])[:top_n]

    def _search_one(
        self, key: float, q: np.ndarray, top_n: int, allowed: list[int] | None, selector
    ) -> dict[int, float]:
        """Panorama id -> best window score in the sub-index of FOV ``key``, for at least
        ``top_n`` distinct panoramas when it has them. The top ``top_n`` of the union over
        sub-indices is then the top ``top_n`` over all windows."""
        index = self.sub_indices[key]
        counts = self.fov_windows.get(key, {})
        if allowed is not None:
            n_candidates = sum(counts.get(p, 0) for p in allowed)
            params = self._search_params(index, selector, exhaustive=True)
        else:
            n_candidates = int(index.ntotal)
            params = self._search_params(index, None, exhaustive=False)
        if n_candidates == 0:
            return {}
        mean_windows = max(1, int(index.ntotal) // max(1, len(counts)))
        k = min(n_candidates, max(64, top_n * mean_windows))
        while True:  # grow k until top_n distinct panoramas (a panorama owns many windows)
            scores, labels_found = index.search(q, k, params=params)
            valid = labels_found[0] >= 0
            best: dict[int, float] = {}
            for label, score in zip(labels_found[0][valid], scores[0][valid]):
                pid = int(label) >> WINDOW_BITS
                if pid not in best:  # results are best-first: the first is the best
                    best[pid] = float(score)
            if len(best) >= top_n or k >= n_candidates or valid.sum() < k:
                return best
            k = min(n_candidates, k * 4)

    def _search_params(self, index: faiss.Index, selector, exhaustive: bool):
        ivf = faiss.try_extract_index_ivf(index)
        if ivf is not None:
            # With a candidate filter, scan every list: the allowed panoramas may sit anywhere.
            nprobe = ivf.nlist if exhaustive else self.nprobe
            return faiss.SearchParametersIVF(sel=selector, nprobe=nprobe) if selector else (
                faiss.SearchParametersIVF(nprobe=nprobe)
            )
        return faiss.SearchParameters(sel=selector) if selector is not None else None
