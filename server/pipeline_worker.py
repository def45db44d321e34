"""One pipeline worker process of ``--pipeline-workers`` (see :mod:`~puzzles_warp.server.pool`).

It owns one device's :class:`~puzzles_warp.server.executor.ThreadExecutor` (batching, deadlines,
the resident scene LRU, device-fault handling: all as in one serving process) and serves jobs from
the HTTP processes over a Unix socket: one connection per HTTP process, length-prefixed JSON frames
both ways. It encodes each clip as its request asked, builds the body in a span of its shared body
arena (:mod:`~puzzles_warp.server.arena`; a file of the exchange directory when the arena has no
room, and for contact sheets) and answers with where the body is: the worker thread writes a
clip's answer to its link itself, the moment the clip is made (:mod:`~puzzles_warp.server.worker_links`);
preparations, clips with frames and contact sheets are served on the event loop. It ignores SIGINT (a terminal's Ctrl+C reaches the whole
process group, and the HTTP processes still draining need it); SIGTERM, which the supervisor sends
once every HTTP process has exited, or the loss of the supervisor, stops it after its queue.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import functools
import itertools
import logging
import os
import signal
import socket
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from puzzles_warp import ClipParams, codec
from puzzles_warp.errors import InputError
from puzzles_warp.types import MAX_SIDE

from . import heap
from .arena import BodyArena, send_no_arena
from .placement import BodyPlacement
from .encoding import ClipEncoding, encode_body, encode_on_worker
from .errors import ApiError, SceneNotFound, StoreUnavailable, from_input_error
from .executor import ClipJob, PrepareJob, ThreadExecutor, direct_pending
from .forecast import Forecast
from .pool import (EXITED, FAILED, READY, MappedFile, PoolHandles, ProtocolError, error_doc, labels_workers, no_room,
                   take_file, unlink_quietly, write_file)
from .settings import Settings
from .worker_links import Link

log = logging.getLogger("puzzles_warp.server")

METRICS_REFRESH_S = 0.5
UNCLAIMED_S = 10.0
"""A body not picked up by its job this long after it was written is removed (its job was cancelled)."""
ARENA_FULL_WARN_S = 60.0
"""At most one warning this often that the arena had no room (bodies then go to files)."""
ACCEPT_RETRY_S = 1.0
"""How long the worker stops accepting links after an accept failed for want of descriptors."""
_PARAMS_CACHE = 1024
"""Distinct params documents whose parsed ClipParams are kept (trainers send a handful)."""


def pipeline_main(settings: Settings, index: int, handles: PoolHandles, conn: Connection, clock=None) -> None:
    """Entry point of the spawned process (``index``: its place in the pool; ``clock``: the
    supervisor's :class:`~puzzles_warp.server.stall.BatchClock` of its slot)."""
    from puzzles_warp import kernels

    from .procname import name_process
    from .run import configure_logging

    name_process(f"pipe-{index}")
    configure_logging(settings)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(settings.switch_interval_ms / 1000.0)
    kernels.set_cpu_threads(settings.resolved_cpu_threads())
    try:  # (the supervisor marked the slot STARTING before it spawned this process)
        worker = PipelineWorker(settings, index, handles, conn)
        if clock is not None:
            from .stall import watch_stalls

            watch_stalls(worker.executor, settings, clock)
        code = _run(worker.serve())
    finally:
        handles.status[index] = EXITED
    sys.exit(code)


def _run(coro):
    """``asyncio.run`` on uvloop where it is installed, as uvicorn runs the HTTP processes: the
    link loop shares this process's GIL with the planning thread (py-spy, dev box: the default
    loop's selector and callbacks were ~9 % of a pipeline worker's CPU)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


class PipelineWorker:
    def __init__(self, settings: Settings, index: int, handles: PoolHandles, conn: Connection):
        from .app import multiprocess_metrics
        from .metrics import Metrics
        from .store import SceneStore

        self.settings = settings
        self.index = index
        self.handles = handles
        self.conn = conn
        self.store = SceneStore(settings.store, clean=False)
        devices = settings.resolved_devices()
        if labels_workers(settings):  # labelled by pipeline worker (index) and its device
            names = [str(devices[i % len(devices)]) for i in range(handles.count)]
            self.metrics = Metrics(names, multiprocess=multiprocess_metrics(settings))
            recorder = self.metrics.for_worker(index)
        else:
            self.metrics = recorder = Metrics(multiprocess=multiprocess_metrics(settings))
        self.executor = ThreadExecutor(
            devices[index % len(devices)], metrics=recorder, loader=self._load, still_stored=self.store.exists,
            is_stored=self.store.exists,
            queue_size=settings.queue_size, max_batch=settings.max_batch, max_batch_pixels=settings.max_batch_pixels,
            batch_window_s=settings.batch_window_ms / 1000.0,
            cache_bytes=settings.cache_bytes, retry_after_s=settings.retry_after_s, warm=settings.warmup,
            delay_s=settings.worker_delay_ms / 1000.0, pinned_idle_bytes=settings.pinned_idle_bytes, index=index,
            finish_clip=encode_on_worker(self.metrics.encode, write=self._write_body), drop_result=self._drop_body,
            forecast=Forecast(handles.forecast, index), place_clip=self._place_clip, release_clip=self._release_clip)
        self.metrics.bind_executor(self.executor.queue_depth, self.executor.resident, lambda: self.executor.ready)
        if self.metrics.per_device:
            self.metrics.bind_worker(index, self.executor.queue_depth, self.executor.resident,
                                     lambda: self.executor.healthy)
        self._params: dict[str, ClipParams] = {}
        self._unclaimed: dict[str | tuple, float] = {}
        """Body files written on the worker thread that no job has picked up yet, and arena spans of
        links this worker dropped (path or span: when); removed after :data:`UNCLAIMED_S`."""
        self.arena: BodyArena | None = None
        if settings.body_arena_mb:
            try:
                self.arena = BodyArena(settings.body_arena_mb << 20)
            except (OSError, AttributeError) as e:  # (no memfd on this platform)
                log.warning("pipeline worker %d: no body arena (%s); bodies go through files", index, e)
        self._arena_full_warned = -ARENA_FULL_WARN_S
        if self.arena is not None:
            self.metrics.bind_arena(lambda: self.arena.used)
        self.placement: BodyPlacement | None = None
        """Bodies' spans reserved before their images leave the device (``--body-placement``);
        made once the executor has its device (and the arena is page-locked for a CUDA one)."""
        self._placement_tried = not (self.arena is not None and settings.body_placement)
        self._copier = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="puzzles-warp-copy")
        self._bodies = itertools.count(1)  # next() is atomic: the worker thread and the loop both name files
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._links: set[Link] = set()
        self._expiry: asyncio.TimerHandle | None = None
        self._expiry_at: float | None = None
        """When :meth:`_expire_due` next runs (the earliest deadline of a queued job, or later)."""
        self._holding = 0
        self._holding_lock = threading.Lock()
        handles.load[index] = 0  # (a dead predecessor in this slot may have left a count)
        self.exit_code = 0

    def _load(self, scene_id: str):
        # Stored scenes passed the limits at upload (see Service.load_stored).
        try:
            return self.store.load(scene_id, max_frames=1 << 20, max_pixels=MAX_SIDE * MAX_SIDE)
        except OSError as e:
            log.error("pipeline worker %d: could not read stored scene %s: %s", self.index, scene_id, e)
            raise StoreUnavailable(e, self.settings.retry_after_s) from None

    async def serve(self) -> int:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        loop.add_signal_handler(signal.SIGTERM, self._stop.set)
        threading.Thread(target=self._watch_supervisor, args=(loop,), name="puzzles-warp-watch", daemon=True).start()
        try:
            self.executor.start()
        except Exception as e:
            log.error("pipeline worker %d cannot use its device: %s", self.index, e)
            return 3
        self.handles.set_device(self.index, self.executor.device)
        # Page-locking the arena pins its pages (tens of ms for 256 MiB): here, not in a batch, and
        # before the links open (no clip job can reach the worker thread meanwhile).
        await asyncio.to_thread(self._setup_placement)
        self._remove_leftovers()
        path = self.handles.socket_path(self.index)
        unlink_quietly(path)  # a dead predecessor's socket
        listener = self.listen(path)
        self.conn.send(("started", None))
        reporter = asyncio.ensure_future(self._report())
        await self._stop.wait()
        log.info("pipeline worker %d: stopping after its queue", self.index)
        self.stop_listening(listener)
        reporter.cancel()
        await self.executor.close(self.settings.drain_timeout_s)
        await asyncio.to_thread(self._copier.shutdown, wait=True)
        # (the arena stays mapped until the process exits: HTTP processes may still copy from it)
        unlink_quietly(path)
        self.metrics.refresh()
        return self.exit_code

    def _watch_supervisor(self, loop: asyncio.AbstractEventLoop) -> None:
        try:
            while True:
                self.conn.recv()  # returns only at EOF: the supervisor is gone
        except (EOFError, OSError):
            pass
        log.error("pipeline worker %d: the supervisor is gone; stopping", self.index)
        loop.call_soon_threadsafe(self._stop.set)

    def _remove_leftovers(self) -> None:
        """Bodies a predecessor in this slot wrote and nobody claimed (it died meanwhile)."""
        for leftover in Path(self.handles.exchange).glob(f"w{self.index}-*"):
            unlink_quietly(str(leftover))

    async def _report(self) -> None:
        """Publish the warm-up's outcome, then keep the shared gauges fresh; exit (to be restarted)
        if the worker stops working after a good warm-up."""
        told = False
        while True:
            ex = self.executor
            if not told and (ex.ready or ex.failure):
                told = True
                if ex.ready and self.settings.gc_freeze:
                    log.info("pipeline worker %d: froze %d objects of its heap", self.index, heap.freeze())
                self.handles.status[self.index] = READY if ex.ready else FAILED
                try:
                    self.conn.send(("ready", None) if ex.ready else ("failed", ex.failure))
                except OSError:
                    pass
            elif told and self.handles.status[self.index] == READY and not ex.healthy and not ex.draining:
                log.error("pipeline worker %d: its worker stopped (%s); exiting to be restarted", self.index,
                          ex.failure or "thread gone")
                self.handles.status[self.index] = FAILED
                self.exit_code = 1
                self._stop.set()
            self._sweep()
            if self.metrics.multiprocess:
                try:
                    self.metrics.refresh()
                except Exception:  # a metric must never take the worker down
                    log.exception("refreshing the shared metrics failed")
            await asyncio.sleep(0.02 if not told else METRICS_REFRESH_S)

    def _sweep(self) -> None:
        """A backstop: remove body files nobody claimed (a job whose result was dropped has its body
        removed at once, :meth:`_drop_body`), and free the spans of links this worker dropped."""
        old = time.monotonic() - UNCLAIMED_S
        for where, made in list(self._unclaimed.items()):
            if made < old:
                self._unclaimed.pop(where, None)
                try:
                    self._discard(where)
                except ValueError:  # a span already back: never worth stopping the reports for
                    log.exception("pipeline worker %d: sweeping %s", self.index, where)

    def _setup_placement(self) -> None:
        """Make :attr:`placement` (once; the executor must have started)."""
        if self._placement_tried:
            return
        self._placement_tried = True
        device = self.executor.aug.device
        if not device.is_cuda or self.arena.register_cuda(device.context):
            self.placement = BodyPlacement(self.arena, self.metrics.bodies_placed)
        else:
            log.warning("pipeline worker %d: the body arena is not page-locked; images are staged and copied",
                        self.index)

    def _place_clip(self, job, shape: tuple[int, int, int]):
        """The executor's ``place_clip`` (worker thread): a body span for the clip's images (the
        placement is made here for a worker whose executor was started without :meth:`serve`)."""
        if not self._placement_tried:
            self._setup_placement()
        return self.placement.reserve(job, shape) if self.placement is not None else None

    def _release_clip(self, job) -> None:
        if self.placement is not None:
            self.placement.release(job)

    def _drop_body(self, result) -> None:
        """The executor's ``drop_result``: a finished clip whose job was cancelled meanwhile."""
        if result.body_span is not None:
            self._free_span(result)
        elif result.body_path is not None:
            self._unclaimed.pop(result.body_path, None)
            unlink_quietly(result.body_path)
            result.body_path = None

    def _discard(self, where: str | tuple) -> None:
        """Remove a body nobody will read: unlink its file or free its span."""
        if isinstance(where, tuple):
            self.arena.free(where[0], where[1])
        else:
            unlink_quietly(where)

    # --- the links of the HTTP processes -------------------------------------------------------
    def listen(self, path: str) -> socket.socket:
        """Accept links at ``path`` on the running event loop (each served by :meth:`_readable`)."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(path)
            listener.listen(64)
            listener.setblocking(False)
            loop.add_reader(listener.fileno(), self._accept, listener)
        except BaseException:
            listener.close()
            raise
        return listener

    def stop_listening(self, listener: socket.socket) -> None:
        """Accept no more links (those open stay: HTTP processes still draining read their answers)."""
        self._loop.remove_reader(listener.fileno())
        listener.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                sock, _ = listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # EMFILE, ENFILE, ENOBUFS: the HTTP process retries
                log.error("pipeline worker %d: cannot accept a link (%s); accepting again in %.0f s", self.index, e,
                          ACCEPT_RETRY_S)
                # (the listener stays readable while the connection waits: without a pause, this
                # callback would run again at once, for ever)
                self._loop.remove_reader(listener.fileno())
                self._loop.call_later(ACCEPT_RETRY_S, self._accept_again, listener)
                return
            try:
                self._hello(sock)
            except OSError:
                sock.close()
                continue
            link = Link(sock, self._loop)
            self._links.add(link)
            self._loop.add_reader(link.fd, self._readable, link)

    def _accept_again(self, listener: socket.socket) -> None:
        if listener.fileno() >= 0:  # (not closed by stop_listening meanwhile)
            self._loop.add_reader(listener.fileno(), self._accept, listener)

    def _hello(self, sock: socket.socket) -> None:
        """The link's first bytes: the arena's size, with its descriptor (see :mod:`.arena`)."""
        if self.arena is not None:
            self.arena.send(sock)
        else:
            send_no_arena(sock)

    def _readable(self, link: Link) -> None:
        try:
            for doc in link.receive():
                self._dispatch(link, doc)
        except (EOFError, ConnectionResetError, BrokenPipeError):
            self._drop_link(link, peer_closed=True)  # the HTTP process closed its link (or died)
        except (ProtocolError, OSError, ValueError, KeyError, TypeError, IndexError) as e:
            log.error("pipeline worker %d: dropping a link that sent a bad frame (%s: %s)", self.index,
                      type(e).__name__, e)
            self._drop_link(link, peer_closed=False)
        except Exception:  # never leave a link half-served: its HTTP process relinks
            log.exception("pipeline worker %d: serving a link failed; dropping it", self.index)
            self._drop_link(link, peer_closed=False)

    def _dispatch(self, link: Link, doc: dict) -> None:
        op = doc.get("op")
        if op == "free":  # the HTTP process copied a body out of the arena
            span = (int(doc["span"][0]), int(doc["span"][1]))
            if link.take_span(span):
                self.arena.free(*span)
            return
        job_id = int(doc["id"])
        if op == "cancel":  # its request went away: skip it if still queued
            self._cancel(link, job_id)
            return
        if op == "info":  # a scene summary: is it resident here?
            info = self.executor.scene_info(str(doc["scene"]))
            link.send({"id": job_id, "ok": True, "resident": info is not None,
                       "device_bytes": None if info is None else info.device_bytes})
            return
        if op == "clip" and not doc.get("frames"):
            try:
                encoding = ClipEncoding.from_wire(doc["enc"])
            except (KeyError, TypeError, ValueError) as e:  # one bad job, not a bad link
                _refuse_unreadable(link, job_id, e)
                return
            if encoding.kind != "png":
                self._queue_clip(link, job_id, doc, encoding)
                return
        # Preparations, clips with frames and contact sheets: served on this loop.
        task = asyncio.ensure_future(self._job(doc, link))
        link.tasks[job_id] = task
        self._held(+1)
        task.add_done_callback(lambda _, job_id=job_id: (link.tasks.pop(job_id, None), self._held(-1)))

    def _queue_clip(self, link: Link, job_id: int, doc: dict, encoding: ClipEncoding) -> None:
        """A clip of a resident or stored scene: queued for the worker thread, which answers it on
        the link itself (:meth:`_reply`)."""
        try:
            text = doc["params"]  # (the HTTP process's job.key[1]: the canonical dump)
            job = ClipJob(str(doc["scene"]), self._clip_params(text), int(doc["seed"]), float(doc["deadline"]),
                          cache=bool(doc["cache"]), encoding=encoding, params_json=text)
        except (KeyError, TypeError, ValueError) as e:  # (pydantic's ValidationError is a ValueError)
            _refuse_unreadable(link, job_id, e)
            return
        item = direct_pending(job, functools.partial(self._reply, link, job_id))
        link.add_job(job_id, item)  # before it is queued: the worker thread may answer it at once
        self._held(+1)
        try:
            self.executor.offer(item)
        except ApiError as e:
            link.pop_job(job_id)
            self._held(-1)
            link.send(error_doc(job_id, e))
            return
        if self._expiry_at is None or job.deadline < self._expiry_at:
            self._expire_at(job.deadline)

    def _cancel(self, link: Link, job_id: int) -> None:
        task = link.tasks.get(job_id)
        if task is not None:
            task.cancel()
            return
        item = link.pop_job(job_id)
        if item is not None:  # queued: the worker skips it; in a batch: its result is dropped (_reply)
            item.future.cancel()
            self._held(-1)

    def _drop_link(self, link: Link, peer_closed: bool) -> None:
        self._links.discard(link)
        self._loop.remove_reader(link.fd)
        jobs, spans = link.close()
        for item in jobs:
            item.future.cancel()
            self._held(-1)
        for task in list(link.tasks.values()):
            task.cancel()
        if peer_closed:  # its reads are over (it copies a body out before it reads the next answer)
            for span in spans:
                self.arena.free(*span)
        else:  # it may still read the answers it has: free their spans later
            now = time.monotonic()
            for span in spans:
                self._unclaimed[span] = now

    def _expire_at(self, deadline: float) -> None:
        """Look for queued jobs past their deadline at ``deadline`` (event loop; one timer for all
        the links' jobs, moved only when a job with an earlier deadline comes)."""
        if self._expiry is not None:
            self._expiry.cancel()
        self._expiry_at = deadline
        self._expiry = self._loop.call_later(max(deadline - time.monotonic(), 0.0), self._expire_due)

    def _expire_due(self) -> None:
        self._expiry = self._expiry_at = None
        now = time.monotonic()
        soonest = None
        for link in list(self._links):
            late, next_at = link.due(now)
            for item in late:
                self.executor.expire(item)  # (answered through _reply if still queued)
            if next_at is not None and (soonest is None or next_at < soonest):
                soonest = next_at
        if soonest is not None:
            self._expire_at(soonest)

    def _reply(self, link: Link, job_id: int, value, error: BaseException | None) -> None:
        """The answer to a clip job queued by :meth:`_queue_clip` (on the thread that has it)."""
        if link.pop_job(job_id) is None:  # cancelled, or its link dropped: nobody reads this answer
            if error is None and value is not None:
                self._drop_body(value)
            return
        self._held(-1)
        if error is not None:
            if not isinstance(error, ApiError):
                error = ApiError(500, f"the pipeline worker failed: {type(error).__name__}", code="internal")
            link.send(error_doc(job_id, error))
        elif value.copy_done is not None:  # answered by the copy thread once the images are in place
            value.copy_done.add_done_callback(lambda done: self._answer_copied(link, job_id, value, done))
        else:
            self._answer(link, job_id, value)

    def _answer_copied(self, link: Link, job_id: int, result, done) -> None:
        if done.cancelled() or done.exception() is not None:
            log.error("pipeline worker %d: copying a body failed: %r", self.index,
                      None if done.cancelled() else done.exception())
            self._free_span(result)
            link.send(error_doc(job_id, ApiError(500, "the pipeline worker failed to copy the body", code="internal")))
            return
        result.copy_done = None
        self._answer(link, job_id, result)

    def _answer(self, link: Link, job_id: int, result) -> None:
        """Send a made clip's answer: where its body is (any thread)."""
        answer = {"id": job_id, "ok": True, "queue_s": result.queue_wait_s, "compute_s": result.compute_s,
                  "encode_s": result.encode_s, "batch": result.batch_size, "device": result.device}
        span, path = result.body_span, result.body_path
        if span is not None:
            answer["arena"] = list(span)
            if not link.send(answer, span[:2]):
                self.arena.free(*span[:2])
        else:
            self._unclaimed.pop(path, None)
            answer["path"] = path
            if not link.send(answer):
                unlink_quietly(path)

    def _held(self, change: int) -> None:
        """Count a job received (+1) or answered or dropped (-1) in the shared load the HTTP processes
        route by (the loop, the worker thread and the copy thread all count)."""
        with self._holding_lock:
            self._holding += change
            self.handles.load[self.index] = self._holding

    def _clip_params(self, text: str) -> ClipParams:
        params = self._params.get(text)
        if params is None:
            params = ClipParams.model_validate_json(text)
            if len(self._params) >= _PARAMS_CACHE:
                self._params.clear()
            self._params[text] = params
        return params

    async def _job(self, doc: dict, link: Link) -> None:
        """A job served on the event loop: a preparation, a clip with its frames, a contact sheet."""
        job_id = int(doc["id"])
        try:
            scene_id, deadline = str(doc["scene"]), float(doc["deadline"])
            if doc["op"] == "prepare":
                frames = await asyncio.to_thread(self._load, scene_id)
                if frames is None:
                    raise SceneNotFound(scene_id)
                info = await self.executor.submit(PrepareJob(scene_id, frames, deadline))
                link.send({"id": job_id, "ok": True, "num_frames": info.num_frames, "height": info.height,
                           "width": info.width, "device_bytes": info.device_bytes})
                return
            frames = None
            if doc.get("frames"):
                frames = await asyncio.to_thread(self._frames_file, doc["frames"])
            text = doc["params"]  # (the HTTP process's job.key[1]: the canonical dump)
            job = ClipJob(scene_id, self._clip_params(text), int(doc["seed"]), deadline, frames=frames,
                          cache=bool(doc["cache"]), encoding=ClipEncoding.from_wire(doc["enc"]), params_json=text)
            result = await self.executor.submit(job)
            if result.copy_done is not None:
                await self._copied(result)
            if job.encoding.kind == "png":  # a contact sheet: encoded here, off the worker thread
                result.clip.meta["scene_id"] = scene_id
                path = self._body_path("png")
                self._unclaimed[path] = time.monotonic()  # swept if this job is cancelled
                t0 = time.perf_counter()
                try:
                    await asyncio.to_thread(self._encode_to, result, job.encoding, path)
                except OSError as e:
                    raise no_room(e, "the contact sheet", self.settings.retry_after_s) from None
                result.encode_s = time.perf_counter() - t0
                result.body_path = path
                self.metrics.encode.observe(result.encode_s)
        except ApiError as e:
            link.send(error_doc(job_id, e))
            return
        except InputError as e:
            link.send(error_doc(job_id, from_input_error(e)))
            return
        except Exception as e:
            log.exception("pipeline worker %d: job %s failed", self.index, doc.get("op"))
            link.send(error_doc(job_id, ApiError(500, f"the pipeline worker failed: {type(e).__name__}", code="internal")))
            return
        self._answer(link, job_id, result)

    async def _copied(self, result) -> None:
        """Wait for the copy thread to fill a body's arrays (:meth:`_write_span`). If that fails, or
        the job goes away meanwhile, the span is freed once the copy has stopped writing to it."""
        try:
            await asyncio.wrap_future(result.copy_done)
        except BaseException:
            self._free_span(result)
            raise
        result.copy_done = None

    def _free_span(self, result) -> None:
        """Give a result's body span back: at once, or once its copy thread stopped writing to it."""
        span, result.body_span = result.body_span, None
        if span is None:
            return
        if result.copy_done is not None:
            result.copy_done.add_done_callback(lambda _: self.arena.free(*span[:2]))
        else:
            self.arena.free(*span[:2])

    @staticmethod
    def _frames_file(path: str):
        return codec.decode_frames(take_file(path), max_frames=1 << 20, max_pixels=MAX_SIDE * MAX_SIDE)

    def _body_path(self, suffix: str) -> str:
        return os.path.join(self.handles.exchange, f"w{self.index}-{os.getpid()}-{next(self._bodies)}.{suffix}")

    def _write_body(self, job, result, enc: ClipEncoding) -> None:
        """Where the worker thread puts a safetensors body: a span of the arena
        (``result.body_span``), else a new file of the exchange directory (``result.body_path``),
        built in place either way (see :func:`encode_on_worker` for why this thread). A body whose
        images were placed in a reserved span (:mod:`.placement`) is finished there."""
        res = self.placement.take(job) if self.placement is not None else None
        try:
            if res is not None and self._write_placed(result, enc, res):
                res = None  # (the body's span now)
                return
            # The clip's arrays may be views of the reservation: it is freed once they are copied.
            if self.arena is not None and self._write_span(result, enc, defer=res is None):
                return
            path = self._body_path("body")
            try:
                self._encode_to(result, enc, path)
            except OSError as e:  # ENOSPC: the exchange directory (tmpfs) is full
                raise no_room(e, "the clip body", self.settings.retry_after_s) from None
            self._unclaimed[path] = time.monotonic()
            result.body_path = path
        finally:
            if res is not None:
                self.arena.free(res.offset, res.length)

    def _write_span(self, result, enc: ClipEncoding, defer: bool = True) -> bool:
        """Build the body in a span of the arena; False (nothing kept) when no free span fits.
        ``defer``: the copy thread may copy the images (``--body-copy-thread``)."""
        taken: list[tuple[int, int]] = []

        def alloc(nbytes: int) -> memoryview:
            span = self.arena.alloc(nbytes)
            if span is None:
                raise _NoRoom
            taken.append(span)
            return self.arena.view(span[0], nbytes)

        def copy(pairs: list) -> None:
            result.copy_done = self._copier.submit(_copy_arrays, pairs)

        try:
            # (With the copy thread, a body's 2.8 MB of images are not in encode_s.)
            body = encode_body(result.clip, result.sources, enc, alloc=alloc,
                               copy=copy if defer and self.settings.body_copy_thread else None)
        except _NoRoom:
            now = time.monotonic()
            if now - self._arena_full_warned >= ARENA_FULL_WARN_S:
                self._arena_full_warned = now
                log.warning("pipeline worker %d: the body arena (%d MiB, %d MiB in use) has no room for a body;"
                            " it goes through a file (raise --body-arena-mb)", self.index, self.arena.size >> 20,
                            self.arena.used >> 20)
            self.metrics.body_files.inc()
            return False
        except BaseException:
            for span in taken:
                self.arena.free(*span)
            raise
        nbytes = body.nbytes
        body.release()
        (span,) = taken
        # Claimed by its job (_job) or, when that was cancelled meanwhile, freed by _drop_body.
        result.body_span = (span[0], span[1], nbytes)
        self.metrics.arena_bodies.inc()
        return True

    def _write_placed(self, result, enc: ClipEncoding, res) -> bool:
        """Finish a body whose images were placed in its reservation: header and small tensors
        (False: the header does not fit the room in front of the images; nothing written)."""
        def alloc(nbytes: int) -> memoryview:
            if nbytes > res.length:
                raise ValueError(f"a clip body of {nbytes} bytes in a reservation of {res.length}")
            return self.arena.view(res.offset, nbytes)

        body = encode_body(result.clip, result.sources, enc, alloc=alloc, data_at=res.data_at)
        if body is None:
            # What its header needs, for the next clips of its size (encoding it again costs less
            # than a miss a clip).
            self.placement.finished(res, codec.clip_header_length(
                result.clip, depth_dtype=enc.depth_dtype, include_valid=enc.include_valid,
                include_pts3d=enc.include_pts3d), placed=False)
            return False
        try:
            self.placement.finished(res, len(bytes(body[8:res.data_at]).rstrip(b" ")), placed=True)
            nbytes = body.nbytes
        finally:
            body.release()
        result.body_span = (res.offset, res.length, nbytes)
        self.metrics.arena_bodies.inc()
        return True

    @staticmethod
    def _encode_to(result, enc: ClipEncoding, path: str) -> None:
        target = MappedFile(path)
        try:
            body = encode_body(result.clip, result.sources, enc, alloc=target)
            if enc.kind == "png":  # not built in place
                write_file(path, body)
            else:
                body.release()
        except BaseException:
            unlink_quietly(path)
            raise
        finally:
            target.close()


def _refuse_unreadable(link: Link, job_id: int, e: Exception) -> None:
    """Answer 400 a job whose fields the worker cannot read (the link itself stays)."""
    link.send(error_doc(job_id, ApiError(400, f"a job the pipeline worker cannot read: {e!r}", code="malformed")))


def _copy_arrays(pairs: list) -> None:
    """The copy thread's work: a body's large arrays into their places (NumPy copies without the
    GIL, so the worker thread plans its next batch meanwhile)."""
    for dst, src in pairs:
        np.copyto(dst, src, casting="unsafe")


class _NoRoom(Exception):
    """The arena has no free span for a body."""
