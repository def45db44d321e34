"""A pipeline worker's end of a link: frames read whole however they arrive, answers written whole
from several threads, through the outbox when the socket is full, and nothing after the close."""

from __future__ import annotations

import asyncio
import json
import socket
import threading

import pytest

from puzzles_warp.server import pool
from puzzles_warp.server.worker_links import Link


def _pair(loop):
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    return Link(ours, loop), theirs


def _frames(data: bytes) -> list[dict]:
    docs, at = [], 0
    while at < len(data):
        (n,) = pool._LEN.unpack_from(data, at)
        docs.append(json.loads(data[at + pool._LEN.size:at + pool._LEN.size + n]))
        at += pool._LEN.size + n
    assert at == len(data)
    return docs


def test_frames_are_read_whole_however_the_bytes_arrive():
    async def go():
        link, peer = _pair(asyncio.get_running_loop())
        data = b"".join(pool.pack({"id": i, "pad": "x" * (i * 37)}) for i in range(50))
        got = []
        for cut in range(0, len(data), 333):  # a frame's length and body split across reads
            peer.sendall(data[cut:cut + 333])
            got += link.receive()
        assert link.receive() == []  # nothing more: no read blocks
        peer.close()
        with pytest.raises(EOFError):
            link.receive()
        link.close()
        return got

    got = asyncio.run(go())
    assert [d["id"] for d in got] == list(range(50)) and got[7]["pad"] == "x" * 259


@pytest.mark.parametrize("bad, error", [
    ((pool.MAX_FRAME_BYTES + 1).to_bytes(4, "little"), pool.ProtocolError),  # longer than any frame of ours
    (pool._LEN.pack(3) + b"{x]", ValueError),  # not JSON
    (pool._LEN.pack(3) + b"[1]", pool.ProtocolError),  # JSON, not an object
])
def test_a_frame_that_is_not_ours_is_refused(bad, error):
    async def go():
        link, peer = _pair(asyncio.get_running_loop())
        peer.sendall(pool.pack({"id": 1}) + bad)
        try:
            with pytest.raises(error):
                link.receive()
        finally:
            link.close()
            peer.close()

    asyncio.run(go())


def test_answers_from_several_threads_arrive_whole_through_a_full_socket():
    # The peer reads nothing at first: the socket buffer fills, the rest waits in the outbox, and
    # the event loop writes it out once the peer reads. Four threads send 300 frames each.
    async def go():
        loop = asyncio.get_running_loop()
        link, peer = _pair(loop)
        link.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)

        def sender(k):
            for i in range(300):
                assert link.send({"id": k * 1000 + i, "pad": "y" * 400})

        threads = [threading.Thread(target=sender, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        queued = len(link._outbox)
        want = sum(len(pool.pack({"id": k * 1000 + i, "pad": "y" * 400})) for k in range(4) for i in range(300))
        peer.setblocking(False)
        data = b""
        for _ in range(2000):
            await asyncio.sleep(0.002)  # the loop flushes the outbox as the peer reads
            try:
                data += peer.recv(1 << 20)
            except BlockingIOError:
                pass
            if len(data) >= want:
                break
        flushing = link._flushing
        link.close()
        peer.close()
        return queued, data, flushing

    queued, data, flushing = asyncio.run(go())
    assert queued > 0, "the socket took everything: the outbox was not exercised"
    docs = _frames(data)
    assert len(docs) == 1200 and not flushing
    for k in range(4):  # each thread's frames in its own order
        assert [d["id"] for d in docs if d["id"] // 1000 == k] == [k * 1000 + i for i in range(300)]


def test_nothing_is_written_after_the_close_and_what_was_pending_is_handed_back():
    async def go():
        link, peer = _pair(asyncio.get_running_loop())
        link.add_job(3, "job 3")
        assert link.send({"id": 1}, span=(0, 4096))
        assert link.take_span((0, 4096)) and not link.take_span((0, 4096))  # given back once
        assert link.send({"id": 2}, span=(4096, 4096))
        jobs, spans = link.close()
        assert not link.send({"id": 4}, span=(8192, 4096))  # closed: the caller frees its span
        assert link.pop_job(3) is None
        data = peer.recv(1 << 16)
        peer.close()
        return jobs, spans, data

    jobs, spans, data = asyncio.run(go())
    assert jobs == ["job 3"] and spans == {(4096, 4096)}
    assert [d["id"] for d in _frames(data)] == [1, 2]
