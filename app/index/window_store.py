"""`WindowStore`: every window vector of every indexed panorama at float16, memory-mapped from
immutable segment files (`window_segments`), for the exact second stage of the compact index
(`faiss_compact`).

The compact index keeps only a compressed coarse index in RAM; the exact window scores of its
candidate panoramas are recomputed from these vectors. At 1M panoramas x 144 windows x 320
dims they are 92 GB: they stay on disk and the OS pages in the few hundred panoramas a query
reads (a panorama's windows are one contiguous run of rows, its FOVs in consecutive blocks).

A query's scores are computed from the float16 rows directly (`Fp16Scorer`: FAISS's float16
decoder into a small float32 buffer that stays in the CPU cache, then one matrix-vector
product per buffer), not through a float32 copy of every candidate row: converting 200
candidates x 144 windows x 320 dims with numpy took ~20 ms of CPU and wrote 37 MB, the
scores themselves ~4 ms (docs/index-scale.md).

Panoramas added since the last `flush` are held in RAM (at most ``max_pending_bytes`` of
them, then flushed to a new segment); a removed panorama's rows stay in their segment, dead,
until `compact` rewrites the segments that are mostly dead.
"""

from __future__ import annotations

import logging
from pathlib import Path

import faiss
import numpy as np

from app.index.window_segments import Segment, SegmentWriter, open_segment, segment_paths

logger = logging.getLogger(__name__)

#: A segment with less than this fraction of live rows is rewritten by `compact`.
COMPACT_LIVE_FRACTION = 0.5


#: Rows decoded to float32 per matrix-vector product: 512 x 320 dims x 4 bytes = 640 KB,
#: about a core's L2 cache (measured here: 5 ms CPU for 28,800 rows, 9-13 ms with 2048- or
#: 8192-row buffers, 20 ms decoding all rows at once).
SCORE_BUFFER_BYTES = 640 << 10


class Fp16Scorer:
    """Inner products of one float32 query with float16 rows given as contiguous blocks,
    decoded block by block into a reused float32 buffer (exact: float16 -> float32 is
    lossless, the products are float32 as with a float32 copy)."""

    def __init__(self, dim: int, buffer_bytes: int = SCORE_BUFFER_BYTES):
        self.dim = int(dim)
        self._quantizer = faiss.ScalarQuantizer(self.dim, faiss.ScalarQuantizer.QT_fp16)
        self._buffer = np.empty((max(1, buffer_bytes // (4 * self.dim)), self.dim), np.float32)

    def scores(self, parts: list[np.ndarray], q: np.ndarray) -> np.ndarray:
        """``(sum of len(part),)`` float32: ``part @ q`` for every part, concatenated."""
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

    def _scores(self, parts: list[np.ndarray], q: np.ndarray) -> np.ndarray:
        buf, cap = self._buffer, len(self._buffer)
        out = np.empty(sum(len(x) for x in parts), dtype=np.float32)
        filled = done = 0  # rows in the buffer; rows of ``out`` written
        for x in parts:
            codes = np.ascontiguousarray(x, dtype="<f2").view(np.uint8)  # rows x (2 * dim)
            lo = 0
            while lo < len(codes):
                take = min(cap - filled, len(codes) - lo)
                self._quantizer.decode_c(faiss.swig_ptr(codes[lo:lo + take]),
                                         faiss.swig_ptr(buf[filled:filled + take]), take)
                filled += take
                lo += take
                if filled == cap:
                    np.matmul(buf, q, out=out[done:done + cap])
                    done += cap
                    filled = 0
        if filled:
            np.matmul(buf[:filled], q, out=out[done:done + filled])
        return out


class WindowStore:
    """Float16 windows of every panorama: ``locations`` maps a panorama id to ``(segment
    number, first row, row count)``; segment ``-1`` is the in-RAM pending list.

    Not thread-safe: the owner (`faiss_compact.CompactIndex`, under the facade's lock)
    serialises every call.
    """

    def __init__(self, directory: Path, dim: int, max_pending_bytes: int = 64 << 20):
        self.directory = Path(directory)
        self.dim = int(dim)
        self.max_pending_bytes = max_pending_bytes
        self.segments: list[Segment] = []
        self.locations: dict[int, tuple[int, int, int]] = {}
        self._pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._pending_bytes = 0
        self._scorer = Fp16Scorer(self.dim)

    def __len__(self) -> int:
        return len(self.locations)

    def __contains__(self, pid: object) -> bool:
        return pid in self.locations

    @property
    def live_rows(self) -> int:
        return sum(n for _, _, n in self.locations.values())

    @property
    def total_rows(self) -> int:
        return sum(s.rows for s in self.segments) + sum(len(f) for _, f in self._pending.values())

    # --- writing -------------------------------------------------------------------------
    def add(self, pid: int, x: np.ndarray, fov_deg: np.ndarray) -> None:
        """Add (or replace) one panorama's windows ``x (N, dim)`` of FOVs ``fov_deg (N,)``."""
        if x.shape[1] != self.dim:
            raise ValueError(f"windows have {x.shape[1]} dims, the store {self.dim}")
        self.remove(pid)
        x16 = np.ascontiguousarray(x, dtype=np.float16)
        fov = np.ascontiguousarray(fov_deg, dtype=np.float32)
        self._pending[int(pid)] = (x16, fov)
        self._pending_bytes += x16.nbytes
        self.locations[int(pid)] = (-1, 0, len(x16))
        if self._pending_bytes > self.max_pending_bytes:
            self.flush()

    def add_segment(self, segment: Segment, rows: dict[int, tuple[int, int]]) -> None:
        """Adopt a segment written by a `SegmentWriter`: ``rows`` = pid -> (first row, count)."""
        number = len(self.segments)
        self.segments.append(segment)
        for pid, (start, count) in rows.items():
            self.remove(pid)
            self.locations[int(pid)] = (number, int(start), int(count))

    def remove(self, pid: int) -> bool:
        where = self.locations.pop(int(pid), None)
        if where is None:
            return False
        if where[0] == -1:
            x16, _ = self._pending.pop(int(pid))
            self._pending_bytes -= x16.nbytes
        return True

    def flush(self) -> None:
        """Write the pending panoramas to a new segment (`OSError` when it cannot)."""
        if not self._pending:
            return
        writer = SegmentWriter(self.directory, self.dim)
        rows: dict[int, tuple[int, int]] = {}
        try:
            for pid, (x16, fov) in self._pending.items():
                rows[pid] = (writer.write(x16, fov), len(fov))
            segment = writer.close()
        except BaseException:
            writer.abort()
            raise
        for pid in rows:  # now in the segment: no longer pending
            del self.locations[pid]
        self._pending.clear()
        self._pending_bytes = 0
        self.add_segment(segment, rows)

    def compact(self) -> int:
        """Rewrite the segments with less than `COMPACT_LIVE_FRACTION` live rows into one new
        segment (streamed); returns the number of segments dropped."""
        live = np.zeros(len(self.segments), np.int64)
        for seg_no, _, count in self.locations.values():
            if seg_no >= 0:
                live[seg_no] += count
        sparse = {i for i, s in enumerate(self.segments)
                  if s.rows and live[i] < COMPACT_LIVE_FRACTION * s.rows}
        if not sparse:
            return 0
        moving = sorted((p, w) for p, w in self.locations.items() if w[0] in sparse)
        writer = SegmentWriter(self.directory, self.dim)
        rows: dict[int, tuple[int, int]] = {}
        try:
            for pid, (seg_no, start, count) in moving:
                seg = self.segments[seg_no]
                rows[pid] = (writer.write(seg.vectors[start:start + count],
                                          seg.fov_deg[start:start + count]), count)
            segment = writer.close()
        except BaseException:
            writer.abort()
            raise
        kept = [i for i in range(len(self.segments)) if i not in sparse]
        renumber = {old: new for new, old in enumerate(kept)}
        self.segments = [self.segments[i] for i in kept]
        self.locations = {p: (renumber.get(w[0], w[0]) if w[0] >= 0 else -1, w[1], w[2])
                          for p, w in self.locations.items() if w[0] not in sparse}
        self.add_segment(segment, rows)
        logger.info("window store compacted: %d segment(s) rewritten", len(sparse))
        return len(sparse)

    # --- reading -------------------------------------------------------------------------
    def windows(self, pid: int) -> tuple[np.ndarray, np.ndarray]:
        """``(vectors (N, dim) float16, fov_deg (N,))`` of one panorama (views, not copies)."""
        seg_no, start, count = self.locations[int(pid)]
        if seg_no == -1:
            return self._pending[int(pid)]
        seg = self.segments[seg_no]
        return seg.vectors[start:start + count], seg.fov_deg[start:start + count]

    def best_windows(self, pids: list[int], q: np.ndarray, fov_key: float | None = None,
                     decimals: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """``(scores, windows)``, both ``(len(pids),)``: each panorama's best inner product of
        ``q (dim,)`` with its windows, only those whose FOV rounds to ``fov_key`` when given,
        and the row (window index) that gives it; -inf and -1 for a panorama without any."""
        q = np.asarray(q, dtype=np.float32).reshape(-1)
        parts, owners, rows_of = [], [], []
        for i, pid in enumerate(pids):
            x, fov = self.windows(pid)
            rows = None  # the part's rows: all of the panorama's
            if fov_key is not None:
                keep = np.flatnonzero(np.round(fov, decimals) == fov_key)
                if len(keep) == 0:
                    continue
                # FOV blocks are contiguous: a slice reads only those rows from disk.
                x = x[keep[0]:keep[-1] + 1] if keep[-1] - keep[0] + 1 == len(keep) else x[keep]
                rows = keep
            if len(x):
                parts.append(x)
                owners.append(i)
                rows_of.append(rows)
        best = np.full(len(pids), -np.inf, dtype=np.float32)
        windows = np.full(len(pids), -1, dtype=np.int64)
        if not parts:
            return best, windows
        lengths = np.array([len(x) for x in parts])
        starts = np.r_[0, np.cumsum(lengths[:-1])]
        scores = self._scorer.scores(parts, q)  # the parts read straight from the memory map
        best_part = np.maximum.reduceat(scores, starts)
        # The first row of each part that reaches its best score.
        part_of = np.repeat(np.arange(len(parts)), lengths)
        at_best = np.flatnonzero(scores == best_part[part_of])
        first = at_best[np.unique(part_of[at_best], return_index=True)[1]] - starts
        best[owners] = best_part
        windows[owners] = [r if rows is None else rows[r] for r, rows in zip(first.tolist(), rows_of)]
        return best, windows

    # --- snapshot ------------------------------------------------------------------------
    def describe(self) -> dict:
        """The manifest entry of the store (call `flush` first: pending rows are not in it)."""
        if self._pending:
            raise RuntimeError("flush the window store before describing it")
        return {"dim": self.dim,
                "segments": [{"name": s.name, "rows": s.rows} for s in self.segments]}

    def location_arrays(self) -> dict[str, np.ndarray]:
        ids = np.fromiter(self.locations, dtype=np.int64, count=len(self.locations))
        where = np.array(list(self.locations.values()), dtype=np.int64).reshape(-1, 3)
        return {"panorama_id": ids, "segment": where[:, 0], "start": where[:, 1],
                "count": where[:, 2]}

    @classmethod
    def restore(cls, directory: Path, described: dict, arrays: dict[str, np.ndarray]) -> WindowStore:
        """The store a snapshot describes (`ValueError`/`OSError`/`KeyError` when it does not
        match its files)."""
        store = cls(directory, int(described["dim"]))
        for entry in described["segments"]:
            store.segments.append(open_segment(directory, str(entry["name"]), int(entry["rows"]),
                                               store.dim))
        n_seg = len(store.segments)
        for pid, seg_no, start, count in zip(arrays["panorama_id"].tolist(), arrays["segment"].tolist(),
                                             arrays["start"].tolist(), arrays["count"].tolist()):
            if not 0 <= seg_no < n_seg or start < 0 or start + count > store.segments[seg_no].rows:
                raise ValueError(f"panorama {pid}: rows outside its segment")
            store.locations[int(pid)] = (int(seg_no), int(start), int(count))
        return store

    def ensure_files(self) -> None:
        """Rewrite any segment whose files are gone (another process sharing the folder
        removed them) from its memory map, so a snapshot listing it stays loadable."""
        for i, seg in enumerate(self.segments):
            vec_path, fov_path = segment_paths(self.directory, seg.name)
            if vec_path.is_file() and fov_path.is_file():
                continue
            writer = SegmentWriter(self.directory, self.dim)
            try:
                for lo in range(0, seg.rows, 1 << 16):
                    writer.write(seg.vectors[lo:lo + (1 << 16)], seg.fov_deg[lo:lo + (1 << 16)])
                self.segments[i] = writer.close()
            except BaseException:
                writer.abort()
                raise
            logger.warning("segment %s had been removed: rewritten as %s", seg.name, writer.name)
