"""`RowScorer`: a query's inner products with a window store's rows, straight from the stored
int8 or float16 rows (`window_store.WindowStore.best_windows`).

Each block of rows is converted into a small float32 buffer that stays in the CPU cache --
FAISS's float16 decoder, numpy's int8 cast --, one matrix-vector product per buffer, the int8
rows' products times their scales; not through a float32 copy of every candidate row:
converting 200 candidates x 144 windows x 320 dims with numpy took ~20 ms of CPU and wrote
37 MB, the scores themselves ~4 ms (docs/index-scale.md).
"""

from __future__ import annotations

import faiss
import numpy as np

#: Rows decoded to float32 per matrix-vector product: 512 x 320 dims x 4 bytes = 640 KB,
#: about a core's L2 cache (measured here: 5 ms CPU for 28,800 rows, 9-13 ms with 2048- or
#: 8192-row buffers, 20 ms decoding all rows at once).
SCORE_BUFFER_BYTES = 640 << 10


#: One block of stored rows for `RowScorer`: ``(rows, None)``, float16 values; ``(rows,
#: scale)``, int8 codes and their float32 scales (row ``r`` is ``rows[r] * scale[r]``).
Part = tuple[np.ndarray, np.ndarray | None]


class RowScorer:
    """Inner products of one float32 query with stored rows given as contiguous blocks
    (`Part`), converted block by block into a reused float32 buffer (exact: float16 and int8
    -> float32 are lossless). The products are float32 as with a float32 copy; an int8 row's
    is ``scale * (codes . q)``, which differs from ``(codes * scale) . q`` (the float16 copy
    of the same values) only by float32 rounding."""

    def __init__(self, dim: int, buffer_bytes: int = SCORE_BUFFER_BYTES):
        self.dim = int(dim)
        self._quantizer = faiss.ScalarQuantizer(self.dim, faiss.ScalarQuantizer.QT_fp16)
        self._buffer = np.empty((max(1, buffer_bytes // (4 * self.dim)), self.dim), np.float32)

    def scores(self, parts: list[Part], q: np.ndarray) -> np.ndarray:
        """``(sum of len(rows),)`` float32: each part's rows' inner products with ``q``,
        concatenated."""
        # FAISS's decoder opens an OpenMP region per call: with its default 2 threads on this
        # busy 2-core machine, waiting for the second thread took 5-200 ms per query where
        # one thread decodes in ~4 ms. The setting is per calling thread (OpenMP's
        # nthreads-var), so other threads keep theirs.
        threads = faiss.omp_get_max_threads()
        faiss.omp_set_num_threads(1)
        try:
            return self._scores(parts, np.ascontiguousarray(q, dtype=np.float32).reshape(-1))
        finally:
            faiss.omp_set_num_threads(threads)

    def _scores(self, parts: list[Part], q: np.ndarray) -> np.ndarray:
        buf, cap = self._buffer, len(self._buffer)
        out = np.empty(sum(len(x) for x, _ in parts), dtype=np.float32)
        filled = done = 0  # rows in the buffer; rows of ``out`` written
        for x, scale in parts:
            if scale is None:
                x = np.ascontiguousarray(x, dtype="<f2").view(np.uint8)  # rows x (2 * dim)
            lo = 0
            while lo < len(x):
                take = min(cap - filled, len(x) - lo)
                if scale is None:
                    self._quantizer.decode_c(faiss.swig_ptr(x[lo:lo + take]),
                                             faiss.swig_ptr(buf[filled:filled + take]), take)
                else:  # numpy's int8 -> float32 cast, no temporary
                    buf[filled:filled + take] = x[lo:lo + take]
                filled += take
                lo += take
                if filled == cap:
                    np.matmul(buf, q, out=out[done:done + cap])
                    done += cap
                    filled = 0
        if filled:
            np.matmul(buf[:filled], q, out=out[done:done + filled])
        if any(scale is not None for _, scale in parts):
            out *= np.concatenate([np.ones(len(x), np.float32) if scale is None else scale
                                   for x, scale in parts])
        return out
