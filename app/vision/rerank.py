"""Spatial re-scoring: the query's feature map against a panorama's stored band, cell by cell.

A pooled descriptor forgets where things are inside the window. Here the query map
(``K x h x w``) is laid on the band (``K x Hb x W'``) at every circular column offset ``o``,
its rows on the band rows it would cover (centred on the horizon as the windows are, see
:func:`app.vision.windows.horizon_rows`), and scored by the mean over query cells of the cosine
between the query cell and the band cell under it:

    score[o] = mean_{r, c} cos(Q[:, r, c], B[:, r', (o + c) mod W'])

Cells are L2-normalised over channels, a ``(w, W')`` table of summed cosines comes from one
tensor product, and each offset's score sums one wrapped diagonal of that table.
Offset ``o`` looks at yaw ``(o + w / 2) / W' * 360 - 180`` (the centre of the query span).

The rendered-view verification of the same stage lives in ``app/vision/verify.py``.
"""

from __future__ import annotations

import logging

import numpy as np

from app.vision.heading import parabola_vertex, wrap_deg
from app.vision.pooling import l2_normalize
from app.vision.windows import horizon_rows

logger = logging.getLogger(__name__)


def _check_maps(query_fmap: np.ndarray, band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    query_fmap, band = np.asarray(query_fmap), np.asarray(band)
    if query_fmap.ndim != 3 or band.ndim != 3 or min(query_fmap.shape) < 1 or min(band.shape) < 1:
        raise ValueError(
            f"expected K x h x w query map and K x Hb x W' band, got {query_fmap.shape} and {band.shape}"
        )
    if query_fmap.shape[0] != band.shape[0]:
        raise ValueError(f"query map has {query_fmap.shape[0]} channels, band has {band.shape[0]}")
    if query_fmap.shape[2] > band.shape[2]:
        raise ValueError(
            f"query map is {query_fmap.shape[2]} cells wide, more than the {band.shape[2]}-cell band (360°)"
        )
    return query_fmap, band


def spatial_scores(
    query_fmap: np.ndarray, band: np.ndarray, band_top_cell: int, map_height_cells: int
) -> np.ndarray:
    """Mean cell cosine of the query map laid on the band at every column offset, ``(W',)``.

    ``band`` holds full-map rows ``[band_top_cell, band_top_cell + Hb)`` of a map
    ``map_height_cells`` tall; query rows falling outside the band are left out (the mean is
    over the query cells that overlap it). Score ``o`` lays query column ``c`` on band column
    ``(o + c) mod W'``.
    """
    query_fmap, band = _check_maps(query_fmap, band)
    _, h, w = query_fmap.shape
    _, band_h, map_w = band.shape
    row0, row1, skipped = horizon_rows(h, band_top_cell, band_h, map_height_cells)
    n_rows = row1 - row0
    q = l2_normalize(query_fmap[:, skipped : skipped + n_rows].astype(np.float32), axis=0)  # K x n x w
    b = l2_normalize(band[:, row0:row1].astype(np.float32), axis=0)  # K x n x W'
    table = np.tensordot(q, b, axes=([0, 1], [0, 1]))  # w x W': summed cosines over rows
    cols = np.arange(w)[:, None]
    diagonals = table[cols, (np.arange(map_w)[None, :] + cols) % map_w]  # w x W'
    return (diagonals.sum(axis=0, dtype=np.float64) / (n_rows * w)).astype(np.float32)


def offset_yaw_deg(offset_cells: float, query_width_cells: int, map_width_cells: int) -> float:
    """Yaw of the centre of a query span starting at (fractional) column ``offset_cells``."""
    return float(wrap_deg((offset_cells + query_width_cells / 2) / map_width_cells * 360.0 - 180.0))


def spatial_rescore(
    query_fmap: np.ndarray, band: np.ndarray, band_top_cell: int, map_height_cells: int
) -> tuple[float, float]:
    """``(best_score, yaw_deg)``: the best offset's score and its yaw, refined by a parabola
    through it and its two circular neighbours (by at most half a cell)."""
    scores = spatial_scores(query_fmap, band, band_top_cell, map_height_cells).astype(np.float64)
    map_w, w = len(scores), np.asarray(query_fmap).shape[2]
    best = int(np.argmax(scores))
    offset = float(best)
    if map_w >= 3:
        vertex = parabola_vertex(1.0, scores[(best - 1) % map_w], scores[best], 1.0, scores[(best + 1) % map_w])
        if vertex is not None:
            offset += float(np.clip(vertex, -0.5, 0.5))
    return float(scores[best]), offset_yaw_deg(offset, w, map_w)
