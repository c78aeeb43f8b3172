"""`WindowIndex`, the exact backend (``faiss-exact``): every window of every panorama in RAM,
in one FAISS sub-index per window FOV (`common`).

FAISS labels encode both keys (`app.index.backend.labels_for`: ``panorama_id << WINDOW_BITS |
window_index``, the index of the window in the panorama's whole `WindowSet`, whatever its
FOV), so removing a panorama is one id range and a panorama can never be in the index twice.
A query of known FOV searches only the nearest FOV's sub-index (a third of the work at the
default three FOVs); a query of unknown FOV searches them all and keeps each panorama's best
window. Made, snapshotted and restored by `kinds.ExactKind` (`exact_snapshot`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import faiss
import numpy as np

from app.index.backend import WINDOW_BITS, WindowHit, fov_groups, labels_for
from app.index.faiss.common import new_faiss_index
from app.vision.windows import nearest_fov

logger = logging.getLogger(__name__)

_WINDOW_MASK = (1 << WINDOW_BITS) - 1


class WindowIndex:
    """The window vectors of many panoramas in one FAISS sub-index per window FOV: an
    `app.index.backend.IndexBackend`.

    Not thread-safe: the owner (`app.index.facade.PanoramaIndex`) serialises every call.
    ``sub_indices``: FOV key (degrees) -> FAISS index; ``fov_windows``: FOV key -> panorama id
    -> number of its windows in that sub-index; ``windows``: panorama id -> its window count
    over all FOVs.
    """

    name = "faiss-exact"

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
    ) -> list[WindowHit]:
        """Best first, up to ``top_n`` distinct panoramas with their best window;
        ``q (1, dim)`` float32 in the space of the stored vectors. ``fov_deg``: only the
        sub-index of the nearest FOV (None: all). See `IndexBackend.search`."""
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
        best: dict[int, tuple[float, int]] = {}  # pid -> (score, window)
        for key in sorted(keys):
            for pid, found in self._search_one(key, q, top_n, allowed, selector).items():
                if pid not in best or found[0] > best[pid][0]:
                    best[pid] = found
        top = sorted(best.items(), key=lambda kv: -kv[1][0])[:top_n]
        return [WindowHit(pid, score, window) for pid, (score, window) in top]

    def _search_one(
        self, key: float, q: np.ndarray, top_n: int, allowed: list[int] | None, selector
    ) -> dict[int, tuple[float, int]]:
        """Panorama id -> ``(score, window)`` of its best window in the sub-index of FOV
        ``key``, best first, for at least ``top_n`` distinct panoramas when it has them. The
        top ``top_n`` of the union over sub-indices is then the top ``top_n`` over all
        windows."""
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
            labels, pids = labels_found[0][valid], labels_found[0][valid] >> WINDOW_BITS
            # Results are best-first: a panorama's first result is its best window.
            first = np.sort(np.unique(pids, return_index=True)[1])
            best = dict(zip(pids[first].tolist(), zip(scores[0][valid][first].tolist(),
                                                      (labels[first] & _WINDOW_MASK).tolist())))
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

    # --- reading back ----------------------------------------------------------------------
    def export_windows(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]] | None:
        """``(pid, vectors, fov_deg)`` of every panorama, in window order, read from the FAISS
        codes in place (no descriptor file needed) when every sub-index stores plain float16
        or float32 codes (SQfp16, Flat); None for other factories. The caller must not change
        the index while iterating (the vectors are views of it)."""
        views: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, tuple[int, int]]]] = {}
        for key, index in self.sub_indices.items():
            if index.ntotal == 0:
                continue
            inner = faiss.downcast_index(index.index) if hasattr(index, "id_map") else None
            if isinstance(inner, faiss.IndexScalarQuantizer) and inner.sq.qtype == faiss.ScalarQuantizer.QT_fp16:
                dtype = np.float16
            elif isinstance(inner, faiss.IndexFlat):
                dtype = np.float32
            else:
                return None
            n, dim = int(index.ntotal), int(index.d)
            codes = faiss.rev_swig_ptr(inner.codes.data(), n * inner.code_size)
            vectors = np.frombuffer(codes, dtype=dtype).reshape(n, dim)
            labels = faiss.rev_swig_ptr(index.id_map.data(), n).copy()
            order = np.argsort(labels, kind="stable")  # by pid, then window index
            sorted_pids = labels[order] >> WINDOW_BITS
            starts = np.flatnonzero(np.r_[True, sorted_pids[1:] != sorted_pids[:-1]])
            ends = np.r_[starts[1:], n]
            runs = {int(sorted_pids[s]): (s, e) for s, e in zip(starts.tolist(), ends.tolist())}
            views[key] = (vectors, order, labels[order] & _WINDOW_MASK, runs)

        def generate() -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
            for pid in sorted(self.windows):
                parts, fovs, windows = [], [], []
                for key in sorted(views):
                    vectors, order, window_of, runs = views[key]
                    if pid in runs:
                        s, e = runs[pid]
                        parts.append(np.asarray(vectors[order[s:e]], dtype=np.float32))
                        fovs.append(np.full(e - s, key, dtype=np.float32))
                        windows.append(window_of[s:e])
                rows = np.argsort(np.concatenate(windows), kind="stable")  # WindowSet order
                yield pid, np.concatenate(parts)[rows], np.concatenate(fovs)[rows]

        return generate()
