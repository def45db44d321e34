"""Several HTTP worker processes (``--http-workers N``, N > 1) and/or shared pipeline workers
(``--pipeline-workers P``, see :mod:`~puzzles_warp.server.pool`): one supervisor, N copies of the
service, P pipeline processes. The pipeline workers are started, restarted and stopped as the HTTP
workers are, except that they get SIGTERM only once every HTTP worker has exited.

One process is bounded by its GIL: HTTP parsing, validation, encoding the clip bodies and the worker
thread's host-side planning all share it, while the Warp work per clip is microseconds. With
``http_workers`` > 1 the process that parses the settings becomes a *supervisor* that serves no HTTP:

* **Sockets.** It binds the listening socket(s) and logs the bound address, the real port included
  when ``--port 0``, in the same ``Uvicorn running on ...`` line as one process does. Then it starts
  N children with the ``spawn`` start method and hands each its socket, as uvicorn's own supervisor
  does. Nothing here touches Warp or CUDA, and nothing is forked: each child is a fresh interpreter.
  By default (``http_reuse_port``) each child gets a socket of its own, all bound to the one port
  with ``SO_REUSEPORT``: the kernel then spreads new connections over the children by a hash of their
  addresses. With one socket shared by all (``--no-http-reuse-port``, uvicorn's way), whichever child
  wakes first accepts every connection waiting, so a burst of new connections (a trainer's data
  loader workers starting together) tends to land on one child. A keep-alive connection stays with
  the child that accepted it, either way. A child's own socket is closed when the child dies (the
  connections the kernel had queued on it are reset, as are those the child held) and bound again
  for its replacement.
* **Children.** Each runs the whole app (:func:`~puzzles_warp.server.app.create_app`: its own
  executor on every device of ``--devices``, its own queue, batching and scene LRU) under
  :class:`~puzzles_warp.server.run.DrainingServer`, so each drains as one process does.
* **Scenes.** The children share the scene store: ``--store``, or, without one, a private temporary
  directory made here, logged, and removed at exit. An upload is answered once its scene is in the
  store, and a child that does not hold a scene loads it from there on its first request. A DELETE
  removes the file and the answering child's copy; the other children drop theirs on their next
  access, when they find the file gone (:meth:`~puzzles_warp.server.app.Service.holds`).
* **Signals.** SIGTERM or SIGINT here sends SIGTERM to every child, and the supervisor closes its
  copies of the sockets, so that new connections are refused once the children have closed theirs (a terminal's Ctrl+C has reached
  them as SIGINT already, and a second SIGINT would make uvicorn skip the drain); a second SIGINT is
  forwarded as SIGINT, which, as with one process, forces the children to stop without waiting. Once
  every child has exited, the supervisor exits *by* the signal, as one process does (143 for SIGTERM
  in a container). Children that have not exited ``2 * drain_timeout_s + 30`` seconds after the
  signal are killed.
* **Restarts.** A child that dies on its own is started again after a backoff (0.5 s, doubling, at
  most 10 s), at most :data:`RESTART_LIMIT` times per child within :data:`RESTART_WINDOW_S`; beyond
  that the supervisor stops the others and exits 1. A child of the first generation that exits
  before its server started (invalid settings, an unusable device) stops everything: the supervisor
  exits with that child's status (2 for invalid settings). A child also drains and exits by itself
  when the supervisor disappears (it watches a pipe whose other end the supervisor holds).
* **Stalls.** Each child's device workers write when their current step started (the warm-up, a
  scene preparation, or one pipeline call of a batch's clips) into an array the supervisor shares
  with them (:class:`~puzzles_warp.server.stall.BatchClock`). A child in one step for longer than
  its limit (``worker_stall_s``; for a warm-up at least 900 s) is killed (SIGKILL: a hung device
  call ends no other way) and replaced once it has exited, as a child that died. One that has not
  exited :data:`STALL_EXIT_S` later is abandoned: the supervisor stops the others and exits 1
  without waiting for it.
* **Metrics.** ``PROMETHEUS_MULTIPROC_DIR`` is set to a fresh temporary directory before the first
  child starts, so every child records into prometheus-client's multiprocess files, and ``/metrics``
  in any child merges them (:mod:`~puzzles_warp.server.metrics`). A child that exits is marked dead
  there, so that the live gauges stop counting it.

Probes and scrapes reach one child at a time: ``/readyz`` says whether *that* child is ready (every
response names it in ``X-Worker-Pid``), and ``/metrics`` covers all of them.
"""

from __future__ import annotations

import collections
import logging
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path

import uvicorn

from .mps import MpsDaemon, MpsError
from .settings import Settings
from .stall import BatchClock, watch_stalls

log = logging.getLogger("puzzles_warp.server")

RESTART_LIMIT = 5
"""Restarts of one child within :data:`RESTART_WINDOW_S` beyond which the supervisor gives up."""
RESTART_WINDOW_S = 60.0
BACKOFF_BASE_S = 0.5
"""Delay before the first restart of a child; it doubles with each restart in the window."""
BACKOFF_MAX_S = 10.0
_POLL_S = 0.2
STALL_EXIT_S = 30.0
"""How long a child killed for a stall may take to exit before the supervisor gives up on it."""

_SPAWN = multiprocessing.get_context("spawn")
# Sockets and pipe ends travel to the spawned children as file descriptors.
multiprocessing.allow_connection_pickling()


# --- the child ----------------------------------------------------------------------------------
def child_main(settings: Settings, sock: socket.socket, conn: Connection, pool=None, clock=None, index: int = 0) -> None:
    """One HTTP worker: the whole service on the inherited listening socket (runs in a spawned
    interpreter; the socket is bound, and the child's server listens on it). With ``pool`` (the
    shared state of ``--pipeline-workers``), its jobs run in the pipeline workers instead.

    It tells the supervisor through ``conn`` when its server has started and when it is ready, and
    drains itself if the supervisor's end of ``conn`` closes (the supervisor died). Its device
    workers write when their oldest step still running started into ``clock`` (a
    :class:`~puzzles_warp.server.stall.BatchClock`), for the supervisor's stall watch. ``index``:
    its place among the HTTP workers.
    """
    from .procname import name_process
    from .run import build_server, configure_logging

    name_process(f"http-{index}")
    configure_logging(settings)
    executor = None
    if pool is not None:
        from .app import multiprocess_metrics
        from .pool import PoolExecutor, http_metrics
        from .store import SceneStore

        executor = PoolExecutor(pool, SceneStore(settings.store, clean=False), queue_size=settings.queue_size,
                                retry_after_s=settings.retry_after_s, first_turn=index,
                                metrics=http_metrics(settings, multiprocess_metrics(settings)))
    server = build_server(settings, executor=executor)
    if server is None:
        sys.exit(2)
    executor = server.config.app.state.service.executor
    if clock is not None:
        watch_stalls(executor, settings, clock)
    threading.Thread(target=_report, args=(conn, server, executor), name="puzzles-warp-report", daemon=True).start()
    threading.Thread(target=_watch_supervisor, args=(conn,), name="puzzles-warp-watch", daemon=True).start()
    server.run(sockets=[sock])
    # Reached only without a signal (uvicorn re-raises a signal it stopped for, and the child exits by
    # it); the server failed to start.
    sys.exit(0 if server.started else 3)


def _report(conn: Connection, server: uvicorn.Server, executor) -> None:
    """Send ``("started", None)`` once uvicorn serves, then ``("ready", None)`` or ``("failed", why)``
    once the warm-up is over. (This thread only sends; ``_watch_supervisor`` only receives: the two
    directions of the pipe are independent.)"""
    started = False
    try:
        while not server.should_exit:
            if not started and server.started:
                conn.send(("started", None))
                started = True
            if started and (executor.ready or executor.failure):
                conn.send(("ready", None) if executor.ready else ("failed", executor.failure))
                return
            time.sleep(0.05)
    except (OSError, ValueError):  # the supervisor is gone: _watch_supervisor handles it
        pass


def _watch_supervisor(conn: Connection) -> None:
    try:
        while True:
            conn.recv()  # the supervisor sends nothing: this returns only at EOF, when it is gone
    except (EOFError, OSError):
        pass
    log.error("the HTTP worker supervisor is gone; draining and exiting")
    os.kill(os.getpid(), signal.SIGTERM)


# --- the supervisor -----------------------------------------------------------------------------
class Listeners:
    """The listening sockets: one per child bound with ``SO_REUSEPORT``, or one shared by all.

    Args:
        host, port: where to bind (port 0: the first bind picks one, the others join it).
        count: children.
        reuse_port: one socket per child (falls back to one shared socket, with a warning, where the
            platform has no ``SO_REUSEPORT``).

    Raises:
        OSError: the address cannot be bound.
    """

    def __init__(self, host: str, port: int, count: int, reuse_port: bool):
        if reuse_port and not hasattr(socket, "SO_REUSEPORT"):
            log.warning("SO_REUSEPORT is not available here: the HTTP workers share one listening socket")
            reuse_port = False
        self.host = host
        self.family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.reuse_port = reuse_port
        first = self._bind(port)
        self.port = first.getsockname()[1]
        self._socks: list[socket.socket | None] = [first]
        if reuse_port:
            try:
                self._socks += [self._bind(self.port) for _ in range(count - 1)]
            except OSError:
                self.close()
                raise

    def _bind(self, port: int) -> socket.socket:
        sock = socket.socket(self.family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if self.reuse_port:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind((self.host, port))
        except OSError:
            sock.close()
            raise
        sock.set_inheritable(True)
        return sock

    def for_child(self, index: int) -> socket.socket:
        """Child ``index``'s socket, bound again if its last child's was released.

        Raises:
            OSError: it cannot be bound again.
        """
        if not self.reuse_port:
            return self._socks[0]
        if self._socks[index] is None:
            self._socks[index] = self._bind(self.port)
        return self._socks[index]

    def release(self, index: int) -> None:
        """Child ``index`` died: close its own socket, so that the kernel stops queueing new
        connections where nobody accepts them (a shared socket stays: the others accept)."""
        if self.reuse_port and self._socks[index] is not None:
            self._socks[index].close()
            self._socks[index] = None

    def close(self) -> None:
        for i, sock in enumerate(self._socks):
            if sock is not None:
                sock.close()
                self._socks[i] = None

    def url(self) -> str:
        host = f"[{self.host}]" if self.family == socket.AF_INET6 else self.host
        return f"http://{host}:{self.port}"


@dataclass(eq=False)
class _Slot:
    """One of the children, across its restarts."""

    index: int
    """Its index among the children of its kind."""
    kind: str = "http"
    """``http`` (an HTTP worker) or ``pipeline`` (a pipeline worker of ``--pipeline-workers``)."""
    proc: multiprocessing.process.BaseProcess | None = None
    conn: Connection | None = None
    started: bool = False
    """The current child's server has started (it sent ``started``)."""
    ready: bool = False
    generation: int = 0
    """Children started in this slot so far (1 for the first)."""
    restarts: collections.deque = field(default_factory=collections.deque)
    """Times of the restarts within the window."""
    restart_at: float | None = None
    """When the slot's next child is due (after a backoff); None when it has one or none is due."""
    replaced_pid: int | None = None
    clock: BatchClock | None = None
    """Where the slot's children report their steps (for the stall watch)."""
    stalled_s: float | None = None
    """Set when the current child was killed for a step that ran this long."""
    killed_at: float | None = None
    """When the current child was killed for a stall."""
    abandoned: list = field(default_factory=list)
    """Children that did not exit after their stall kill (no longer waited for)."""

    @property
    def label(self) -> str:
        return f"{'HTTP' if self.kind == 'http' else 'pipeline'} worker {self.index}"


class Supervisor:
    """Starts, watches, restarts and stops the children (see the module docstring).

    Args:
        settings: the children's settings (``store`` already set).
        listeners: the bound listening sockets.
        pool: the shared state of ``--pipeline-workers`` (None without them).
    """

    def __init__(self, settings: Settings, listeners: Listeners | None, pool=None):
        self.settings = settings
        self.listeners = listeners
        self.pool = pool
        self.slots = [_Slot(i) for i in range(settings.http_workers)]
        self.slots += [_Slot(i, "pipeline") for i in range(settings.pipeline_workers if pool is not None else 0)]
        starts, limits = _SPAWN.RawArray("d", len(self.slots)), _SPAWN.RawArray("d", len(self.slots))
        for i, slot in enumerate(self.slots):
            slot.clock = BatchClock(starts, limits, i)
        self._pipelines_told = False
        self.signals: list[int] = []
        self._acted = 0  # signals[:_acted] have been acted on
        self._stopping = False
        self._stop_deadline: float | None = None
        self._killed = False
        self._status: int | None = None
        self._announced_ready = False

    # --- signals -------------------------------------------------------------------------------
    def handle_signal(self, sig: int, frame) -> None:
        # Only recorded here: the handler may run in the middle of any step of the loop (starting or
        # reaping a child), which acts on it at its next turn, at most _POLL_S later.
        self.signals.append(sig)

    def _act_on_signals(self) -> None:
        while self._acted < len(self.signals):
            sig = self.signals[self._acted]
            self._acted += 1
            if self._acted == 1:
                log.info("%s: draining %d HTTP workers", signal.Signals(sig).name, self._count("http"))
                self.stop(signal.SIGTERM)
            elif sig == signal.SIGINT:
                log.warning("second SIGINT: the HTTP workers stop without waiting for requests in flight")
                self._send_all(signal.SIGINT)

    def _count(self, kind: str) -> int:
        return sum(1 for s in self.slots if s.kind == kind)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """Stop restarting, and send ``sig`` to every HTTP worker. The pipeline workers get SIGTERM
        once no HTTP worker runs any more: until then, requests in flight need them."""
        if not self._stopping:
            self._stopping = True
            self._stop_deadline = time.monotonic() + 2 * self.settings.drain_timeout_s + 30.0
            for slot in self.slots:
                slot.restart_at = None
        self._send_all(sig, kinds=("http",))

    def _tell_pipelines(self) -> None:
        if not self._pipelines_told and not any(s.proc is not None for s in self.slots if s.kind == "http"):
            self._pipelines_told = True
            if self._count("pipeline"):
                log.info("every HTTP worker has exited: stopping the %d pipeline workers", self._count("pipeline"))
            self._send_all(signal.SIGTERM, kinds=("pipeline",))

    def _send_all(self, sig: int, kinds: tuple[str, ...] = ("http", "pipeline")) -> None:
        for slot in self.slots:
            if slot.kind in kinds and slot.proc is not None and slot.proc.exitcode is None:
                try:
                    os.kill(slot.proc.pid, sig)
                except ProcessLookupError:
                    pass

    # --- the loop ------------------------------------------------------------------------------
    def run(self) -> int:
        """Start the children and supervise them until they are all gone. Returns the exit status
        when the supervisor stopped for another reason than a signal (then ``signals`` is empty)."""
        for slot in self.slots:
            self._act_on_signals()
            if not self._stopping:
                self._start(slot)
        while any(s.proc is not None for s in self.slots) or (
                not self._stopping and any(s.restart_at is not None for s in self.slots)):
            self._act_on_signals()
            now = time.monotonic()
            for slot in self.slots:
                if slot.proc is None and slot.restart_at is not None and now >= slot.restart_at:
                    slot.restart_at = None
                    self._start(slot)
            if self._stopping and self.listeners is not None:
                self.listeners.close()
                self.listeners = None
            if self._stopping:
                self._tell_pipelines()
            self._watch_stalls(now)
            if self._stopping and not self._killed and now > self._stop_deadline:
                log.error("children still running %.0f s after the signal; killing them",
                          2 * self.settings.drain_timeout_s + 30.0)
                self._send_all(signal.SIGKILL)
                self._killed = True
            waitables = [s.proc.sentinel for s in self.slots if s.proc is not None]
            waitables += [s.conn for s in self.slots if s.conn is not None]
            due = [s.restart_at for s in self.slots if s.restart_at is not None]
            timeout = _POLL_S if not due else max(0.0, min(_POLL_S, min(due) - now))
            if waitables:
                wait(waitables, timeout)
            else:
                time.sleep(timeout)
            for slot in self.slots:
                self._read(slot)
                if slot.proc is not None and slot.proc.exitcode is not None:
                    self._exited(slot)
        return 0 if self._status is None else self._status

    def _watch_stalls(self, now: float) -> None:
        """Kill a child whose device worker has been in one step beyond its stall limit: nothing
        inside it can end a hung device call. It is replaced once it has exited (the jobs a pipeline
        worker held are answered 503 by the HTTP processes as its links break; none is routed to it
        meanwhile). A child that has not exited :data:`STALL_EXIT_S` after the kill is stuck where
        SIGKILL cannot reach it (inside the driver): it is abandoned, and the supervisor stops the
        others and exits 1 without waiting for it, for its orchestrator to start a fresh container."""
        for slot in self.slots:
            if slot.proc is None or slot.proc.exitcode is not None:
                continue
            if slot.killed_at is not None:
                if now - slot.killed_at > STALL_EXIT_S:
                    log.error("%s (pid %d) has not exited %.0f s after SIGKILL (stuck in the driver?); abandoning it "
                              "and stopping", slot.label, slot.proc.pid, STALL_EXIT_S)
                    slot.abandoned.append(slot.proc)
                    slot.proc = None
                    if slot.conn is not None:
                        slot.conn.close()
                        slot.conn = None
                    self._status = 1
                    self.stop(signal.SIGTERM)
                continue
            overdue = slot.clock.overdue(now)
            if overdue is not None:
                running, limit = overdue
                slot.stalled_s, slot.killed_at = running, now
                log.error("%s (pid %d) has been in one step for %.0f s (limit %g s, worker_stall_s): killing it",
                          slot.label, slot.proc.pid, running, limit)
                if slot.kind == "pipeline":
                    from .pool import EXITED

                    self.pool.status[slot.index] = EXITED  # (routed to no more)
                try:
                    os.kill(slot.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass

    @property
    def abandoned(self) -> bool:
        """Some child did not exit after its stall kill: the process must not wait for it at exit."""
        return any(s.abandoned for s in self.slots)

    def _start(self, slot: _Slot) -> None:
        slot.clock.set(0.0, 0.0)  # (a killed predecessor may have left its step's start)
        slot.stalled_s = slot.killed_at = None
        parent_end, child_end = _SPAWN.Pipe()
        if slot.kind == "pipeline":
            from .pipeline_worker import pipeline_main
            from .pool import STARTING

            self.pool.status[slot.index] = STARTING
            proc = _SPAWN.Process(target=pipeline_main, args=(self.settings, slot.index, self.pool, child_end, slot.clock),
                                  name=f"puzzles-warp-pipeline-{slot.index}")
        else:
            try:
                sock = self.listeners.for_child(slot.index)
            except OSError as e:
                log.error("cannot bind the socket of HTTP worker %d again: %s", slot.index, e)
                parent_end.close()
                child_end.close()
                self._restart_later(slot, slot.replaced_pid, f"its socket: {e}")
                return
            proc = _SPAWN.Process(target=child_main, args=(self.settings, sock, child_end, self.pool, slot.clock, slot.index),
                                  name=f"puzzles-warp-http-{slot.index}")
        proc.start()
        child_end.close()  # the child's copy is the only one left: it sees EOF when this process dies
        slot.proc, slot.conn, slot.started, slot.ready = proc, parent_end, False, False
        slot.generation += 1
        if slot.replaced_pid is None:
            log.info("started %s (pid %d)", slot.label, proc.pid)
        else:
            log.info("started %s (pid %d), replacing pid %d", slot.label, proc.pid, slot.replaced_pid)

    def _read(self, slot: _Slot) -> None:
        conn = slot.conn
        if conn is None:
            return
        try:
            while conn.poll():
                kind, value = conn.recv()
                if kind == "started":
                    slot.started = True
                elif kind == "ready":
                    slot.ready = True
                    log.info("%s (pid %d) is ready", slot.label, slot.proc.pid)
                    if not self._announced_ready and all(s.ready for s in self.slots):
                        self._announced_ready = True
                        pipelines = self._count("pipeline")
                        log.info("all %d HTTP workers are ready%s", self._count("http"),
                                 f" (and all {pipelines} pipeline workers)" if pipelines else "")
                elif kind == "failed":
                    log.error("%s (pid %d) cannot become ready: %s", slot.label, slot.proc.pid, value)
        except (EOFError, OSError):  # the child is gone; its sentinel says so too
            conn.close()
            slot.conn = None

    def _exited(self, slot: _Slot) -> None:
        proc = slot.proc
        code, pid = proc.exitcode, proc.pid
        proc.close()
        if slot.conn is not None:
            slot.conn.close()
        slot.proc, slot.conn = None, None
        _mark_dead(pid)
        how = _describe(code) if slot.stalled_s is None else f"killed after {slot.stalled_s:.0f} s in one step"
        if slot.kind == "pipeline":
            from .pool import EXITED

            self.pool.status[slot.index] = EXITED
        elif self.pool is not None:
            # One-shot frames the dead HTTP process wrote and no worker read.
            for leftover in Path(self.pool.exchange).glob(f"{pid}-*"):
                leftover.unlink(missing_ok=True)
        if self._stopping:
            log.info("%s (pid %d) exited (%s)", slot.label, pid, how)
            return
        if self.listeners is not None and slot.kind == "http":
            self.listeners.release(slot.index)
        if not slot.started and slot.generation == 1 and slot.stalled_s is None:
            log.error("%s (pid %d) failed to start (%s); stopping", slot.label, pid, how)
            self._status = code if code and code > 0 else 1
            self.stop(signal.SIGTERM)
            return
        self._restart_later(slot, pid, how)

    def _restart_later(self, slot: _Slot, pid: int | None, how: str) -> None:
        """Schedule the slot's next child after the backoff, or give up (see the module docstring)."""
        now = time.monotonic()
        while slot.restarts and now - slot.restarts[0] > RESTART_WINDOW_S:
            slot.restarts.popleft()
        if len(slot.restarts) >= RESTART_LIMIT:
            log.error("%s (pid %s) died (%s), its %d restart in %.0f s; giving up and stopping",
                      slot.label, pid, how, len(slot.restarts) + 1, RESTART_WINDOW_S)
            self._status = 1
            self.stop(signal.SIGTERM)
            return
        delay = min(BACKOFF_BASE_S * 2 ** len(slot.restarts), BACKOFF_MAX_S)
        slot.restarts.append(now)
        slot.restart_at = now + delay
        slot.replaced_pid = pid
        slot.ready = False
        log.error("%s (pid %s) died unexpectedly (%s); restarting it in %.1f s (restart %d of at most %d "
                  "within %.0f s)", slot.label, pid, how, delay, len(slot.restarts), RESTART_LIMIT, RESTART_WINDOW_S)


def _describe(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _mark_dead(pid: int) -> None:
    """Stop the live gauges from counting a child that exited."""
    from prometheus_client import multiprocess

    if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        return
    try:
        multiprocess.mark_process_dead(pid)
    except OSError as e:
        log.warning("could not mark the metrics of pid %d dead: %s", pid, e)


def _no_app(scope, receive, send):  # pragma: no cover - the supervisor's Config only sets up logging
    raise RuntimeError("the supervisor serves no HTTP")


EXCHANGE_MIN_FREE = 1 << 30
"""Free bytes ``/dev/shm`` needs to hold the exchange directory (a container's default 64 MiB does
not: the temporary directory is used instead, and a warning says so)."""


def _exchange_parent() -> str | None:
    """Where the pipeline workers' exchange directory goes: shared memory where it can (bodies are
    written and read back as memory copies), else the temporary directory."""
    shm = "/dev/shm"
    if not (os.path.isdir(shm) and os.access(shm, os.W_OK | os.X_OK)):
        return None
    st = os.statvfs(shm)
    if st.f_bavail * st.f_frsize < EXCHANGE_MIN_FREE:
        log.warning("/dev/shm has %d MiB free (less than %d): the pipeline workers exchange clip bodies in the "
                    "temporary directory instead; give the container a larger /dev/shm", st.f_bavail * st.f_frsize >> 20,
                    EXCHANGE_MIN_FREE >> 20)
        return None
    return shm


def serve(settings: Settings) -> int:
    """Run ``settings.http_workers`` children until a signal or a fatal failure (see the module
    docstring). Exits by the signal that stopped it, as one server process does; otherwise returns
    the exit status (a child's startup failure, or 1 once a child exhausted its restarts)."""
    n = settings.http_workers
    cleanup: list[Path] = []
    metrics_dir = Path(tempfile.mkdtemp(prefix="puzzles-warp-metrics-"))
    cleanup.append(metrics_dir)
    # Before any child exists: each imports prometheus_client fresh and picks the mode from it.
    os.environ["PROMETHEUS_MULTIPROC_DIR"] = str(metrics_dir)
    log.info("the %d HTTP workers record their metrics in PROMETHEUS_MULTIPROC_DIR=%s (removed at exit)", n, metrics_dir)
    mps = None
    try:
        if settings.store is None:
            store = Path(tempfile.mkdtemp(prefix="puzzles-warp-store-"))
            cleanup.append(store)
            log.info("no --store: the %d HTTP workers share the private scene store %s (removed at exit)", n, store)
            settings = settings.model_copy(update={"store": store})
        else:
            from .store import SceneStore

            SceneStore(settings.store)  # creates it and removes leftovers once, before it is shared
            log.info("the %d HTTP workers share the scene store %s", n, settings.store)
        # The Config a single process makes (minus the app) sets uvicorn's logging up the same way.
        from .run import uvicorn_config

        uvicorn_config(_no_app, settings)
        try:
            listeners = Listeners(settings.host, settings.port, n, settings.http_reuse_port)
        except OSError as e:  # as uvicorn does for one process
            logging.getLogger("uvicorn.error").error(e)
            return 3
        logging.getLogger("uvicorn.error").info("Uvicorn running on %s (Press CTRL+C to quit)", listeners.url())
        log.info("%d HTTP workers on %s", n, "a listening socket each (SO_REUSEPORT)" if listeners.reuse_port
                 else "one shared listening socket")
        pool = None
        if settings.pipeline_workers:
            if settings.devices not in (None, "all") and settings.pipeline_workers < len(settings.devices.split(",")):
                log.warning("%d pipeline workers for %d devices: devices beyond the first %d stay idle",
                            settings.pipeline_workers, len(settings.devices.split(",")), settings.pipeline_workers)
            from .pool import make_handles

            exchange = Path(tempfile.mkdtemp(prefix="puzzles-warp-exchange-", dir=_exchange_parent()))
            cleanup.append(exchange)
            pool = make_handles(_SPAWN, settings.pipeline_workers, str(exchange))
            log.info("%d pipeline workers shared by the HTTP workers; sockets and clip bodies in %s (removed at exit)",
                     settings.pipeline_workers, exchange)
        supervisor = Supervisor(settings, listeners, pool)
        previous = {sig: signal.signal(sig, supervisor.handle_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            if settings.cuda_mps:
                # After the signal handlers (a SIGTERM now still reaches the quit below), before any
                # child (each child's CUDA context connects to it). A SIGKILL leaves it running.
                mps_root = Path(tempfile.mkdtemp(prefix="puzzles-warp-mps-"))
                cleanup.append(mps_root)
                mps = MpsDaemon(mps_root)
                try:
                    mps.start()
                except MpsError as e:
                    log.error("%s", e)
                    return 2
            status = supervisor.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            listeners.close()
    finally:
        if mps is not None:
            mps.stop()  # after the last child has exited (Supervisor.run waits for them)
        os.environ.pop("PROMETHEUS_MULTIPROC_DIR", None)
        for d in cleanup:
            shutil.rmtree(d, ignore_errors=True)
    if supervisor.abandoned:
        # multiprocessing would join the abandoned child at interpreter exit, forever.
        log.error("exiting without waiting for the abandoned child(ren)")
        logging.shutdown()
        os._exit(status or 1)
    log.info("supervisor finished (%d HTTP workers)", n)
    # As uvicorn does for one process: exit by the signal(s) that stopped us, last first.
    for sig in reversed(supervisor.signals):
        signal.raise_signal(sig)
    return status
