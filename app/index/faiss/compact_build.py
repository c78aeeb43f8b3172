"""Building a `faiss.compact.CompactIndex` in two phases: `write_windows` streams every
panorama's windows to new window-store segments once (one per encoding: int8 where it holds
the windows exactly, `window_segments`; drawing the training sample as it goes), then `from_store` trains the coarse template and fills the coarse indices from the
store. The second phase reads only the store, so it runs while the old index still serves
(a rebuild, or an exact index converted at the threshold: `facade.PanoramaIndex`).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import faiss
import numpy as np

from app.index.backend import WindowItems
from app.index.faiss.compact import CompactConfig, CompactIndex, coarse_rows
from app.index.faiss.window_segments import StoreWriter
from app.index.faiss.window_store import WindowStore

logger = logging.getLogger(__name__)

#: Training vectors per IVF list (FAISS warns below 39).
_TRAIN_PER_LIST = 64


def auto_nlist(n_vectors_per_fov: int) -> int:
    """~sqrt(n) lists (a power of two, 16..1024). Capped: every added vector is compared with
    every list centroid (1024 x 320 dims each), which dominates a 1M-panorama build here;
    longer lists cost less at search time (bench/index_scale.py)."""
    n = max(1, n_vectors_per_fov)
    return int(min(1024, max(16, 2 ** round(math.log2(math.sqrt(n))))))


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


def build(items: WindowItems, n_items: int, config: CompactConfig, directory: Path,
          seed: int = 0) -> CompactIndex:
    """A trained index of ``items`` (`write_windows`, then `from_store`)."""
    return from_store(*write_windows(items, n_items, config, directory, seed), config)


def write_windows(items: WindowItems, n_items: int, config: CompactConfig, directory: Path,
                  seed: int = 0) -> tuple[WindowStore, np.ndarray, int]:
    """Phase 1 of a build: ``items`` (``(pid, vectors (N, dim), fov_deg (N,))``, about
    ``n_items`` of them, read ONCE) streamed to new store segments, while a random
    sample of the panoramas gives the training vectors. Returns ``(store, training
    vectors, nlist)``. Memory: the training sample, whatever ``n_items``."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    writer: StoreWriter | None = None
    rows: dict[int, tuple[int, int, int]] = {}
    train: list[np.ndarray] = []
    train_pick = np.zeros(0, dtype=bool)
    nlist = 0
    try:
        for i, (pid, x, fov) in enumerate(items):
            if writer is None:
                writer = StoreWriter(Path(directory), x.shape[1])
                # The sample size, from the first panorama's coarse vectors per FOV.
                groups = coarse_rows(fov, config.window_step)
                per_pano = sum(len(r) for r in groups.values())
                nlist = config.nlist or auto_nlist(n_items * per_pano // max(1, len(groups)))
                n_pick = min(n_items, math.ceil(_TRAIN_PER_LIST * nlist / max(1, per_pano)))
                train_pick = np.zeros(n_items, dtype=bool)
                train_pick[rng.choice(n_items, size=n_pick, replace=False)] = True
            if x.shape[1] != writer.dim:
                raise ValueError(f"panorama {pid}: {x.shape[1]}-dim windows, index {writer.dim}")
            rows[int(pid)] = (*writer.write(x, fov), len(x))
            if i < n_items and train_pick[i]:
                picked = np.concatenate(list(coarse_rows(fov, config.window_step).values()))
                # float16-rounded as the training always was (the same values for windows
                # that int8 holds exactly, the stored ones for the others).
                train.append(np.asarray(x[picked], np.float16).astype(np.float32))
        if writer is None:
            raise ValueError("no panoramas to build a compact index from")
        segments = writer.close()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    store = WindowStore(Path(directory), writer.dim)
    store.add_segments(segments, rows)
    logger.info("compact index: %d panoramas' windows written in %.1f s (%d training "
                "panoramas)", len(rows), time.perf_counter() - t0, len(train))
    return store, np.concatenate(train), nlist


def from_store(store: WindowStore, train: np.ndarray, nlist: int,
               config: CompactConfig) -> CompactIndex:
    """Phase 2 of a build: train the coarse template on ``train`` and add the coarse vectors
    of every panorama of ``store`` (read back from its memory map). Reads ``store`` only, so
    it may run without the facade's lock while the old index serves."""
    t0 = time.perf_counter()
    factory = config.factory.format(nlist=nlist)
    template = new_template(factory, store.dim, train)
    t_trained = time.perf_counter()
    index = CompactIndex(config, store, template)
    index.add_coarse_from_store(sorted(store.locations))
    logger.info("compact index built: %d panoramas, %s, trained in %.1f s, coarse vectors "
                "added in %.1f s", len(index.windows), factory, t_trained - t0,
                time.perf_counter() - t_trained)
    return index
