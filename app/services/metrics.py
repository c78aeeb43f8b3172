"""Prometheus metrics of one app instance (its own ``CollectorRegistry``, so two apps in one
process, e.g. in tests, never share counters).

Request counts and latency are recorded by `app.api.middleware.MetricsMiddleware` through
`Metrics.observe`. Gauges that describe state (panoramas by status, queue depth, index size)
are computed at scrape time by a collector that calls the functions it was given
(`status_counts` is the panoramas' one).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram
from prometheus_client import generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from app.models import Panorama, PanoramaStatus

logger = logging.getLogger(__name__)

__all__ = ["CONTENT_TYPE_LATEST", "Metrics", "status_counts"]

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
#: The statuses that count as the ingestion queue's depth.
QUEUE_STATUSES = (PanoramaStatus.QUEUED, PanoramaStatus.PROCESSING)


def status_counts(engine: Engine) -> dict[str, int]:
    """Panoramas per status value (statuses without any are absent)."""
    with Session(engine) as session:
        rows = session.execute(
            select(Panorama.status, func.count()).group_by(Panorama.status)
        ).all()
    return {str(status): int(n) for status, n in rows}


class _StateCollector(Collector):
    """Gauges read at scrape time; a failing source is logged and skipped, never a 500."""

    def __init__(
        self,
        status_counts: Callable[[], Mapping[str, int]] | None,
        index_size: Callable[[], tuple[int, int]] | None,
    ):
        self.status_counts = status_counts
        self.index_size = index_size

    def collect(self) -> Iterable[GaugeMetricFamily]:
        if self.status_counts is not None:
            try:
                counts = dict(self.status_counts())
            except Exception:
                logger.warning("metrics: could not count panoramas by status", exc_info=True)
            else:
                by_status = GaugeMetricFamily(
                    "panoloc_panoramas", "Panoramas by processing status", labels=["status"]
                )
                for status in PanoramaStatus:
                    by_status.add_metric([status.value], counts.get(status.value, 0))
                yield by_status
                yield GaugeMetricFamily(
                    "panoloc_queue_depth",
                    "Panoramas waiting for or under processing (queued + processing)",
                    value=sum(counts.get(s.value, 0) for s in QUEUE_STATUSES),
                )
        if self.index_size is not None:
            try:
                n_vectors, n_panoramas = self.index_size()
            except Exception:
                logger.warning("metrics: could not read the index size", exc_info=True)
            else:
                yield GaugeMetricFamily(
                    "panoloc_index_vectors", "Window descriptors in the search index",
                    value=n_vectors,
                )
                yield GaugeMetricFamily(
                    "panoloc_index_panoramas", "Panoramas in the search index", value=n_panoramas
                )


class Metrics:
    """The registry and instruments of one app."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "panoloc_http_requests",
            "HTTP requests by method, route template and status code",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "panoloc_http_request_duration_seconds",
            "HTTP request latency by method and route template",
            ["method", "route"],
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self._state: _StateCollector | None = None

    def bind_state(
        self,
        status_counts: Callable[[], Mapping[str, int]] | None,
        index_size: Callable[[], tuple[int, int]] | None,
    ) -> None:
        """Register the scrape-time gauges (once; later calls replace the sources)."""
        if self._state is None:
            self._state = _StateCollector(status_counts, index_size)
            self.registry.register(self._state)
        else:
            self._state.status_counts = status_counts
            self._state.index_size = index_size

    def observe(self, method: str, route: str, status: int, duration_s: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(duration_s)

    def render(self) -> bytes:
        """The Prometheus text exposition of everything in the registry."""
        return generate_latest(self.registry)
