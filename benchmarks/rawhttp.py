"""A minimal keep-alive HTTP/1.1 client over an asyncio buffered protocol, for the load generator.

httpx parses responses in Python and reads a 2.8 MB clip body in ~6 ms of one core (dev box:
~160 bodies/s per process, against ~460 with this client); at 1,000 clips/s the load generator
would take more of the host's cores than the server it measures. This client reads the head up to
its blank line and a ``Content-Length`` body straight from the socket into the body's own buffer
(``asyncio.BufferedProtocol``: one copy, from the kernel), and parses nothing else: it is for
``loadtest.py`` against our own server on loopback, not a general HTTP client (no TLS, no
redirects, no proxies; ``Content-Length``, chunked and read-to-close bodies).
"""

from __future__ import annotations

import asyncio
from urllib.parse import urlsplit

MAX_HEAD = 64 << 10
"""Largest response head accepted (status line and headers), and largest chunk-size or trailer line."""
READ_LIMIT = 16 << 20
"""Bytes received ahead of what a request has consumed before the socket is paused (a body being
read into its own buffer does not count: it goes there directly)."""
_CHUNK = 256 << 10
"""Size of one socket read into the connection's own buffer (heads, chunked and read-to-close bodies)."""


class HTTPProtocolError(Exception):
    """The server's answer is not HTTP/1.1 this client understands."""


class _Reader(asyncio.BufferedProtocol):
    """The receiving side of one connection: what asyncio's ``StreamReader`` offers this client
    (``readuntil``, ``readexactly``, ``read``), without its copies. ``readexactly`` hands the socket
    the rest of the body's own buffer (``get_buffer``), so a body is copied once, from the kernel;
    with a stream it was appended to the stream's buffer, then copied out, then cut from the buffer
    (dev box, uvloop, 2.82 MB bodies from a local server, three alternating runs of 300 bodies:
    0.92-1.15 ms of client CPU a body against 2.22-2.59)."""

    def __init__(self) -> None:
        self.transport: asyncio.Transport | None = None
        self._buf = bytearray()  # received, not yet consumed
        self._chunk = bytearray(_CHUNK)
        self._target: memoryview | None = None  # the unfilled rest of the body being read
        self._eof = False
        self._exc: BaseException | None = None
        self._waiter: asyncio.Future | None = None
        self._paused = False
        self.pauses = 0
        """Times the socket was paused for read-ahead beyond :data:`READ_LIMIT`."""
        self.closed = asyncio.get_running_loop().create_future()

    # --- protocol -------------------------------------------------------------------------------
    def connection_made(self, transport) -> None:
        self.transport = transport

    def get_buffer(self, sizehint: int) -> memoryview | bytearray:
        return self._target if self._target is not None else self._chunk

    def buffer_updated(self, nbytes: int) -> None:
        if self._target is not None:
            self._target = self._target[nbytes:] if nbytes < len(self._target) else None
            if self._target is None:
                self._wake()
            return
        self._buf += memoryview(self._chunk)[:nbytes]
        if len(self._buf) > READ_LIMIT and not self._paused:
            self._paused = True
            self.pauses += 1
            self.transport.pause_reading()
        self._wake()

    def eof_received(self) -> bool:
        self._eof = True
        self._wake()
        return False  # close the transport

    def connection_lost(self, exc: BaseException | None) -> None:
        self._eof = True
        self._exc = exc
        self._wake()
        if not self.closed.done():
            self.closed.set_result(None)

    def _wake(self) -> None:
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    # --- reading ----------------------------------------------------------------------------------
    async def _more(self) -> None:
        """Wait for bytes, the end of the stream, or a filled body buffer."""
        if self._eof:
            return
        self._resume()  # (more is needed than the read-ahead holds)
        self._waiter = asyncio.get_running_loop().create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None

    def _take(self, n: int) -> bytes:
        out = bytes(self._buf[:n])
        self._drop(n)
        return out

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        if len(self._buf) <= READ_LIMIT // 2:
            self._resume()

    def _resume(self) -> None:
        if self._paused:
            self._paused = False
            self.transport.resume_reading()

    def _ended(self, partial: bytes, expected: int | None) -> BaseException:
        return self._exc if self._exc is not None else asyncio.IncompleteReadError(partial, expected)

    async def readuntil(self, sep: bytes, limit: int) -> bytes:
        """Through ``sep``; ``asyncio.LimitOverrunError`` once ``limit`` bytes came without it."""
        start = 0
        while True:
            i = self._buf.find(sep, start)
            if i >= 0:
                return self._take(i + len(sep))
            if len(self._buf) > limit:
                raise asyncio.LimitOverrunError("separator not found within the limit", len(self._buf))
            if self._eof:
                raise self._ended(self._take(len(self._buf)), None)
            start = max(0, len(self._buf) - len(sep) + 1)
            await self._more()

    async def readexactly(self, n: int) -> bytearray:
        """Exactly ``n`` bytes, into a buffer of their own."""
        out = bytearray(n)
        have = min(n, len(self._buf))
        with memoryview(self._buf) as received:
            out[:have] = received[:have]
        self._drop(have)
        if have < n:
            self._target = memoryview(out)[have:]
            while self._target is not None and not self._eof:
                await self._more()
            if self._target is not None:
                got = n - len(self._target)
                self._target = None
                raise self._ended(bytes(out[:got]), n)
        return out

    async def read(self) -> bytes:
        """Everything up to the end of the stream."""
        while not self._eof:
            await self._more()
        if self._exc is not None:  # a reset is not the end of a read-to-close body
            raise self._exc
        return self._take(len(self._buf))


class RawConnection:
    """One keep-alive connection to ``base_url`` (``http://host:port``), reopened after a close.

    Args:
        base_url: the server's base URL (http only).
        headers: headers sent with every request (``Content-Length`` and ``Host`` are added).
        timeout: seconds for one request and its answer.
    """

    def __init__(self, base_url: str, headers: dict[str, str] | None = None, timeout: float = 30.0):
        parts = urlsplit(base_url)
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"RawConnection speaks plain http only, got {base_url!r}")
        self.host = parts.hostname
        self.port = parts.port or 80
        host = f"[{self.host}]" if ":" in self.host else self.host
        fixed = {"host": f"{host}:{self.port}", **{k.lower(): v for k, v in (headers or {}).items()}}
        self._request_head = "".join(f"{k}: {v}\r\n" for k, v in fixed.items() if k != "content-length").encode("latin-1")
        self.timeout = timeout
        self._reader: _Reader | None = None

    async def open(self) -> None:
        if self._reader is None:
            _, self._reader = await asyncio.get_running_loop().create_connection(_Reader, self.host, self.port)

    async def close(self, *, abort: bool = False) -> None:
        """Close the connection; ``abort`` drops it at once (after a failure the peer may not be
        reading, and a graceful close could wait on it)."""
        reader, self._reader = self._reader, None
        if reader is None:
            return
        if abort:
            reader.transport.abort()
            return
        reader.transport.close()
        await reader.closed

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, dict[str, str], bytes]:
        """Send one request and read its whole answer: ``(status, headers (lower-case names), body)``
        (a ``Content-Length`` body comes as the ``bytearray`` it was read into).

        Any failure drops the connection (the next request opens a new one) and is raised:
        ``OSError``/``asyncio.IncompleteReadError`` (connection), ``TimeoutError``, ``HTTPProtocolError``.
        """
        try:
            return await asyncio.wait_for(self._exchange(method, path, body), self.timeout)
        except BaseException:
            await self.close(abort=True)
            raise

    async def _read_head(self) -> tuple[str, int, dict[str, str]]:
        assert self._reader is not None
        head = await self._line(b"\r\n\r\n", "response head")
        lines = head[:-4].decode("latin-1").split("\r\n")
        status_line = lines[0].split(" ", 2)
        if len(status_line) < 2 or not status_line[0].startswith("HTTP/1.") or not status_line[1].isdigit():
            raise HTTPProtocolError(f"bad status line {lines[0][:80]!r}")
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if not sep:
                raise HTTPProtocolError(f"bad header line {line[:80]!r}")
            headers[name.strip().lower()] = value.strip()
        return status_line[0], int(status_line[1]), headers

    async def _exchange(self, method: str, path: str, body: bytes) -> tuple[int, dict[str, str], bytes]:
        await self.open()
        assert self._reader is not None
        self._reader.transport.write(b"%s %s HTTP/1.1\r\n%scontent-length: %d\r\n\r\n" % (
            method.encode("ascii"), path.encode("ascii"), self._request_head, len(body)) + body)
        version, status, headers = await self._read_head()
        while 100 <= status < 200 and status != 101:  # interim answers (100 Continue): the real one follows
            version, status, headers = await self._read_head()
        tokens = {t.strip().lower() for t in headers.get("connection", "").split(",")}
        if method == "HEAD" or status in (101, 204, 304):
            data = b""
        elif "chunked" in headers.get("transfer-encoding", "").lower():
            # Transfer-Encoding wins over a Content-Length sent with it (RFC 9112, 6.3).
            data = await self._chunked()
        elif "content-length" in headers:
            n = headers["content-length"]
            if not n.isdigit():
                raise HTTPProtocolError(f"bad Content-Length {n[:40]!r}")
            data = await self._reader.readexactly(int(n))
        else:
            data = await self._reader.read()
            tokens.add("close")
        if "close" in tokens or version == "HTTP/1.0" and "keep-alive" not in tokens:
            await self.close()
        return status, headers, data

    async def _line(self, sep: bytes, what: str) -> bytes:
        """Read through ``sep``; a head or line over :data:`MAX_HEAD` bytes is a protocol error."""
        assert self._reader is not None
        try:
            line = await self._reader.readuntil(sep, MAX_HEAD)
        except asyncio.LimitOverrunError:
            line = b""
        if not line or len(line) > MAX_HEAD:
            raise HTTPProtocolError(f"{what} over {MAX_HEAD} bytes")
        return line

    async def _chunked(self) -> bytes:
        assert self._reader is not None
        parts = []
        while True:
            size_line = (await self._line(b"\r\n", "chunk-size line"))[:-2].split(b";")[0].strip()
            if not size_line or any(c not in b"0123456789abcdefABCDEF" for c in size_line):
                raise HTTPProtocolError(f"bad chunk size {size_line[:40]!r}")
            size = int(size_line, 16)
            if size == 0:
                while (await self._line(b"\r\n", "trailer line")) != b"\r\n":
                    pass
                return b"".join(parts)
            parts.append(await self._reader.readexactly(size))
            if await self._reader.readexactly(2) != b"\r\n":
                raise HTTPProtocolError("chunk not terminated by CRLF")


def run(coro):
    """``asyncio.run`` on uvloop where it is installed (the load generator's own event-loop cost)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    if not hasattr(uvloop, "run"):  # uvloop < 0.18
        uvloop.install()
        return asyncio.run(coro)
    return uvloop.run(coro)
