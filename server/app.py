"""The FastAPI application: wiring of settings, executor, scene store, metrics and routes."""

from __future__ import annotations

import asyncio
import hmac
import logging
import os
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Callable

from fastapi import Depends, FastAPI, Request
from starlette.concurrency import run_in_threadpool

from puzzles_warp import __version__
from puzzles_warp.types import MAX_SIDE, Frame

from . import heap
from .encoding import encode_on_worker
from .errors import ApiError, Draining, StoreUnavailable, error_response, install_handlers
from .executor import Executor, ThreadExecutor
from .multi import MultiExecutor, parse_fail_worker
from .metrics import Metrics, MetricsMiddleware
from .settings import Settings
from .store import SceneStore, is_scene_id

log = logging.getLogger("puzzles_warp.server")


@dataclass(eq=False)
class Service:
    """Everything a route needs; one per app (``request.app.state.service``)."""

    settings: Settings
    executor: Executor
    metrics: Metrics
    store: SceneStore | None
    _loading: dict[str, asyncio.Future] = field(default_factory=dict)
    _upload_locks: dict[str, asyncio.Lock] = field(default_factory=dict)
    unsaved: set[str] = field(default_factory=set)
    """Scenes this process has prepared for an upload but not yet written to the store."""

    @property
    def shared(self) -> bool:
        """One of several HTTP worker processes sharing the store: the store, not this process's
        resident cache, decides whether a scene exists (another process may have deleted it)."""
        return self.settings.supervised and self.store is not None

    def holds(self, scene_id: str) -> bool:
        """Whether this process may serve the scene from its resident copy.

        Alone, that is residency. Sharing the store with other HTTP workers, a resident copy also
        needs the scene to be still stored (or its upload here still in progress): a DELETE answered
        by another process removed the file, and the copy here is dropped on this first access after
        it, so that every process answers 404 from then on. The check is one ``stat`` of a local file,
        cheap enough for the event loop.
        """
        if not self.executor.has_scene(scene_id):
            return False
        if self.shared and not self.executor.residency_is_storage and self.stale(scene_id, self.store.exists(scene_id)):
            self._drop_deleted(scene_id)
            return False
        return True

    def stale(self, scene_id: str, stored: bool) -> bool:
        """Whether a copy resident here is of a scene another HTTP worker deleted: the store is
        shared, the file is gone (``stored`` False) and no upload of it is in progress here."""
        return self.shared and not stored and scene_id not in self.unsaved

    def _drop_deleted(self, scene_id: str) -> None:
        if self.executor.drop_scene(scene_id):
            log.info("scene %s was deleted by another HTTP worker; dropped its resident copy here", scene_id)

    def load_stored(self, scene_id: str) -> list[Frame] | None:
        """Frames of a stored scene (blocking: disk read, decode, hash check)."""
        if self.store is None:
            return None
        # Stored scenes passed the limits when they were uploaded; a restart with smaller limits
        # must not turn them into "corrupt" files, so only the frame type's own bounds apply here.
        try:
            return self.store.load(scene_id, max_frames=1 << 20, max_pixels=MAX_SIDE * MAX_SIDE)
        except OSError as e:  # (the file is there: not a 404, and not the client's fault)
            log.error("could not read stored scene %s: %s", scene_id, e)
            raise StoreUnavailable(e, self.settings.retry_after_s) from None

    async def stored_frames(self, scene_id: str) -> list[Frame] | None:
        """Frames of a stored scene, read once in a worker thread however many requests want them."""
        if self.store is None:
            return None
        fut = self._loading.get(scene_id)
        if fut is None:
            fut = asyncio.ensure_future(run_in_threadpool(self.load_stored, scene_id))
            self._loading[scene_id] = fut
            fut.add_done_callback(lambda _: self._loading.pop(scene_id, None))
        return await asyncio.shield(fut)

    def upload_lock(self, scene_id: str) -> asyncio.Lock:
        lock = self._upload_locks.get(scene_id)
        if lock is None:
            lock = self._upload_locks[scene_id] = asyncio.Lock()
        return lock

    def release_upload_lock(self, scene_id: str, lock: asyncio.Lock) -> None:
        if not lock.locked() and self._upload_locks.get(scene_id) is lock:
            del self._upload_locks[scene_id]

    def summary(self, scene_id: str) -> dict | None:
        """The scene's summary, or None when it is neither resident nor stored (blocking: may read a
        stored file's header)."""
        info = self.executor.scene_info(scene_id)
        stored = self.store is not None and self.store.exists(scene_id)
        if info is not None and self.stale(scene_id, stored):
            self._drop_deleted(scene_id)  # see holds()
            info = None
        if info is not None:
            sizes = {"num_frames": info.num_frames, "height": info.height, "width": info.width}
        elif stored:
            sizes = self.store.summary(scene_id)
            if sizes is None:
                return None
        else:
            return None
        return {
            "id": scene_id,
            **sizes,
            "mode": "image_to_clips" if sizes["num_frames"] == 1 else "clips_to_clips",
            "resident": info is not None,
            "stored": stored,
            "device_bytes": None if info is None else info.device_bytes,
            "clips_url": f"/v1/scenes/{scene_id}/clips",
        }


async def get_service(request: Request) -> Service:
    # async: FastAPI runs a plain-def dependency in its thread pool, a thread hop on every request.
    return request.app.state.service


def check_scene_id(scene_id: str) -> str:
    """400 for anything but 32 lowercase hex digits, before the id reaches a path or a cache."""
    if not is_scene_id(scene_id):
        raise ApiError(400, "scene id must be 32 lowercase hexadecimal digits", "scene_id", code="malformed")
    return scene_id


def _auth_dependency(settings: Settings):
    expected = None if settings.token is None else settings.token.get_secret_value().encode("utf-8")

    async def require_token(request: Request) -> None:
        if expected is None:
            return
        scheme, _, credentials = request.headers.get("authorization", "").partition(" ")
        # compare_digest takes time independent of where the strings differ.
        if scheme.lower() != "bearer" or not hmac.compare_digest(credentials.strip().encode("utf-8"), expected):
            raise ApiError(401, "missing or invalid bearer token", "Authorization", code="unauthorized",
                           headers={"WWW-Authenticate": 'Bearer realm="puzzles-warp"'})

    return require_token


def build_executor(settings: Settings, loader: Callable[[str], list[Frame] | None] | None = None,
                   is_stored: Callable[[str], bool] | None = None) -> Executor:
    """The executor the settings describe: one :class:`ThreadExecutor` for one device, a
    :class:`MultiExecutor` (one worker per device, per-device metrics) for several. ``loader`` and
    ``is_stored`` are the store's (see :class:`ThreadExecutor`).

    Raises:
        ValueError: ``fail_worker`` with fewer than two devices, or naming a worker that is not there.
    """
    devices = settings.resolved_devices()
    multiprocess = multiprocess_metrics(settings)
    metrics = Metrics(multiprocess=multiprocess) if len(devices) == 1 else Metrics(devices, multiprocess=multiprocess)
    common = dict(loader=loader, is_stored=is_stored, finish_clip=encode_on_worker(metrics.encode),
                  queue_size=settings.queue_size,
                  max_batch=settings.max_batch, max_batch_pixels=settings.max_batch_pixels,
                  batch_window_s=settings.batch_window_ms / 1000.0, cache_bytes=settings.cache_bytes,
                  retry_after_s=settings.retry_after_s, warm=settings.warmup, delay_s=settings.worker_delay_ms / 1000.0,
                  pinned_idle_bytes=settings.pinned_idle_bytes)
    if len(devices) == 1:
        if settings.fail_worker:
            raise ValueError("fail_worker needs two or more devices (--devices)")
        return ThreadExecutor(devices[0], metrics=metrics, **common)
    if not common.pop("warm"):
        log.warning("--no-warmup is ignored with several devices: each worker warms up before serving "
                    "(first launches from several threads at once are not safe in Warp)")
    return MultiExecutor(devices, metrics=metrics, replicate_load=settings.replicate_load,
                         fault_at_batch=parse_fail_worker(settings.fail_worker), **common)


def multiprocess_metrics(settings: Settings) -> bool:
    """Whether this app's metrics are one process's share of a merged scrape: several HTTP workers,
    and the supervisor's ``PROMETHEUS_MULTIPROC_DIR`` in the environment (an app built in process with
    ``http_workers`` > 1 but without it keeps its own registry)."""
    return settings.supervised and bool(os.environ.get("PROMETHEUS_MULTIPROC_DIR"))


METRICS_REFRESH_S = 0.5
"""With several HTTP workers: how often each child writes its queue depth, resident scenes and
readiness into the shared metric files (a scrape that lands on it writes them first)."""


class WorkerPidMiddleware:
    """Adds ``X-Worker-Pid`` (the answering process) to every response of an HTTP worker child."""

    def __init__(self, app):
        self.app = app
        self._header = (b"x-worker-pid", str(os.getpid()).encode("ascii"))

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_pid(message):
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", ()), self._header]
            await send(message)

        await self.app(scope, receive, send_with_pid)


class DrainCutoffMiddleware:
    """Answers 503 ``draining`` to a request still running when the drain's time is up.

    Once ``--drain-timeout-s`` has passed after SIGTERM, uvicorn cancels the requests it is still
    handling (a clip in a worker's batch, the clips queued behind it, a body still arriving) and
    answers each that has sent nothing yet with its plain-text 500, which no client retries. Here
    that cancellation ends in the service's JSON 503 ``draining`` with Retry-After instead, so the
    client retries against a fresh instance. uvicorn awaits those requests no more, so the answer
    delays nothing; a cancelled job is skipped by the worker, or its result dropped.
    """

    def __init__(self, app, executor: Executor, retry_after_s: int):
        self.app = app
        self.executor = executor
        self.retry_after_s = retry_after_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_watched(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_watched)
        except asyncio.CancelledError:
            if started or not self.executor.draining:
                raise
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()  # the cancellation is handled: the answer must not be cut off too
            e = Draining(self.retry_after_s)
            await error_response(e.status, e.code, e.message, e.field, e.headers)(scope, receive, send)


def create_app(settings: Settings | None = None, *, executor: Executor | None = None,
               freeze_heap: bool = False) -> FastAPI:
    """Build the app.

    Args:
        settings: service settings (default: from the environment).
        executor: replaces the one :func:`build_executor` makes from the settings (it must record
            into its own ``metrics`` attribute if it has one).
        freeze_heap: freeze this process's garbage collector (:func:`heap.freeze`) once the
            executor is ready. For a process that only serves (``build_server`` passes the
            ``gc_freeze`` setting): an app embedded in another program leaves its host's heap alone.
    """
    from .routes import clips, health, scenes

    settings = settings if settings is not None else Settings()
    # HTTP worker children share the store: its leftovers were cleaned once, by the supervisor.
    store = SceneStore(settings.store, clean=not settings.supervised) if settings.store is not None else None
    service_box: list[Service] = []
    if executor is None:
        executor = build_executor(settings, lambda sid: service_box[0].load_stored(sid),
                                  None if store is None else store.exists)
    metrics = getattr(executor, "metrics", None) or Metrics()
    service = Service(settings=settings, executor=executor, metrics=metrics, store=store)
    service_box.append(service)
    metrics.bind_executor(executor.queue_depth, executor.resident, lambda: executor.ready)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        executor.start()
        refresher = asyncio.ensure_future(_refresh_metrics(metrics)) if metrics.multiprocess else None
        freezer = None
        if freeze_heap:
            # Before the first request: the full collection over the imports' objects happens here;
            # the freeze once the warm-up is over (the process serves by then) collects nothing.
            _freeze_logged(collect=True, when="")
            freezer = asyncio.ensure_future(_freeze_when_ready(executor))
        try:
            yield
        finally:
            if freezer is not None:
                freezer.cancel()
            await executor.close(settings.drain_timeout_s)
            if refresher is not None:
                refresher.cancel()
                metrics.refresh()  # the last values: drained, not ready

    app = FastAPI(
        title="puzzles-warp",
        version=__version__,
        summary="Puzzles augmentation service: posed RGB-D frames in, consistent video-depth clips out.",
        lifespan=lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.service = service
    install_handlers(app)
    # (inside the metrics: the 503 it answers is counted as such)
    app.add_middleware(DrainCutoffMiddleware, executor=executor, retry_after_s=settings.retry_after_s)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    if settings.supervised:
        app.add_middleware(WorkerPidMiddleware)
    auth = [Depends(_auth_dependency(settings))]
    app.include_router(health.router)
    app.include_router(scenes.router, dependencies=auth)
    app.include_router(clips.router, dependencies=auth)
    return app


async def _freeze_when_ready(executor: Executor) -> None:
    """Freeze the heap again once the executor is ready: its warm-up made objects the process keeps
    (Warp's modules and kernels). The process may serve by then, so without a collection first."""
    while not executor.ready:
        if getattr(executor, "failure", None):  # a failed warm-up: it will never be ready
            return
        await asyncio.sleep(0.05)
    _freeze_logged(collect=False, when=" after its warm-up,")


def _freeze_logged(collect: bool, when: str) -> None:
    t0 = time.perf_counter()
    frozen = heap.freeze(collect)
    log.info("froze %d objects of this process's heap%s in %.1f ms", frozen, when, (time.perf_counter() - t0) * 1e3)


async def _refresh_metrics(metrics: Metrics) -> None:
    while True:
        try:
            metrics.refresh()
        except Exception:  # a metric must never take the child down
            log.exception("refreshing the shared metrics failed")
        await asyncio.sleep(METRICS_REFRESH_S)
