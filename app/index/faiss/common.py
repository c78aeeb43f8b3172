"""What both FAISS backends share: window FOV keys, FAISS labels, and FAISS index creation.

Every panorama has windows at several FOVs (``WindowConfig.fovs_deg``); each FOV, rounded to
``FOV_KEY_DECIMALS``, has its own FAISS sub-index in both backends, so a query of known FOV
searches only the sub-index of the nearest FOV (`app.vision.windows.nearest_fov`, the rule the
ranking uses to pick the windows it scores). Scores are inner products (cosine on
L2-normalised vectors).
"""

from __future__ import annotations

import logging

import faiss
import numpy as np

logger = logging.getLogger(__name__)

#: Low bits of an exact index's FAISS label hold the window index (up to ~1M per panorama).
WINDOW_BITS = 20
#: Sub-indices are keyed by the window FOV rounded to this many decimals (degrees).
FOV_KEY_DECIMALS = 2
#: An IVF index needs this many training vectors per list before it is worth training.
_MIN_TRAIN_PER_LIST = 39


def labels_for(panorama_id: int, n_windows: int) -> np.ndarray:
    """The exact index's labels of a panorama's windows: ``panorama_id << WINDOW_BITS |
    window_index`` (so removing a panorama is one id range)."""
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


def set_nprobe(index: faiss.Index, nprobe: int) -> None:
    """Visit ``nprobe`` lists per search when ``index`` is an IVF index (else nothing)."""
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is not None:
        ivf.nprobe = nprobe
