"""Prometheus metrics, one registry per app (no process-global state: tests and
embedding may create several apps in one process)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger(__name__)


class _QueueCollector(Collector):
    """Queue depth read from Redis at scrape time (a gauge we would otherwise have
    to keep in step with every worker)."""

    def __init__(self, depth: Callable[[], int]) -> None:
        self.depth = depth

    def collect(self) -> Iterator[GaugeMetricFamily]:
        g = GaugeMetricFamily("hks_queue_depth", "Analysis jobs waiting in the queue.")
        try:
            g.add_metric([], float(self.depth()))
        except Exception as e:  # a scrape must not fail because Redis blinked
            log.warning("queue depth unavailable: %s", e)
            return
        yield g


class _JobCollector(Collector):
    """Job metrics the work-horses keep in Redis (``jobs.telemetry``), read at scrape
    time: stage durations (histogram), failures by reason, outcomes by status."""

    def __init__(self, read: Callable[[], Any]) -> None:
        self.read = read

    def collect(self) -> Iterator[Any]:
        try:
            m = self.read()
        except Exception as e:  # a scrape must not fail because Redis blinked
            log.warning("job metrics unavailable: %s", e)
            return
        h = HistogramMetricFamily(
            "hks_job_stage_duration_seconds",
            "Wall time of each stage of an analysis job.",
            labels=["stage"],
        )
        for stage, hist in sorted(m.stages.items()):
            h.add_metric([stage], buckets=hist.buckets, sum_value=hist.sum)
        yield h
        f = CounterMetricFamily(
            "hks_job_failures", "Failed job attempts by reason (error code).", labels=["reason"]
        )
        for reason, n in sorted(m.failures.items()):
            f.add_metric([reason], n)
        yield f
        o = CounterMetricFamily(
            "hks_jobs_finished", "Jobs that ended, by final status.", labels=["status"]
        )
        for status, n in sorted(m.outcomes.items()):
            o.add_metric([status], n)
        yield o


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "hks_http_requests_total",
            "HTTP requests.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "hks_http_request_duration_seconds",
            "HTTP request latency.",
            ["method", "route"],
            registry=self.registry,
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30),
        )
        self.upload_bytes = Counter(
            "hks_upload_bytes_total", "Bytes of accepted uploads.", registry=self.registry
        )
        self.jobs_submitted = Counter(
            "hks_jobs_submitted_total", "Analysis jobs enqueued.", registry=self.registry
        )

    def watch_queue(self, depth: Callable[[], int]) -> None:
        self.registry.register(_QueueCollector(depth))

    def watch_jobs(self, read: Callable[[], Any]) -> None:
        """Export the workers' job metrics (``jobs.telemetry.read``) at scrape time."""
        self.registry.register(_JobCollector(read))


class MetricsMiddleware:
    """Pure ASGI middleware (no response buffering, unlike BaseHTTPMiddleware),
    labelled by route template so that ids do not explode the label set."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route: Any = scope.get("route")
            path = getattr(route, "path", None) or "<unmatched>"
            method = scope.get("method", "")
            self.metrics.requests.labels(method, path, str(status)).inc()
            self.metrics.latency.labels(method, path).observe(time.perf_counter() - start)
