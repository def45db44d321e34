"""Connection guards uvicorn lacks, on its httptools protocol.

uvicorn closes a connection that idles between requests (``timeout_keep_alive_s``) and the app
bounds a body that stops arriving (``body_timeout_s``), but nothing bounds the time to a request's
headers: a client that connects and sends nothing, or a header line a minute, holds its connection
and file descriptor forever, and enough of them exhaust the process's descriptors (every later
accept fails, ready or not). Nor is the number of connections bounded, and a request that does not
parse is answered in plain text. This protocol adds, per serving process:

- ``header_timeout_s``: from a connection's opening, a request's first byte, or any byte after a
  response that starts no request (blank lines, the rest of a body answered early), to the end of
  a request's headers. Past it the client gets ``408 header_timeout`` and the connection is closed.
  While an earlier response on the connection is still being made (a pipelined request) the clock
  waits: that delay is the server's.
- ``max_header_bytes``: a request line and headers longer than this get ``431 headers_too_large``
  (httptools gathers a header by concatenation, so one endless header line cost quadratic CPU and
  unbounded memory within the deadline).
- ``max_connections``: a connection beyond it is answered ``503 too_many_connections`` with
  Retry-After and closed at once, before it can hold a descriptor for long.
- a request that does not parse as HTTP/1.1 is answered ``400 bad_request`` in the service's JSON
  error shape, as every other error is (:mod:`puzzles_warp.server.errors`).

Each answer closes the connection; behind pipelined requests still being answered it waits for
them, so answers keep their order and none is cut off. A connection that closes while pipelined
requests run marks them all disconnected (uvicorn marks only the newest, and the one still running
wrote to the closed transport and logged a traceback).

It relies on asyncio's protocol methods, httptools' parser callbacks (``on_message_begin``,
``on_headers_complete``) and uvicorn 0.57's protocol internals (``cycle``, ``pipeline``,
``on_response_complete``, ``send_400_response``); ``tests/server/test_connections.py`` pins the
behaviour on a real server, so that an incompatible uvicorn fails the tests, not the service.
"""

from __future__ import annotations

import asyncio
import json
import logging
import resource
from typing import Any, Callable

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

log = logging.getLogger("puzzles_warp.server")

_REASONS = {400: b"Bad Request", 408: b"Request Timeout", 431: b"Request Header Fields Too Large",
            503: b"Service Unavailable"}


def error_response(status: int, code: str, message: str, headers: tuple[tuple[bytes, bytes], ...] = ()) -> bytes:
    """A complete HTTP/1.1 response in the service's JSON error shape that closes the connection."""
    body = json.dumps({"error": {"code": code, "message": message, "field": None}}, separators=(",", ":")).encode()
    lines = [b"HTTP/1.1 %d %s" % (status, _REASONS[status]), b"content-type: application/json",
             b"content-length: %d" % len(body), b"connection: close"]
    lines += [name + b": " + value for name, value in headers]
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


class _Refusals:
    """Connections refused over the cap, logged at most once every ``every_s``: a flood of them must
    not flood the log too, and the refusals of a burst are reported when its window ends."""

    def __init__(self, every_s: float = 10.0):
        self.every_s, self.count, self.last = every_s, 0, -float("inf")
        self.limit = 0
        self._flush: asyncio.TimerHandle | None = None

    def note(self, loop: asyncio.AbstractEventLoop, limit: int) -> None:
        self.count += 1
        self.limit = limit
        wait = self.last + self.every_s - loop.time()
        if wait <= 0:
            self.flush(loop.time())
        elif self._flush is None:
            self._flush = loop.call_later(wait, lambda: self.flush(loop.time()))

    def flush(self, now: float) -> None:
        self._flush = None
        if self.count:
            log.warning("refused %d connection(s) over --max-connections %d since the last such warning",
                        self.count, self.limit)
            self.count, self.last = 0, now


_refusals = _Refusals()


class GuardedProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header deadline and size bound, a connection cap, and
    JSON answers to requests that do not parse.

    Subclassed per server by :func:`guarded_protocol`, which sets the class attributes below.
    """

    header_timeout_s: float = 20.0
    max_header_bytes: int = 64 * 1024
    max_connections: int = 1024
    retry_after_s: int = 1
    on_refuse: Callable[[str], None] | None = None
    """Called with the error code of every answer this protocol gives (metrics)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None
        self._header_bytes = 0
        self._awaiting_headers = True
        self._open_cycles: list[Any] = []
        self._deferred: bytes | None = None

    # --- asyncio protocol ------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            _refusals.note(self.loop, self.max_connections)
            self._refuse(503, "too_many_connections",
                         f"the server holds {self.max_connections} connections, its limit; retry later",
                         ((b"retry-after", str(self.retry_after_s).encode()),))
            return
        # An idle new connection waits for its first request's headers like a started request.
        self._arm()

    def data_received(self, data: bytes) -> None:
        if self._deferred is not None:
            return  # the connection ends once its earlier requests are answered; nothing more is read
        super().data_received(data)
        if self.transport.is_closing() or self._deferred is not None:
            return
        if self._awaiting_headers:
            # Counted per read: httptools gathers a header by concatenation (quadratic in its
            # length), so a header is cut off at the first read that takes it past the bound.
            self._header_bytes += len(data)
            if self._header_bytes > self.max_header_bytes:
                self._refuse(431, "headers_too_large",
                             f"the request line and headers exceed {self.max_header_bytes} bytes")
                return
        if self._header_timer is None and not self._busy():
            # Bytes that start no request (blank lines between requests, the rest of a body whose
            # request was answered early) stop uvicorn's keep-alive timer and start no other: the
            # header deadline keeps such a connection from being held forever.
            self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        # uvicorn marks only the newest request's cycle disconnected: one still running behind it
        # (pipelined requests) would write to the closed transport and log a traceback.
        for cycle in self._open_cycles:
            if not cycle.response_complete:
                cycle.disconnected = True
                cycle.message_event.set()
        self._open_cycles.clear()
        super().connection_lost(exc)

    # --- httptools callbacks ---------------------------------------------------------------------
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._awaiting_headers = True
        self._arm()

    def on_headers_complete(self) -> None:
        self._disarm()
        self._awaiting_headers = False
        self._header_bytes = 0
        previous = self.cycle
        super().on_headers_complete()
        if self.cycle is not previous:
            self._open_cycles.append(self.cycle)

    # --- uvicorn hooks ---------------------------------------------------------------------------
    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._open_cycles = [c for c in self._open_cycles if not c.response_complete]
        if self._deferred is not None and not self._busy() and not self.transport.is_closing():
            self.transport.write(self._deferred)
            self.transport.close()

    def send_400_response(self, msg: str) -> None:
        self._refuse(400, "bad_request", f"the request is not valid HTTP/1.1 ({msg.rstrip('.')})")

    # --- internals -------------------------------------------------------------------------------
    def _busy(self) -> bool:
        """An earlier request on this connection is still being answered, or waits its turn."""
        return bool(self.pipeline) or any(not c.response_complete for c in self._open_cycles)

    def _arm(self) -> None:
        if self._header_timer is None and self.header_timeout_s > 0:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_late)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if self.transport is None or self.transport.is_closing() or self._deferred is not None:
            return
        if self._busy():
            # A pipelined request waits for the response before it: the server's delay, not the client's.
            self._arm()
            return
        self._refuse(408, "header_timeout",
                     f"the request's headers did not arrive within {self.header_timeout_s:g} s of the connection "
                     "or of the request's first byte")

    def _refuse(self, status: int, code: str, message: str, headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
        """Answer ``status`` and close; after the earlier requests' answers when some are still
        being made (pipelined requests keep their order, and none is cut off)."""
        self._disarm()
        if self.transport.is_closing() or self._deferred is not None:
            return
        if self.on_refuse is not None:
            self.on_refuse(code)
        answer = error_response(status, code, message, tuple(self.server_state.default_headers) + headers)
        if self._busy():
            self._deferred = answer
            self.transport.pause_reading()
            return
        self.transport.write(answer)
        self.transport.close()


def guarded_protocol(header_timeout_s: float, max_header_bytes: int, max_connections: int, retry_after_s: int,
                     on_refuse: Callable[[str], None] | None = None) -> type[GuardedProtocol]:
    """A :class:`GuardedProtocol` subclass with these limits, for ``uvicorn.Config(http=...)``."""
    return type("GuardedProtocol", (GuardedProtocol,), {
        "header_timeout_s": float(header_timeout_s), "max_header_bytes": int(max_header_bytes),
        "max_connections": int(max_connections), "retry_after_s": int(retry_after_s),
        "on_refuse": staticmethod(on_refuse) if on_refuse is not None else None, "__module__": __name__,
    })


def raise_open_file_limit(connections: int, spare: int = 256) -> int:
    """Raise this process's soft limit of open files to hold ``connections`` plus ``spare``
    descriptors (the store, arenas, pipes, the device driver), within the hard limit: a Debian
    shell's soft limit is 1,024, which the default connection cap alone would fill. Returns the
    soft limit now in force; warns when the hard limit is below what is wanted."""
    want = connections + spare
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= want:
        return soft
    new = want if hard == resource.RLIM_INFINITY else min(want, hard)
    if new > soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
            soft = new
        except (ValueError, OSError) as e:  # a sandbox may forbid it; the cap still bounds the rest
            log.warning("could not raise the open-file limit from %d to %d: %s", soft, new, e)
    if soft < want:
        log.warning("the open-file limit (%d) is below --max-connections %d plus %d spare descriptors: "
                    "connections may fail before the cap is reached", soft, connections, spare)
    return soft
