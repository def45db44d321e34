"""Execution: one worker thread owns the Augmentor (the Warp device) and runs batches of jobs.

Requests never touch the device: a route builds a job and awaits ``Executor.submit(job)``. The
worker takes up to ``max_batch`` queued jobs (an idle worker also what arrives within
``batch_window`` of its first), answers
expired and cancelled ones without computing, prepares scenes, groups clip jobs by
``(scene id, params)`` and makes every group's clips with one ``Augmentor.scene_clips`` call.
Prepared scenes stay on the device in a byte-bounded LRU owned by the worker.

:class:`Executor` is the interface the routes see; :class:`ThreadExecutor` is the one-device,
in-process implementation. :class:`~puzzles_warp.server.multi.MultiExecutor` composes one
ThreadExecutor per device behind the same interface: it routes each job to a worker, and a worker
whose device fails hands its unanswered jobs back to it (``on_fault``) instead of answering them.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import itertools
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp.errors import InputError
from puzzles_warp.samples import sample_frames
from puzzles_warp.scene import Scene
from puzzles_warp.types import Clip, Frame

from .encoding import ClipEncoding
from .errors import ApiError, DeadlineExceeded, Draining, QueueFull, SceneNotFound, from_input_error
from .metrics import Metrics, WorkerMetrics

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
        cache: keep a scene prepared for this job in the resident cache (False for one-shot, and
            once the scene is deleted while the job waits: :meth:`ThreadExecutor.drop_scene`).
        encoding: the body the client asked for; an executor that encodes clips itself
            (:class:`~puzzles_warp.server.pool.PoolExecutor`) answers with that body.
        stored: ``frames`` are those of a stored scene (read from the store, or another worker's
            copy of one): a copy prepared from them stays resident only if the file is still there
            once it is cached, since a DELETE may have removed it after they were read.
    """

    scene_id: str
    params: ClipParams
    seed: int
    deadline: float
    frames: list[Frame] | None = None
    cache: bool = True
    encoding: ClipEncoding | None = None
    stored: bool = False
    params_json: str | None = None
    """``params`` as :meth:`ClipParams.model_dump_json` writes it, when the caller has it already (a
    pipeline worker receives it so: dumping the params again costs the link loop ~20 us a job)."""
    key: tuple = field(init=False)

    def __post_init__(self) -> None:
        # Jobs with equal keys share one pipeline call; the JSON dump is a canonical form of params.
        self.key = (self.scene_id, self.params.model_dump_json() if self.params_json is None else self.params_json)


@dataclass(eq=False)
class PrepareJob:
    """Prepare a scene on the device and keep it resident (scene upload)."""

    scene_id: str
    frames: list[Frame]
    deadline: float


@dataclass
class ClipResult:
    clip: Clip | None
    """The clip (None when it comes already encoded, as ``body``)."""
    sources: list[Frame]
    queue_wait_s: float
    compute_s: float
    batch_size: int
    device: str = ""
    """Warp device that made the clip ("" when the executor does not say)."""
    worker: int | None = None
    """Index of the worker that made it (multi-device executors, pipeline worker processes)."""
    body: bytes | None = None
    """The response body, encoded as the job's ``encoding`` asked, by an executor that encodes."""
    encode_s: float = 0.0
    """How long encoding ``body`` took."""
    body_path: str | None = None
    """Where ``finish_clip`` wrote the encoded body (pipeline worker processes)."""
    body_span: tuple[int, int, int] | None = None
    """Or the span of the body arena it built the body in: offset, span length, body bytes
    (pipeline worker processes, :class:`~puzzles_warp.server.arena.BodyArena`)."""
    link_s: float | None = None
    """With pipeline workers: the job's round trip from the HTTP process, less the worker's queue,
    compute and encode times of this clip: the links both ways, the worker's event loop, the copy
    thread, and the encoding (and copies) of the clips answered before it in its batch."""
    copy_done: Any = None
    """A ``concurrent.futures.Future`` while another thread still copies the body's arrays into
    ``body_span`` (the span is read, or freed, only once it is done)."""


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

    def workers(self) -> list[WorkerStatus] | None:
        """Per-worker state of an executor with several workers; ``None`` for a single worker."""
        return None

    def busy(self) -> tuple[float, bool]:
        """(how long a device worker of this process has been in its current step, whether that
        step is its warm-up); (0, False) when none is busy. A batch's steps are its scene
        preparations and its pipeline calls, one per group of clips (each with its scene's load and
        its clips' encoding). A worker stuck in one (a hung device or driver call) shows here; the
        health routes compare it with ``worker_stall_s`` (:func:`~puzzles_warp.server.stall.step_limit`)."""
        return 0.0, False

    def watch_batches(self, listener: Callable[[float, bool], None]) -> None:
        """Call ``listener(started, warming)`` from the worker thread when its warm-up, a batch or
        one of a batch's steps starts (``started``: its ``time.monotonic()``; ``warming``: it is the
        warm-up) and ``listener(0.0, False)`` when the warm-up or the batch ends; with several
        workers, the oldest step still running. The supervisor reads it from another process, so
        it sees a stuck worker even when the stuck process can run nothing else. Executors whose
        batches run in other processes (the pipeline workers' pool) have none to report."""

    async def residency(self, scene_id: str) -> tuple[bool, int | None] | None:
        """For an executor whose scenes are resident in other processes (the pipeline workers):
        whether one of them holds the scene, and its device bytes. None: :meth:`scene_info` says it."""
        return None

    residency_is_storage = False
    """``has_scene`` asks the shared store itself (the pipeline workers' pool), so a copy it reports
    cannot outlive a DELETE's removal of the file, and needs no second look at the store."""


@dataclass(frozen=True)
class WorkerStatus:
    """One worker of a multi-device executor, as /readyz reports it."""

    worker: int
    device: str
    healthy: bool
    ready: bool
    load: int
    resident_scenes: int
    failure: str | None


_WARMUP_LOCK = threading.Lock()
"""Warm-ups of several workers run one at a time (see :func:`warmup`)."""


def warmup(aug: Augmentor) -> None:
    """Compile every loaded Warp module on the device and run both code paths once.

    Warp compiles a module on its first launch (seconds); doing it here keeps that off the first
    request, and fills the kernel cache when run at image build time.

    Warm-ups are serialised process-wide. Warp 1.19 is not safe against one thread loading a module
    while another instantiates a generic kernel of it (``scatter_views`` gets one overload per dtype
    on its first launch, which clears the module's hashes under the other thread's feet). Once one
    warm-up has made every overload the pipeline uses, later loads and launches from several threads
    leave those tables alone.
    """
    import warp as wp

    with _WARMUP_LOCK:
        wp.force_load(device=aug.device)
        frames = sample_frames(3, 48, 64)
        params = ClipParams(num_views=4, resolution=(32, 32), rotation_prob=1.0, fixed_intrinsics_prob=0.5,
                            perspective_prob=0.5)
        aug.scene_clips(aug.scene(frames[:1]), params, [0, 1])
        aug.scene_clips(aug.scene(frames), params, [0])


class Cancellable:
    """The future of a job answered through its ``reply`` (:func:`direct_pending`): no event loop
    awaits it, so all it holds is whether the job was cancelled (then the worker skips it)."""

    __slots__ = ("_cancelled",)

    def __init__(self) -> None:
        self._cancelled = False

    def cancel(self) -> bool:
        self._cancelled = True
        return True

    def cancelled(self) -> bool:
        return self._cancelled

    def done(self) -> bool:
        return self._cancelled


@dataclass(eq=False)
class _Pending:
    job: ClipJob | PrepareJob
    future: asyncio.Future | Cancellable
    loop: asyncio.AbstractEventLoop | None
    enqueued: float
    answered: bool = False
    """Set (on the worker's thread) once a result or error was sent: a worker that loses its
    device hands back exactly the jobs that are not answered yet."""
    running: bool = False
    """In the batch a worker is running (counted in its load until answered)."""
    taken: bool = False
    """A worker took it into a batch (never reset: a job past that point is not expired early)."""
    expired: bool = False
    """Answered 504 at its deadline while still queued (:func:`await_answer`,
    :meth:`ThreadExecutor.expire`); the worker skips it."""
    reply: Callable[[Any, BaseException | None], None] | None = None
    """``reply(value, error)``: called on the thread that answers the job (the worker's, mostly),
    instead of settling ``future`` on ``loop`` (:func:`direct_pending`)."""


def direct_pending(job: ClipJob | PrepareJob, reply: Callable[[Any, BaseException | None], None]) -> _Pending:
    """A job that no event loop awaits: its answer goes straight to ``reply(value, error)`` on the
    thread that has it, and it is cancelled through ``.future.cancel()`` (any thread). A pipeline
    worker queues its links' clip jobs so (:meth:`ThreadExecutor.offer`): the worker thread then
    writes each answer to its link the moment the clip is made, instead of handing it to the event
    loop, which must first win the GIL from the next batch's planning."""
    return _Pending(job, Cancellable(), None, time.monotonic(), reply=reply)


def _pixels(job: ClipJob | PrepareJob) -> int:
    """Output pixels of a job's clip (0 for a scene preparation)."""
    return job.params.output_pixels if isinstance(job, ClipJob) else 0


async def await_answer(it: _Pending, on_expired: Callable[[], None],
                       drop: Callable[[Any], None] | None = None) -> Any:
    """The answer to a queued job: its result, or its error raised.

    A job that no worker has taken by its deadline is answered :class:`DeadlineExceeded` at the
    deadline, not once a worker reaches it behind a long batch: its future is cancelled, so the
    worker skips it. A job taken before its deadline is awaited to the end. If the awaiting request
    is cancelled, so is the job (skipped if still queued); a result that came just before is
    handed to ``drop``.
    """
    fut = it.future
    # One timer and a plain await: asyncio.wait and shield made two futures, a set and callbacks a
    # job, on the event loop that every job of a pipeline worker passes through.
    remaining = it.job.deadline - time.monotonic()
    timer = None
    if remaining > 0:
        timer = it.loop.call_later(remaining, _expire, it, on_expired)
    else:
        _expire(it, on_expired)
    try:
        return await fut
    except asyncio.CancelledError:
        task = asyncio.current_task()
        if it.expired and fut.cancelled() and not (task is not None and task.cancelling()):
            raise DeadlineExceeded(time.monotonic() - it.enqueued) from None
        # The request went away: a job still queued is skipped (awaiting it cancelled it), a
        # result that came just before is handed to drop.
        if not fut.done():
            fut.cancel()
        elif drop is not None and not fut.cancelled() and fut.exception() is None:
            drop(fut.result())
        raise
    finally:
        if timer is not None:
            timer.cancel()


def _expire(it: _Pending, on_expired: Callable[[], None]) -> None:
    """At a job's deadline: one that no worker has taken yet is cancelled (the worker skips it)
    and its awaiting request answered :class:`DeadlineExceeded`."""
    if not it.future.done() and not it.taken:
        it.expired = True
        it.future.cancel()
        on_expired()


def answer(it: _Pending, value: Any = None, error: BaseException | None = None,
           drop: Callable[[Any], None] | None = None) -> None:
    """Send a job's result or error to the event loop that awaits it (any thread); ``drop(value)``
    runs there instead if nobody awaits it any more."""
    it.answered = True
    if it.reply is not None:
        it.reply(value, error)
        return
    try:
        it.loop.call_soon_threadsafe(_settle, it.future, value, error, drop)
    except RuntimeError:  # the event loop is closed: nobody waits any more
        pass


class WorkerGone(Exception):
    """The worker takes no more jobs: its device failed, or it stopped after draining."""


class _DeviceLost(Exception):
    """Raised inside a batch when the device itself failed (not the job); unwinds to ``_run``."""


def _settle(fut: asyncio.Future, value: Any, error: BaseException | None,
            drop: Callable[[Any], None] | None = None) -> None:
    if fut.done():
        if drop is not None and error is None and value is not None:
            drop(value)
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result(value)


class ThreadExecutor(Executor):
    """One worker thread on one Warp device.

    Args:
        device: Warp device (``None``: first CUDA device, else CPU).
        metrics: where to record queue waits, batch sizes and compute times (a :class:`Metrics`, or
            the :class:`WorkerMetrics` view of one worker of a multi-device executor).
        loader: ``loader(scene_id) -> frames | None`` for scenes not resident (the disk store).
        queue_size: bound of the queue (429 beyond it).
        max_batch: most jobs per batch.
        max_batch_pixels: most output pixels (views x H x W) of a batch's clips; a batch always
            takes its first job. None: no bound.
        batch_window_s: how long a worker that was idle waits for more jobs once one is held (jobs
            that queued while a batch ran are taken at once).
        cache_bytes: device bytes of the resident scene LRU.
        retry_after_s: Retry-After of 429 and 503 answers.
        warm: run :func:`warmup` before serving.
        delay_s: testing aid, sleep before each batch.
        index: the worker's index in a multi-device executor (0 alone).
        on_fault: ``on_fault(worker, pending, reason)``, called on the worker's thread when its device
            fails, with every job it has not answered (in flight and queued). The worker then stops.
            Without it (one device), those jobs are answered 500, as any other failure.
        fault_at_batch: testing aid: the device "fails" on this batch (1-based; warm-up is not a
            batch): the batch raises and the device probe fails from then on.
        pinned_idle_bytes: page-locked host memory kept for reuse (CUDA; 0: ordinary memory).
        still_stored: ``still_stored(scene_id) -> bool``, asked before a resident scene serves a job
            without frames: False drops the copy and the job proceeds as for a scene not resident
            (several processes share a store, and another one answered a DELETE). None: never asked.
        is_stored: ``is_stored(scene_id) -> bool``, asked only once a scene prepared from stored
            frames (the loader's, or those of a job marked ``stored``) is in the resident cache:
            False drops it again. A DELETE removes the file before it drops the resident copies, so
            either its drop finds this copy or this check finds the file gone: a clip accepted
            before a DELETE does not bring its scene back. None: never asked.
        finish_clip: ``finish_clip(job, result) -> result``, run on the worker thread for each clip
            before it is answered (a pipeline worker process encodes the body there: on the one
            thread, encoding does not contend with the next batch's planning for the GIL). Its
            InputError is the job's 422; any other exception its 500.
        drop_result: ``drop_result(result)``, run on the event loop for a finished result that
            nobody awaits any more (its job was cancelled meanwhile): it releases what
            ``finish_clip`` made for it (a pipeline worker's body).
        forecast: told on the worker thread as each batch starts (``started(jobs, now)``, the
            jobs it will compute), as its jobs are answered (``unanswered(jobs)``, those left) and
            as it ends (``finished(jobs, seconds, typical)``, ``typical`` False when it prepared a
            scene or computed nothing;
            a :class:`~puzzles_warp.server.forecast.Forecast`, which a pipeline worker publishes
            to route by).
        place_clip: ``place_clip(job, (M, H, W))``, on the worker thread once a batch is rendered:
            host arrays to put the job's clip's images in (``into`` of
            :meth:`puzzles_warp.batch.ClipBatch.clips`; a pipeline worker's body span), or None.
        release_clip: ``release_clip(job)``, on the worker thread after each batch for each of its
            jobs: frees what ``place_clip`` kept for a job that ``finish_clip`` did not take over
            (failed, cancelled).
    """

    def __init__(self, device: Any = None, *, metrics: Metrics | WorkerMetrics | None = None,
                 loader: Callable[[str], list[Frame] | None] | None = None, queue_size: int = 1024,
                 max_batch: int = 64, batch_window_s: float = 0.002, cache_bytes: int = 8 << 30,
                 retry_after_s: int = 1, warm: bool = True, delay_s: float = 0.0, index: int = 0,
                 max_batch_pixels: int | None = None,
                 on_fault: Callable[[ThreadExecutor, list[_Pending], str], None] | None = None,
                 fault_at_batch: int | None = None, pinned_idle_bytes: int = 512 << 20,
                 still_stored: Callable[[str], bool] | None = None,
                 is_stored: Callable[[str], bool] | None = None,
                 finish_clip: Callable[[ClipJob, ClipResult], ClipResult] | None = None,
                 drop_result: Callable[[ClipResult], None] | None = None, forecast: Any = None,
                 place_clip: Callable[[ClipJob, tuple[int, int, int]], dict | None] | None = None,
                 release_clip: Callable[[ClipJob], None] | None = None):
        self._device_arg = device
        self._place_clip = place_clip
        self._release_clip = release_clip
        self._forecast = forecast
        self._prepared_in_batch = False
        self._drop_result = drop_result
        self._still_stored = still_stored
        self._is_stored = is_stored
        self._finish_clip = finish_clip
        self._pinned_idle_bytes = int(pinned_idle_bytes)
        self.metrics = metrics or Metrics()
        self._loader = loader
        self.queue_size = int(queue_size)
        self.max_batch = int(max_batch)
        self.max_batch_pixels = None if max_batch_pixels is None else int(max_batch_pixels)
        self.batch_window_s = float(batch_window_s)
        self.cache_bytes = int(cache_bytes)
        self.retry_after_s = int(retry_after_s)
        self._warm = warm
        self._delay_s = float(delay_s)
        self.index = int(index)
        self._on_fault = on_fault
        self._fault_at_batch = fault_at_batch

        self._cond = threading.Condition()
        self._queue: collections.deque[_Pending] = collections.deque()
        self._batch: list[_Pending] = []
        """The batch being run (read under the lock by :meth:`drop_scene`)."""
        self._in_flight = 0
        self._cache: collections.OrderedDict[str, Scene] = collections.OrderedDict()
        self._cache_used = 0
        self._retired: list[Scene] = []
        self._draining = False
        self._stopping = False
        self._ready = False
        self._failure: str | None = None
        self._gone = False
        self._broken = False
        self._thread: threading.Thread | None = None
        self.aug: Augmentor | None = None
        self._step: tuple[float, bool] = (0.0, False)  # (its start, warm-up): one attribute, read whole
        self._step_listener: Callable[[float, bool], None] | None = None

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is not None:
            return
        # Resolving the device here (not in the thread) makes a bad --device fail the startup.
        self.aug = Augmentor(self._device_arg, pinned=self._pinned_idle_bytes > 0, pinned_idle_bytes=self._pinned_idle_bytes)
        self._thread = threading.Thread(target=self._run, name=f"puzzles-warp-worker-{self.index}", daemon=True)
        self._thread.start()

    def begin_drain(self) -> None:
        # Called from a signal handler: a plain attribute store, no lock.
        self._draining = True

    def stop(self) -> None:
        """Refuse new jobs and let the thread exit once its queue is empty (no waiting)."""
        self._draining = True
        with self._cond:
            self._stopping = True
            self._cond.notify_all()

    async def close(self, timeout: float) -> None:
        self.stop()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, max(timeout, 0.0))
            if self._thread.is_alive():
                log.warning("worker %d still busy after %.1f s of draining; leaving it", self.index, timeout)
        with self._cond:
            left = list(self._queue)
            self._queue.clear()
            # Jobs handed to this worker from now on (by a multi-device executor) are refused.
            self._gone = True
        for it in left:
            self._fail(it, Draining(self.retry_after_s))

    @property
    def ready(self) -> bool:
        return self._ready and not self._draining and self._failure is None

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def failure(self) -> str | None:
        return self._failure

    @property
    def healthy(self) -> bool:
        """The worker runs and its device works (warm-up did not fail, no device fault)."""
        return self._failure is None and not self._gone and self._thread is not None and self._thread.is_alive()

    def busy(self) -> tuple[float, bool]:
        started, warming = self._step
        return (time.monotonic() - started, warming) if started else (0.0, False)

    def watch_batches(self, listener: Callable[[float, bool], None]) -> None:
        self._step_listener = listener

    def _mark_step(self, started: float, warming: bool = False) -> None:
        self._step = (started, warming)
        if self._step_listener is not None:
            self._step_listener(started, warming)

    @property
    def warmed(self) -> bool:
        """The warm-up is over, whatever its outcome."""
        return self._ready or self._failure is not None

    @property
    def device(self) -> str:
        return str(self.aug.device) if self.aug is not None else str(self._device_arg)

    # --- submission ---------------------------------------------------------------------------
    async def submit(self, job: ClipJob | PrepareJob) -> ClipResult | SceneInfo:
        loop = asyncio.get_running_loop()
        item = _Pending(job, loop.create_future(), loop, time.monotonic())
        self.offer(item)
        return await await_answer(item, self.metrics.jobs.labels("expired").inc, self._drop_result)

    def offer(self, item: _Pending) -> None:
        """Queue a job, bounded by ``queue_size`` (any thread; :meth:`submit` without the waiting,
        for a :func:`direct_pending` job).

        Raises:
            ApiError: 503 while draining or once the worker has stopped, 429 when the queue is full.
        """
        if self._draining:
            raise Draining(self.retry_after_s)
        try:
            self.enqueue(item, bounded=True)
        except WorkerGone:
            raise ApiError(503, f"the worker on {self.device} has stopped: {self._failure or 'shut down'}",
                           code="unavailable", headers={"Retry-After": str(self.retry_after_s)}) from None

    def expire(self, item: _Pending) -> bool:
        """Answer a queued job :class:`DeadlineExceeded` now, at its deadline, rather than once the
        worker reaches it behind a long batch (any thread; for :func:`direct_pending` jobs, whose
        owner keeps the deadlines). A job already taken into a batch, answered or cancelled is left
        alone (False)."""
        with self._cond:  # (the lock _take marks jobs taken under)
            if item.answered:
                return False
            _expire(item, self.metrics.jobs.labels("expired").inc)  # the worker skips it
        if not item.expired:
            return False
        answer(item, None, DeadlineExceeded(time.monotonic() - item.enqueued))
        return True

    def enqueue(self, item: _Pending, *, bounded: bool) -> None:
        """Queue a pending job (any thread).

        Args:
            bounded: refuse with :class:`QueueFull` at ``queue_size``; jobs handed over from a failed
                worker are not bounded (they were accepted once and must not be lost).

        Raises:
            WorkerGone: the worker takes no more jobs (device failed, or stopped after draining).
        """
        with self._cond:
            if self._gone:
                raise WorkerGone(self.index)
            if bounded and len(self._queue) >= self.queue_size and not self._purge_cancelled():
                raise QueueFull(self.retry_after_s)
            self._queue.append(item)
            self._cond.notify()

    def _purge_cancelled(self) -> int:
        """Drop queued jobs whose requests went away (called with the lock held, when the queue is
        full): a burst of disconnects must not hold slots that live requests need."""
        gone = [it for it in self._queue if it.future.cancelled()]
        if gone:
            self._queue = collections.deque(it for it in self._queue if not it.future.cancelled())
            # (expired jobs were counted when they were answered)
            self.metrics.jobs.labels("cancelled").inc(sum(not it.expired for it in gone))
        return len(gone)

    # --- scene cache --------------------------------------------------------------------------
    def queue_depth(self) -> int:
        return len(self._queue)

    def load(self) -> int:
        """Jobs queued plus jobs in the batch being run: what routing balances."""
        return len(self._queue) + self._in_flight

    def resident(self) -> tuple[int, int]:
        with self._cond:
            return len(self._cache), self._cache_used

    def scene_info(self, scene_id: str) -> SceneInfo | None:
        with self._cond:
            s = self._cache.get(scene_id)
        return None if s is None else _info(scene_id, s)

    def has_scene(self, scene_id: str) -> bool:
        return scene_id in self._cache

    def host_frames(self, scene_id: str) -> list[Frame] | None:
        """The host-side frames of a resident scene (to prepare it on another device), or None."""
        with self._cond:
            s = self._cache.get(scene_id)
        return None if s is None else s.frames

    def take_scenes(self) -> dict[str, tuple[list[Frame], SceneInfo]]:
        """Empty the cache, returning each scene's host frames and summary (a failed worker's scenes
        are adopted by the others from these)."""
        with self._cond:
            scenes = {sid: (s.frames, _info(sid, s)) for sid, s in self._cache.items()}
            self._cache.clear()
            self._cache_used = 0
        return scenes

    def drop_scene(self, scene_id: str) -> bool:
        with self._cond:
            # Clip jobs of the scene already queued or running here keep no copy they prepare (from
            # frames read from the store, or a replica's): a DELETE is not undone by a clip accepted
            # before it. (_insert reads the flag under this lock.)
            for it in itertools.chain(self._queue, self._batch):
                if isinstance(it.job, ClipJob) and it.job.scene_id == scene_id:
                    it.job.cache = False
            s = self._cache.pop(scene_id, None)
            if s is None:
                return False
            self._cache_used -= s.nbytes
            # The worker drops the last reference, so device memory is freed on the device's thread.
            self._retired.append(s)
            self._cond.notify()
        return True

    def _insert(self, scene_id: str, scene: Scene, jobs: list[ClipJob] | None = None) -> bool:
        """Keep the scene resident (an upload's; or one prepared for ``jobs``, if one of them still
        asks for that); False when it is not kept."""
        if scene.nbytes > self.cache_bytes:
            return False
        with self._cond:
            if jobs is not None and not any(j.cache for j in jobs):
                return False
            if scene_id in self._cache:
                self._cache.move_to_end(scene_id)
                return True
            self._cache[scene_id] = scene
            self._cache_used += scene.nbytes
            while self._cache_used > self.cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cache_used -= old.nbytes
        return True

    def _scene(self, scene_id: str, frames: list[Frame] | None, jobs: list[ClipJob] | None = None) -> Scene:
        """The resident scene, or the scene prepared now from ``frames`` (else the loader's). A scene
        prepared for the clip jobs ``jobs`` is kept resident as they ask (:meth:`_insert`); one for
        a scene upload (``jobs`` None) is not: the upload inserts it itself."""
        with self._cond:
            s = self._cache.get(scene_id)
            if s is not None:
                self._cache.move_to_end(scene_id)
        if s is not None and frames is None and self._still_stored is not None and not self._still_stored(scene_id):
            log.info("scene %s was deleted from the store; dropped its resident copy", scene_id)
            self.drop_scene(scene_id)
            s = None
        if s is not None:
            return s
        stored = any(j.stored for j in jobs or ())
        if frames is None and self._loader is not None:
            frames = self._loader(scene_id)
            stored = True
        if frames is None:
            raise SceneNotFound(scene_id)
        t0 = time.perf_counter()
        self._prepared_in_batch = True
        try:
            scene = self.aug.scene(frames)
        except (InputError, ApiError):
            raise
        except Exception:
            self._check_device()
            raise
        self.metrics.prepare.observe(time.perf_counter() - t0)
        if jobs is not None and self._insert(scene_id, scene, jobs) and stored and self._is_stored is not None \
                and not self._is_stored(scene_id):
            # Deleted since its frames were read (insert, then check: see is_stored).
            log.info("scene %s was deleted while it was prepared; it is not kept resident", scene_id)
            self.drop_scene(scene_id)
        return scene

    # --- device health ------------------------------------------------------------------------
    def _device_ok(self) -> bool:
        """Probe the device with a round trip that no job can break (upload, download, sync)."""
        if self._broken:
            return False
        import warp as wp

        try:
            probe = np.arange(4, dtype=np.float32)
            back = wp.array(probe, dtype=wp.float32, device=self.aug.device).numpy()
            wp.synchronize_device(self.aug.device)
            return bool(np.array_equal(back, probe))
        except Exception:
            return False

    def _check_device(self) -> None:
        """After an unexpected failure: raise :class:`_DeviceLost` when the device itself is at fault.

        Only a worker with ``on_fault`` hands jobs over, so only it distinguishes: a failure the probe
        survives is the job's own (answered 500, the worker carries on).
        """
        if self._on_fault is not None and not self._device_ok():
            raise _DeviceLost("the device failed its probe after an error")

    def _lose_device(self, batch: list[_Pending], reason: str) -> None:
        """Stop taking jobs and hand every unanswered one over (or answer 500 without ``on_fault``)."""
        with self._cond:
            self._failure = f"device failed: {reason}"
            self._gone = True
            left = [it for it in batch if not it.answered] + list(self._queue)
            self._queue.clear()
            self._in_flight = 0
            for it in left:
                it.running = False
        log.error("worker %d (%s) lost its device (%s); %d unanswered job(s) %s", self.index, self.device, reason,
                  len(left), "handed over" if self._on_fault is not None else "answered 500")
        if self._on_fault is not None:
            self._on_fault(self, left, reason)
        else:
            for it in left:
                self._fail(it, ApiError(500, f"worker failure: {reason}", code="internal"))

    # --- worker -------------------------------------------------------------------------------
    def _run(self) -> None:
        import warp as wp

        clean = False
        batch: list[_Pending] = []
        try:
            # ScopedDevice makes the device's CUDA context current on this thread (per thread in the
            # driver). The default device it also sets is process-wide, but every allocation and
            # launch of the pipeline names its device, so workers on other devices are unaffected.
            with wp.ScopedDevice(self.aug.device):
                if self._warm:
                    self._mark_step(time.monotonic(), warming=True)
                    try:
                        t0 = time.perf_counter()
                        warmup(self.aug)
                        log.info("warm-up on %s took %.2f s", self.aug.device, time.perf_counter() - t0)
                    except Exception as e:  # the device is unusable: stay unready, say why on /readyz
                        log.exception("warm-up failed")
                        self._failure = f"warm-up failed: {e!r}"
                    finally:
                        self._mark_step(0.0)
                if self._failure is None:
                    self._ready = True
                batches = 0
                while True:
                    with self._cond:
                        retired, self._retired = self._retired, []
                    # Scenes dropped by DELETE lose their last reference here, on the device's thread.
                    retired.clear()
                    batch = self._take()
                    if batch is None:
                        clean = True
                        break
                    if not batch:
                        continue
                    batches += 1
                    began = time.monotonic()
                    self._mark_step(began)
                    self._prepared_in_batch = False
                    # The jobs the batch will compute (cancelled and expired ones cost nothing).
                    live = sum(not it.future.cancelled() and it.job.deadline >= began for it in batch)
                    if self._forecast is not None:
                        self._forecast.started(live, began)
                    try:
                        # (the stand-in for compute time: none for a batch of cancelled jobs only)
                        if self._delay_s > 0 and not all(it.future.cancelled() for it in batch):
                            time.sleep(self._delay_s)
                        if batches == self._fault_at_batch:
                            self._broken = True
                            raise RuntimeError(f"injected device fault on batch {batches} (setting fail_worker)")
                        self._process(batch)
                    except BaseException as e:  # never leave a request waiting forever
                        if self._on_fault is not None and (isinstance(e, _DeviceLost) or not self._device_ok()):
                            self._lose_device(batch, f"{type(e).__name__}: {e}")
                            return
                        log.exception("worker batch failed")
                        for it in batch:
                            if not it.answered:
                                self._fail(it, ApiError(500, f"worker failure: {type(e).__name__}", code="internal"))
                    finally:
                        self._mark_step(0.0)
                        if self._forecast is not None:
                            self._forecast.finished(live, time.monotonic() - began,
                                                    typical=live > 0 and not self._prepared_in_batch)
                        with self._cond:
                            self._in_flight = 0
                            self._batch = []
                            for it in batch:
                                it.running = False
                    batch = []
        except BaseException as e:
            # Outside a batch nothing should raise; if something does, the thread is dying: hand over.
            log.exception("worker %d died", self.index)
            self._lose_device(batch, f"worker thread died: {type(e).__name__}: {e}")
        finally:
            if not clean and not self._gone:
                self._lose_device(batch, "worker thread exited")
            with self._cond:
                self._retired.clear()

    def _take(self) -> list[_Pending] | None:
        """The next batch; ``[]`` when woken only to release dropped scenes; ``None`` to stop."""
        with self._cond:
            # Jobs that queued while the previous batch ran have waited already: they go at once.
            # Only a worker that found nothing to do waits the window, to batch a burst's arrivals.
            idle = not self._queue
            while not self._queue and not self._stopping and not self._retired:
                self._cond.wait()
            if not self._queue:
                if self._stopping:
                    # Decided under the lock that enqueue checks: nothing is queued after this.
                    self._gone = True
                    return None
                return []
            batch: list[_Pending] = []
            self._batch = batch
            pixels = self._fill(batch, 0)
            if idle and self.batch_window_s > 0 and not self._stopping:
                end = time.monotonic() + self.batch_window_s
                # (a job still queued after a fill is one that did not fit: the batch is full)
                while not self._queue and len(batch) < self.max_batch:
                    remaining = end - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
                    pixels = self._fill(batch, pixels)
            for it in batch:
                it.running = it.taken = True
            self._in_flight = len(batch)
            return batch

    def _fill(self, batch: list[_Pending], pixels: int) -> int:
        """Move queued jobs into ``batch`` (of ``pixels`` output pixels) while they fit: at most
        ``max_batch`` jobs and ``max_batch_pixels``, its first job whatever its size. Returns the
        batch's pixels. Called with the lock held."""
        while self._queue and len(batch) < self.max_batch:
            more = _pixels(self._queue[0].job)
            if batch and self.max_batch_pixels is not None and pixels + more > self.max_batch_pixels:
                break
            batch.append(self._queue.popleft())
            pixels += more
        return pixels

    def _process(self, batch: list[_Pending]) -> None:
        now = time.monotonic()
        groups: dict[tuple, list[_Pending]] = {}
        prepares: list[_Pending] = []
        for it in batch:
            if it.future.cancelled():
                if not it.expired:
                    self.metrics.jobs.labels("cancelled").inc()
                self._finish(it)
                it.answered = True  # nobody waits for it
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
        # Each step restarts the stall clock: a long batch of many steps is progress, not a stall.
        self._mark_step(time.monotonic())
        job = it.job
        try:
            scene = self._scene(job.scene_id, job.frames)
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
        except _DeviceLost:
            raise
        except Exception as e:
            log.exception("preparing scene %s failed", job.scene_id)
            self.metrics.jobs.labels("error").inc()
            self._fail(it, ApiError(500, f"preparing the scene failed: {type(e).__name__}", code="internal"))
            return
        self.metrics.jobs.labels("ok").inc()
        self._resolve(it, _info(job.scene_id, scene))

    def _clips(self, items: list[_Pending], picked: float) -> None:
        try:
            self._clips_of(items, picked)
        finally:
            if self._release_clip is not None:
                for it in items:
                    self._release_clip(it.job)

    def _into(self, items: list[_Pending]):
        """``into`` for the batch's clips (see ``place_clip``), or None."""
        place = self._place_clip
        if place is None:
            return None

        def into(c: int, shape: tuple[int, int, int]):
            it = items[c]
            return None if it.future.cancelled() else place(it.job, shape)

        return into

    def _clips_of(self, items: list[_Pending], picked: float) -> None:
        self._mark_step(time.monotonic())  # (a step: also each job of a failed group run again alone)
        job0: ClipJob = items[0].job
        frames = next((it.job.frames for it in items if it.job.frames is not None), None)
        try:
            scene = self._scene(job0.scene_id, frames, [it.job for it in items])
        except ApiError as e:  # (unknown scene, or a store that cannot be read)
            self.metrics.jobs.labels("missing" if e.status == 404 else "error").inc(len(items))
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
            clips = self.aug.scene_clips(scene, job0.params, [it.job.seed for it in items], self._into(items))
        except InputError as e:
            if len(items) > 1:
                # A seed's own draw can make its cameras degenerate (extreme params): only its
                # job is invalid, so rerun one by one.
                for it in items:
                    self._clips([it], picked)
                return
            self.metrics.jobs.labels("invalid").inc(len(items))
            for it in items:
                self._fail(it, from_input_error(e))
            return
        except Exception as e:
            # A failed device fails every job: hand them over rather than rerun them one by one here.
            self._check_device()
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
        device = self.device
        for it, clip in zip(items, clips):
            result = ClipResult(clip=clip, sources=scene.frames, queue_wait_s=picked - it.enqueued,
                                compute_s=dt, batch_size=len(items), device=device, worker=self.index)
            if self._finish_clip is not None and not it.future.cancelled():
                try:
                    result = self._finish_clip(it.job, result)
                except InputError as e:
                    self.metrics.jobs.labels("invalid").inc()
                    self._fail(it, from_input_error(e))
                    continue
                except ApiError as e:  # the finisher's own verdict (e.g. 503: no room for the body)
                    self.metrics.jobs.labels("error").inc()
                    self._fail(it, e)
                    continue
                except Exception as e:
                    log.exception("finishing the clip of scene %s seed %d failed", it.job.scene_id, it.job.seed)
                    self.metrics.jobs.labels("error").inc()
                    self._fail(it, ApiError(500, f"encoding the clip failed: {type(e).__name__}", code="internal"))
                    continue
            self.metrics.jobs.labels("ok").inc()
            self._resolve(it, result)

    def _finish(self, it: _Pending) -> None:
        # Before the answer is scheduled: whoever routes after seeing it sees this load already.
        with self._cond:
            if it.running:
                it.running = False
                self._in_flight -= 1
                if self._forecast is not None:
                    self._forecast.unanswered(self._in_flight)

    def _resolve(self, it: _Pending, value: Any) -> None:
        self._finish(it)
        answer(it, value, drop=self._drop_result if isinstance(value, ClipResult) else None)

    def _fail(self, it: _Pending, error: BaseException) -> None:
        self._finish(it)
        answer(it, None, error)


def _info(scene_id: str, s: Scene) -> SceneInfo:
    return SceneInfo(scene_id=scene_id, num_frames=s.num_frames, height=s.height, width=s.width,
                     device_bytes=int(s.nbytes))
