"""A pipeline worker's end of one HTTP process's link (see :mod:`~puzzles_warp.server.pool`).

The worker's event loop reads the link (a non-blocking Unix socket, its reader registered on the
loop): length-prefixed JSON frames, parsed here. Answers are written by whichever thread has them,
the moment it has them: the worker thread as each clip is made, the copy thread once a body's
images are in place, the loop for what it serves itself. So no answer waits for the event loop,
which shares the process's GIL with the next batch's planning (each hand-over to it cost up to a
switch interval per step, ``link`` in ``Server-Timing``). One lock keeps frames whole; what the
socket does not take at once waits in an outbox that the loop flushes when the socket is writable.
"""

from __future__ import annotations

import asyncio
import socket
import threading
from typing import Any

from puzzles_warp import _json

from .pool import _LEN, MAX_FRAME_BYTES, ProtocolError, pack

_READ_BYTES = 1 << 16


class Link:
    """One link, served by a pipeline worker.

    Args:
        sock: the accepted connection, past the worker's hello (made non-blocking here).
        loop: the worker's event loop, which reads the link and flushes its outbox.
    """

    def __init__(self, sock: socket.socket, loop: asyncio.AbstractEventLoop):
        sock.setblocking(False)
        self.sock = sock
        self.fd = sock.fileno()
        self.loop = loop
        self._lock = threading.Lock()
        self._inbox = bytearray()
        self._outbox = bytearray()
        self._flushing = False
        self.closed = False
        self.jobs: dict[int, Any] = {}
        """Clip jobs queued on the worker thread (:func:`~.executor.direct_pending`) and not yet
        answered, by id; under the lock (:meth:`add_job`, :meth:`pop_job`)."""
        self.tasks: dict[int, asyncio.Task] = {}
        """Jobs served on the event loop (preparations, frames, contact sheets), by id (loop only)."""
        self._spans: set[tuple[int, int]] = set()
        """Spans of the arena answered on this link and not given back yet."""

    # --- reading (event loop) -------------------------------------------------------------------
    def receive(self) -> list[dict]:
        """The frames that have arrived (all those complete; a partial one waits for its rest).

        Raises:
            EOFError: the other end closed the link (frames before it are of no use any more: nobody
                waits for their answers).
            ProtocolError: a frame longer than :data:`~.pool.MAX_FRAME_BYTES`.
            ValueError: a frame that is not JSON.
        """
        while True:
            try:
                data = self.sock.recv(_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            if not data:
                raise EOFError
            self._inbox += data
            if len(data) < _READ_BYTES:
                break
        docs = []
        inbox, start, head = self._inbox, 0, _LEN.size
        while len(inbox) - start >= head:
            (n,) = _LEN.unpack_from(inbox, start)
            if n > MAX_FRAME_BYTES:
                raise ProtocolError(f"a link frame of {n} bytes")
            if len(inbox) - start - head < n:
                break
            doc = _json.loads(inbox[start + head:start + head + n])
            if not isinstance(doc, dict):
                raise ProtocolError(f"a link frame that is a {type(doc).__name__}, not an object")
            docs.append(doc)
            start += head + n
        if start:
            del inbox[:start]
        return docs

    # --- writing (any thread) -------------------------------------------------------------------
    def send(self, doc: dict, span: tuple[int, int] | None = None) -> bool:
        """Write one frame; ``span``: the arena span its body is in, given back later by a ``free``
        frame (or when the link closes). False (nothing written, the span not taken) once the link
        is closed: the caller then releases what the answer pointed to."""
        data = pack(doc)
        with self._lock:
            if self.closed:
                return False
            if span is not None:
                self._spans.add(span)
            if not self._outbox:
                try:
                    sent = self.sock.send(data)
                except (BlockingIOError, InterruptedError):
                    sent = 0
                except OSError:  # broken: the loop's next read sees it and drops the link
                    return True
                if sent == len(data):
                    return True
                data = data[sent:]
            self._outbox += data
            if not self._flushing:
                self._flushing = True
                try:
                    self.loop.call_soon_threadsafe(self._watch_writable)
                except RuntimeError:  # the loop is closed (the process is exiting): nobody flushes
                    pass
        return True

    def _watch_writable(self) -> None:
        with self._lock:
            if not self.closed and self._flushing:
                self.loop.add_writer(self.fd, self._flush)

    def _flush(self) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                sent = self.sock.send(self._outbox)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                sent = len(self._outbox)  # (as in send)
            del self._outbox[:sent]
            if not self._outbox:
                self._flushing = False
                self.loop.remove_writer(self.fd)

    # --- bookkeeping ----------------------------------------------------------------------------
    def add_job(self, job_id: int, item: Any) -> None:
        with self._lock:
            self.jobs[job_id] = item

    def pop_job(self, job_id: int) -> Any:
        """The job's pending entry, taken off the link: None when it was cancelled or the link closed."""
        with self._lock:
            return self.jobs.pop(job_id, None)

    def take_span(self, span: tuple[int, int]) -> bool:
        """True when ``span`` was answered on this link and not given back yet (it is now)."""
        with self._lock:
            if span in self._spans:
                self._spans.discard(span)
                return True
            return False

    def due(self, now: float) -> tuple[list[Any], float | None]:
        """The queued jobs whose deadline has passed, and the earliest deadline of the others."""
        with self._lock:
            items = list(self.jobs.values())
        late, next_at = [], None
        for it in items:
            deadline = it.job.deadline
            if deadline <= now:
                late.append(it)
            elif not it.taken and (next_at is None or deadline < next_at):
                next_at = deadline
        return late, next_at

    def close(self) -> tuple[list[Any], set[tuple[int, int]]]:
        """Close the socket (event loop, its reader already removed). Returns the jobs not answered
        and the spans not given back: from now on :meth:`send` writes nothing."""
        with self._lock:
            self.closed = True
            if self._flushing:
                self._flushing = False
                self.loop.remove_writer(self.fd)
            jobs, self.jobs = list(self.jobs.values()), {}
            spans, self._spans = self._spans, set()
            self.sock.close()
        return jobs, spans
