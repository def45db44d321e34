"""One pipeline worker process of ``--pipeline-workers`` (see :mod:`~puzzles_warp.server.pool`).

It owns one device's :class:`~puzzles_warp.server.executor.ThreadExecutor` (batching, deadlines,
the resident scene LRU, device-fault handling: all as in one serving process) and serves jobs from
the HTTP processes over a Unix socket: one connection per HTTP process, length-prefixed JSON frames
both ways. It encodes each clip as its request asked, writes the body to a file in the exchange
directory and answers with the file's path. It ignores SIGINT (a terminal's Ctrl+C reaches the whole
process group, and the HTTP processes still draining need it); SIGTERM, which the supervisor sends
once every HTTP process has exited, or the loss of the supervisor, stops it after its queue.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

from puzzles_warp import ClipParams, codec
from puzzles_warp.errors import InputError
from puzzles_warp.types import MAX_SIDE

from .encoding import ClipEncoding, encode_body, encode_on_worker
from .errors import ApiError, SceneNotFound, from_input_error
from .pool import (EXITED, FAILED, READY, MappedFile, PoolHandles, error_doc, no_room, pack, read_doc,
                   take_file, unlink_quietly, write_file)
from .settings import Settings

log = logging.getLogger("puzzles_warp.server")

METRICS_REFRESH_S = 0.5
UNCLAIMED_S = 10.0
"""A body not picked up by its job this long after it was written is removed (its job was cancelled)."""
_PARAMS_CACHE = 1024
"""Distinct params documents whose parsed ClipParams are kept (trainers send a handful)."""


def pipeline_main(settings: Settings, index: int, handles: PoolHandles, conn: Connection) -> None:
    """Entry point of the spawned process (``index``: its place in the pool)."""
    from puzzles_warp import kernels

    from .run import configure_logging

    configure_logging(settings)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(settings.switch_interval_ms / 1000.0)
    kernels.set_cpu_threads(settings.resolved_cpu_threads())
    try:  # (the supervisor marked the slot STARTING before it spawned this process)
        code = asyncio.run(PipelineWorker(settings, index, handles, conn).serve())
    finally:
        handles.status[index] = EXITED
    sys.exit(code)


class PipelineWorker:
    def __init__(self, settings: Settings, index: int, handles: PoolHandles, conn: Connection):
        from .app import multiprocess_metrics
        from .executor import ThreadExecutor
        from .metrics import Metrics
        from .store import SceneStore

        self.settings = settings
        self.index = index
        self.handles = handles
        self.conn = conn
        self.store = SceneStore(settings.store, clean=False)
        devices = settings.resolved_devices()
        self.metrics = Metrics(multiprocess=multiprocess_metrics(settings))
        self.executor = ThreadExecutor(
            devices[index % len(devices)], metrics=self.metrics, loader=self._load, still_stored=self.store.exists,
            queue_size=settings.queue_size, max_batch=settings.max_batch, batch_window_s=settings.batch_window_ms / 1000.0,
            cache_bytes=settings.cache_bytes, retry_after_s=settings.retry_after_s, warm=settings.warmup,
            delay_s=settings.worker_delay_ms / 1000.0, pinned_idle_bytes=settings.pinned_idle_bytes, index=index,
            finish_clip=encode_on_worker(self.metrics.encode, write=self._write_body))
        self.metrics.bind_executor(self.executor.queue_depth, self.executor.resident, lambda: self.executor.ready)
        self._params: dict[str, ClipParams] = {}
        self._unclaimed: dict[str, float] = {}
        """Bodies written on the worker thread that no job has picked up yet (path: when)."""
        self._bodies = itertools.count(1)  # next() is atomic: the worker thread and the loop both name files
        self._stop: asyncio.Event | None = None
        self.exit_code = 0

    def _load(self, scene_id: str):
        # Stored scenes passed the limits at upload (see Service.load_stored).
        return self.store.load(scene_id, max_frames=1 << 20, max_pixels=MAX_SIDE * MAX_SIDE)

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
        self._remove_leftovers()
        path = self.handles.socket_path(self.index)
        unlink_quietly(path)  # a dead predecessor's socket
        server = await asyncio.start_unix_server(self._connection, path)
        self.conn.send(("started", None))
        reporter = asyncio.ensure_future(self._report())
        await self._stop.wait()
        log.info("pipeline worker %d: stopping after its queue", self.index)
        server.close()
        reporter.cancel()
        await self.executor.close(self.settings.drain_timeout_s)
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
        """Remove bodies whose request went away while its clip was made (the job was cancelled after
        the worker thread wrote the file, so nobody claims it)."""
        old = time.monotonic() - UNCLAIMED_S
        for path, made in list(self._unclaimed.items()):
            if made < old:
                self._unclaimed.pop(path, None)
                unlink_quietly(path)

    # --- one HTTP process's link ----------------------------------------------------------------
    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        tasks: dict[int, asyncio.Task] = {}
        try:
            while True:
                doc = await read_doc(reader)
                job_id = int(doc["id"])
                if doc.get("op") == "cancel":  # its request went away: skip it if still queued
                    task = tasks.get(job_id)
                    if task is not None:
                        task.cancel()
                    continue
                task = asyncio.ensure_future(self._job(doc, writer))
                tasks[job_id] = task
                task.add_done_callback(lambda _, job_id=job_id: tasks.pop(job_id, None))
        except (asyncio.IncompleteReadError, ConnectionError, OSError, ValueError, KeyError):
            pass  # the HTTP process closed its link (or died): nobody waits for its jobs any more
        finally:
            for task in list(tasks.values()):
                task.cancel()
            writer.close()

    def _clip_params(self, text: str) -> ClipParams:
        params = self._params.get(text)
        if params is None:
            params = ClipParams.model_validate_json(text)
            if len(self._params) >= _PARAMS_CACHE:
                self._params.clear()
            self._params[text] = params
        return params

    async def _job(self, doc: dict, writer: asyncio.StreamWriter) -> None:
        from .executor import ClipJob, PrepareJob

        job_id = int(doc["id"])
        body_path = None
        try:
            scene_id, deadline = str(doc["scene"]), float(doc["deadline"])
            if doc["op"] == "prepare":
                frames = await asyncio.to_thread(self._load, scene_id)
                if frames is None:
                    raise SceneNotFound(scene_id)
                info = await self.executor.submit(PrepareJob(scene_id, frames, deadline))
                answer = {"id": job_id, "ok": True, "num_frames": info.num_frames, "height": info.height,
                          "width": info.width, "device_bytes": info.device_bytes}
            else:
                frames = None
                if doc.get("frames"):
                    frames = await asyncio.to_thread(self._frames_file, doc["frames"])
                job = ClipJob(scene_id, self._clip_params(doc["params"]), int(doc["seed"]), deadline, frames=frames,
                              cache=bool(doc["cache"]), encoding=ClipEncoding.from_wire(doc["enc"]))
                result = await self.executor.submit(job)
                if result.body_path is None:  # a contact sheet: encoded here, off the worker thread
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
                body_path = result.body_path
                self._unclaimed.pop(body_path, None)
                answer = {"id": job_id, "ok": True, "path": body_path, "queue_s": result.queue_wait_s,
                          "compute_s": result.compute_s, "encode_s": result.encode_s, "batch": result.batch_size,
                          "device": result.device}
        except ApiError as e:
            answer = error_doc(job_id, e)
        except InputError as e:
            answer = error_doc(job_id, from_input_error(e))
        except asyncio.CancelledError:
            if body_path is not None:
                unlink_quietly(body_path)
            raise
        except Exception as e:
            log.exception("pipeline worker %d: job %s failed", self.index, doc.get("op"))
            answer = error_doc(job_id, ApiError(500, f"the pipeline worker failed: {type(e).__name__}", code="internal"))
        if writer.is_closing():
            if body_path is not None:
                unlink_quietly(body_path)
            return
        writer.write(pack(answer))

    @staticmethod
    def _frames_file(path: str):
        return codec.decode_frames(take_file(path), max_frames=1 << 20, max_pixels=MAX_SIDE * MAX_SIDE)

    def _body_path(self, suffix: str) -> str:
        return os.path.join(self.handles.exchange, f"w{self.index}-{os.getpid()}-{next(self._bodies)}.{suffix}")

    def _write_body(self, job, result, enc: ClipEncoding) -> None:
        """Where the worker thread puts a safetensors body: a new file of the exchange directory
        (``result.body_path``), built in place (see :func:`encode_on_worker` for why this thread)."""
        path = self._body_path("body")
        try:
            self._encode_to(result, enc, path)
        except OSError as e:  # ENOSPC: the exchange directory (tmpfs) is full
            raise no_room(e, "the clip body", self.settings.retry_after_s) from None
        self._unclaimed[path] = time.monotonic()
        result.body_path = path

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
