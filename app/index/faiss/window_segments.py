"""The immutable segment files of the window store (`window_store.WindowStore`): their names,
how one is written (streamed, atomically) and memory-mapped, and the sweep of unlisted ones.

Files in the index folder (raw little-endian arrays, no header; the manifest gives the shapes
and the encoding):

- ``seg-<token>.i8``: ``rows x dim`` int8 codes, and ``seg-<token>.scale``: ``rows`` float32,
  the scale of each row (an `INT8` segment: row ``r`` is ``codes[r] * scale[r]``);
- ``seg-<token>.f16``: ``rows x dim`` float16 vectors (a `FLOAT16` segment);
- ``seg-<token>.fov``: ``rows`` float32, the FOV (degrees) of each row (both encodings).

A panorama's windows go to an int8 segment when int8 codes with one scale per row
(`app.storage.quantize.quantize_windows`, the descriptor files' own quantiser) give them back
EXACTLY, as they do for the windows of a format-2 descriptor file: 324 bytes a row instead of
640, the same values, so the same scores. Windows that are not (whitened ones, those of a
format-1 file) go to a float16 segment, as every segment was written before int8 segments
(a manifest entry without ``encoding``: float16; those snapshots still load). The scales are
float32, as in the descriptor file: exact for every scale the quantiser makes (a float16
would hold only those between 2^-21 and 65504), 2 bytes a row more.

A segment is written once (atomically, under a fresh random name) and never changed, so a
snapshot that lists it stays valid, and several processes sharing the folder never write the
same file.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import mmap
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.files import atomic_write
from app.storage.quantize import dequantize_windows, quantize_windows

logger = logging.getLogger(__name__)

SEGMENT_PREFIX = "seg-"
INT8 = "int8"
FLOAT16 = "float16"
#: Encoding -> (suffix of its vector file, dtype of its vectors).
_VECTOR_FILE = {INT8: (".i8", "i1"), FLOAT16: (".f16", "<f2")}
SCALE_SUFFIX = ".scale"
FOV_SUFFIX = ".fov"
SEGMENT_SUFFIXES = (".i8", ".f16", SCALE_SUFFIX, FOV_SUFFIX)


@dataclass
class Segment:
    name: str  # file stem, ``seg-<token>``
    vectors: np.ndarray  # (rows, dim): int8 codes, or float16 values; memory-mapped
    fov_deg: np.ndarray  # (rows,) float32, in RAM
    scale: np.ndarray | None = None  # (rows,) float32 of the int8 codes, memory-mapped

    @property
    def encoding(self) -> str:
        return FLOAT16 if self.scale is None else INT8

    @property
    def rows(self) -> int:
        return len(self.fov_deg)

    def values(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` decoded: ``(stop - start, dim)`` float32 (a copy)."""
        if self.scale is None:
            return np.asarray(self.vectors[start:stop], dtype=np.float32)
        return dequantize_windows(self.vectors[start:stop], self.scale[start:stop])


def check_encoding(encoding: str) -> str:
    if encoding not in _VECTOR_FILE:
        raise ValueError(f"unknown window segment encoding {encoding!r}; known: "
                         f"{', '.join(_VECTOR_FILE)}")
    return encoding


def segment_paths(directory: Path, name: str, encoding: str) -> list[Path]:
    """The files of a segment: its vectors, its scales (int8 only), its FOVs."""
    suffix = _VECTOR_FILE[check_encoding(encoding)][0]
    scale = [directory / f"{name}{SCALE_SUFFIX}"] if encoding == INT8 else []
    return [directory / f"{name}{suffix}", *scale, directory / f"{name}{FOV_SUFFIX}"]


def open_segment(directory: Path, name: str, rows: int, dim: int, encoding: str = FLOAT16) -> Segment:
    """Memory-map a segment (read-only); `ValueError` when its files are not ``rows x dim``
    of ``encoding``, `OSError` when unreadable."""
    paths = segment_paths(directory, name, encoding)
    dtype = _VECTOR_FILE[encoding][1]
    sizes = [rows * dim * np.dtype(dtype).itemsize] + [rows * 4] * (len(paths) - 1)
    if [p.stat().st_size for p in paths] != sizes:
        raise ValueError(f"segment {name}: file sizes differ from {rows} rows x {dim} dims "
                         f"of {encoding}")
    scale = np.zeros(0, np.float32) if encoding == INT8 else None
    if rows == 0:
        return Segment(name, np.zeros((0, dim), dtype), np.zeros(0, np.float32), scale)
    # Plain ndarray views of the maps (the map stays open as their base): a query slices
    # them a few times per candidate, ~1.5 us a slice of an np.memmap (its Python-level
    # __array_finalize__), ~0.15 us of an ndarray.
    vectors = np.memmap(paths[0], dtype=dtype, mode="r", shape=(rows, dim)).view(np.ndarray)
    if encoding == INT8:  # read per candidate, as the vectors: mapped
        scale = np.memmap(paths[1], dtype="<f4", mode="r", shape=(rows,)).view(np.ndarray)
    fov = np.array(np.memmap(paths[-1], dtype="<f4", mode="r", shape=(rows,)))  # small: in RAM
    return Segment(name, vectors, fov, scale)


def _libc_madvise():
    """libc's ``madvise`` (None where there is none, e.g. Windows: advice is optional)."""
    advice = getattr(mmap, "MADV_WILLNEED", None)
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None, None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return (fn, advice) if advice is not None else (None, None)


_MADVISE, _WILLNEED = _libc_madvise()


def prefetch(arrays) -> int:
    """Ask the OS to start reading the pages of every array of ``arrays`` (views of the
    memory-mapped segments) at once (``madvise(MADV_WILLNEED)``), before they are read one
    after the other. Where the store is larger than the page cache (1M panoramas: 47 GB) a
    query's candidates are on disk: their pages read fault by fault took ~530 ms for 200
    candidates here, advised first ~5-9 ms (the disk serves them in parallel;
    docs/index-scale.md). Only advice: returns how many ranges were advised (0 where
    ``madvise`` is unavailable); arrays in RAM are harmless to advise."""
    if _MADVISE is None:
        return 0
    page = mmap.PAGESIZE
    n = 0
    for a in arrays:
        if a is None or a.nbytes == 0 or not a.flags.c_contiguous:
            continue
        start = a.ctypes.data
        aligned = start - start % page
        _MADVISE(aligned, a.nbytes + (start - aligned), _WILLNEED)  # failures: no advice
        n += 1
    return n


class SegmentWriter:
    """Streams rows, already encoded, into one new segment of ``encoding``."""

    def __init__(self, directory: Path, dim: int, encoding: str):
        self.directory = directory
        self.dim = dim
        self.encoding = check_encoding(encoding)
        self.name = SEGMENT_PREFIX + secrets.token_hex(8)
        self.rows = 0
        self._stack = contextlib.ExitStack()
        self._files = [self._stack.enter_context(atomic_write(p))
                       for p in segment_paths(directory, self.name, encoding)]

    def write(self, vectors: np.ndarray, fov_deg: np.ndarray, scale: np.ndarray | None = None) -> int:
        """Append rows (int8 codes and their ``scale``, or float16 values); returns the row
        number of the first."""
        start = self.rows
        arrays = [np.ascontiguousarray(vectors, dtype=_VECTOR_FILE[self.encoding][1])]
        if self.encoding == INT8:
            arrays.append(np.ascontiguousarray(scale, dtype="<f4"))
        arrays.append(np.ascontiguousarray(fov_deg, dtype="<f4"))
        for fh, array in zip(self._files, arrays):
            fh.write(array.tobytes())
        self.rows += len(fov_deg)
        return start

    def close(self) -> Segment:
        """Finish the files (fsync + rename) and map them."""
        self._stack.close()
        return open_segment(self.directory, self.name, self.rows, self.dim, self.encoding)

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)


def encode_windows(x: np.ndarray) -> tuple[str, np.ndarray, np.ndarray | None]:
    """One panorama's windows ``(N, dim)`` as a segment stores them: ``(INT8, codes,
    scales)`` when the codes give them back exactly, else ``(FLOAT16, float16 values, None)``."""
    x32 = np.asarray(x, dtype=np.float32)
    # The first row first: whitened windows fail there, for a 50th of the whole check's CPU.
    if np.isfinite(x32).all() and _exact_in_int8(x32[:1]):
        codes, scale = quantize_windows(x32)
        if np.array_equal(dequantize_windows(codes, scale), x32):
            return INT8, codes, scale
    return FLOAT16, x32.astype(np.float16), None


def _exact_in_int8(x: np.ndarray) -> bool:
    return bool(np.array_equal(dequantize_windows(*quantize_windows(x)), x))


class StoreWriter:
    """Streams panoramas into new segments (for a rebuild: never all of them in RAM), each
    to the segment of its encoding (`encode_windows`): at most one segment per encoding, made
    when its first panorama comes."""

    def __init__(self, directory: Path, dim: int):
        self.directory = Path(directory)
        self.dim = int(dim)
        self._writers: dict[str, SegmentWriter] = {}  # in the order they were made

    def write(self, x: np.ndarray, fov_deg: np.ndarray) -> tuple[int, int]:
        """Append one panorama's windows ``x (N, dim)``; returns ``(the segment they went to,
        numbered as in `close`'s list; the row number of the first)``."""
        if x.shape[1] != self.dim:
            raise ValueError(f"windows have {x.shape[1]} dims, the segments {self.dim}")
        encoding, vectors, scale = encode_windows(x)
        if encoding not in self._writers:
            self._writers[encoding] = SegmentWriter(self.directory, self.dim, encoding)
        start = self._writers[encoding].write(vectors, fov_deg, scale)
        return list(self._writers).index(encoding), start

    def close(self) -> list[Segment]:
        """Finish every segment (fsync + rename) and map them; [] when nothing was written."""
        return [w.close() for w in self._writers.values()]

    def abort(self) -> None:
        for writer in self._writers.values():
            writer.abort()


def remove_unlisted_segments(directory: Path, listed: set[str], in_use: set[str],
                             older_than_s: float = 3600.0) -> None:
    """Delete segment files neither the manifest nor this process uses, once old enough that
    another process sharing the folder cannot still be about to list them."""
    cutoff = time.time() - older_than_s
    for path in [p for suffix in SEGMENT_SUFFIXES for p in directory.glob(f"{SEGMENT_PREFIX}*{suffix}")]:
        if path.stem in listed or path.stem in in_use:
            continue
        try:
            if path.stat().st_mtime < cutoff:
                os.unlink(path)
                logger.info("removed an unused window segment file %s", path.name)
        except OSError:
            pass
