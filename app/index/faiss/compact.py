"""`CompactIndex`, the coarse-to-fine backend (``faiss-compact``) for large databases
(``index_mode=compact``).

Stage 1 (coarse, in RAM): for every panorama and FOV, every ``window_step``-th window (in yaw
order) goes into that FOV's FAISS index of the compact factory (default IVF-PQ with 32-byte
codes, `DEFAULT_FACTORY`): ~2 KB per panorama instead of the 92 KB of the exact index. FAISS
labels are panorama ids (a panorama owns several coarse vectors), so removing a panorama is
one id range and a GPS prior is one id selector. A query takes the ``candidates`` panoramas
with the best coarse scores.

Stage 2 (fine, from disk): the candidates' exact best windows are recomputed from all their
windows (`window_store.WindowStore`, memory-mapped: int8 codes with a scale per window, the
descriptor files' own values, 47 KB per panorama; float16 where int8 would not hold them
exactly, e.g. whitened windows), the windows of the nearest FOV
only when the query's FOV is known — the same scores the exact index gives, so ``search``
returns what the exact index returns whenever the exact top panoramas are among the
candidates (bench/index_scale.py measures how often: docs/index-scale.md).

The coarse indices need training: one trained empty index (``template``, trained on a sample
of the coarse vectors of every FOV, `compact_build`) is cloned per FOV, including FOVs first
seen later. The facade keeps the exact index until the database reaches
``index_compact_min_panoramas``. Made, snapshotted and restored by `faiss.kinds.CompactKind`
(`compact_build`, `compact_snapshot`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass

import faiss
import numpy as np

from app.index.backend import WindowHit, fov_groups
from app.index.faiss.window_store import WindowStore
from app.vision.windows import nearest_fov

logger = logging.getLogger(__name__)

#: ``{nlist}`` is replaced by the number of IVF lists (`compact_build.auto_nlist` unless
#: configured). 8-bit PQ codes. The 4-bit fast-scan codes of the same size (``PQ64x4fs``,
#: scanned with SIMD lookups) work too (`_clear_stale_slots`) and scan ~5x faster, but at 1M
#: panoramas they lost the exact top panorama for 4.9% of the known-FOV queries and 3.1 / 5.6
#: points of the ranking's R@1 (sanity / cross-capture; docs/index-scale.md, the second
#: 2026-12-24 session's 1M results).
DEFAULT_FACTORY = "IVF{nlist},PQ32"
#: A coarse search asks each FOV's index for this many vectors per wanted candidate first.
_K_PER_CANDIDATE = 4


@dataclass(frozen=True)
class CompactConfig:
    """The compact index's parameters (from `Settings`: ``index_compact_*``)."""

    factory: str = DEFAULT_FACTORY
    nlist: int = 0  # 0: `compact_build.auto_nlist`
    nprobe: int = 0  # 0: `auto_nprobe` (the same share of the lists at every size)
    window_step: int = 6
    candidates: int = 200
    #: An ``allowed_ids`` set of at most this many panoramas is scored exactly, no coarse stage.
    exact_max_panoramas: int = 500

    @property
    def key(self) -> str:
        """What a snapshot must have been made with (search-time knobs excluded)."""
        return f"{self.factory}|nlist={self.nlist}|step={self.window_step}"


#: `auto_nprobe` visits this share of the IVF lists (and at least `_MIN_AUTO_NPROBE`).
AUTO_NPROBE_FRACTION = 1 / 16
_MIN_AUTO_NPROBE = 16


def auto_nprobe(nlist: int) -> int:
    """Lists a coarse search visits when ``nprobe`` is 0: 1/16 of them, at least 16 (all of
    them below 16). A fixed nprobe visits an ever smaller share as `auto_nlist` grows with the
    database (16 of 256 lists at 10k panoramas, 16 of 1024 at 100k), and at 100k the coarse
    stage then missed half the exact top 15's real panoramas: the service's ranking fed by it
    lost 11 points of R@1 on cross-capture queries, none with 64 lists (docs/index-scale.md)."""
    return int(min(nlist, max(_MIN_AUTO_NPROBE, round(nlist * AUTO_NPROBE_FRACTION))))


def coarse_rows(fov_deg: np.ndarray, step: int) -> dict[float, np.ndarray]:
    """FOV key -> the rows of the windows that go into the coarse index (every ``step``-th
    window of each FOV block, in yaw order)."""
    return {key: rows[::step] for key, rows in fov_groups(fov_deg).items()}


class CompactIndex:
    """Coarse FAISS indices per FOV + the `WindowStore` of every window: an
    `app.index.backend.IndexBackend`. Built by `compact_build` (the template needs training).

    Not thread-safe: the owner (`app.index.facade.PanoramaIndex`) serialises every call.
    """

    name = "faiss-compact"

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

    def add_coarse_from_store(self, pids: list[int], chunk: int = 2048) -> None:
        """Index the coarse vectors of ``pids`` (already in the store), ``chunk`` at a time."""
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
        self.add_coarse_from_store([pid])

    def remove(self, pid: int) -> bool:
        """Forget a panorama at once (its coarse vectors and its store rows)."""
        pid = int(pid)
        count = self.windows.pop(pid, None)
        if count is None:
            return False
        # Which sub-indices hold it is not kept (it would cost RAM per panorama): each is
        # asked; an IVF removal scans its id lists (tens of ms at 1M panoramas).
        for index in self.sub_indices.values():
            before = _packed_list_sizes(index)
            index.remove_ids(faiss.IDSelectorRange(pid, pid + 1))
            if before is not None:
                _clear_stale_slots(index, before)
        self.store.remove(pid)
        self.n_vectors -= count
        return True

    # --- searching -----------------------------------------------------------------------
    def search(
        self, q: np.ndarray, top_n: int, allowed_ids=None, fov_deg: float | None = None
    ) -> list[WindowHit]:
        """As `WindowIndex.search` (`IndexBackend.search`): the scores and windows exact, the
        panoramas those of the coarse candidates (see the module docstring)."""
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
        scores, windows = self.store.best_windows(candidates, q.reshape(-1), fov_key)
        order = np.argsort(-scores, kind="stable")[:top_n]
        return [WindowHit(int(candidates[i]), float(scores[i]), int(windows[i]))
                for i in order if np.isfinite(scores[i])]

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
        nprobe = min(nlist, self.config.nprobe or auto_nprobe(nlist))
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
            sizes = _packed_list_sizes(index)
            if sizes is None:
                total += int(ivf.ntotal) * (int(ivf.code_size) + 8)  # codes + int64 ids
            else:  # fast-scan: codes in whole blocks of `n_per_block` vectors
                lists = faiss.downcast_InvertedLists(ivf.invlists)
                blocks = -(-sizes // int(lists.n_per_block))
                total += int(blocks.sum()) * int(lists.block_size) + int(ivf.ntotal) * 8
            total += int(ivf.quantizer.ntotal) * int(ivf.d) * 4
            pq = getattr(faiss.downcast_index(ivf), "pq", None)
            if pq is not None:
                total += int(pq.M) * int(pq.ksub) * int(pq.dsub) * 4
        return total

    # --- reading back ----------------------------------------------------------------------
    def export_windows(self) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """``(pid, vectors float32, fov_deg)`` of every panorama, from the window store."""
        for pid in sorted(self.windows):
            x, fov = self.store.windows(pid)
            yield pid, np.asarray(x, dtype=np.float32), np.asarray(fov)


# --- FAISS fast-scan lists ---------------------------------------------------------------------

def _packed_list_sizes(index: faiss.Index) -> np.ndarray | None:
    """Every list's size when ``index`` is an IVF fast-scan index (its codes packed in blocks
    of ``n_per_block`` vectors: `faiss.BlockInvertedLists`); None for any other index."""
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is None:
        return None
    lists = faiss.downcast_InvertedLists(ivf.invlists)
    if not isinstance(lists, faiss.BlockInvertedLists):
        return None
    return np.fromiter((lists.list_size(i) for i in range(ivf.nlist)), np.int64, ivf.nlist)


def _clear_stale_slots(index: faiss.Index, before: np.ndarray) -> None:
    """Zero the slots a removal freed in each list's last block (``before``: the list sizes
    before it). FAISS 1.16's fast-scan ``remove_ids`` leaves the moved codes behind there, and
    ``add`` packs new codes into a block by XOR, assuming free slots are zero: without this, the
    codes added after a removal are corrupted (measured: ~5% of them no longer found their own
    vector; tests/index/faiss/test_compact.py)."""
    ivf = faiss.try_extract_index_ivf(index)
    lists = faiss.downcast_InvertedLists(ivf.invlists)
    per_block = int(lists.n_per_block)
    zero = np.zeros(int(ivf.code_size), dtype=np.uint8)
    after = _packed_list_sizes(index)
    for list_no in np.flatnonzero(after < before).tolist():
        size = int(after[list_no])
        end = min(int(before[list_no]), -(-size // per_block) * per_block)
        if end <= size:
            continue  # the freed slots were whole blocks: FAISS dropped them (and zeroes new ones)
        codes = lists.get_codes(list_no)
        for slot in range(size, end):
            lists.packer.pack_1_c(faiss.swig_ptr(zero), slot, codes)
