"""Pipeline worker processes shared by the HTTP processes (``--pipeline-workers P``).

With ``--http-workers N`` alone, every HTTP process runs its own pipeline, so a batch holds only the
requests that one process accepted (batches of ~2 at concurrency 32 with 8 processes), and the
planning of those small batches shares a GIL with the HTTP work. With ``--pipeline-workers P`` the
supervisor also starts P *pipeline worker* processes (:mod:`~puzzles_warp.server.pipeline_worker`),
each owning one device's Warp pipeline, and the N HTTP processes only parse, route and move bytes:

* **Links.** Each pipeline worker listens on a Unix socket in the *exchange* directory (made by the
  supervisor, on ``/dev/shm`` where there is one). Every HTTP process keeps one connection to each
  (:class:`PoolExecutor`) and sends it jobs as length-prefixed JSON frames; answers come back on the
  same connection, in completion order, matched by job id. A link that breaks (its worker died)
  fails the jobs sent on it at once with 503 ``unavailable`` and ``Retry-After`` (a clip is a pure
  function of scene, params and seed, so the retry gives the same clip), and the HTTP process
  connects again when the supervisor's replacement listens.
* **Routing.** A job goes to the ready worker that would answer it soonest (round robin among
  equals; :mod:`~puzzles_warp.server.forecast`): each worker publishes in shared arrays how many
  jobs it holds from all HTTP processes, when its running batch should end and what its batches
  cost, and an HTTP process counts its own jobs still on their way as well. Every HTTP process spreads its jobs over
  all the workers, so a worker batches requests of every HTTP process: what queues while it
  computes one batch is its next batch.
* **Bodies.** A worker encodes each clip as the request asked. It builds a safetensors body in a
  span of its shared memory arena (:mod:`~puzzles_warp.server.arena`, whose descriptor the HTTP
  process received when it linked); the HTTP process copies the span out and gives it back with a
  ``free`` frame. A contact sheet, or a body the arena has no room for, goes to a file in the
  exchange directory instead, which the HTTP process reads back in a thread and unlinks. Frames of
  a one-shot request travel the other way as a file too.
* **Scenes** are shared through the store, as between HTTP processes: an upload is written to the
  store first, then prepared by one worker (so that a scene whose frames the pipeline refuses is
  refused and removed; one whose preparation failed for a passing reason stays stored); any worker
  loads a scene from the store on its first job for it, and drops its resident copy when the file
  is gone (a DELETE).
* **Readiness.** Each worker publishes its state (starting, ready, failed) in a shared array; an
  HTTP process is ready while it has a link to at least one ready worker, and ``/readyz`` lists the
  workers.
"""

from __future__ import annotations

import asyncio
import logging
import mmap
import os
import socket
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from puzzles_warp import _json, codec

from . import forecast
from .arena import receive_arena
from .encoding import ClipEncoding
from .errors import ApiError, Draining, QueueFull
from .executor import ClipJob, ClipResult, Executor, PrepareJob, SceneInfo, WorkerStatus
from .store import SceneStore

log = logging.getLogger("puzzles_warp.server")

STARTING, READY, FAILED, EXITED = 0, 1, 2, 3
"""Pipeline worker states in the shared status array."""
_STATE_NAMES = {STARTING: "starting", READY: "ready", FAILED: "warm-up failed", EXITED: "exited"}
DEVICE_CHARS = 32
"""Bytes of each worker's device name in the shared device array."""

_LEN = struct.Struct("<I")
MAX_FRAME_BYTES = 1 << 24
"""Largest control frame on a link (job and answer documents are a few hundred bytes)."""
RECONNECT_S = 0.1
"""How often a broken or missing link is tried again."""
INFO_TIMEOUT_S = 2.0
"""How long a scene summary waits for each worker to say whether it holds the scene."""
HELLO_TIMEOUT_S = 5.0
"""How long a new link waits for the worker's hello (it is sent as the connection is accepted)."""
INLINE_COPY_BYTES = 8 << 20
"""Arena bodies up to this size are copied out on the event loop (~0.2 ms for a 2.82 MB clip,
less than a thread hop); larger ones (many views of large resolutions: up to hundreds of MB) in a
thread, whose NumPy copy releases the GIL, so the loop serves other requests meanwhile."""
TIE_S = 1e-4
"""Workers whose expected waits are this close count as equal: they take turns."""
ANSWER_GRACE_S = 30.0
"""After a job's deadline, how long an HTTP process still waits for a worker's answer before it
gives up with 503 (a worker answers 504 itself for a job still queued at its deadline; this bounds
the wait on a worker that is alive but stuck)."""


# --- shared state and wire format --------------------------------------------------------------
@dataclass
class PoolHandles:
    """What the supervisor hands every child: where the workers listen and how they are doing.

    Attributes:
        exchange: directory of the workers' sockets and of the body files.
        status: one state per worker (:data:`STARTING` ... :data:`EXITED`), a lock-free shared array.
        devices: each worker's device name (:data:`DEVICE_CHARS` bytes each, NUL-padded).
        load: jobs each worker holds (received and not yet answered, from every HTTP process),
            written by that worker alone; the HTTP processes route by it.
        forecast: when each worker's running batch is expected to end, and its learned batch
            costs (:mod:`~puzzles_warp.server.forecast`), written by that worker alone.
    """

    exchange: str
    status: Any
    devices: Any
    load: Any
    forecast: Any

    @property
    def count(self) -> int:
        return len(self.status)

    def socket_path(self, index: int) -> str:
        return os.path.join(self.exchange, f"pipeline-{index}.sock")

    def device(self, index: int) -> str:
        raw = bytes(self.devices[index * DEVICE_CHARS:(index + 1) * DEVICE_CHARS])
        return raw.split(b"\0", 1)[0].decode("ascii", "replace")

    def set_device(self, index: int, name: str) -> None:
        raw = name.encode("ascii", "replace")[:DEVICE_CHARS].ljust(DEVICE_CHARS, b"\0")
        self.devices[index * DEVICE_CHARS:(index + 1) * DEVICE_CHARS] = raw


def _copy_out(arena: mmap.mmap, off: int, nbytes: int) -> np.ndarray:
    return np.frombuffer(arena, np.uint8, nbytes, off).copy()


def make_handles(ctx, count: int, exchange: str) -> PoolHandles:
    """Shared state for ``count`` workers (``ctx``: the multiprocessing context the children use)."""
    return PoolHandles(exchange=exchange, status=ctx.RawArray("b", count), devices=ctx.RawArray("c", count * DEVICE_CHARS),
                       load=ctx.RawArray("i", count), forecast=forecast.make_shared(ctx, count))


def labels_workers(settings) -> bool:
    """Whether the pipeline workers' per-device metrics carry ``worker`` and ``device`` labels: when
    ``--devices`` lists several devices or is ``all``, as a process with several devices labels its
    workers. Decided from the setting as given, so that the HTTP processes, which never start Warp,
    agree with the workers without resolving ``all``."""
    return settings.devices is not None and (settings.devices == "all" or "," in settings.devices)


def http_metrics(settings, multiprocess: bool):
    """The metrics of an HTTP process of the pipeline-worker layout: the same names and labels as
    the workers' (it records only the request metrics)."""
    from .metrics import Metrics

    return Metrics([] if labels_workers(settings) else None, multiprocess=multiprocess)


class ProtocolError(ConnectionError):
    """The other end of a link sent something that is not a frame of ours (the link is dropped)."""


def pack(doc: dict) -> bytes:
    data = _json.dumps(doc)
    return _LEN.pack(len(data)) + data


async def read_doc(reader: asyncio.StreamReader) -> dict:
    """The next frame of a link. Raises ``asyncio.IncompleteReadError`` at EOF."""
    (n,) = _LEN.unpack(await reader.readexactly(_LEN.size))
    if n > MAX_FRAME_BYTES:
        raise ProtocolError(f"a link frame of {n} bytes")
    return _json.loads(await reader.readexactly(n))


def write_file(path: str, data: bytes | memoryview) -> None:
    """Write a new file (blocking; ``os.write`` releases the GIL during the copy). A failed write
    (ENOSPC) leaves no file behind."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        view = memoryview(data).cast("B")
        while view.nbytes:
            view = view[os.write(fd, view):]
    except BaseException:
        os.close(fd)
        unlink_quietly(path)
        raise
    os.close(fd)


def no_room(e: OSError, what: str, retry_after_s: int) -> ApiError:
    """503 + Retry-After for an exchange directory that is full (a capacity limit, not a fault)."""
    return ApiError(503, f"no room for {what} in the exchange directory ({e.strerror or e}); retry", None,
                    code="unavailable", headers={"Retry-After": str(retry_after_s)})


class MappedFile:
    """A new file of a given size, mapped for writing (``alloc`` for :func:`codec.write_safetensors`):
    the body is built in the page cache directly, one copy, instead of in memory and then copied."""

    def __init__(self, path: str):
        self.path = path
        self._map: mmap.mmap | None = None

    def __call__(self, nbytes: int) -> memoryview:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            if nbytes:
                # Reserve the pages now: a sparse file on a full tmpfs would fault (SIGBUS) on the
                # first write into its map; this raises ENOSPC instead.
                os.posix_fallocate(fd, 0, nbytes)
                self._map = mmap.mmap(fd, nbytes)
        except BaseException:
            os.close(fd)
            unlink_quietly(self.path)
            raise
        os.close(fd)
        return memoryview(self._map) if self._map is not None else memoryview(b"")

    def close(self) -> None:
        if self._map is not None:
            try:
                self._map.close()
            except BufferError:  # a view of it is still alive: the map closes when it is collected
                pass
            self._map = None


def take_file(path: str) -> bytes:
    """Read a file and unlink it (blocking)."""
    try:
        with open(path, "rb", buffering=0) as f:
            return f.readall()
    finally:
        unlink_quietly(path)


def unlink_quietly(path: str) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _connect(path: str) -> tuple[socket.socket, mmap.mmap | None]:
    """A new link to the worker listening at ``path``, past its hello (blocking: run in a thread)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(HELLO_TIMEOUT_S)
        sock.connect(path)
        arena = receive_arena(sock)
    except BaseException:
        sock.close()
        raise
    return sock, arena


def error_doc(job_id: int, e: ApiError) -> dict:
    return {"id": job_id, "ok": False, "status": e.status, "message": e.message, "field": e.field, "code": e.code,
            "headers": e.headers}


def error_of(doc: dict) -> ApiError:
    return ApiError(int(doc["status"]), str(doc["message"]), doc.get("field"), code=doc.get("code"),
                    headers=doc.get("headers") or None)


# --- the HTTP side -----------------------------------------------------------------------------
class _Link:
    """This process's connection to one pipeline worker."""

    def __init__(self, index: int, path: str):
        self.index = index
        self.path = path
        self.writer: asyncio.StreamWriter | None = None
        self.arena: mmap.mmap | None = None
        """The worker's body arena, mapped read-only (None: it sends every body as a file)."""
        self.pending: dict[int, asyncio.Future] = {}
        """Jobs sent on the link and not answered yet (this process's load on the worker)."""
        self.asks: dict[int, asyncio.Future] = {}
        """Questions sent on it (scene summaries): answered like jobs, but no load."""
        self.task: asyncio.Task | None = None

    @property
    def connected(self) -> bool:
        return self.writer is not None and not self.writer.is_closing()


class PoolExecutor(Executor):
    """The executor of an HTTP process whose jobs run in the shared pipeline workers.

    Args:
        handles: the pool's shared state (from the supervisor).
        store: the shared scene store.
        queue_size: jobs this process may have outstanding in all the workers (429 beyond).
        retry_after_s: Retry-After of 429 and 503 answers.
        metrics: the app's metrics (request metrics are recorded here; the workers record the
            queue, batch, compute and encode metrics).
        first_turn: where this process starts taking turns among equally loaded workers (its
            index among the HTTP processes; default its pid), so that the processes spread.
    """

    def __init__(self, handles: PoolHandles, store: SceneStore, *, queue_size: int = 1024, retry_after_s: int = 1,
                 metrics=None, first_turn: int | None = None):
        self.handles = handles
        self.metrics = metrics
        self.store = store
        self.queue_size = int(queue_size)
        self.retry_after_s = int(retry_after_s)
        self.links = [_Link(i, handles.socket_path(i)) for i in range(handles.count)]
        self._next_id = 0
        # Where this process starts among tied workers: HTTP processes that all started at the same
        # worker would send their first jobs of every idle spell to it together (they cannot see
        # each other's jobs in transit), and it would batch them while the others stay idle.
        self._turn = os.getpid() if first_turn is None else int(first_turn)
        self._draining = False
        self._closing = False
        self._prefix = f"{os.getpid()}-"
        self._infos: dict[str, SceneInfo] = {}
        """Summaries of the scenes uploaded through this process (the workers hold the scenes)."""

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        for link in self.links:
            if link.task is None:
                link.task = asyncio.ensure_future(self._maintain(link))
        if self.metrics is not None and self.metrics.per_device:
            self.metrics.add_refresher(self._publish_health)

    def _publish_health(self) -> None:
        """``puzzles_warp_worker_healthy`` of every pipeline worker as this process sees its slot, so
        that a dead worker reads 0 (its own series goes with it) until its replacement runs."""
        for i in range(len(self.links)):
            device = self.handles.device(i)
            if device:  # (named by the worker once it started: the label the worker uses too)
                self.metrics.worker_healthy.labels(str(i), device).set(1.0 if self._state(i) in (STARTING, READY) else 0.0)

    def begin_drain(self) -> None:
        self._draining = True

    async def close(self, timeout: float) -> None:
        self._draining = True
        end = time.monotonic() + max(timeout, 0.0)
        while any(link.pending for link in self.links) and time.monotonic() < end:
            await asyncio.sleep(0.02)
        self._closing = True
        for link in self.links:
            if link.task is not None:
                link.task.cancel()
            if link.writer is not None:
                link.writer.close()
            self._fail_all(link, Draining(self.retry_after_s))

    async def _maintain(self, link: _Link) -> None:
        """Keep the link up: connect, read answers until it breaks, fail what was sent on it, retry."""
        announced = False
        complaint = None
        while not self._closing:
            try:
                sock, arena = await asyncio.to_thread(_connect, link.path)
            except (OSError, ConnectionError) as e:
                # Nobody listening yet (a worker starting or being replaced) is the normal case;
                # anything else is said once, until it changes.
                if not isinstance(e, (FileNotFoundError, ConnectionRefusedError)) and str(e) != complaint:
                    complaint = str(e)
                    log.warning("pipeline worker %d: cannot link (%s: %s); retrying", link.index, type(e).__name__, e)
                await asyncio.sleep(RECONNECT_S)
                continue
            complaint = None
            try:
                reader, writer = await asyncio.open_unix_connection(sock=sock)
            except BaseException:
                sock.close()
                if arena is not None:
                    arena.close()
                raise
            link.writer, link.arena = writer, arena
            if announced:
                log.info("pipeline worker %d: link up again", link.index)
            announced = True
            try:
                while True:
                    doc = await read_doc(reader)
                    fut = link.pending.pop(int(doc["id"]), None) or link.asks.pop(int(doc["id"]), None)
                    span = doc.get("arena")
                    if span is not None:
                        # Copied out before the next answer is read, so the span goes back at once.
                        off, length, nbytes = (int(x) for x in span)
                        if link.arena is None or not 0 <= off < off + nbytes <= min(off + length, len(link.arena)):
                            raise ProtocolError(f"an answer names the span {span} of an arena it did not send")
                        if fut is not None and not fut.done():
                            if nbytes <= INLINE_COPY_BYTES:
                                doc["body"] = link.arena[off:off + nbytes]
                            else:
                                doc["body"] = memoryview(await asyncio.to_thread(_copy_out, link.arena, off, nbytes))
                        writer.write(pack({"op": "free", "span": [off, length]}))
                    if fut is None or fut.done():  # the request went away: drop its body
                        if doc.get("path"):
                            unlink_quietly(doc["path"])
                        continue
                    if doc.get("ok") and doc.get("path"):
                        asyncio.ensure_future(self._deliver(fut, doc))
                    else:
                        fut.set_result(doc)
            except (asyncio.IncompleteReadError, ConnectionError, OSError, ValueError, TypeError) as e:
                if not self._closing:
                    log.warning("pipeline worker %d: link lost (%s); %d job(s) answered 503", link.index,
                                type(e).__name__, len(link.pending))
            finally:
                link.writer = None
                writer.close()
                if link.arena is not None:
                    try:
                        link.arena.close()
                    except BufferError:  # a thread still copies a body out (at shutdown): the map
                        pass             # closes when that copy's view is collected
                    link.arena = None
            self._count_lost(link)
            self._fail_all(link, ApiError(503, f"pipeline worker {link.index} went away; retry", None,
                                          code="unavailable", headers={"Retry-After": str(self.retry_after_s)}))
            await asyncio.sleep(RECONNECT_S)

    @staticmethod
    async def _deliver(fut: asyncio.Future, doc: dict) -> None:
        try:
            doc["body"] = await asyncio.to_thread(take_file, doc["path"])
        except OSError as e:
            if not fut.done():
                fut.set_exception(ApiError(500, f"the clip body could not be read: {e.strerror or e}", code="internal"))
            return
        if not fut.done():
            fut.set_result(doc)

    def _count_lost(self, link: _Link) -> None:
        """``puzzles_warp_jobs_total{outcome="lost"}``: the jobs of a link that broke (its worker died
        with them, and cannot count them itself); each is answered 503 here."""
        lost = sum(not fut.done() for fut in link.pending.values())
        if self.metrics is None or not lost or self._closing:
            return
        if self.metrics.per_device:
            self.metrics.jobs.labels("lost", str(link.index), self.handles.device(link.index)).inc(lost)
        else:
            self.metrics.jobs.labels("lost").inc(lost)

    def _fail_all(self, link: _Link, error: ApiError) -> None:
        pending, link.pending = link.pending, {}
        asks, link.asks = link.asks, {}
        for fut in [*pending.values(), *asks.values()]:
            if not fut.done():
                fut.set_exception(error)

    # --- state --------------------------------------------------------------------------------
    def _state(self, index: int) -> int:
        return int(self.handles.status[index])

    def _usable(self) -> list[_Link]:
        return [link for link in self.links if link.connected and self._state(link.index) == READY]

    @property
    def ready(self) -> bool:
        return not self._draining and bool(self._usable())

    @property
    def draining(self) -> bool:
        return self._draining

    @property
    def failure(self) -> str | None:
        if self.links and all(self._state(i) == FAILED for i in range(len(self.links))):
            return "every pipeline worker failed its warm-up (see the server log)"
        return None

    @property
    def device(self) -> str:
        names = dict.fromkeys(self.handles.device(i) for i in range(len(self.links)))
        return ",".join(n for n in names if n)

    def workers(self) -> list[WorkerStatus]:
        out = []
        for link in self.links:
            state = self._state(link.index)
            out.append(WorkerStatus(worker=link.index, device=self.handles.device(link.index),
                                    healthy=state in (STARTING, READY), ready=state == READY and link.connected,
                                    load=self._load(link), resident_scenes=0,
                                    failure=None if state in (STARTING, READY) else _STATE_NAMES[state]))
        return out

    def queue_depth(self) -> int:
        # The workers report the jobs they hold (their queue-depth gauges); none waits here.
        return 0

    def resident(self) -> tuple[int, int]:
        return 0, 0

    async def residency(self, scene_id: str) -> tuple[bool, int | None]:
        """Asks every linked worker (a worker that does not answer in time counts as not holding it)."""
        answers = await asyncio.gather(*(self._ask(link, {"op": "info", "scene": scene_id})
                                         for link in self.links if link.connected), return_exceptions=True)
        for a in answers:
            if isinstance(a, dict) and a.get("resident"):
                return True, int(a["device_bytes"])
        return False, None

    async def _ask(self, link: _Link, doc: dict) -> dict:
        self._next_id += 1
        job_id = self._next_id
        fut = asyncio.get_running_loop().create_future()
        link.asks[job_id] = fut
        try:
            link.writer.write(pack({"id": job_id, **doc}))
            return await asyncio.wait_for(fut, INFO_TIMEOUT_S)
        finally:
            link.asks.pop(job_id, None)

    residency_is_storage = True

    def has_scene(self, scene_id: str) -> bool:
        # Any worker can serve a stored scene (it loads it on its first job for it).
        return self.store.exists(scene_id)

    def scene_info(self, scene_id: str) -> SceneInfo | None:
        return self._infos.get(scene_id) if self.store.exists(scene_id) else None

    def drop_scene(self, scene_id: str) -> bool:
        # The workers drop their copies when they find the file gone.
        return self._infos.pop(scene_id, None) is not None

    # --- submission ---------------------------------------------------------------------------
    def _load(self, link: _Link) -> int:
        """Jobs the link's worker holds: its shared count covers every HTTP process's jobs it has
        received; this process's outstanding jobs also cover those still on their way to it."""
        return max(self.handles.load[link.index], len(link.pending))

    def _choose(self) -> _Link:
        usable = self._usable()
        if not usable:
            # Workers still warming up (or being replaced) are worth queueing on once linked.
            usable = [link for link in self.links if link.connected and self._state(link.index) == STARTING]
        if not usable:
            raise ApiError(503, "no pipeline worker is available", None, code="unavailable",
                           headers={"Retry-After": str(self.retry_after_s)})
        # Seconds until each worker would answer one more job (:func:`.forecast.expected_wait`).
        now, shared = time.monotonic(), self.handles.forecast
        fixed, per_clip = forecast.mean_costs(shared, [link.index for link in usable])
        score = {link.index: forecast.expected_wait(shared, link.index, self._load(link), now, fixed, per_clip)
                 for link in usable}
        least = min(score.values())
        # (workers within a tenth of a millisecond of each other take turns: idle ones, mostly)
        tied = [link for link in usable if score[link.index] <= least + TIE_S]
        self._turn += 1
        return tied[self._turn % len(tied)]

    async def submit(self, job: ClipJob | PrepareJob) -> ClipResult | SceneInfo:
        if self._draining:
            raise Draining(self.retry_after_s)
        if sum(len(link.pending) for link in self.links) >= self.queue_size:
            raise QueueFull(self.retry_after_s)
        link = self._choose()
        self._next_id += 1
        job_id = self._next_id
        doc: dict[str, Any] = {"id": job_id, "scene": job.scene_id, "deadline": job.deadline, "enqueued": time.monotonic()}
        created = False
        frames_path = None
        refused = False
        try:
            if isinstance(job, PrepareJob):
                # Stored first: the worker loads it from the store, as every worker will.
                if not self.store.exists(job.scene_id):
                    created = await asyncio.to_thread(self._save, job.scene_id, job.frames)
                doc["op"] = "prepare"
            else:
                doc.update(op="clip", params=job.key[1], seed=job.seed, cache=job.cache,
                           enc=(job.encoding or ClipEncoding()).to_wire())
                if job.frames is not None and not (job.cache and self.store.exists(job.scene_id)):
                    frames_path = os.path.join(self.handles.exchange, f"{self._prefix}{job_id}.frames")
                    frames = job.frames
                    # Encoded in the thread too: the frames of a large one-shot take a while.
                    writing = asyncio.ensure_future(asyncio.to_thread(
                        lambda: write_file(frames_path, codec.encode_frames(frames))))
                    try:
                        await asyncio.shield(writing)
                    except asyncio.CancelledError:
                        writing.add_done_callback(lambda _, path=frames_path: unlink_quietly(path))
                        raise
                    except OSError as e:
                        raise no_room(e, "the frames", self.retry_after_s) from None
                    doc["frames"] = frames_path
            if not link.connected:  # it broke while we wrote files
                link = self._choose()
            fut = asyncio.get_running_loop().create_future()
            link.pending[job_id] = fut
            sent = time.monotonic()
            link.writer.write(pack(doc))
            try:
                wait = max(job.deadline - time.monotonic(), 0.0) + ANSWER_GRACE_S
                answer = await asyncio.wait_for(fut, wait)
            except asyncio.CancelledError:
                # The client went away: the worker skips the job if it is still queued.
                if link.connected and job_id in link.pending:
                    link.writer.write(pack({"id": job_id, "op": "cancel"}))
                raise
            except asyncio.TimeoutError:
                raise ApiError(503, f"pipeline worker {link.index} did not answer in time; retry", None,
                               code="unavailable", headers={"Retry-After": str(self.retry_after_s)}) from None
            finally:
                link.pending.pop(job_id, None)
            if not answer.get("ok"):
                error = error_of(answer)
                refused = error.status == 422
                raise error
        finally:
            if frames_path is not None:
                unlink_quietly(frames_path)  # read and removed by the worker, or left by a failure
            if created and refused:
                # An upload whose frames the pipeline refuses is not kept. One whose preparation
                # failed for a passing reason (queued past its deadline, a lost worker, a cancelled
                # request) stays: other HTTP processes may have answered 200 for it on seeing the
                # file, and any worker prepares it on its first clip.
                await asyncio.shield(asyncio.to_thread(self._unsave, job.scene_id))
        if isinstance(job, PrepareJob):
            info = SceneInfo(scene_id=job.scene_id, num_frames=int(answer["num_frames"]), height=int(answer["height"]),
                             width=int(answer["width"]), device_bytes=int(answer["device_bytes"]))
            self._infos[job.scene_id] = info
            while len(self._infos) > 4096:
                self._infos.pop(next(iter(self._infos)))
            return info
        round_trip = time.monotonic() - sent
        queue_s, compute_s, encode_s = float(answer["queue_s"]), float(answer["compute_s"]), float(answer["encode_s"])
        return ClipResult(clip=None, sources=[], queue_wait_s=queue_s, compute_s=compute_s,
                          batch_size=int(answer["batch"]), device=str(answer.get("device", "")),
                          worker=link.index, body=answer["body"], encode_s=encode_s,
                          link_s=max(round_trip - queue_s - compute_s - encode_s, 0.0))

    def _save(self, scene_id: str, frames) -> bool:
        """Store an upload (True when this wrote its file; 507 when it cannot be written)."""
        try:
            return self.store.ensure(scene_id, frames)
        except OSError as e:
            log.error("could not store scene %s: %s", scene_id, e)
            raise ApiError(507, f"could not store the scene: {e.strerror or e}", None, code="insufficient_storage") from None

    def _unsave(self, scene_id: str) -> None:
        try:
            self.store.delete(scene_id)
        except OSError as e:  # (the refusal is the answer; the file stays behind)
            log.error("could not remove refused scene %s from the store: %s", scene_id, e)


