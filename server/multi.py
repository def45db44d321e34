"""Several devices: one :class:`~puzzles_warp.server.executor.ThreadExecutor` per device, one router.

Each worker keeps its own queue (bounded by ``queue_size``), its own batching and its own
byte-bounded scene LRU (``cache_bytes`` per device). :class:`MultiExecutor` implements the
:class:`~puzzles_warp.server.executor.Executor` interface the routes see and decides, for every
job, which worker runs it. The rules are deterministic functions of the workers' state at that
moment (``load`` = jobs queued + jobs in the batch being run):

* **A clip of a resident scene** goes to the least-loaded healthy worker holding the scene (ties: the
  lowest index), except that it **replicates**: when that worker's load is at least
  ``replicate_load`` more than the load of the best healthy worker *not* holding the scene, the job
  goes to that other worker instead, which prepares the scene from the holder's host-side frames
  and keeps it (from then on both hold it, and clips balance between them). ``replicate_load = 0``
  turns replication off.
* **A clip of a scene no healthy worker holds, a scene upload, a one-shot clip** go to the best
  *placement*: the least-loaded healthy worker, ties to the one with the fewest resident bytes,
  then to the lowest index (so that idle workers take new scenes in turn). It prepares the scene
  there from the job's frames (upload, one-shot, store) or through the store loader.
* A clip's bytes do not depend on the worker that made it (when the devices are of one kind): the
  pipeline is a pure function of (scene, params, seed).

**Failure.** A worker whose device fails (an error the device probe does not survive, a worker
thread that dies, or the testing aid ``fault_at_batch``) is marked unhealthy and never routed to
again. On its own thread it hands every job it has not answered (the batch it was running and its
queue) back here, and each is routed again among the healthy workers, unbounded by their queue
size: every accepted request is answered exactly once. The failed worker's scenes are kept as host
frames ("orphans"): a later clip of one is placed on a healthy worker without a new upload. With
no healthy worker left, jobs are answered 503 (``no_healthy_worker``) and ``/readyz`` answers 503.

**Drain.** ``begin_drain`` refuses new jobs on every worker; ``close`` lets every worker finish its
queue (in parallel, up to the timeout), jobs handed over meanwhile included.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Callable, Sequence

from puzzles_warp.types import Frame

from .errors import ApiError, Draining
from .executor import (ClipJob, ClipResult, Executor, PrepareJob, SceneInfo, ThreadExecutor, WorkerGone,
                       WorkerStatus, _Pending, answer, await_answer)
from .metrics import Metrics

log = logging.getLogger("puzzles_warp.server")


class NoHealthyWorker(ApiError):
    def __init__(self, retry_after: int):
        super().__init__(503, "no healthy device worker is left to run the job", code="no_healthy_worker",
                         headers={"Retry-After": str(retry_after)})


class MultiExecutor(Executor):
    """One worker per device, with routing, on-demand replication and failover.

    Args:
        devices: Warp device names, one worker each (the same device may appear several times).
        metrics: built with ``Metrics(devices=...)`` for these devices (default: made here).
        loader: ``loader(scene_id) -> frames | None`` for scenes no worker holds (the disk store).
        is_stored: the store's ``exists``, for each worker (see :class:`ThreadExecutor`): a copy
            prepared from stored frames, or from another worker's copy, stays only while the file is
            there (a DELETE while a replica is prepared does not bring the scene back).
        replicate_load: load difference that makes a clip go to a worker without its scene (see the
            module docstring); 0 disables replication.
        fault_at_batch: testing aid, ``{worker index: batch number}``: that worker's device fails on
            that batch (see :class:`ThreadExecutor`).
        queue_size, max_batch, max_batch_pixels, batch_window_s, cache_bytes, retry_after_s, delay_s,
        pinned_idle_bytes: each worker's, as
            in :class:`ThreadExecutor` (``queue_size`` and ``cache_bytes`` per device).

    Every worker always warms up (one after the other, :func:`~puzzles_warp.server.executor.warmup`):
    the first launches of a module from two threads at once are not safe in Warp 1.19, launches after
    the warm-up are.
    """

    def __init__(self, devices: Sequence[str], *, metrics: Metrics | None = None,
                 loader: Callable[[str], list[Frame] | None] | None = None,
                 is_stored: Callable[[str], bool] | None = None, queue_size: int = 1024,
                 max_batch: int = 64, batch_window_s: float = 0.002, cache_bytes: int = 8 << 30,
                 retry_after_s: int = 1, delay_s: float = 0.0, replicate_load: int = 4, pinned_idle_bytes: int = 512 << 20,
                 fault_at_batch: dict[int, int] | None = None, finish_clip: Callable | None = None,
                 max_batch_pixels: int | None = None):
        devices = [str(d) for d in devices]
        if not devices:
            raise ValueError("at least one device is required")
        fault_at_batch = dict(fault_at_batch or {})
        bad = [k for k in fault_at_batch if not 0 <= k < len(devices)]
        if bad:
            raise ValueError(f"fail_worker names worker {bad[0]}, but there are {len(devices)} workers (0..{len(devices) - 1})")
        self.metrics = metrics if metrics is not None else Metrics(devices)
        if self.metrics.devices != devices:
            raise ValueError("metrics must be built with Metrics(devices=...) for the same devices")
        self.retry_after_s = int(retry_after_s)
        self.replicate_load = int(replicate_load)
        self._draining = False
        self._lock = threading.Lock()
        # Host frames and summaries of scenes whose worker failed, until a healthy worker holds them.
        self._orphans: dict[str, tuple[list[Frame], SceneInfo]] = {}
        self._workers = [
            ThreadExecutor(d, metrics=self.metrics.for_worker(i), loader=loader, is_stored=is_stored,
                           queue_size=queue_size,
                           max_batch=max_batch, max_batch_pixels=max_batch_pixels, batch_window_s=batch_window_s,
                           cache_bytes=cache_bytes,
                           retry_after_s=retry_after_s, warm=True, delay_s=delay_s, index=i,
                           on_fault=self._on_fault, fault_at_batch=fault_at_batch.get(i),
                           pinned_idle_bytes=pinned_idle_bytes, finish_clip=finish_clip)
            for i, d in enumerate(devices)
        ]
        for w in self._workers:
            self.metrics.bind_worker(w.index, w.queue_depth, w.resident, lambda w=w: w.healthy)

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        for w in self._workers:
            w.start()

    def begin_drain(self) -> None:
        # Signal-safe: plain attribute stores.
        self._draining = True
        for w in self._workers:
            w.begin_drain()

    async def close(self, timeout: float) -> None:
        self._draining = True
        # Every worker is told first, so that all drain at once; a worker still running keeps
        # accepting jobs handed over from a failing one until its own queue is empty.
        for w in self._workers:
            w.stop()
        await asyncio.gather(*(w.close(timeout) for w in self._workers))

    @property
    def ready(self) -> bool:
        """Every worker is past its warm-up, at least one is healthy, and not draining."""
        return (not self._draining and all(w.warmed for w in self._workers)
                and any(w.healthy for w in self._workers))

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def failure(self) -> str | None:
        if any(w.healthy or not w.warmed for w in self._workers):
            return None
        return "no healthy device worker: " + "; ".join(
            f"worker {w.index} ({w.device}): {w.failure or 'stopped'}" for w in self._workers)

    @property
    def device(self) -> str:
        return ",".join(w.device for w in self._workers)

    def busy(self) -> tuple[float, bool]:
        return max((w.busy() for w in self._workers), key=lambda b: b[0])

    def watch_batches(self, listener: Callable[[float, bool], None]) -> None:
        steps: dict[int, tuple[float, bool]] = {}
        lock = threading.Lock()

        def relay(index: int, started: float, warming: bool) -> None:
            with lock:  # (from the workers' threads)
                if started:
                    steps[index] = (started, warming)
                else:
                    steps.pop(index, None)
                listener(*min(steps.values(), default=(0.0, False)))

        for w in self._workers:
            w.watch_batches(lambda started, warming, i=w.index: relay(i, started, warming))

    def workers(self) -> list[WorkerStatus]:
        return [WorkerStatus(worker=w.index, device=w.device, healthy=w.healthy, ready=w.ready, load=w.load(),
                             resident_scenes=w.resident()[0], failure=w.failure) for w in self._workers]

    # --- submission and routing ---------------------------------------------------------------
    async def submit(self, job: ClipJob | PrepareJob) -> ClipResult | SceneInfo:
        if self._draining:
            raise Draining(self.retry_after_s)
        loop = asyncio.get_running_loop()
        item = _Pending(job, loop.create_future(), loop, time.monotonic())
        target = self._route(item, bounded=True)
        return await await_answer(item, target.metrics.jobs.labels("expired").inc)

    def _route(self, item: _Pending, *, bounded: bool) -> ThreadExecutor:
        """Queue the job on the worker the rules choose (any thread). Raises QueueFull (bounded
        only), Draining, or NoHealthyWorker."""
        refused: set[int] = set()
        while True:
            target, replica = self._choose(item.job, refused)
            if target is None:
                if self._draining:
                    raise Draining(self.retry_after_s)
                raise NoHealthyWorker(self.retry_after_s)
            self._attach_frames(item.job, target)
            try:
                target.enqueue(item, bounded=bounded)
            except WorkerGone:  # it failed or finished draining since _choose looked at it
                refused.add(target.index)
                continue
            if replica:
                target.metrics.replica_jobs.inc()
            return target

    def _choose(self, job: ClipJob | PrepareJob, refused: set[int]) -> tuple[ThreadExecutor | None, bool]:
        """(worker, whether it is a replication) by the rules of the module docstring."""
        live = [w for w in self._workers if w.index not in refused and w.healthy]
        if not live:
            return None, False
        load = {w.index: w.load() for w in live}
        placement = min(live, key=lambda w: (load[w.index], w.resident()[1], w.index))
        holders = [w for w in live if w.has_scene(job.scene_id)]
        if not holders:
            return placement, False
        best = min(holders, key=lambda w: (load[w.index], w.index))
        if isinstance(job, PrepareJob) or self.replicate_load <= 0:
            return best, False
        others = [w for w in live if w not in holders]
        if not others:
            return best, False
        idle = min(others, key=lambda w: (load[w.index], w.resident()[1], w.index))
        if load[best.index] - load[idle.index] >= self.replicate_load:
            return idle, True
        return best, False

    def _attach_frames(self, job: ClipJob | PrepareJob, target: ThreadExecutor) -> None:
        """Give a job headed for a worker without its scene the scene's host frames, when another
        worker (healthy, or failed: its orphans) has them; otherwise the target's loader is asked.

        Those are the frames of a known scene, so of a stored one when there is a store: the copy
        made from them is checked against the store like one loaded from it (``ClipJob.stored``).
        Without a store, a DELETE that comes while the job waits revokes its caching instead
        (:meth:`ThreadExecutor.drop_scene`)."""
        if job.frames is not None or target.has_scene(job.scene_id):
            return
        frames = None
        for w in self._workers:
            if w is not target:
                frames = w.host_frames(job.scene_id)
                if frames is not None:
                    break
        if frames is None:
            with self._lock:
                orphan = self._orphans.get(job.scene_id)
            frames = None if orphan is None else orphan[0]
        if frames is not None:
            job.frames = frames
            if isinstance(job, ClipJob):  # (an upload's PrepareJob always has its frames)
                job.stored = True

    def _on_fault(self, worker: ThreadExecutor, pending: list[_Pending], reason: str) -> None:
        """Called on the failed worker's thread: keep its scenes' frames, route its jobs again."""
        # take_scenes drops the worker's Scene objects (device arrays) here, on its own thread.
        scenes = worker.take_scenes()
        with self._lock:
            for sid, entry in scenes.items():
                self._orphans.setdefault(sid, entry)
        worker.metrics.jobs.labels("rerouted").inc(len(pending))
        moved: dict[int, int] = {}
        for it in pending:
            try:
                target = self._route(it, bounded=False)
            except ApiError as e:
                answer(it, None, e)
                continue
            moved[target.index] = moved.get(target.index, 0) + 1
        log.warning("worker %d (%s) is unhealthy; its %d unanswered job(s) went to %s", worker.index, worker.device,
                    len(pending), ", ".join(f"worker {k}: {v}" for k, v in sorted(moved.items())) or "no worker")

    # --- queries ------------------------------------------------------------------------------
    def queue_depth(self) -> int:
        return sum(w.queue_depth() for w in self._workers)

    def resident(self) -> tuple[int, int]:
        n = b = 0
        for w in self._workers:
            wn, wb = w.resident()
            n, b = n + wn, b + wb
        return n, b

    def _forget_adopted(self, scene_id: str) -> None:
        if scene_id in self._orphans and any(w.healthy and w.has_scene(scene_id) for w in self._workers):
            with self._lock:
                self._orphans.pop(scene_id, None)

    def has_scene(self, scene_id: str) -> bool:
        """Resident on a healthy worker, or kept from a failed one (served without a new upload)."""
        self._forget_adopted(scene_id)
        return any(w.healthy and w.has_scene(scene_id) for w in self._workers) or scene_id in self._orphans

    def scene_info(self, scene_id: str) -> SceneInfo | None:
        for w in self._workers:
            if w.healthy:
                info = w.scene_info(scene_id)
                if info is not None:
                    self._forget_adopted(scene_id)
                    return info
        with self._lock:
            orphan = self._orphans.get(scene_id)
        return None if orphan is None else orphan[1]

    def drop_scene(self, scene_id: str) -> bool:
        dropped = False
        for w in self._workers:
            dropped = w.drop_scene(scene_id) or dropped
        with self._lock:
            dropped = self._orphans.pop(scene_id, None) is not None or dropped
        return dropped

    def worker(self, index: int) -> ThreadExecutor:
        return self._workers[index]


def parse_fail_worker(spec: str | None) -> dict[int, int]:
    """``"1"`` / ``"1:3"`` / ``"0:2,1:2"`` -> ``{worker: batch}`` (batch 1 when omitted)."""
    out: dict[int, int] = {}
    if not spec:
        return out
    for part in spec.split(","):
        worker, _, batch = part.partition(":")
        out[int(worker)] = int(batch) if batch else 1
    return out

