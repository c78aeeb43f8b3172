"""`QueryGate`: how many queries may wait for the model at once.

The model runs one call at a time on its own torch thread (`VisionModel.run`), so queries
beyond a few only wait, each holding a request thread and memory; past the bound they are
answered at once with 503 and ``Retry-After`` (`OverloadedError`) instead of piling up until
every client times out.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from app.exceptions import OverloadedError

#: Weight of the newest query in the running mean of query latencies (Retry-After).
LATENCY_EWMA_WEIGHT = 0.2
RETRY_AFTER_MAX_S = 60


class QueryGate:
    """Admits at most ``max_pending`` queries at once (running or waiting for the model)."""

    def __init__(self, max_pending: int):
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.max_pending = max_pending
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
