"""Prometheus metrics of one app (own registry, so that several apps in one process do not clash).

Request metrics are labelled by the matched route *template* (``/v1/scenes/{scene_id}/clips``),
never by the raw path, so that clients cannot blow up the label cardinality.

With several HTTP worker processes (``http_workers`` > 1) every child records into
prometheus-client's multiprocess files (``PROMETHEUS_MULTIPROC_DIR``, set by the supervisor before
the children start), and :meth:`Metrics.exposition` merges the files of every child: counters and
histograms add up, the queue depth and resident-scene gauges are summed over the live children
(``livesum``), and ``ready`` / ``worker_healthy`` are the minimum over them (``livemin``: 1 only when
every live child is ready). Gauges read by callbacks at scrape time cannot see other processes, so
there each child sets them from the same callbacks (:meth:`Metrics.refresh`, periodically and before
it answers a scrape).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Sequence

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from . import heap

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
_GC_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5)
_APP_PATHS = frozenset({"/docs", "/docs/oauth2-redirect", "/openapi.json"})
"""FastAPI's own routes, which do not record themselves in the scope as API routes do."""


class Metrics:
    """The service's metrics. ``bind_executor`` connects the gauges read at scrape time.

    Args:
        devices: the device of each worker of a multi-device executor. Given, the per-device
            metrics (queue depth, queue wait, compute, scene prepare, batch size, jobs, resident
            scenes and bytes) carry the labels ``worker`` (its index) and ``device``, and
            ``puzzles_warp_worker_healthy`` is added; record into them through
            :meth:`for_worker`. ``None`` (one worker): the same names, without those labels.
        multiprocess: record for a scrape merged over several processes (see the module docstring);
            needs ``PROMETHEUS_MULTIPROC_DIR`` set before ``prometheus_client`` was imported.
    """

    def __init__(self, devices: Sequence[str] | None = None, *, multiprocess: bool = False) -> None:
        if multiprocess and not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            raise ValueError("multiprocess metrics need PROMETHEUS_MULTIPROC_DIR (set by the HTTP worker supervisor)")
        self.multiprocess = bool(multiprocess)
        self._refreshers: list[Callable[[], None]] = []
        r = self.registry = CollectorRegistry()
        self.devices = None if devices is None else [str(d) for d in devices]
        dev = [] if devices is None else ["worker", "device"]
        self.requests = Counter("puzzles_warp_http_requests", "HTTP requests by route, method and status",
                                ["route", "method", "status"], registry=r)
        self.connections_refused = Counter(
            "puzzles_warp_connections_refused",
            "Requests and connections answered and closed before the app, by code: bad_request (not HTTP/1.1), "
            "header_timeout, headers_too_large, too_many_connections", ["code"], registry=r)
        self.request_seconds = Histogram("puzzles_warp_http_request_seconds", "HTTP request duration by route",
                                         ["route"], buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram("puzzles_warp_queue_wait_seconds", "Time a job waited in the queue",
                                    dev, buckets=_LATENCY_BUCKETS, registry=r)
        self.compute = Histogram("puzzles_warp_compute_seconds", "Duration of one pipeline call (one batch group)",
                                 dev, buckets=_LATENCY_BUCKETS, registry=r)
        self.prepare = Histogram("puzzles_warp_scene_prepare_seconds", "Time to prepare a scene on the device",
                                 dev, buckets=_LATENCY_BUCKETS, registry=r)
        self.encode = Histogram("puzzles_warp_encode_seconds", "Time to encode one response body",
                                buckets=_LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram("puzzles_warp_batch_size", "Clips per pipeline call",
                                    dev, buckets=_BATCH_BUCKETS, registry=r)
        self.jobs = Counter("puzzles_warp_jobs",
                            "Jobs by outcome (ok, expired, cancelled, invalid, error, missing, rerouted, lost)",
                            ["outcome", *dev], registry=r)
        # The multiprocess modes only matter with several HTTP workers (one process ignores them).
        self.queue_depth = Gauge("puzzles_warp_queue_depth", "Jobs waiting for the worker", dev, registry=r,
                                 multiprocess_mode="livesum")
        self.resident_scenes = Gauge("puzzles_warp_resident_scenes", "Scenes resident on the device", dev, registry=r,
                                     multiprocess_mode="livesum")
        self.resident_bytes = Gauge("puzzles_warp_resident_scene_bytes", "Device bytes of resident scenes", dev,
                                    registry=r, multiprocess_mode="livesum")
        self.arena_bytes = Gauge("puzzles_warp_body_arena_bytes",
                                 "Bytes of the pipeline workers' body arenas held by bodies not yet copied out",
                                 registry=r, multiprocess_mode="livesum")
        self.arena_bodies = Counter("puzzles_warp_body_arena_bodies",
                                    "Clip bodies a pipeline worker built in its body arena", registry=r)
        self.bodies_placed = Counter("puzzles_warp_bodies_placed",
                                     "Clip bodies whose images the device copied into their arena span before they "
                                     "were encoded, by outcome (placed: encoded there; missed: the header needed "
                                     "more room, copied into a new span)", ["outcome"], registry=r)
        self.body_files = Counter("puzzles_warp_body_files",
                                  "Clip bodies a pipeline worker sent through a file because its arena had no room",
                                  registry=r)
        self.gc_pause = Histogram("puzzles_warp_gc_pause_seconds",
                                  "Garbage-collector pauses of the serving processes, by generation",
                                  ["generation"], buckets=_GC_BUCKETS, registry=r)
        self.gc_frozen = Gauge("puzzles_warp_gc_frozen_objects",
                               "Objects moved out of the collector's reach after warm-up (gc.freeze)",
                               registry=r, multiprocess_mode="livesum")
        self.ready = Gauge("puzzles_warp_ready", "1 once kernels are compiled and the warm-up clip ran", registry=r,
                           multiprocess_mode="livemin")
        if devices is not None:
            self.worker_healthy = Gauge("puzzles_warp_worker_healthy",
                                        "1 while the worker runs and its device works", dev, registry=r,
                                        multiprocess_mode="livemin")
            self.replica_jobs = Counter("puzzles_warp_replica_jobs",
                                        "Clips routed to this worker while only other workers held their scene "
                                        "(it prepares a replica for the first of them)", dev, registry=r)
        self._gc_pauses = heap.pauses()
        self._refreshers.append(self._record_gc)

    def _record_gc(self) -> None:
        for generation, seconds in self._gc_pauses.take():
            self.gc_pause.labels(str(generation)).observe(seconds)
        self.gc_frozen.set(heap.frozen())

    @property
    def per_device(self) -> bool:
        return self.devices is not None

    def for_worker(self, index: int) -> WorkerMetrics:
        """What worker ``index`` records into (metrics built with ``devices`` only)."""
        if self.devices is None:
            raise ValueError("per-worker metrics need Metrics(devices=...)")
        return WorkerMetrics(self, str(index), self.devices[index])

    def connection_refused(self, code: str) -> None:
        """Count one answer of the connection guards (:mod:`puzzles_warp.server.connections`)."""
        self.connections_refused.labels(code).inc()

    def bind_executor(self, queue_depth: Callable[[], int], resident: Callable[[], tuple[int, int]],
                      ready: Callable[[], bool]) -> None:
        """Read the executor's state at scrape time (the per-device gauges are bound by
        :meth:`bind_worker` instead, when there are several workers)."""
        self._bind(self.ready, lambda: 1.0 if ready() else 0.0)
        if self.devices is None:
            self._bind(self.queue_depth, lambda: float(queue_depth()))
            self._bind(self.resident_scenes, lambda: float(resident()[0]))
            self._bind(self.resident_bytes, lambda: float(resident()[1]))

    def bind_worker(self, index: int, queue_depth: Callable[[], int], resident: Callable[[], tuple[int, int]],
                    healthy: Callable[[], bool]) -> None:
        labels = (str(index), self.devices[index])
        self._bind(self.queue_depth.labels(*labels), lambda: float(queue_depth()))
        self._bind(self.resident_scenes.labels(*labels), lambda: float(resident()[0]))
        self._bind(self.resident_bytes.labels(*labels), lambda: float(resident()[1]))
        self._bind(self.worker_healthy.labels(*labels), lambda: 1.0 if healthy() else 0.0)

    def bind_arena(self, used: Callable[[], int]) -> None:
        """Read a pipeline worker's body arena at scrape time."""
        self._bind(self.arena_bytes, lambda: float(used()))

    def _bind(self, gauge: Gauge, value: Callable[[], float]) -> None:
        if self.multiprocess:
            self._refreshers.append(lambda: gauge.set(value()))
        else:
            gauge.set_function(value)

    def add_refresher(self, refresh: Callable[[], None]) -> None:
        """Run ``refresh`` before every scrape of this process (and, in multiprocess mode, with the
        periodic refresh): for gauges whose label sets are only known later."""
        self._refreshers.append(refresh)

    def refresh(self) -> None:
        """Set the bound gauges from their callbacks (multiprocess mode: other processes read the
        values from this process's files, so they must be written, not computed at scrape time), and
        run the :meth:`add_refresher` ones."""
        for refresh in self._refreshers:
            refresh()

    def exposition(self) -> bytes:
        """The Prometheus text page: this registry, or, in multiprocess mode, every process's files."""
        if not self.multiprocess:
            self.refresh()  # (only add_refresher's: bound gauges read their callbacks themselves here)
            return generate_latest(self.registry)
        from prometheus_client.multiprocess import MultiProcessCollector

        self.refresh()
        merged = CollectorRegistry()
        MultiProcessCollector(merged)
        return generate_latest(merged)


class _Outcomes:
    """``jobs.labels(outcome)`` of one worker, as the single-worker counter is called."""

    def __init__(self, jobs: Counter, worker: str, device: str):
        self._jobs, self._worker, self._device = jobs, worker, device

    def labels(self, outcome: str):
        return self._jobs.labels(outcome, self._worker, self._device)


class WorkerMetrics:
    """The metrics one worker records into, bound to its ``worker`` and ``device`` labels; it has the
    attributes of :class:`Metrics` that a worker uses, so a worker records the same way alone or as one
    of several."""

    def __init__(self, parent: Metrics, worker: str, device: str):
        self.parent = parent
        self.registry = parent.registry
        self.worker, self.device = worker, device
        self.queue_wait = parent.queue_wait.labels(worker, device)
        self.compute = parent.compute.labels(worker, device)
        self.prepare = parent.prepare.labels(worker, device)
        self.batch_size = parent.batch_size.labels(worker, device)
        self.replica_jobs = parent.replica_jobs.labels(worker, device)
        self.jobs = _Outcomes(parent.jobs, worker, device)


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
