"""A minimal keep-alive HTTP/1.1 client over asyncio streams, for the load generator.

httpx parses responses in Python and reads a 2.8 MB clip body in ~6 ms of one core (dev box:
~160 bodies/s per process, against ~460 with this client); at 1,000 clips/s the load generator
would take more of the host's cores than the server it measures. This client reads the head with
one ``readuntil`` and the body with one ``readexactly``, and parses nothing else: it is for
``loadtest.py`` against our own server on loopback, not a general HTTP client (no TLS, no
redirects, no proxies; ``Content-Length``, chunked and read-to-close bodies).
"""

from __future__ import annotations

import asyncio
from urllib.parse import urlsplit

MAX_HEAD = 64 << 10
"""Largest response head accepted (status line and headers), and largest chunk-size or trailer line."""
READ_LIMIT = 16 << 20
"""The stream's buffer limit: bodies up to twice this are read without pausing the socket. With a
head-sized limit the stream paused it every 128 KiB, which made reading a 2.82 MB body twice as
costly (dev box, uvloop: 8.4-10 ms against 3.9-4.3 ms). Heads and lines are held to
:data:`MAX_HEAD` separately."""


class HTTPProtocolError(Exception):
    """The server's answer is not HTTP/1.1 this client understands."""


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
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def open(self) -> None:
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port, limit=READ_LIMIT)

    async def close(self, *, abort: bool = False) -> None:
        """Close the connection; ``abort`` drops it at once (after a failure the peer may not be
        reading, and a graceful close could wait on it)."""
        writer, self._reader, self._writer = self._writer, None, None
        if writer is None:
            return
        if abort:
            writer.transport.abort()
            return
        writer.close()
        try:
            await writer.wait_closed()
        except OSError:
            pass

    async def request(self, method: str, path: str, body: bytes = b"") -> tuple[int, dict[str, str], bytes]:
        """Send one request and read its whole answer: ``(status, headers (lower-case names), body)``.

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
        assert self._reader is not None and self._writer is not None
        self._writer.write(b"%s %s HTTP/1.1\r\n%scontent-length: %d\r\n\r\n" % (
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
            line = await self._reader.readuntil(sep)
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
