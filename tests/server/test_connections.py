"""Connection guards (server/connections.py) on a real uvicorn: the header deadline, the connection
cap, JSON for requests that do not parse, and the open-file limit."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import time

import httpx
import pytest

from puzzles_warp import codec
from puzzles_warp.server.connections import error_response
from puzzles_warp.server.process import ServerProcess

HEADER_TIMEOUT_S = 1.5
MAX_CONNECTIONS = 6
MAX_HEADER_BYTES = 4096


@pytest.fixture(scope="module")
def guarded():
    proc = ServerProcess(["--device", "cpu", "--header-timeout-s", str(HEADER_TIMEOUT_S),
                          "--max-connections", str(MAX_CONNECTIONS), "--retry-after-s", "2",
                          "--max-header-bytes", str(MAX_HEADER_BYTES), "--timeout-keep-alive-s", "30",
                          "--worker-delay-ms", "1000", "--batch-window-ms", "1"])
    proc.start()
    yield proc
    proc.close()


def _connect(server) -> socket.socket:
    return socket.create_connection(("127.0.0.1", server.port), timeout=15)


def _error(reply: bytes, status: int, code: str) -> dict:
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 %d" % status), reply[:300]
    assert b"content-type: application/json" in head.lower() and b"connection: close" in head.lower()
    err = json.loads(body)["error"]
    assert set(err) == {"code", "message", "field"} and err["code"] == code and err["message"], err
    return err


def _closed(sock: socket.socket) -> bool:
    """The server closed the connection (nothing more to read)."""
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True


def _read_answers(sock: socket.socket, n: int) -> list[bytes]:
    """The next ``n`` responses (each with a Content-Length body) of a connection, split apart."""
    data, answers = b"", []
    while len(answers) < n:
        head, sep, rest = data.partition(b"\r\n\r\n")
        if sep:
            length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                          if line.lower().startswith(b"content-length:"))
            if len(rest) >= length:
                answers.append(head + sep + rest[:length])
                data = rest[length:]
                continue
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return answers


def _healthy(server) -> None:
    with httpx.Client(base_url=server.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200


def test_a_connection_that_sends_nothing_is_closed_with_408(guarded, h):
    with _connect(guarded) as s:
        t0 = time.monotonic()
        reply = h.read_response(s)
        waited = time.monotonic() - t0
        _error(reply, 408, "header_timeout")
        assert _closed(s)
    # Closed by the header deadline, not by the 30 s keep-alive timeout.
    assert HEADER_TIMEOUT_S * 0.8 < waited < HEADER_TIMEOUT_S + 5
    _healthy(guarded)


def test_headers_that_trickle_past_the_deadline_are_cut_off(guarded, h):
    with _connect(guarded) as s:
        t0 = time.monotonic()
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        reply = b""
        # A header line every 0.4 s: each byte arrives in time, the headers as a whole never do.
        for i in range(20):
            try:
                s.sendall(b"X-Slow-%d: 1\r\n" % i)
            except (BrokenPipeError, ConnectionResetError):
                break
            s.settimeout(0.4)
            try:
                reply = s.recv(65536)
            except socket.timeout:
                continue
            except ConnectionResetError:
                break
            break
        s.settimeout(15)
        waited = time.monotonic() - t0
    _error(reply, 408, "header_timeout")
    assert waited < HEADER_TIMEOUT_S + 3
    _healthy(guarded)


def test_slow_headers_within_the_deadline_and_slow_keep_alive_requests_are_served(guarded, h):
    with _connect(guarded) as s:
        # Two requests on one connection, the second after an idle gap longer than the header
        # deadline: idle time between requests is the keep-alive timeout's (30 s), and each
        # request's clock starts at its own first byte.
        for _ in range(2):
            for part in (b"GET /healthz HTTP/1.1\r\n", b"Host: 127.0.0.1\r\n", b"\r\n"):
                s.sendall(part)
                time.sleep(HEADER_TIMEOUT_S / 5)
            reply = h.read_response(s)
            assert reply.startswith(b"HTTP/1.1 200"), reply[:200]
            time.sleep(HEADER_TIMEOUT_S * 1.5)


def test_a_request_that_is_not_http_gets_a_json_400(guarded, h):
    for junk in (b"GARBAGE\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\nBad Header Line\r\n\r\n", b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03"):
        with _connect(guarded) as s:
            s.sendall(junk)
            reply = h.read_response(s)
            err = _error(reply, 400, "bad_request")
            assert "HTTP/1.1" in err["message"]
    _healthy(guarded)


def test_connections_beyond_the_cap_get_503_and_the_server_recovers(guarded, h):
    held = [_connect(guarded) for _ in range(MAX_CONNECTIONS)]
    try:
        time.sleep(0.2)  # the server has seen them all
        with _connect(guarded) as extra:
            reply = h.read_response(extra)
        head = reply.partition(b"\r\n\r\n")[0].lower()
        _error(reply, 503, "too_many_connections")
        assert b"retry-after: 2" in head
        # The held ones still work.
        held[0].sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert h.read_response(held[0]).startswith(b"HTTP/1.1 200")
    finally:
        for s in held:
            s.close()
    deadline = time.monotonic() + 10
    while True:  # the server notices the closes within a loop turn or two
        try:
            _healthy(guarded)
            break
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_headers_over_the_size_bound_get_431_at_once(guarded, h):
    with _connect(guarded) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * (MAX_HEADER_BYTES - 100) + b"\r\n\r\n")
        assert h.read_response(s).startswith(b"HTTP/1.1 200")  # just under the bound: served
    with _connect(guarded) as s:
        t0 = time.monotonic()
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Endless: ")
        reply = b""
        for _ in range(64):  # an endless header line, 1 KiB at a time
            try:
                s.sendall(b"b" * 1024)
            except (BrokenPipeError, ConnectionResetError):
                break
        reply = h.read_response(s)
        # Refused by size, well before the header deadline.
        assert time.monotonic() - t0 < HEADER_TIMEOUT_S
    _error(reply, 431, "headers_too_large")
    _healthy(guarded)


@pytest.mark.parametrize("stray", [b"\r\n", b"\r\n\r\n\r\n"])
def test_blank_lines_after_a_response_do_not_hold_the_connection(guarded, h, stray):
    # Blank lines between requests start no request (the parser skips them), and they stop
    # uvicorn's keep-alive timer: the header deadline must take over.
    with _connect(guarded) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert h.read_response(s).startswith(b"HTTP/1.1 200")
        t0 = time.monotonic()
        s.sendall(stray)
        reply = h.read_response(s)
        waited = time.monotonic() - t0
        _error(reply, 408, "header_timeout")
        assert _closed(s)
    assert waited < HEADER_TIMEOUT_S + 5  # not the 30 s keep-alive timeout, and not never


def test_the_rest_of_a_body_answered_early_does_not_hold_the_connection(guarded, h):
    with _connect(guarded) as s:
        # A wrong Content-Type is answered 415 before the body is read.
        s.sendall(b"POST /v1/scenes HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: text/plain\r\n"
                  b"Content-Length: 20000\r\n\r\n" + b"x" * 1000)
        assert h.read_response(s).startswith(b"HTTP/1.1 415")
        s.sendall(b"x" * 19000)
        reply = h.read_response(s)
        _error(reply, 408, "header_timeout")
        assert _closed(s)


def test_pipelined_junk_is_answered_after_the_requests_before_it(guarded, h):
    get = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    with _connect(guarded) as s:
        s.sendall(get + get + b"GARBAGE\r\n\r\n")
        answers = _read_answers(s, 3)
        assert _closed(s)
    assert [a[:12] for a in answers] == [b"HTTP/1.1 200", b"HTTP/1.1 200", b"HTTP/1.1 400"], answers
    _error(answers[2], 400, "bad_request")


def test_a_client_gone_behind_pipelined_requests_leaves_no_traceback(guarded, h, frames1):
    with httpx.Client(base_url=guarded.url, timeout=60) as c:
        sid = h.upload(c, frames1).json()["id"]
    body = json.dumps({"seed": 1, "params": h.PARAMS}).encode()
    clip = (b"POST /v1/scenes/%s/clips HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Accept: %s\r\nContent-Length: %d\r\n\r\n%s" % (sid.encode(), codec.CLIP_MEDIA_TYPE.encode(), len(body), body))
    s = _connect(guarded)
    # A clip (the worker takes 1 s over it) with a request pipelined behind it, then a reset.
    s.sendall(clip + b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    time.sleep(0.3)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()
    time.sleep(2.0)  # the clip finishes after its client has gone
    log = guarded.log()
    assert "Traceback" not in log and "unable to perform operation" not in log, log[-3000:]
    _healthy(guarded)


def test_the_guards_answers_are_counted(guarded):
    # Runs after the tests above (file order), each of which drew at least one of these answers.
    with httpx.Client(base_url=guarded.url, timeout=10) as c:
        text = c.get("/metrics").text
    counts = {}
    for line in text.splitlines():
        if line.startswith("puzzles_warp_connections_refused_total{"):
            code = line.split('code="', 1)[1].split('"', 1)[0]
            counts[code] = float(line.rsplit(" ", 1)[1])
    assert set(counts) == {"bad_request", "header_timeout", "headers_too_large", "too_many_connections"}, counts
    assert all(v >= 1 for v in counts.values()), counts


def test_error_response_is_a_complete_http_message():
    raw = error_response(503, "too_many_connections", "full", ((b"retry-after", b"1"),))
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    assert lines[0] == b"HTTP/1.1 503 Service Unavailable"
    assert b"content-length: %d" % len(body) in lines and b"retry-after: 1" in lines
    assert json.loads(body) == {"error": {"code": "too_many_connections", "message": "full", "field": None}}


def test_the_open_file_limit_is_raised_to_fit_the_connection_cap():
    # In a child: the test process's own limits stay as they are.
    code = (
        "import resource\n"
        "from puzzles_warp.server.connections import raise_open_file_limit\n"
        "soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)\n"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))\n"
        "want = 1000 if hard == resource.RLIM_INFINITY else min(1000, hard)\n"
        "got = raise_open_file_limit(1000 - 256)\n"
        "assert got == want == resource.getrlimit(resource.RLIMIT_NOFILE)[0], (got, want)\n"
        "assert raise_open_file_limit(10) == want  # never lowered\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_refusals_are_logged_at_most_once_in_ten_seconds_and_a_burst_is_reported(caplog):
    from puzzles_warp.server.connections import _Refusals

    class Loop:  # the loop's clock and timers, by hand
        def __init__(self):
            self.now, self.timers = 0.0, []

        def time(self):
            return self.now

        def call_later(self, delay, fn):
            self.timers.append((self.now + delay, fn))
            return object()

    loop, r = Loop(), _Refusals(every_s=10.0)
    with caplog.at_level("WARNING", logger="puzzles_warp.server"):
        for t in (0.0, 1.0, 2.0, 9.9):
            loop.now = t
            r.note(loop, 8)
        assert len(caplog.records) == 1 and len(loop.timers) == 1  # one flush scheduled for the burst
        due, flush = loop.timers.pop()
        assert due == 10.0
        loop.now = due
        flush()
    lines = [rec.getMessage() for rec in caplog.records]
    assert lines == ["refused 1 connection(s) over --max-connections 8 since the last such warning",
                     "refused 3 connection(s) over --max-connections 8 since the last such warning"]
    assert r.count == 0
