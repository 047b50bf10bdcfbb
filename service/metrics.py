"""The service's Prometheus metrics (``GET /metrics``), on ``prometheus_client`` with a registry of
the app's own (two apps in one process do not share counters).

Counted as requests are answered: ``gmac_http_requests_total`` (method, route, status),
``gmac_http_request_seconds_total`` (method, route), ``gmac_batches_acknowledged_total``,
``gmac_batches_rejected_total`` (4xx answers to batch uploads, refused keys included) and
``gmac_slow_clients_total`` (reason: connections cut off by the header or body deadline, or
refused over the connection cap). Read from the store and the worker pool at each scrape:
``gmac_batches`` (status), ``gmac_batch_retries``, ``gmac_rigs``, ``gmac_workers``,
``gmac_workers_backing_off`` and the worker pool's start, crash and start-error counters.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, disable_created_metrics, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

BATCH_ROUTE = "/rigs/{rig_id}/batches"
SLOW_REASONS = ("header_timeout", "body_deadline", "body_stalled", "connection_limit")
disable_created_metrics()  # no *_created series beside the counters


class _StoreCollector(Collector):
    """The gauges and the worker counters, read when scraped (``runtime`` exists once the app's
    lifespan has opened the store and started the pool)."""

    def __init__(self, runtime: Callable[[], Any]) -> None:
        self.runtime = runtime

    def collect(self) -> Iterator[Metric]:
        rt = self.runtime()
        if rt is None:
            return
        store, pool = rt.store, rt.pool
        batches = GaugeMetricFamily("gmac_batches", "Stored batches by status.", labels=["status"])
        counts = store.counts()
        for status in ("queued", "applied", "failed"):
            batches.add_metric([status], counts.get(status, 0))
        yield batches
        yield GaugeMetricFamily(
            "gmac_batch_retries",
            "Attempts beyond the first over stored batches.",
            value=store.attempt_total(),
        )
        yield GaugeMetricFamily("gmac_rigs", "Rigs stored.", value=store.rig_count())
        yield GaugeMetricFamily("gmac_workers", "Live worker processes.", value=pool.alive())
        yield GaugeMetricFamily(
            "gmac_workers_backing_off",
            "Rigs whose worker failed and waits before its next start.",
            value=pool.backing_off(),
        )
        yield CounterMetricFamily(
            "gmac_worker_starts", "Worker processes started since start.", value=pool.started
        )
        yield CounterMetricFamily(
            "gmac_worker_crashes", "Worker processes that exited non-zero since start.", value=pool.crashes
        )
        yield CounterMetricFamily(
            "gmac_worker_start_errors",
            "Worker processes that could not be started.",
            value=pool.start_errors,
        )


class Metrics:
    """The app's registry and its request counters."""

    def __init__(self, runtime: Callable[[], Any]) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.requests = Counter(
            "gmac_http_requests",
            "HTTP requests by method, route and status.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.seconds = Counter(
            "gmac_http_request_seconds",
            "Time spent answering, by method and route.",
            ["method", "route"],
            registry=self.registry,
        )
        self.acknowledged = Counter(
            "gmac_batches_acknowledged", "Batches acknowledged (202) since start.", registry=self.registry
        )
        self.rejected = Counter(
            "gmac_batches_rejected",
            "Batch uploads refused (4xx, refused keys included) since start.",
            registry=self.registry,
        )
        self.slow = Counter(
            "gmac_slow_clients",
            "Connections cut off (header_timeout, body_deadline, body_stalled) or refused "
            "(connection_limit) since start.",
            ["reason"],
            registry=self.registry,
        )
        for reason in SLOW_REASONS:
            self.slow.labels(reason)  # shown at 0 from the start
        self.registry.register(_StoreCollector(runtime))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.seconds.labels(method, route).inc(seconds)
        # acknowledgements are counted by the route (a replay is not a new batch)
        if method == "POST" and route == BATCH_ROUTE and 400 <= status < 500:
            self.rejected.inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
