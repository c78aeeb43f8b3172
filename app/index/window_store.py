"""`WindowStore`: every window vector of every indexed panorama at float16, memory-mapped from
immutable segment files, for the exact second stage of the compact index (`compact_index`).

The compact index keeps only a compressed coarse index in RAM; the exact window scores of its
candidate panoramas are recomputed from these vectors. At 1M panoramas x 144 windows x 320
dims they are 92 GB: they stay on disk and the OS pages in the few hundred panoramas a query
reads (a panorama's windows are one contiguous run of rows, its FOVs in consecutive blocks).

Files in the index folder (raw little-endian arrays, no header; the manifest gives the shapes):

- ``seg-<token>.f16``: ``rows x dim`` float16 vectors;
- ``seg-<token>.fov``: ``rows`` float32, the FOV (degrees) of each row.

A segment is written once (atomically, under a fresh random name) and never changed, so a
snapshot that lists it stays valid, and several processes sharing the folder never write the
same file. Panoramas added since the last `flush` are held in RAM (at most
``max_pending_bytes`` of them, then flushed to a new segment); a removed panorama's rows stay
in their segment, dead, until `compact` rewrites the segments that are mostly dead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.files import atomic_write

logger = logging.getLogger(__name__)

SEGMENT_PREFIX = "seg-"
#: A segment with less than this fraction of live rows is rewritten by `compact`.
COMPACT_LIVE_FRACTION = 0.5


@dataclass
class Segment:
    name: str  # file stem, ``seg-<token>``
    vectors: np.ndarray  # (rows, dim) float16, memory-mapped (or in RAM while pending)
    fov_deg: np.ndarray  # (rows,) float32

    @property
    def rows(self) -> int:
        return len(self.fov_deg)


def segment_paths(directory: Path, name: str) -> tuple[Path, Path]:
    return directory / f"{name}.f16", directory / f"{name}.fov"


def open_segment(directory: Path, name: str, rows: int, dim: int) -> Segment:
    """Memory-map a segment (read-only); `ValueError` when its files are not ``rows x dim``,
    `OSError` when unreadable."""
    vec_path, fov_path = segment_paths(directory, name)
    if vec_path.stat().st_size != rows * dim * 2 or fov_path.stat().st_size != rows * 4:
        raise ValueError(f"segment {name}: file sizes differ from {rows} rows x {dim} dims")
    if rows == 0:
        return Segment(name, np.zeros((0, dim), np.float16), np.zeros(0, np.float32))
    vectors = np.memmap(vec_path, dtype="<f2", mode="r", shape=(rows, dim))
    fov = np.array(np.memmap(fov_path, dtype="<f4", mode="r", shape=(rows,)))  # small: in RAM
    return Segment(name, vectors, fov)


class SegmentWriter:
    """Streams rows into a new segment (for a rebuild: never all of them in RAM)."""

    def __init__(self, directory: Path, dim: int):
        self.directory = directory
        self.dim = dim
        self.name = SEGMENT_PREFIX + secrets.token_hex(8)
        self.rows = 0
        self._stack = contextlib.ExitStack()
        vec_path, fov_path = segment_paths(directory, self.name)
        self._vec = self._stack.enter_context(atomic_write(vec_path))
        self._fov = self._stack.enter_context(atomic_write(fov_path))

    def write(self, x: np.ndarray, fov_deg: np.ndarray) -> int:
        """Append rows; returns the row number of the first."""
        start = self.rows
        self._vec.write(np.ascontiguousarray(x, dtype="<f2").tobytes())
        self._fov.write(np.ascontiguousarray(fov_deg, dtype="<f4").tobytes())
        self.rows += len(x)
        return start

    def close(self) -> Segment:
        """Finish the files (fsync + rename) and map them."""
        self._stack.close()
        return open_segment(self.directory, self.name, self.rows, self.dim)

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)


class WindowStore:
    """Float16 windows of every panorama: ``locations`` maps a panorama id to ``(segment
    number, first row, row count)``; segment ``-1`` is the in-RAM pending list.

    Not thread-safe: the owner (`compact_index.CompactIndex`, under the facade's lock)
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

    def best_scores(self, pids: list[int], q: np.ndarray, fov_key: float | None = None,
                    decimals: int = 2) -> np.ndarray:
        """``(len(pids),)`` best inner product of ``q (dim,)`` with each panorama's windows,
        only those whose FOV rounds to ``fov_key`` when given (-inf for a panorama without
        any)."""
        q = np.asarray(q, dtype=np.float32).reshape(-1)
        parts, owners = [], []
        for i, pid in enumerate(pids):
            x, fov = self.windows(pid)
            if fov_key is not None:
                keep = np.flatnonzero(np.round(fov, decimals) == fov_key)
                if len(keep) == 0:
                    continue
                # FOV blocks are contiguous: a slice reads only those rows from disk.
                x = x[keep[0]:keep[-1] + 1] if keep[-1] - keep[0] + 1 == len(keep) else x[keep]
            if len(x):
                parts.append(x)
                owners.append(i)
        best = np.full(len(pids), -np.inf, dtype=np.float32)
        if not parts:
            return best
        # One float32 block, each part converted straight into it (one copy, not two).
        starts = np.cumsum([0] + [len(x) for x in parts[:-1]])
        block = np.empty((int(starts[-1]) + len(parts[-1]), self.dim), dtype=np.float32)
        for start, x in zip(starts.tolist(), parts):
            block[start:start + len(x)] = x
        best[owners] = np.maximum.reduceat(block @ q, starts)
        return best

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


def remove_unlisted_segments(directory: Path, listed: set[str], in_use: set[str],
                             older_than_s: float = 3600.0) -> None:
    """Delete segment files neither the manifest nor this process uses, once old enough that
    another process sharing the folder cannot still be about to list them."""
    cutoff = time.time() - older_than_s
    for path in list(directory.glob(f"{SEGMENT_PREFIX}*.f16")) + list(directory.glob(f"{SEGMENT_PREFIX}*.fov")):
        if path.stem in listed or path.stem in in_use:
            continue
        try:
            if path.stat().st_mtime < cutoff:
                os.unlink(path)
                logger.info("removed an unused window segment file %s", path.name)
        except OSError:
            pass
