"""Prometheus metrics of one app instance (its own ``CollectorRegistry``, so two apps in one
process, e.g. in tests, never share counters).

Request counts and latency are recorded by `app.api.middleware.MetricsMiddleware` through
`Metrics.observe`; the time of each query stage by the query route (`observe_query_stages`,
from the timings the search service returns); ingestion by the worker (`IngestMetrics`: the
API's own registry for an in-process worker; a standalone worker serves a registry of its own,
`serve_ingest_metrics`). Gauges that describe state (panoramas by status, queue depth, index
size, queries admitted) are computed at scrape time by a collector that calls the functions
it was given (`status_counts` is the panoramas' one). The process and Python collectors of
prometheus_client (memory, CPU, open files, GC) are registered too.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    GC_COLLECTOR,
    PLATFORM_COLLECTOR,
    PROCESS_COLLECTOR,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
    start_http_server,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from app.models import Panorama, PanoramaStatus

logger = logging.getLogger(__name__)

__all__ = ["CONTENT_TYPE_LATEST", "IngestMetrics", "Metrics", "serve_ingest_metrics", "status_counts"]

LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
#: A query stage takes from well under a millisecond (search) to seconds (rendered views).
STAGE_BUCKETS_S = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
                   2.5, 5.0)
INGEST_BUCKETS_S = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)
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


def add_runtime_collectors(registry: CollectorRegistry) -> None:
    """The process (CPU, memory, open files), platform and GC collectors of prometheus_client,
    which otherwise live only in its global registry. They read the process as a whole, so
    two apps in one process (tests) report the same values."""
    for collector in (PROCESS_COLLECTOR, PLATFORM_COLLECTOR, GC_COLLECTOR):
        registry.register(collector)


class IngestMetrics:
    """What the ingestion worker records: panoramas processed by outcome and how long each
    took (claim to result)."""

    OUTCOMES = ("ready", "failed", "retry", "lost")

    def __init__(self, registry: CollectorRegistry):
        self.processed = Counter(
            "panoloc_ingest_panoramas",
            "Panoramas processed by the ingestion worker(s) of this process, by outcome "
            "(ready, failed for good, retry = back in the queue, lost = lease lost)",
            ["outcome"], registry=registry,
        )
        self.duration = Histogram(
            "panoloc_ingest_duration_seconds",
            "Time to process one panorama (read, decode, CNN, write), by outcome",
            ["outcome"], buckets=INGEST_BUCKETS_S, registry=registry,
        )
        stages = ("decode, resize, cnn, windows, local = local features, write = descriptor "
                  "file and database")
        self.stage_seconds = Counter(
            "panoloc_ingest_stage_seconds",
            f"Wall time the ingestion worker(s) of this process spent per stage ({stages})",
            ["stage"], registry=registry,
        )
        self.stage_cpu_seconds = Counter(
            "panoloc_ingest_stage_cpu_seconds",
            f"CPU time of the thread that ran each ingestion stage ({stages})",
            ["stage"], registry=registry,
        )
        for outcome in self.OUTCOMES:  # present (at 0) before the first job
            self.processed.labels(outcome)
            self.duration.labels(outcome)

    def observe(self, outcome: str, duration_s: float) -> None:
        self.processed.labels(outcome).inc()
        self.duration.labels(outcome).observe(duration_s)

    def observe_stages(self, seconds_by_stage: Mapping[str, float],
                       cpu_seconds_by_stage: Mapping[str, float]) -> None:
        """Add the wall and CPU seconds a batch spent per stage."""
        for counter, values in ((self.stage_seconds, seconds_by_stage),
                                (self.stage_cpu_seconds, cpu_seconds_by_stage)):
            for stage, seconds in values.items():
                if seconds > 0:
                    counter.labels(stage).inc(seconds)


def serve_ingest_metrics(host: str, port: int) -> IngestMetrics:
    """A standalone worker's metrics: a registry of its own (ingestion, process and Python
    collectors) served at ``http://host:port/metrics`` from a daemon thread."""
    registry = CollectorRegistry()
    add_runtime_collectors(registry)
    metrics = IngestMetrics(registry)
    start_http_server(port, addr=host, registry=registry)
    logger.info("worker metrics on http://%s:%d/metrics", host, port)
    return metrics


class _QueryGateCollector(Collector):
    def __init__(self, gate) -> None:
        self.gate = gate

    def collect(self) -> Iterable[GaugeMetricFamily | CounterMetricFamily]:
        yield GaugeMetricFamily(
            "panoloc_queries_pending", "Queries running or waiting for the model",
            value=self.gate.pending,
        )
        yield CounterMetricFamily(
            "panoloc_queries_rejected",
            "Queries answered 503 because PANOLOC_MAX_PENDING_QUERIES were pending",
            value=self.gate.rejected_total,
        )
        budget = self.gate.budget
        yield GaugeMetricFamily(
            "panoloc_memory_in_flight_bytes",
            "Bytes reserved by queries and views in flight (of PANOLOC_MEMORY_BUDGET_MB)",
            value=budget.in_flight_bytes,
        )
        yield GaugeMetricFamily(
            "panoloc_memory_budget_bytes", "PANOLOC_MEMORY_BUDGET_MB in bytes",
            value=budget.budget_bytes,
        )
        yield CounterMetricFamily(
            "panoloc_memory_rejected",
            "Queries and views answered 503 because PANOLOC_MEMORY_BUDGET_MB was taken",
            value=budget.rejected_total,
        )


class Metrics:
    """The registry and instruments of one app."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        add_runtime_collectors(self.registry)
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
        self.query_stages = Histogram(
            "panoloc_query_stage_seconds",
            "Time of each stage of POST /query (decode, cnn, search, load, rank, total and any "
            "later stage the service reports)",
            ["stage"], buckets=STAGE_BUCKETS_S, registry=self.registry,
        )
        self.ingest = IngestMetrics(self.registry)
        self._state: _StateCollector | None = None
        self._gate: _QueryGateCollector | None = None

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

    def bind_query_gate(self, gate) -> None:
        """Report a `QueryGate`'s pending and rejected queries (once; later calls replace it)."""
        if self._gate is None:
            self._gate = _QueryGateCollector(gate)
            self.registry.register(self._gate)
        self._gate.gate = gate

    def observe_query_stages(self, timings_ms: Mapping[str, float]) -> None:
        """One observation per stage of a query's ``timings_ms`` (milliseconds)."""
        for stage, ms in timings_ms.items():
            if isinstance(ms, int | float):
                self.query_stages.labels(stage).observe(float(ms) / 1000.0)

    def observe(self, method: str, route: str, status: int, duration_s: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(duration_s)

    def render(self) -> bytes:
        """The Prometheus text exposition of everything in the registry."""
        return generate_latest(self.registry)
