"""Execution: one worker thread owns the Augmentor (the Warp device) and runs batches of jobs.

Requests never touch the device: a route builds a job and awaits ``Executor.submit(job)``. The
worker takes up to ``max_batch`` queued jobs (or what arrives within ``batch_window``), answers
expired and cancelled ones without computing, prepares scenes, groups clip jobs by
``(scene id, params)`` and makes every group's clips with one ``Augmentor.scene_clips`` call.
Prepared scenes stay on the device in a byte-bounded LRU owned by the worker.

:class:`Executor` is the interface the routes see; :class:`ThreadExecutor` is the one-device,
in-process implementation. A multi-process or multi-GPU executor (one worker per device, scenes
pinned or replicated) implements the same five calls.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp.errors import InputError
from puzzles_warp.samples import sample_frames
from puzzles_warp.scene import Scene
from puzzles_warp.types import Clip, Frame

from .errors import ApiError, DeadlineExceeded, Draining, QueueFull, SceneNotFound, from_input_error
from .metrics import Metrics

log = logging.getLogger("puzzles_warp.server")


# --- jobs and results -------------------------------------------------------------------------
@dataclass(eq=False)
class ClipJob:
    """Make one clip of a scene.

    Attributes:
        scene_id: content address of the scene.
        params: validated clip parameters.
        seed: the clip's seed.
        deadline: ``time.monotonic()`` after which the job is answered 504 instead of computed.
        frames: the scene's frames when the worker may have to prepare it (one-shot requests, scenes
            reloaded from the store); ``None`` for a scene expected to be resident.
        cache: keep a scene prepared for this job in the resident cache (False for one-shot).
    """

    scene_id: str
    params: ClipParams
    seed: int
    deadline: float
    frames: list[Frame] | None = None
    cache: bool = True
    key: tuple = field(init=False)

    def __post_init__(self) -> None:
        # Jobs with equal keys share one pipeline call; the JSON dump is a canonical form of params.
        self.key = (self.scene_id, self.params.model_dump_json())


@dataclass(eq=False)
class PrepareJob:
    """Prepare a scene on the device and keep it resident (scene upload)."""

    scene_id: str
    frames: list[Frame]
    deadline: float


@dataclass
class ClipResult:
    clip: Clip
    sources: list[Frame]
    queue_wait_s: float
    compute_s: float
    batch_size: int


@dataclass(frozen=True)
class SceneInfo:
    scene_id: str
    num_frames: int
    height: int
    width: int
    device_bytes: int


# --- interface --------------------------------------------------------------------------------
class Executor(abc.ABC):
    """What the routes need from an executor."""

    @abc.abstractmethod
    def start(self) -> None:
        """Start workers (and their warm-up). Raises if the device cannot be used."""

    @abc.abstractmethod
    async def submit(self, job: ClipJob | PrepareJob) -> ClipResult | SceneInfo:
        """Queue a job and await its result.

        Raises:
            QueueFull: the queue is at its bound (429).
            Draining: the executor is shutting down (503).
            ApiError: the job's own failure (404 unknown scene, 422, 504 deadline, ...).
        """

    @abc.abstractmethod
    def begin_drain(self) -> None:
        """Refuse new jobs from now on; queued and running ones still complete. Signal-safe."""

    @abc.abstractmethod
    async def close(self, timeout: float) -> None:
        """Finish queued jobs (at most ``timeout`` seconds), then stop the workers."""

    @property
    @abc.abstractmethod
    def ready(self) -> bool:
        """Kernels compiled and warm-up clip made."""

    @property
    @abc.abstractmethod
    def draining(self) -> bool: ...

    @property
    def failure(self) -> str | None:
        """Why the executor cannot become ready, if it cannot."""
        return None

    @abc.abstractmethod
    def queue_depth(self) -> int: ...

    @abc.abstractmethod
    def resident(self) -> tuple[int, int]:
        """(number of resident scenes, their device bytes)."""

    @abc.abstractmethod
    def has_scene(self, scene_id: str) -> bool:
        """Whether the scene is resident (a hint: it may be evicted before a job runs)."""

    @abc.abstractmethod
    def scene_info(self, scene_id: str) -> SceneInfo | None:
        """The resident scene's summary, or None."""

    @abc.abstractmethod
    def drop_scene(self, scene_id: str) -> bool:
        """Evict a resident scene; True if it was resident."""


def warmup(aug: Augmentor) -> None:
    """Compile every loaded Warp module on the device and run both code paths once.

    Warp compiles a module on its first launch (seconds); doing it here keeps that off the first
    request, and fills the kernel cache when run at image build time.
    """
    import warp as wp

    wp.force_load(device=aug.device)
    frames = sample_frames(3, 48, 64)
    params = ClipParams(num_views=4, resolution=(32, 32), rotation_prob=1.0, fixed_intrinsics_prob=0.5,
                        perspective_prob=0.5)
    aug.scene_clips(aug.scene(frames[:1]), params, [0, 1])
    aug.scene_clips(aug.scene(frames), params, [0])


@dataclass(eq=False)
class _Pending:
    job: ClipJob | PrepareJob
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop
    enqueued: float


def _settle(fut: asyncio.Future, value: Any, error: BaseException | None) -> None:
    if fut.done():
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(value)


class ThreadExecutor(Executor):
    """One worker thread on one Warp device.

    Args:
        device: Warp device (``None``: first CUDA device, else CPU).
        metrics: where to record queue waits, batch sizes and compute times.
        loader: ``loader(scene_id) -> frames | None`` for scenes not resident (the disk store).
        queue_size: bound of the queue (429 beyond it).
        max_batch: most jobs per batch.
        batch_window_s: how long to wait for more jobs once one is held.
        cache_bytes: device bytes of the resident scene LRU.
        retry_after_s: Retry-After of 429 and 503 answers.
        warm: run :func:`warmup` before serving.
        delay_s: testing aid, sleep before each batch.
    """

    def __init__(self, device: Any = None, *, metrics: Metrics | None = None,
                 loader: Callable[[str], list[Frame] | None] | None = None, queue_size: int = 1024,
                 max_batch: int = 64, batch_window_s: float = 0.002, cache_bytes: int = 8 << 30,
                 retry_after_s: int = 1, warm: bool = True, delay_s: float = 0.0):
        self._device_arg = device
        self.metrics = metrics or Metrics()
        self._loader = loader
        self.queue_size = int(queue_size)
        self.max_batch = int(max_batch)
        self.batch_window_s = float(batch_window_s)
        self.cache_bytes = int(cache_bytes)
        self.retry_after_s = int(retry_after_s)
        self._warm = warm
        self._delay_s = float(delay_s)

        self._cond = threading.Condition()
        self._queue: collections.deque[_Pending] = collections.deque()
        self._cache: collections.OrderedDict[str, Scene] = collections.OrderedDict()
        self._cache_used = 0
        self._retired: list[Scene] = []
        self._draining = False
        self._stopping = False
        self._ready = False
        self._failure: str | None = None
        self._thread: threading.Thread | None = None
        self.aug: Augmentor | None = None

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        # Resolving the device here (not in the thread) makes a bad --device fail the startup.
        self.aug = Augmentor(self._device_arg)
        self._thread = threading.Thread(target=self._run, name="puzzles-warp-worker", daemon=True)
        self._thread.start()

    def begin_drain(self) -> None:
        # Called from a signal handler: a plain attribute store, no lock.
        self._draining = True

    async def close(self, timeout: float) -> None:
        self._draining = True
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, max(timeout, 0.0))
            if self._thread.is_alive():
                log.warning("worker still busy after %.1f s of draining; leaving it", timeout)
        with self._cond:
            left = list(self._queue)
            self._queue.clear()
        for it in left:
            self._fail(it, Draining(self.retry_after_s))

    @property
    def ready(self) -> bool:
        return self._ready and not self._draining

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def failure(self) -> str | None:
        return self._failure

    @property
    def device(self) -> str:
        return str(self.aug.device) if self.aug is not None else str(self._device_arg)

    # --- submission ---------------------------------------------------------------------------
    async def submit(self, job: ClipJob | PrepareJob) -> ClipResult | SceneInfo:
        if self._draining:
            raise Draining(self.retry_after_s)
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        item = _Pending(job, fut, loop, time.monotonic())
        with self._cond:
            if len(self._queue) >= self.queue_size:
                raise QueueFull(self.retry_after_s)
            self._queue.append(item)
            self._cond.notify()
        # If the awaiting request is cancelled, so is the future: the worker then skips the job.
        return await fut

    # --- scene cache --------------------------------------------------------------------------
    def queue_depth(self) -> int:
        return len(self._queue)

    def resident(self) -> tuple[int, int]:
        with self._cond:
            return len(self._cache), self._cache_used

    def scene_info(self, scene_id: str) -> SceneInfo | None:
        with self._cond:
            s = self._cache.get(scene_id)
        return None if s is None else _info(scene_id, s)

    def has_scene(self, scene_id: str) -> bool:
        return scene_id in self._cache

    def drop_scene(self, scene_id: str) -> bool:
        with self._cond:
            s = self._cache.pop(scene_id, None)
            if s is None:
                return False
            self._cache_used -= s.nbytes
            # The worker drops the last reference, so device memory is freed on the device's thread.
            self._retired.append(s)
            self._cond.notify()
        return True

    def _insert(self, scene_id: str, scene: Scene) -> bool:
        if scene.nbytes > self.cache_bytes:
            return False
        with self._cond:
            if scene_id in self._cache:
                self._cache.move_to_end(scene_id)
                return True
            self._cache[scene_id] = scene
            self._cache_used += scene.nbytes
            while self._cache_used > self.cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cache_used -= old.nbytes
        return True

    def _scene(self, scene_id: str, frames: list[Frame] | None, cache: bool) -> Scene:
        with self._cond:
            s = self._cache.get(scene_id)
            if s is not None:
                self._cache.move_to_end(scene_id)
                return s
        if frames is None and self._loader is not None:
            frames = self._loader(scene_id)
        if frames is None:
            raise SceneNotFound(scene_id)
        t0 = time.perf_counter()
        scene = self.aug.scene(frames)
        self.metrics.prepare.observe(time.perf_counter() - t0)
        if cache:
            self._insert(scene_id, scene)
        return scene

    # --- worker -------------------------------------------------------------------------------
    def _run(self) -> None:
        import warp as wp

        with wp.ScopedDevice(self.aug.device):
            if self._warm:
                try:
                    t0 = time.perf_counter()
                    warmup(self.aug)
                    log.info("warm-up on %s took %.2f s", self.aug.device, time.perf_counter() - t0)
                except Exception as e:  # the device is unusable: stay unready, say why on /readyz
                    log.exception("warm-up failed")
                    self._failure = f"warm-up failed: {e!r}"
            if self._failure is None:
                self._ready = True
            while True:
                with self._cond:
                    retired, self._retired = self._retired, []
                # Scenes dropped by DELETE lose their last reference here, on the device's thread.
                retired.clear()
                batch = self._take()
                if batch is None:
                    break
                if not batch:
                    continue
                try:
                    if self._delay_s > 0:
                        time.sleep(self._delay_s)
                    self._process(batch)
                except BaseException as e:  # never leave a request waiting forever
                    log.exception("worker batch failed")
                    for it in batch:
                        self._fail(it, ApiError(500, f"worker failure: {type(e).__name__}", code="internal"))
        with self._cond:
            self._retired.clear()

    def _take(self) -> list[_Pending] | None:
        """The next batch; ``[]`` when woken only to release dropped scenes; ``None`` to stop."""
        with self._cond:
            while not self._queue and not self._stopping and not self._retired:
                self._cond.wait()
            if not self._queue:
                return None if self._stopping else []
            batch = [self._queue.popleft() for _ in range(min(self.max_batch, len(self._queue)))]
            if self.batch_window_s > 0 and not self._stopping:
                end = time.monotonic() + self.batch_window_s
                while len(batch) < self.max_batch:
                    if not self._queue:
                        remaining = end - time.monotonic()
                        if remaining <= 0:
                            break
                        self._cond.wait(remaining)
                        continue
                    batch.append(self._queue.popleft())
            return batch

    def _process(self, batch: list[_Pending]) -> None:
        now = time.monotonic()
        groups: dict[tuple, list[_Pending]] = {}
        prepares: list[_Pending] = []
        for it in batch:
            if it.future.cancelled():
                self.metrics.jobs.labels("cancelled").inc()
                continue
            waited = now - it.enqueued
            self.metrics.queue_wait.observe(waited)
            if now > it.job.deadline:
                self.metrics.jobs.labels("expired").inc()
                self._fail(it, DeadlineExceeded(waited))
                continue
            if isinstance(it.job, PrepareJob):
                prepares.append(it)
            else:
                groups.setdefault(it.job.key, []).append(it)
        for it in prepares:
            self._prepare(it)
        for items in groups.values():
            self._clips(items, now)

    def _prepare(self, it: _Pending) -> None:
        job = it.job
        try:
            scene = self._scene(job.scene_id, job.frames, cache=False)
            if not self._insert(job.scene_id, scene):
                raise ApiError(422, f"the scene needs {scene.nbytes} device bytes, more than the whole scene cache "
                                    f"({self.cache_bytes} bytes, setting cache_bytes)", "frames", code="scene_too_large")
        except InputError as e:
            self.metrics.jobs.labels("invalid").inc()
            self._fail(it, from_input_error(e))
            return
        except ApiError as e:
            self.metrics.jobs.labels("invalid").inc()
            self._fail(it, e)
            return
        except Exception as e:
            log.exception("preparing scene %s failed", job.scene_id)
            self.metrics.jobs.labels("error").inc()
            self._fail(it, ApiError(500, f"preparing the scene failed: {type(e).__name__}", code="internal"))
            return
        self.metrics.jobs.labels("ok").inc()
        self._resolve(it, _info(job.scene_id, scene))

    def _clips(self, items: list[_Pending], picked: float) -> None:
        job0: ClipJob = items[0].job
        frames = next((it.job.frames for it in items if it.job.frames is not None), None)
        try:
            scene = self._scene(job0.scene_id, frames, cache=any(it.job.cache for it in items))
        except ApiError as e:
            self.metrics.jobs.labels("missing").inc(len(items))
            for it in items:
                self._fail(it, e)
            return
        except InputError as e:
            self.metrics.jobs.labels("invalid").inc(len(items))
            for it in items:
                self._fail(it, from_input_error(e))
            return
        t0 = time.perf_counter()
        try:
            clips = self.aug.scene_clips(scene, job0.params, [it.job.seed for it in items])
        except InputError as e:
            self.metrics.jobs.labels("invalid").inc(len(items))
            for it in items:
                self._fail(it, from_input_error(e))
            return
        except Exception as e:
            if len(items) > 1:
                # Rerun one by one so that only the job that fails is answered with an error.
                for it in items:
                    self._clips([it], picked)
                return
            log.exception("clip of scene %s seed %d failed", job0.scene_id, job0.seed)
            self.metrics.jobs.labels("error").inc()
            self._fail(items[0], ApiError(500, f"computing the clip failed: {type(e).__name__}", code="internal"))
            return
        dt = time.perf_counter() - t0
        self.metrics.compute.observe(dt)
        self.metrics.batch_size.observe(len(items))
        self.metrics.jobs.labels("ok").inc(len(items))
        for it, clip in zip(items, clips):
            self._resolve(it, ClipResult(clip=clip, sources=scene.frames, queue_wait_s=picked - it.enqueued,
                                         compute_s=dt, batch_size=len(items)))

    @staticmethod
    def _resolve(it: _Pending, value: Any) -> None:
        try:
            it.loop.call_soon_threadsafe(_settle, it.future, value, None)
        except RuntimeError:  # the event loop is closed: nobody waits any more
            pass

    @staticmethod
    def _fail(it: _Pending, error: BaseException) -> None:
        try:
            it.loop.call_soon_threadsafe(_settle, it.future, None, error)
        except RuntimeError:
            pass


def _info(scene_id: str, s: Scene) -> SceneInfo:
    return SceneInfo(scene_id=scene_id, num_frames=s.num_frames, height=s.height, width=s.width,
                     device_bytes=int(s.nbytes))
