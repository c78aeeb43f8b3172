"""`CompactIndex`: the coarse-to-fine window index for large databases (``index_mode=compact``).

Stage 1 (coarse, in RAM): for every panorama and FOV, every ``window_step``-th window (in yaw
order) goes into that FOV's FAISS index of the compact factory (default IVF-PQ with 32-byte
codes, `DEFAULT_FACTORY`): ~2 KB per panorama instead of the 92 KB of the exact index. FAISS labels are panorama ids (a panorama owns several coarse vectors), so removing a
panorama is one id range and a GPS prior is one id selector. A query takes the
``candidates`` panoramas with the best coarse scores.

Stage 2 (fine, from disk): the candidates' exact best-window scores are recomputed from all
their float16 windows (`window_store.WindowStore`, memory-mapped), the windows of the nearest
FOV only when the query's FOV is known — the same scores the exact index gives, so
``search`` returns what the exact index returns whenever the exact top panoramas are among the
candidates (bench/index_scale.py measures how often: docs/index-scale.md).

The coarse indices need training: one trained empty index (``template``, trained on a sample
of the coarse vectors of every FOV) is cloned per FOV, including FOVs first seen later. The
facade keeps the exact index until the database reaches ``index_compact_min_panoramas``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from app.index.faiss_index import WINDOW_BITS, fov_groups
from app.index.window_store import SegmentWriter, WindowStore
from app.vision.windows import nearest_fov

logger = logging.getLogger(__name__)

#: ``{nlist}`` is replaced by the number of IVF lists (`auto_nlist` unless configured). Not
#: the 4-bit fast-scan codes (``PQ32x4fs``, 2x smaller and faster to scan): in FAISS 1.16
#: an ``add`` after a ``remove_ids`` on an IVF fast-scan index corrupts it (codes of other
#: panoramas get wrong ids; measured: 10% of the vectors added after a removal no longer find
#: themselves), and panoramas are removed and added all the time.
DEFAULT_FACTORY = "IVF{nlist},PQ32"
#: A coarse search asks each FOV's index for this many vectors per wanted candidate first.
_K_PER_CANDIDATE = 4
#: Training vectors per IVF list (FAISS warns below 39).
_TRAIN_PER_LIST = 64


@dataclass(frozen=True)
class CompactConfig:
    """The compact index's parameters (from `Settings`: ``index_compact_*``)."""

    factory: str = DEFAULT_FACTORY
    nlist: int = 0  # 0: `auto_nlist`
    nprobe: int = 16
    window_step: int = 6
    candidates: int = 200
    #: An ``allowed_ids`` set of at most this many panoramas is scored exactly, no coarse stage.
    exact_max_panoramas: int = 500

    @property
    def key(self) -> str:
        """What a snapshot must have been made with (search-time knobs excluded)."""
        return f"{self.factory}|nlist={self.nlist}|step={self.window_step}"


def auto_nlist(n_vectors_per_fov: int) -> int:
    """~sqrt(n) lists (a power of two, 16..1024). Capped: every added vector is compared with
    every list centroid (1024 x 320 dims each), which dominates a 1M-panorama build here;
    longer lists cost less at search time (bench/index_scale.py)."""
    n = max(1, n_vectors_per_fov)
    return int(min(1024, max(16, 2 ** round(math.log2(math.sqrt(n))))))


def coarse_rows(fov_deg: np.ndarray, step: int) -> dict[float, np.ndarray]:
    """FOV key -> the rows of the windows that go into the coarse index (every ``step``-th
    window of each FOV block, in yaw order)."""
    return {key: rows[::step] for key, rows in fov_groups(fov_deg).items()}


def new_template(factory: str, dim: int, train: np.ndarray) -> faiss.Index:
    """An empty inner-product coarse index of ``factory`` trained on ``train``."""
    index = faiss.index_factory(dim, factory, faiss.METRIC_INNER_PRODUCT)
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is None:
        index = faiss.IndexIDMap(index)  # labels are panorama ids
    elif isinstance(faiss.downcast_index(ivf), faiss.IndexIVFPQ):
        # Polysemous training (FAISS's default) only serves Hamming-filtered search, unused
        # here, and took 95% of the training time (173 of 180 s at 1000 panoramas).
        faiss.downcast_index(ivf).do_polysemous_training = False
    if not index.is_trained:
        index.train(np.ascontiguousarray(train, dtype=np.float32))
    return index


class CompactIndex:
    """Coarse FAISS indices per FOV + the float16 `WindowStore`; the interface of
    `faiss_index.WindowIndex` (``windows``, ``fovs_deg``, ``add``, ``remove``, ``search``).

    Not thread-safe: the owner (`app.index.facade.PanoramaIndex`) serialises every call.
    """

    def __init__(self, config: CompactConfig, store: WindowStore, template: faiss.Index):
        self.config = config
        self.store = store
        self.dim = store.dim
        self.template = template
        self.sub_indices: dict[float, faiss.Index] = {}
        self.windows: dict[int, int] = {}  # pid -> its window count (all FOVs)
        self.n_vectors = 0  # windows held (in the store), as `WindowIndex.n_vectors`

    def __len__(self) -> int:
        return self.n_vectors

    @property
    def fovs_deg(self) -> list[float]:
        return sorted(self.sub_indices)

    @property
    def nlist(self) -> int:
        ivf = faiss.try_extract_index_ivf(self.template)
        return 0 if ivf is None else int(ivf.nlist)

    # --- building ------------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        items: Iterable[tuple[int, np.ndarray, np.ndarray]],
        n_items: int,
        config: CompactConfig,
        directory: Path,
        seed: int = 0,
    ) -> CompactIndex:
        """A trained index of ``items`` (`write_windows`, then `from_store`)."""
        return cls.from_store(*cls.write_windows(items, n_items, config, directory, seed), config)

    @staticmethod
    def write_windows(
        items: Iterable[tuple[int, np.ndarray, np.ndarray]],
        n_items: int,
        config: CompactConfig,
        directory: Path,
        seed: int = 0,
    ) -> tuple[WindowStore, np.ndarray, int]:
        """Phase 1 of a build: ``items`` (``(pid, vectors (N, dim), fov_deg (N,))``, about
        ``n_items`` of them, read ONCE) streamed to one new store segment, while a random
        sample of the panoramas gives the training vectors. Returns ``(store, training
        vectors, nlist)``. Memory: the training sample, whatever ``n_items``."""
        t0 = time.perf_counter()
        rng = np.random.default_rng(seed)
        writer: SegmentWriter | None = None
        rows: dict[int, tuple[int, int]] = {}
        train: list[np.ndarray] = []
        train_pick = np.zeros(0, dtype=bool)
        nlist = 0
        try:
            for i, (pid, x, fov) in enumerate(items):
                if writer is None:
                    writer = SegmentWriter(Path(directory), x.shape[1])
                    # The sample size, from the first panorama's coarse vectors per FOV.
                    groups = coarse_rows(fov, config.window_step)
                    per_pano = sum(len(r) for r in groups.values())
                    nlist = config.nlist or auto_nlist(n_items * per_pano // max(1, len(groups)))
                    n_pick = min(n_items, math.ceil(_TRAIN_PER_LIST * nlist / max(1, per_pano)))
                    train_pick = np.zeros(n_items, dtype=bool)
                    train_pick[rng.choice(n_items, size=n_pick, replace=False)] = True
                if x.shape[1] != writer.dim:
                    raise ValueError(f"panorama {pid}: {x.shape[1]}-dim windows, index {writer.dim}")
                x16 = np.ascontiguousarray(x, dtype=np.float16)
                rows[int(pid)] = (writer.write(x16, fov), len(x16))
                if i < n_items and train_pick[i]:
                    picked = np.concatenate(list(coarse_rows(fov, config.window_step).values()))
                    train.append(x16[picked].astype(np.float32))
            if writer is None:
                raise ValueError("no panoramas to build a compact index from")
            segment = writer.close()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        store = WindowStore(Path(directory), segment.vectors.shape[1])
        store.add_segment(segment, rows)
        logger.info("compact index: %d panoramas' windows written in %.1f s (%d training "
                    "panoramas)", len(rows), time.perf_counter() - t0, len(train))
        return store, np.concatenate(train), nlist

    @classmethod
    def from_store(cls, store: WindowStore, train: np.ndarray, nlist: int,
                   config: CompactConfig) -> CompactIndex:
        """Phase 2 of a build: train the coarse template on ``train`` and add the coarse
        vectors of every panorama of ``store`` (read back from its memory map). Reads
        ``store`` only, so it may run without the facade's lock while the old index serves."""
        t0 = time.perf_counter()
        factory = config.factory.format(nlist=nlist)
        template = new_template(factory, store.dim, train)
        t_trained = time.perf_counter()
        index = cls(config, store, template)
        index._add_coarse_from_store(sorted(store.locations))
        logger.info("compact index built: %d panoramas, %s, trained in %.1f s, coarse vectors "
                    "added in %.1f s", len(index.windows), factory, t_trained - t0,
                    time.perf_counter() - t_trained)
        return index

    def _add_coarse_from_store(self, pids: list[int], chunk: int = 2048) -> None:
        """Add the coarse vectors of ``pids`` (already in the store), ``chunk`` at a time."""
        for lo in range(0, len(pids), chunk):
            by_fov: dict[float, tuple[list[np.ndarray], list[np.ndarray]]] = {}
            for pid in pids[lo:lo + chunk]:
                x, fov = self.store.windows(pid)
                for key, rows in coarse_rows(fov, self.config.window_step).items():
                    xs, ids = by_fov.setdefault(key, ([], []))
                    xs.append(np.asarray(x[rows], dtype=np.float32))
                    ids.append(np.full(len(rows), pid, dtype=np.int64))
                self.windows[pid] = len(fov)
                self.n_vectors += len(fov)
            for key, (xs, ids) in by_fov.items():
                self._sub_index(key).add_with_ids(np.concatenate(xs), np.concatenate(ids))

    def _sub_index(self, key: float) -> faiss.Index:
        index = self.sub_indices.get(key)
        if index is None:
            index = self.sub_indices[key] = faiss.clone_index(self.template)
        return index

    def add(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        """Add (or replace) one panorama's windows (stored, and their coarse vectors indexed)."""
        pid = int(pid)
        if pid in self.windows:
            self.remove(pid)
        self.store.add(pid, x, fov_deg)
        self._add_coarse_from_store([pid])

    def remove(self, pid: int) -> bool:
        """Forget a panorama at once (its coarse vectors and its store rows)."""
        pid = int(pid)
        count = self.windows.pop(pid, None)
        if count is None:
            return False
        # Which sub-indices hold it is not kept (it would cost RAM per panorama): each is
        # asked; an IVF removal scans its id lists (tens of ms at 1M panoramas).
        for index in self.sub_indices.values():
            index.remove_ids(faiss.IDSelectorRange(pid, pid + 1))
        self.store.remove(pid)
        self.n_vectors -= count
        return True

    # --- searching -----------------------------------------------------------------------
    def search(
        self, q: np.ndarray, top_n: int, allowed_ids=None, fov_deg: float | None = None
    ) -> list[tuple[int, float]]:
        """Best-first ``(panorama_id, best_window_score)`` as `WindowIndex.search`, the scores
        exact, the panoramas those of the coarse candidates (see the module docstring)."""
        keys = [key for key, index in self.sub_indices.items() if index.ntotal > 0]
        if not keys or top_n <= 0:
            return []
        fov_key = None
        if fov_deg is not None:
            fov_key = float(nearest_fov(keys, float(fov_deg)))
            keys = [fov_key]
        n_candidates = max(self.config.candidates, top_n)
        if allowed_ids is not None:
            allowed = sorted({int(p) for p in allowed_ids} & self.windows.keys())
            if not allowed:
                return []
            if len(allowed) <= max(self.config.exact_max_panoramas, n_candidates):
                candidates = allowed  # a small prior: score them all exactly
            else:
                selector = faiss.IDSelectorBatch(np.asarray(allowed, dtype=np.int64))
                candidates = self._coarse(q, keys, n_candidates, selector)
        else:
            candidates = self._coarse(q, keys, n_candidates, None)
        if not candidates:
            return []
        scores = self.store.best_scores(candidates, q.reshape(-1), fov_key)
        order = np.argsort(-scores, kind="stable")[:top_n]
        return [(int(candidates[i]), float(scores[i])) for i in order if np.isfinite(scores[i])]

    def _coarse(self, q: np.ndarray, keys: list[float], n_candidates: int, selector) -> list[int]:
        """The ``n_candidates`` panoramas with the best coarse scores over the sub-indices of
        ``keys`` (fewer when the index, or the selection, holds fewer)."""
        labels_all, scores_all = [], []
        for key in keys:
            labels, scores = self._coarse_one(self.sub_indices[key], q, n_candidates, selector)
            labels_all.append(labels)
            scores_all.append(scores)
        labels = np.concatenate(labels_all)
        scores = np.concatenate(scores_all)
        order = np.argsort(-scores, kind="stable")
        _, first = np.unique(labels[order], return_index=True)  # each panorama's best
        best = order[np.sort(first)]
        return labels[best][:n_candidates].tolist()

    def _coarse_one(self, index: faiss.Index, q: np.ndarray, n_candidates: int, selector):
        """Labels and scores (best first, a panorama possibly several times) from one
        sub-index, enough for ``n_candidates`` distinct panoramas when it has them."""
        ivf = faiss.try_extract_index_ivf(index)
        nlist = int(ivf.nlist) if ivf is not None else 1
        nprobe = min(nlist, self.config.nprobe)
        k = min(int(index.ntotal), n_candidates * _K_PER_CANDIDATE)
        while True:
            if ivf is not None:
                params = faiss.SearchParametersIVF(nprobe=nprobe)
                if selector is not None:
                    params.sel = selector
            else:
                params = faiss.SearchParameters(sel=selector) if selector is not None else None
            scores, labels = index.search(q, k, params=params)
            valid = labels[0] >= 0
            labels, scores = labels[0][valid], scores[0][valid]
            if len(np.unique(labels)) >= n_candidates or k >= index.ntotal:
                return labels, scores
            if valid.sum() < k:  # the probed lists ran out (a selection): probe more lists
                if nprobe >= nlist:
                    return labels, scores
                nprobe = min(nlist, nprobe * 4)
            else:
                k = min(int(index.ntotal), k * 4)

    # --- sizes ---------------------------------------------------------------------------
    def coarse_bytes(self) -> int:
        """RAM of the coarse indices: codes and ids of every vector, the IVF centroids and
        the PQ codebooks (what FAISS allocates for them, without serialising a copy)."""
        total = 0
        for index in self.sub_indices.values():
            ivf = faiss.try_extract_index_ivf(index)
            if ivf is None:
                total += int(faiss.serialize_index(index).nbytes)
                continue
            total += int(ivf.ntotal) * (int(ivf.code_size) + 8)  # codes + int64 ids
            total += int(ivf.quantizer.ntotal) * int(ivf.d) * 4
            pq = getattr(faiss.downcast_index(ivf), "pq", None)
            if pq is not None:
                total += int(pq.M) * int(pq.ksub) * int(pq.dsub) * 4
        return total


def iter_window_index(windows_index) -> Iterator[tuple[int, np.ndarray, np.ndarray]] | None:
    """``(pid, vectors, fov_deg)`` of every panorama of an exact `WindowIndex` whose
    sub-indices store plain float16 or float32 codes (SQfp16, Flat), read from the FAISS
    codes in place (the conversion to compact needs no descriptor file); None for other
    factories. The caller must not change ``windows_index`` while iterating."""
    views: dict[float, tuple[np.ndarray, np.ndarray, dict[int, tuple[int, int]]]] = {}
    for key, index in windows_index.sub_indices.items():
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
        pids = labels >> WINDOW_BITS
        order = np.argsort(labels, kind="stable")  # by pid, then window index
        runs: dict[int, tuple[int, int]] = {}  # pid -> its range in ``order``
        sorted_pids = pids[order]
        starts = np.flatnonzero(np.r_[True, sorted_pids[1:] != sorted_pids[:-1]])
        ends = np.r_[starts[1:], n]
        for s, e in zip(starts.tolist(), ends.tolist()):
            runs[int(sorted_pids[s])] = (s, e)
        views[key] = (vectors, order, runs)

    def generate() -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for pid in sorted(windows_index.windows):
            parts, fovs = [], []
            for key in sorted(views):
                vectors, order, runs = views[key]
                if pid not in runs:
                    continue
                s, e = runs[pid]
                parts.append(np.asarray(vectors[order[s:e]], dtype=np.float32))
                fovs.append(np.full(e - s, key, dtype=np.float32))
            yield pid, np.concatenate(parts), np.concatenate(fovs)

    return generate()
