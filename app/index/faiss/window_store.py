"""`WindowStore`: every window vector of every indexed panorama, memory-mapped from immutable
segment files (`window_segments`: int8 codes with one scale per row where that holds the
windows exactly -- the descriptor files' own values --, else float16), for the exact second
stage of the compact index (`faiss.compact`).

The compact index keeps only a compressed coarse index in RAM; the exact window scores of its
candidate panoramas are recomputed from these vectors. At 1M panoramas x 144 windows x 320
dims they are 47 GB in int8 (92 GB in float16): they stay on disk and the OS pages in the few
hundred panoramas a query reads (a panorama's windows are one contiguous run of rows, its
FOVs in consecutive blocks).

A query's scores are computed from the stored rows directly, block by block
(`row_scorer.RowScorer`).

Panoramas added since the last `flush` are held in RAM (at most ``max_pending_bytes`` of
them, then flushed to a new segment); a removed panorama's rows stay in their segment, dead,
until `compact` rewrites the segments that are mostly dead.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from app.index.faiss.row_scorer import RowScorer
from app.index.faiss.window_segments import (
    FLOAT16,
    Segment,
    StoreWriter,
    open_segment,
    prefetch,
    segment_paths,
)

logger = logging.getLogger(__name__)

#: A segment with less than this fraction of live rows is rewritten by `compact`.
COMPACT_LIVE_FRACTION = 0.5


class WindowStore:
    """The windows of every panorama: ``locations`` maps a panorama id to ``(segment number,
    first row, row count)``; segment ``-1`` is the in-RAM pending list (float16).

    Not thread-safe: the owner (`faiss.compact.CompactIndex`, under the facade's lock)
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
        self._scorer = RowScorer(self.dim)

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

    def add_segments(self, segments: list[Segment], rows: dict[int, tuple[int, int, int]]) -> None:
        """Adopt the segments a `StoreWriter` wrote: ``rows`` = pid -> (number in
        ``segments``, first row, count); a pid held already (pending too) is replaced."""
        base = len(self.segments)
        self.segments.extend(segments)
        for pid, (k, start, count) in rows.items():
            self.remove(pid)
            self.locations[int(pid)] = (base + int(k), int(start), int(count))

    def remove(self, pid: int) -> bool:
        where = self.locations.pop(int(pid), None)
        if where is None:
            return False
        if where[0] == -1:
            x16, _ = self._pending.pop(int(pid))
            self._pending_bytes -= x16.nbytes
        return True

    def flush(self) -> None:
        """Write the pending panoramas to new segments (`OSError` when it cannot)."""
        if self._pending:
            # A list: adopting the segments removes the pending entries.
            self.add_segments(*self._write([(p, x, f) for p, (x, f) in self._pending.items()]))

    def _write(self, panoramas: Iterable[tuple[int, np.ndarray, np.ndarray]],
               ) -> tuple[list[Segment], dict[int, tuple[int, int, int]]]:
        """``(pid, x, fov_deg)`` streamed into new segments: `add_segments`'s arguments."""
        writer = StoreWriter(self.directory, self.dim)
        rows: dict[int, tuple[int, int, int]] = {}
        try:
            for pid, x, fov in panoramas:
                rows[int(pid)] = (*writer.write(x, fov), len(fov))
            return writer.close(), rows
        except BaseException:
            writer.abort()
            raise

    def _rewrite(self, numbers: set[int]) -> None:
        """Replace segments ``numbers`` with new ones holding their live rows (streamed; a
        float16 segment's panoramas become int8 where that holds them exactly)."""
        moving = sorted((p, w) for p, w in self.locations.items() if w[0] in numbers)
        segments, rows = self._write(
            (pid, self.segments[s].values(start, start + n), self.segments[s].fov_deg[start:start + n])
            for pid, (s, start, n) in moving)
        kept = [i for i in range(len(self.segments)) if i not in numbers]
        renumber = {old: new for new, old in enumerate(kept)}
        self.segments = [self.segments[i] for i in kept]
        self.locations = {p: (renumber.get(w[0], w[0]) if w[0] >= 0 else -1, w[1], w[2])
                          for p, w in self.locations.items() if w[0] not in numbers}
        self.add_segments(segments, rows)

    def compact(self) -> int:
        """Rewrite the segments with less than `COMPACT_LIVE_FRACTION` live rows into new
        segments (streamed); returns the number of segments dropped."""
        live = np.zeros(len(self.segments), np.int64)
        for seg_no, _, count in self.locations.values():
            if seg_no >= 0:
                live[seg_no] += count
        sparse = {i for i, s in enumerate(self.segments)
                  if s.rows and live[i] < COMPACT_LIVE_FRACTION * s.rows}
        if not sparse:
            return 0
        self._rewrite(sparse)
        logger.info("window store compacted: %d segment(s) rewritten", len(sparse))
        return len(sparse)

    # --- reading -------------------------------------------------------------------------
    def windows(self, pid: int) -> tuple[np.ndarray, np.ndarray]:
        """``(vectors (N, dim) float32, fov_deg (N,))`` of one panorama (the vectors decoded:
        a copy)."""
        seg_no, start, count = self.locations[int(pid)]
        if seg_no == -1:
            x16, fov = self._pending[int(pid)]
            return x16.astype(np.float32), fov
        seg = self.segments[seg_no]
        return seg.values(start, start + count), seg.fov_deg[start:start + count]

    def _stored(self, pid: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """``(rows, scale, fov_deg)`` of one panorama as stored (a `Part` and the FOVs; views
        of the memory maps)."""
        seg_no, start, count = self.locations[int(pid)]
        if seg_no == -1:
            x16, fov = self._pending[int(pid)]
            return x16, None, fov
        seg = self.segments[seg_no]
        scale = None if seg.scale is None else seg.scale[start:start + count]
        return seg.vectors[start:start + count], scale, seg.fov_deg[start:start + count]

    def best_windows(self, pids: list[int], q: np.ndarray, fov_key: float | None = None,
                     decimals: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """``(scores, windows)``, both ``(len(pids),)``: each panorama's best inner product of
        ``q (dim,)`` with its windows, only those whose FOV rounds to ``fov_key`` when given,
        and the row (window index) that gives it; -inf and -1 for a panorama without any."""
        q = np.asarray(q, dtype=np.float32).reshape(-1)
        parts, owners, rows_of = [], [], []
        for i, pid in enumerate(pids):
            x, scale, fov = self._stored(pid)
            rows = None  # the part's rows: all of the panorama's
            if fov_key is not None:
                keep = np.flatnonzero(np.round(fov, decimals) == fov_key)
                if len(keep) == 0:
                    continue
                # FOV blocks are contiguous: a slice reads only those rows from disk.
                pick = slice(keep[0], keep[-1] + 1) if keep[-1] - keep[0] + 1 == len(keep) else keep
                x, scale = x[pick], None if scale is None else scale[pick]
                rows = keep
            if len(x):
                parts.append((x, scale))
                owners.append(i)
                rows_of.append(rows)
        best = np.full(len(pids), -np.inf, dtype=np.float32)
        windows = np.full(len(pids), -1, dtype=np.int64)
        if not parts:
            return best, windows
        lengths = np.array([len(x) for x, _ in parts])
        starts = np.r_[0, np.cumsum(lengths[:-1])]
        # Every candidate's rows asked from the disk at once (`prefetch`), then read straight
        # from the memory map.
        prefetch(a for part in parts for a in part)
        scores = self._scorer.scores(parts, q)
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
        return {"dim": self.dim, "segments": [{"name": s.name, "rows": s.rows, "encoding": s.encoding}
                                              for s in self.segments]}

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
        for entry in described["segments"]:  # no encoding: written before int8 segments
            store.segments.append(open_segment(directory, str(entry["name"]), int(entry["rows"]),
                                               store.dim, str(entry.get("encoding", FLOAT16))))
        n_seg = len(store.segments)
        for pid, seg_no, start, count in zip(arrays["panorama_id"].tolist(), arrays["segment"].tolist(),
                                             arrays["start"].tolist(), arrays["count"].tolist()):
            if not 0 <= seg_no < n_seg or start < 0 or start + count > store.segments[seg_no].rows:
                raise ValueError(f"panorama {pid}: rows outside its segment")
            store.locations[int(pid)] = (int(seg_no), int(start), int(count))
        return store

    def ensure_files(self) -> None:
        """Rewrite the live rows of any segment whose files are gone (another process sharing
        the folder removed them) from its memory map, so a snapshot listing it stays
        loadable (segments are renumbered: take `location_arrays` after this)."""
        gone = {i for i, seg in enumerate(self.segments)
                if not all(p.is_file() for p in segment_paths(self.directory, seg.name, seg.encoding))}
        if gone:
            names = [self.segments[i].name for i in sorted(gone)]
            self._rewrite(gone)
            logger.warning("segment(s) %s had been removed: rewritten", ", ".join(names))
