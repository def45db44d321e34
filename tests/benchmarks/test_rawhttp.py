"""benchmarks/rawhttp.py, the load generator's client, against a scripted loopback server: every
body framing it claims (Content-Length, chunked, read to close), keep-alive reuse, reconnection after
a close, and clear errors for what it does not understand."""

from __future__ import annotations

import asyncio
import socket
import struct

import pytest


@pytest.fixture(scope="module")
def rawhttp(bench_script):
    return bench_script("rawhttp")


async def _serve(answers: list[bytes]):
    """A server on a free loopback port that answers the i-th request (over all connections) with
    ``answers[i]`` and records each request's head and body; ``b"CLOSE"`` after an answer closes."""
    seen: list[tuple[bytes, bytes]] = []
    connections = [0]

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections[0] += 1
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                n = next(int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:"))
                seen.append((head, await reader.readexactly(n)))
                answer = answers[len(seen) - 1]
                close = answer.endswith(b"CLOSE")
                writer.write(answer[:-5] if close else answer)
                await writer.drain()
                if close:
                    break
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    return server, f"http://127.0.0.1:{port}", seen, connections


@pytest.fixture(params=["asyncio", "uvloop"])
def run(request, rawhttp):
    """Runs a coroutine on asyncio's own loop, or on uvloop as the load generator does."""
    if request.param == "asyncio":
        return asyncio.run
    pytest.importorskip("uvloop")
    return rawhttp.run


def test_content_length_chunked_and_keep_alive(rawhttp, run):
    big = bytes(range(256)) * 12_000  # 3 MB: several socket reads
    answers = [
        b"HTTP/1.1 200 OK\r\ncontent-length: %d\r\nx-worker-pid: 7\r\n\r\n" % len(big) + big,
        b"HTTP/1.1 422 Unprocessable Entity\r\nTransfer-Encoding: chunked\r\n\r\n5\r\nhello\r\n6;x=1\r\n world\r\n0\r\nT: 1\r\n\r\n",
        b"HTTP/1.1 204 No Content\r\n\r\n",
    ]

    async def go():
        server, url, seen, conns = await _serve(answers)
        async with server:
            c = rawhttp.RawConnection(url, {"Content-Type": "application/json"}, timeout=10)
            r1 = await c.request("POST", "/v1/x", b'{"seed":1}')
            r2 = await c.request("POST", "/v1/y", b"{}")
            r3 = await c.request("POST", "/v1/z")
            await c.close()
        return r1, r2, r3, seen, conns[0]

    (s1, h1, b1), (s2, h2, b2), (s3, _, b3), seen, conns = run(go())
    assert (s1, b1, h1["x-worker-pid"]) == (200, big, "7")
    assert (s2, b2) == (422, b"hello world")
    assert (s3, b3) == (204, b"")
    assert conns == 1  # one connection carried all three requests
    head, body = seen[0]
    assert head.startswith(b"POST /v1/x HTTP/1.1\r\n") and b"content-type: application/json\r\n" in head
    assert b"content-length: 10\r\n" in head and body == b'{"seed":1}'


def test_reconnects_after_a_close(rawhttp, run):
    answers = [
        b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\nconnection: close\r\n\r\nokCLOSE",
        b"HTTP/1.1 503 Service Unavailable\r\n\r\ndrainingCLOSE",  # no length: read to close
        b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\n\r\nz",
    ]

    async def go():
        server, url, _, conns = await _serve(answers)
        async with server:
            c = rawhttp.RawConnection(url, timeout=10)
            out = [await c.request("POST", "/a", b"1") for _ in range(3)]
            await c.close()
        return out, conns[0]

    out, conns = run(go())
    assert [(s, b) for s, _, b in out] == [(200, b"ok"), (503, b"draining"), (200, b"z")]
    assert conns == 3


def test_framing_rules(rawhttp, run):
    answers = [
        # HEAD: a Content-Length but no body.
        b"HTTP/1.1 200 OK\r\ncontent-length: 5\r\n\r\n",
        # An interim 100 Continue, then the answer.
        b"HTTP/1.1 100 Continue\r\n\r\nHTTP/1.1 201 Created\r\ncontent-length: 2\r\n\r\nok",
        # Transfer-Encoding wins over a Content-Length sent with it.
        b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\ntransfer-encoding: chunked\r\n\r\n3\r\nabc\r\n0\r\n\r\n",
        # "close" among other Connection tokens closes.
        b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\nconnection: keep-alive, close\r\n\r\nzCLOSE",
        b"HTTP/1.1 200 OK\r\ncontent-length: 1\r\n\r\ny",
    ]

    async def go():
        server, url, _, conns = await _serve(answers)
        async with server:
            c = rawhttp.RawConnection(url, timeout=5)
            out = [await c.request("HEAD", "/h"), *[await c.request("POST", "/p") for _ in range(4)]]
            await c.close()
        return out, conns[0]

    out, conns = run(go())
    assert [(s, b) for s, _, b in out] == [(200, b""), (201, b"ok"), (200, b"abc"), (200, b"z"), (200, b"y")]
    assert conns == 2  # reopened after the close only


@pytest.mark.parametrize("answer, match", [
    (b"HTTP/1.1 200 OK\r\ncontent-length: x1\r\n\r\n", "Content-Length"),
    (b"HTTP/1.1 200 OK\r\ncontent-length: -5\r\n\r\n", "Content-Length"),
    (b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n-5\r\n", "chunk size"),
    (b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n" + b"f" * 70_000 + b"\r\n", "over"),
    (b"HTTP/1.1 200 OK\r\n" + b"x-big: " + b"a" * 70_000 + b"\r\n\r\n", "over"),
])
def test_malformed_answers_are_protocol_errors(rawhttp, answer, match, run):
    async def go():
        server, url, _, _ = await _serve([answer + b"CLOSE"])
        async with server:
            c = rawhttp.RawConnection(url, timeout=5)
            with pytest.raises(rawhttp.HTTPProtocolError, match=match):
                await c.request("POST", "/a")

    run(go())


def test_errors_are_raised_and_the_connection_recovers(rawhttp, run):
    answers = [
        b"SPDY/3 200 OK\r\n\r\n",
        b"HTTP/1.1 200 OK\r\ncontent-length: 4\r\n\r\nab" + b"CLOSE",  # cut short
        b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\nhi",
    ]

    async def go():
        server, url, _, _ = await _serve(answers)
        async with server:
            c = rawhttp.RawConnection(url, timeout=10)
            with pytest.raises(rawhttp.HTTPProtocolError, match="status line"):
                await c.request("POST", "/a")
            with pytest.raises(asyncio.IncompleteReadError):
                await c.request("POST", "/a")
            ok = await c.request("POST", "/a")
            await c.close()
        return ok

    assert run(go())[0::2] == (200, b"hi")


def test_timeout_and_refused_connection(rawhttp, run):
    async def go():
        async def silent(reader, writer):
            await reader.read()  # never answers

        server = await asyncio.start_server(silent, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server:
            c = rawhttp.RawConnection(f"http://127.0.0.1:{port}", timeout=0.2)
            with pytest.raises(asyncio.TimeoutError):
                await c.request("POST", "/a")
            server.close()
        dead = rawhttp.RawConnection(f"http://127.0.0.1:{port}", timeout=2)
        with pytest.raises(OSError):
            await dead.request("POST", "/a")

    run(go())
    with pytest.raises(ValueError, match="plain http"):
        rawhttp.RawConnection("https://127.0.0.1:1")


def test_bodies_survive_a_paused_socket(rawhttp, monkeypatch, run):
    # A small read-ahead limit: the socket is paused and resumed many times within each answer.
    monkeypatch.setattr(rawhttp, "READ_LIMIT", 4096)
    chunks = [bytes([i]) * 3000 for i in range(40)]
    chunked = b"".join(b"%x\r\n%s\r\n" % (len(c), c) for c in chunks) + b"0\r\n\r\n"
    tail = bytes(range(256)) * 800
    answers = [
        b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n" + chunked,
        b"HTTP/1.1 200 OK\r\ncontent-length: 3\r\n\r\nabc",
        b"HTTP/1.1 200 OK\r\n\r\n" + tail + b"CLOSE",  # read to close
    ]

    async def go():
        server, url, _, _ = await _serve(answers)
        async with server:
            c = rawhttp.RawConnection(url, timeout=10)
            out, pauses = [], 0
            for _ in range(3):
                out.append(await c.request("POST", "/a"))
                pauses += c._reader.pauses if c._reader is not None else 0
            await c.close()
        return out, pauses

    out, pauses = run(go())
    assert [(s, bytes(b)) for s, _, b in out] == [(200, b"".join(chunks)), (200, b"abc"), (200, tail)]
    assert pauses > 0


@pytest.mark.parametrize("framing", [b"content-length: 100000\r\n", b""])
def test_a_reset_mid_body_is_an_error_whatever_the_framing(rawhttp, run, framing):
    async def go():
        async def reset(reader, writer):
            await reader.readuntil(b"\r\n\r\n")
            writer.write(b"HTTP/1.1 200 OK\r\n" + framing + b"\r\n" + b"x" * 1000)
            await writer.drain()
            await asyncio.sleep(0.1)
            # SO_LINGER 0: the close sends a reset, not the end of the stream.
            writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            writer.transport.abort()

        server = await asyncio.start_server(reset, "127.0.0.1", 0)
        async with server:
            c = rawhttp.RawConnection(f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}", timeout=5)
            with pytest.raises(ConnectionResetError):
                await c.request("POST", "/a")

    run(go())
