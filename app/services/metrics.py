"""Prometheus metrics of one app instance (its own ``CollectorRegistry``, so two apps in one
process, e.g. in tests, never share counters).

Request counts and latency are recorded by an ASGI middleware, labelled by the route
*template* (``/panoramas/{panorama_id}``, never the raw path: bounded label cardinality).
Gauges that describe state (panoramas by status, queue depth, index size) are computed at
scrape time by a collector that calls the functions it was given.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram
from prometheus_client import generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

logger = logging.getLogger(__name__)

__all__ = ["CONTENT_TYPE_LATEST", "Metrics", "MetricsMiddleware"]

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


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
                for status in ("queued", "processing", "ready", "failed"):
                    by_status.add_metric([status], counts.get(status, 0))
                yield by_status
                yield GaugeMetricFamily(
                    "panoloc_queue_depth",
                    "Panoramas waiting for or under processing (queued + processing)",
                    value=counts.get("queued", 0) + counts.get("processing", 0),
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


def _route_template(scope: Scope) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    # Unmatched paths (404s, static files) share one label: raw paths are unbounded.
    return path if isinstance(path, str) else "<unmatched>"


class MetricsMiddleware:
    """Pure ASGI middleware (no BaseHTTPMiddleware: it would buffer streamed responses)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status_holder = {"status": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_holder["status"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.observe(
                scope.get("method", "GET"),
                _route_template(scope),
                status_holder["status"],
                time.perf_counter() - started,
            )
