"""What both FAISS backends share: FAISS index creation.

Every panorama has windows at several FOVs (``WindowConfig.fovs_deg``); each FOV key
(`app.index.backend.fov_key`) has its own FAISS sub-index in both backends, so a query of known
FOV searches only the sub-index of the nearest FOV (`app.vision.windows.nearest_fov`, the rule
the ranking uses to pick the windows it scores). Scores are inner products (cosine on
L2-normalised vectors).
"""

from __future__ import annotations

import logging

import faiss
import numpy as np

logger = logging.getLogger(__name__)

#: An IVF index needs this many training vectors per list before it is worth training.
_MIN_TRAIN_PER_LIST = 39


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
