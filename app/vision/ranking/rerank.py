"""Spatial re-scoring: the query's feature map against a panorama's stored band, cell by cell.

A pooled descriptor forgets where things are inside the window. Here the query map
(``K x h x w``) is laid on the band (``K x Hb x W'``) at every circular column offset ``o``
and every row offset ``d`` in ``[-D, D]`` (``d = 0``: its rows on the band rows it would
cover centred on the horizon, as the windows are, see :func:`app.vision.windows.horizon_rows`;
``d > 0``: ``d`` rows lower, i.e. the camera pitched down), and scored by the mean over the
query cells that fall on the band of the cosine between the query cell and the band cell
under it:

    score[d, o] = mean_{r, c} cos(Q[:, r, c], B[:, r' + d, (o + c) mod W'])

Row offsets catch photos taken with the camera pitched a little (a cell of the lite0 map is
7.5° of the panorama). For each query row ONE matrix product gives its cells' cosines with
every cell of the ``2D + 1`` band rows its offsets reach (``w x ((2D + 1) W')``; the band is
not normalised, its cell norms divide the product), and each slice of it is added to that
row offset's ``(w, W')`` table of summed cosines; a table's wrapped diagonals are the column
offsets' scores. (With ``D = 2`` this costs about what the centred rows alone did when the
band was normalised first: 0.23-0.38 ms per panorama for a 6-9 row query map, 1 thread.) Offset ``o`` looks at yaw ``(o + w / 2) / W' * 360 - 180`` (the centre of the query
span).

The rendered-view verification of the same stage lives in ``app/vision/rendered_views.py``.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

from app.vision.heading import parabola_vertex, wrap_deg

logger = logging.getLogger(__name__)

#: Cells of (near) zero norm count as cosine 0 (as ``pooling.l2_normalize`` does).
_NORM_EPS = 1e-12


class SpatialMatch(NamedTuple):
    """The best placement of the query map on a band: its mean cell cosine, the yaw of the
    centre of the query span (refined below a cell) and the row offset (cells, + = lower)."""

    score: float
    yaw_deg: float
    row_offset_cells: int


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


def _cell_norms(x: np.ndarray) -> np.ndarray:
    """L2 norms of the columns of a ``K x n`` matrix, floored at ``_NORM_EPS``."""
    return np.maximum(np.sqrt(np.einsum("kn,kn->n", x, x)), _NORM_EPS)


def spatial_score_table(
    query_fmap: np.ndarray,
    band: np.ndarray,
    band_top_cell: int,
    map_height_cells: int,
    max_row_offset_cells: int = 0,
) -> np.ndarray:
    """Mean cell cosine of the query map laid on the band at every row offset ``d`` in
    ``[-D, D]`` (``D = max_row_offset_cells``) and column offset: ``(2D + 1, W')``, row ``i``
    for ``d = i - D``.

    ``band`` holds full-map rows ``[band_top_cell, band_top_cell + Hb)`` of a map
    ``map_height_cells`` tall; query rows falling outside the band are left out (the mean is
    over the query cells that overlap it). An offset where no query row overlaps the band
    scores ``-inf``; ``ValueError`` when that happens at ``d = 0``. Score ``[i, o]`` lays
    query column ``c`` on band column ``(o + c) mod W'``.
    """
    query_fmap, band = _check_maps(query_fmap, band)
    if max_row_offset_cells < 0:
        raise ValueError(f"max_row_offset_cells must be >= 0, got {max_row_offset_cells}")
    k, h, w = query_fmap.shape
    _, band_h, map_w = band.shape
    top = (map_height_cells - h) // 2  # full-map row of the query's top row at d = 0
    if min(top + h, band_top_cell + band_h) <= max(top, band_top_cell):
        raise ValueError(
            f"query rows [{top}, {top + h}) of a {map_height_cells}-row map miss the "
            f"band rows [{band_top_cell}, {band_top_cell + band_h})"
        )
    d_max = int(max_row_offset_cells)
    n_offsets = 2 * d_max + 1
    q = query_fmap.astype(np.float32, copy=False).reshape(k, h * w)
    q = np.ascontiguousarray((q / _cell_norms(q)).T).reshape(h, w, k)  # h x w x K, unit cells
    # Only the band rows some offset reaches: [lo, hi) (band coordinates).
    lo = max(0, top - band_top_cell - d_max)
    hi = min(band_h, top - band_top_cell + h + d_max)
    band = band[:, lo:hi].astype(np.float32, copy=False)  # K x (hi - lo) x W', a view
    band_norms = _cell_norms(band.reshape(k, -1)).reshape(hi - lo, map_w)
    tables = np.zeros((n_offsets, w, map_w), dtype=np.float32)  # summed cosines over rows
    n_rows = np.zeros(n_offsets, dtype=np.int64)
    for r in range(h):
        # Band rows under query row r at offsets -D..D, clipped to the band.
        centre = top + r - band_top_cell - lo
        first, stop = max(0, centre - d_max), min(hi - lo, centre + d_max + 1)
        if stop <= first:
            continue
        # One product per query row serves every row offset: its cells against the band
        # rows those offsets reach (a strided view of the band, not a copy).
        cos = (q[r] @ band[:, first:stop].reshape(k, -1)).reshape(w, stop - first, map_w)
        cos /= band_norms[first:stop]
        i0 = first - (centre - d_max)  # offset index of band row `first`
        tables[i0 : i0 + stop - first] += cos.transpose(1, 0, 2)
        n_rows[i0 : i0 + stop - first] += 1
    cols = np.arange(w)[:, None]
    diagonals = tables[:, cols, (np.arange(map_w)[None, :] + cols) % map_w].sum(axis=1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        scores = np.where(n_rows[:, None] > 0, diagonals / (np.maximum(n_rows, 1)[:, None] * w), -np.inf)
    return scores.astype(np.float32)


def spatial_scores(
    query_fmap: np.ndarray,
    band: np.ndarray,
    band_top_cell: int,
    map_height_cells: int,
    row_offset_cells: int = 0,
) -> np.ndarray:
    """Mean cell cosine at every column offset for one row offset, ``(W',)``: one row of
    :func:`spatial_score_table` (see there)."""
    d = abs(int(row_offset_cells))
    table = spatial_score_table(query_fmap, band, band_top_cell, map_height_cells, d)
    return table[d + int(row_offset_cells)]


def offset_yaw_deg(offset_cells: float, query_width_cells: int, map_width_cells: int) -> float:
    """Yaw of the centre of a query span starting at (fractional) column ``offset_cells``."""
    return float(wrap_deg((offset_cells + query_width_cells / 2) / map_width_cells * 360.0 - 180.0))


def spatial_rescore(
    query_fmap: np.ndarray,
    band: np.ndarray,
    band_top_cell: int,
    map_height_cells: int,
    max_row_offset_cells: int = 0,
) -> SpatialMatch:
    """The best placement over row offsets ``[-D, D]`` and every column offset: its score,
    its yaw refined by a parabola through it and its two circular column neighbours (by at
    most half a cell), and its row offset (the one nearest 0 on a tie)."""
    table = spatial_score_table(
        query_fmap, band, band_top_cell, map_height_cells, max_row_offset_cells
    ).astype(np.float64)
    d_max = int(max_row_offset_cells)
    # Nearest-to-zero row offset first on ties: order rows 0, -1, +1, -2, +2, ...
    order = sorted(range(2 * d_max + 1), key=lambda i: (abs(i - d_max), i))
    flat = table[order]
    r, best = np.unravel_index(int(np.argmax(flat)), flat.shape)
    scores = flat[r]
    map_w, w = len(scores), np.asarray(query_fmap).shape[2]
    offset = float(best)
    if map_w >= 3:
        vertex = parabola_vertex(1.0, scores[(best - 1) % map_w], scores[best], 1.0, scores[(best + 1) % map_w])
        if vertex is not None:
            offset += float(np.clip(vertex, -0.5, 0.5))
    return SpatialMatch(float(scores[best]), offset_yaw_deg(offset, w, map_w), order[r] - d_max)
