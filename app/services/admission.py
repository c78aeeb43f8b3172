"""Admission: `QueryGate` (how many queries may wait for the model at once) and
`MemoryBudget` (how many bytes queries and views may hold at once).

The model runs one call at a time on its own torch thread (`VisionModel.run`), so queries
beyond a few only wait, each holding a request thread and memory; past the bound they are
answered at once with 503 and ``Retry-After`` (`OverloadedError`) instead of piling up until
every client times out.

A count alone did not bound memory: a 70 KB 16-bit PNG of 6000 x 6000 cost +895 MB while it
was decoded, and 16 of them were admitted. Each query and each view therefore also reserves
the bytes it will hold (the upload, and the decode's peak estimated from the header's size
and mode, `app.vision.imageio.ImageInfo.decode_bytes`; for a view, the panorama's decode and
the rendering) from ONE `MemoryBudget` (``PANOLOC_MEMORY_BUDGET_MB``) before decoding; what
does not fit gets the same 503. A request alone always fits, whatever its estimate (its size
is bounded by the pixel limits), so nothing starves.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

from app.exceptions import OverloadedError

#: Weight of the newest query in the running mean of query latencies (Retry-After).
LATENCY_EWMA_WEIGHT = 0.2
RETRY_AFTER_MAX_S = 60
MIB = 1 << 20


class MemoryBudget:
    """Bytes that the requests in flight may hold together (``budget_bytes``), shared by
    queries and views. `reserve` takes bytes for a block of work or raises `OverloadedError`."""

    def __init__(self, budget_bytes: int):
        if budget_bytes < 1:
            raise ValueError(f"budget_bytes must be >= 1, got {budget_bytes}")
        self.budget_bytes = budget_bytes
        self.in_flight_bytes = 0
        self.holders = 0
        self.rejected_total = 0
        self._lock = threading.Lock()

    @contextmanager
    def reserve(self, nbytes: int, what: str, retry_after_s: int = 1) -> Iterator[None]:
        """Hold ``nbytes`` for the block, or raise `OverloadedError` (503, ``Retry-After``)
        when they do not fit beside what is held; with nothing held they always fit."""
        nbytes = max(0, int(nbytes))
        with self._lock:
            if self.holders and self.in_flight_bytes + nbytes > self.budget_bytes:
                self.rejected_total += 1
                raise OverloadedError(
                    f"not enough memory for this {what} now: {what} needs about "
                    f"{math.ceil(nbytes / MIB)} MB and {math.ceil(self.in_flight_bytes / MIB)} "
                    f"MB of the {self.budget_bytes // MIB} MB budget are held by requests in "
                    f"flight (PANOLOC_MEMORY_BUDGET_MB); retry in {retry_after_s} s",
                    retry_after_s=retry_after_s,
                )
            self.in_flight_bytes += nbytes
            self.holders += 1
        try:
            yield
        finally:
            with self._lock:
                self.in_flight_bytes -= nbytes
                self.holders -= 1


class QueryGate:
    """Admits at most ``max_pending`` queries at once (running or waiting for the model);
    ``budget`` is the memory budget they share with views."""

    def __init__(self, max_pending: int, budget: MemoryBudget | None = None):
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.max_pending = max_pending
        self.budget = budget if budget is not None else MemoryBudget(1 << 62)
        self.pending = 0
        self.rejected_total = 0
        self._latency_s: float | None = None
        self._lock = threading.Lock()

    def retry_after_s(self) -> int:
        """Seconds after which a retry likely gets in: about one query's latency when the
        gate is full (each admitted query waits for the ones before it), 1 s at least."""
        latency_s = self._latency_s or 1.0
        return int(min(RETRY_AFTER_MAX_S, max(1, math.ceil(latency_s))))

    @property
    def full(self) -> bool:
        return self.pending >= self.max_pending

    def refusal(self) -> OverloadedError:
        """The error of a refused query (counted in ``rejected_total``)."""
        self.rejected_total += 1
        return OverloadedError(
            f"too many queries at once: {self.pending} are running or waiting for the model "
            f"(PANOLOC_MAX_PENDING_QUERIES={self.max_pending}); retry in "
            f"{self.retry_after_s()} s",
            retry_after_s=self.retry_after_s(),
        )

    @contextmanager
    def slot(self) -> Iterator[None]:
        """Hold one of the ``max_pending`` places for the duration of a query, or raise
        `OverloadedError` when all are taken."""
        with self._lock:
            if self.full:
                raise self.refusal()
            self.pending += 1
        started = time.monotonic()
        try:
            yield
        finally:
            elapsed_s = time.monotonic() - started
            with self._lock:
                self.pending -= 1
                previous = self._latency_s
                self._latency_s = elapsed_s if previous is None else (
                    (1 - LATENCY_EWMA_WEIGHT) * previous + LATENCY_EWMA_WEIGHT * elapsed_s)

    def reserve(self, nbytes: int) -> AbstractContextManager[None]:
        """A query's bytes from the shared budget (`MemoryBudget.reserve`)."""
        return self.budget.reserve(nbytes, "query", self.retry_after_s())
