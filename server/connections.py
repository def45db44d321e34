"""Connection guards uvicorn lacks, on its httptools protocol.

uvicorn closes a connection that idles between requests (``timeout_keep_alive_s``) and the app
bounds a body that stops arriving (``body_timeout_s``), but nothing bounds the time to a request's
headers: a client that connects and sends nothing, or a header line a minute, holds its connection
and file descriptor forever, and enough of them exhaust the process's descriptors (every later
accept fails, ready or not). Nor is the number of connections bounded, and a request that does not
parse is answered in plain text. This protocol adds, per serving process:

- ``header_timeout_s``: from a connection's opening, or a request's first byte, to the end of the
  request's headers. Past it the client gets ``408 header_timeout`` and the connection is closed.
  While an earlier response on the connection is still being made (a pipelined request) the clock
  waits: that delay is the server's.
- ``max_connections``: a connection beyond it is answered ``503 too_many_connections`` with
  Retry-After and closed at once, before it can hold a descriptor for long.
- a request that does not parse as HTTP/1.1 is answered ``400 bad_request`` in the service's JSON
  error shape, as every other error is (:mod:`puzzles_warp.server.errors`).

It relies on asyncio's protocol methods and httptools' parser callbacks (``on_message_begin``,
``on_headers_complete``), both public APIs, and on uvicorn's ``send_400_response`` hook, whose
absence in a future uvicorn would only bring back its plain-text 400.
"""

from __future__ import annotations

import asyncio
import json
import logging
import resource
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

log = logging.getLogger("puzzles_warp.server")

_REASONS = {400: b"Bad Request", 408: b"Request Timeout", 503: b"Service Unavailable"}


def error_response(status: int, code: str, message: str, headers: tuple[tuple[bytes, bytes], ...] = ()) -> bytes:
    """A complete HTTP/1.1 response in the service's JSON error shape that closes the connection."""
    body = json.dumps({"error": {"code": code, "message": message, "field": None}}, separators=(",", ":")).encode()
    lines = [b"HTTP/1.1 %d %s" % (status, _REASONS[status]), b"content-type: application/json",
             b"content-length: %d" % len(body), b"connection: close"]
    lines += [name + b": " + value for name, value in headers]
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


class _Refusals:
    """Connections refused over the cap, logged at most once every ``every_s`` (a flood of them
    must not flood the log too)."""

    def __init__(self, every_s: float = 10.0):
        self.every_s, self.count, self.last = every_s, 0, -float("inf")

    def note(self, now: float, limit: int) -> None:
        self.count += 1
        if now - self.last >= self.every_s:
            log.warning("refused %d connection(s) over --max-connections %d since the last such warning",
                        self.count, limit)
            self.count, self.last = 0, now


_refusals = _Refusals()


class GuardedProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header deadline, a connection cap and JSON parse errors.

    Subclassed per server by :func:`guarded_protocol`, which sets the class attributes below.
    """

    header_timeout_s: float = 20.0
    max_connections: int = 1024
    retry_after_s: int = 1

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

    # --- asyncio protocol ------------------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            _refusals.note(self.loop.time(), self.max_connections)
            self._refuse(503, "too_many_connections",
                         f"the server holds {self.max_connections} connections, its limit; retry later",
                         ((b"retry-after", str(self.retry_after_s).encode()),))
            return
        # An idle new connection waits for its first request's headers like a started request.
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    # --- httptools callbacks ---------------------------------------------------------------------
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._arm()

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    # --- uvicorn hook ----------------------------------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        self._refuse(400, "bad_request", f"the request is not valid HTTP/1.1 ({msg.rstrip('.')})")

    # --- internals -------------------------------------------------------------------------------
    def _arm(self) -> None:
        if self._header_timer is None and self.header_timeout_s > 0:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_late)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_late(self) -> None:
        self._header_timer = None
        if self.transport is None or self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            # A pipelined request waits for the response before it: the server's delay, not the client's.
            self._arm()
            return
        self._refuse(408, "header_timeout",
                     f"the request's headers did not arrive within {self.header_timeout_s:g} s of the connection "
                     "or of the request's first byte")

    def _refuse(self, status: int, code: str, message: str, headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
        self._disarm()
        if not self.transport.is_closing():
            self.transport.write(error_response(status, code, message, tuple(self.server_state.default_headers) + headers))
            self.transport.close()


def guarded_protocol(header_timeout_s: float, max_connections: int, retry_after_s: int) -> type[GuardedProtocol]:
    """A :class:`GuardedProtocol` subclass with these limits, for ``uvicorn.Config(http=...)``."""
    return type("GuardedProtocol", (GuardedProtocol,), {
        "header_timeout_s": float(header_timeout_s), "max_connections": int(max_connections),
        "retry_after_s": int(retry_after_s), "__module__": __name__,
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
