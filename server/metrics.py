"""Prometheus metrics of one app (own registry, so that several apps in one process do not clash).

Request metrics are labelled by the matched route *template* (``/v1/scenes/{scene_id}/clips``),
never by the raw path, so that clients cannot blow up the label cardinality.
"""

from __future__ import annotations

import time
from typing import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
_APP_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/openapi.json"})
"""FastAPI's own routes, which do not record themselves in the scope as API routes do."""


class Metrics:
    """The service's metrics. ``bind_executor`` connects the gauges read at scrape time."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("puzzles_warp_http_requests", "HTTP requests by route, method and status",
                                ["route", "method", "status"], registry=r)
        self.request_seconds = Histogram("puzzles_warp_http_request_seconds", "HTTP request duration by route",
                                         ["route"], buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram("puzzles_warp_queue_wait_seconds", "Time a job waited in the queue",
                                    buckets=_LATENCY_BUCKETS, registry=r)
        self.compute = Histogram("puzzles_warp_compute_seconds", "Duration of one pipeline call (one batch group)",
                                 buckets=_LATENCY_BUCKETS, registry=r)
        self.prepare = Histogram("puzzles_warp_scene_prepare_seconds", "Time to prepare a scene on the device",
                                 buckets=_LATENCY_BUCKETS, registry=r)
        self.encode = Histogram("puzzles_warp_encode_seconds", "Time to encode one response body",
                                buckets=_LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram("puzzles_warp_batch_size", "Clips per pipeline call",
                                    buckets=_BATCH_BUCKETS, registry=r)
        self.jobs = Counter("puzzles_warp_jobs", "Jobs by outcome (ok, expired, cancelled, invalid, error, missing)",
                            ["outcome"], registry=r)
        self.queue_depth = Gauge("puzzles_warp_queue_depth", "Jobs waiting for the worker", registry=r)
        self.resident_scenes = Gauge("puzzles_warp_resident_scenes", "Scenes resident on the device", registry=r)
        self.resident_bytes = Gauge("puzzles_warp_resident_scene_bytes", "Device bytes of resident scenes", registry=r)
        self.ready = Gauge("puzzles_warp_ready", "1 once kernels are compiled and the warm-up clip ran", registry=r)

    def bind_executor(self, queue_depth: Callable[[], int], resident: Callable[[], tuple[int, int]],
                      ready: Callable[[], bool]) -> None:
        self.queue_depth.set_function(lambda: float(queue_depth()))
        self.resident_scenes.set_function(lambda: float(resident()[0]))
        self.resident_bytes.set_function(lambda: float(resident()[1]))
        self.ready.set_function(lambda: 1.0 if ready() else 0.0)


class MetricsMiddleware:
    """Pure ASGI middleware counting every HTTP request by route template, method and status."""

    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        start = time.perf_counter()

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None)
            if path is None:
                path = scope.get("path") if scope.get("path") in _APP_PATHS else "unmatched"
            self.metrics.requests.labels(path, scope.get("method", ""), str(status)).inc()
            self.metrics.request_seconds.labels(path).observe(time.perf_counter() - start)
