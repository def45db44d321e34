"""Pieces of the shared pipeline workers in process: the link framing, body files, and what a full
exchange directory (a small /dev/shm) gives: 503 with Retry-After and no file left, never a crash."""

from __future__ import annotations

import asyncio
import errno
import multiprocessing
import os

import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server import pool
from puzzles_warp.server.encoding import ClipEncoding
from puzzles_warp.server.errors import ApiError
from puzzles_warp.server.executor import ClipJob, ClipResult
from puzzles_warp.server.pipeline_worker import PipelineWorker
from puzzles_warp.server.settings import Settings


def _enospc(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


class _Open:
    """A link's writer that is connected (for routing alone: nothing is written)."""

    def is_closing(self):
        return False


def _routing_pool(tmp_path, count: int):
    """An HTTP process's pool executor over ``count`` ready workers, linked in name only."""
    from puzzles_warp.server.store import SceneStore

    handles = pool.make_handles(multiprocessing.get_context("spawn"), count, str(tmp_path))
    executor = pool.PoolExecutor(handles, SceneStore(tmp_path / "store"))
    for link in executor.links:
        handles.status[link.index] = pool.READY
        link.writer = _Open()
    return handles, executor


async def _open_link(worker, path: str):
    """Start ``worker``'s thread, listen at ``path`` and link to it as an HTTP process does."""
    worker.executor.start()
    listener = worker.listen(path)
    sock, arena = await asyncio.to_thread(pool._connect, path)
    reader, writer = await asyncio.open_unix_connection(sock=sock)
    return listener, arena, reader, writer


def test_frames_round_trip_and_oversized_frames_are_refused():
    async def go():
        reader = asyncio.StreamReader()
        reader.feed_data(pool.pack({"id": 3, "op": "clip"}) + pool.pack({"id": 4}))
        first, second = await pool.read_doc(reader), await pool.read_doc(reader)
        bad = asyncio.StreamReader()
        bad.feed_data((pool.MAX_FRAME_BYTES + 1).to_bytes(4, "little"))
        with pytest.raises(ConnectionError):
            await pool.read_doc(bad)
        return first, second

    assert asyncio.run(go()) == ({"id": 3, "op": "clip"}, {"id": 4})


def test_body_files_are_written_read_once_and_removed(tmp_path):
    path = str(tmp_path / "b")
    pool.write_file(path, memoryview(b"x" * 100_000))
    assert pool.take_file(path) == b"x" * 100_000 and not os.path.exists(path)
    target = pool.MappedFile(str(tmp_path / "m"))
    view = target(16)
    view[:] = b"0123456789abcdef"
    view.release()
    target.close()
    assert pool.take_file(str(tmp_path / "m")) == b"0123456789abcdef"


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(pool.os, "write", _enospc)
    with pytest.raises(OSError):
        pool.write_file(str(tmp_path / "b"), b"data")
    assert not list(tmp_path.iterdir())


def test_a_full_exchange_directory_answers_503_not_a_crash(tmp_path, monkeypatch):
    # On a full tmpfs a sparse file's map would fault (SIGBUS) on its first write; reserving the
    # pages first turns that into ENOSPC, which the worker answers 503 with Retry-After.
    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", retry_after_s=2, body_arena_mb=0)
    worker = PipelineWorker(settings, 0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    assert worker.arena is None
    aug = Augmentor("cpu")
    params = ClipParams(num_views=2, resolution=(32, 32))
    frames = sample_frames(1, 48, 64)
    clip = aug.scene_clips(aug.scene(frames), params, [0])[0]

    def result():
        return ClipResult(clip=clip, sources=frames, queue_wait_s=0.0, compute_s=0.0, batch_size=1)

    job = ClipJob("a" * 32, params, 0, 1e18, encoding=ClipEncoding())
    done = worker.executor._finish_clip(job, result())
    assert done.clip is None and codec.decode_clip(pool.take_file(done.body_path)).meta["scene_id"] == "a" * 32
    monkeypatch.setattr(pool.os, "posix_fallocate", _enospc)
    with pytest.raises(ApiError) as e:
        worker.executor._finish_clip(job, result())
    assert e.value.status == 503 and e.value.code == "unavailable" and e.value.headers == {"Retry-After": "2"}
    assert not list(exchange.iterdir())


def test_a_cancel_frame_skips_a_queued_job(tmp_path):
    # Bodies come back in arena spans; the link's last free frame gives the arena back whole.
    import time

    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", worker_delay_ms=400,
                        warmup=False)
    worker = PipelineWorker(settings, 0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    frames = sample_frames(1, 48, 64)
    sid = codec.scene_id(frames)
    worker.store.save(sid, frames)
    params = ClipParams(num_views=2, resolution=(32, 32)).model_dump_json()
    path = str(exchange / "link.sock")

    def job(job_id: int, seed: int) -> bytes:
        return pool.pack({"id": job_id, "op": "clip", "scene": sid, "deadline": time.monotonic() + 60,
                          "enqueued": time.monotonic(), "params": params, "seed": seed, "cache": True,
                          "enc": ClipEncoding().to_wire()})

    async def go():
        listener, arena, reader, writer = await _open_link(worker, path)
        writer.write(job(1, 0))
        await asyncio.sleep(0.15)  # job 1 is in the worker's first batch, which sleeps 0.4 s
        writer.write(job(2, 1))
        await asyncio.sleep(0.05)  # job 2 is queued behind that batch
        await asyncio.sleep(0.05)
        held = worker.handles.load[0]  # the shared load the HTTP processes route by
        writer.write(pool.pack({"id": 2, "op": "cancel"}) + job(3, 2))
        answers = [await asyncio.wait_for(pool.read_doc(reader), 30) for _ in range(2)]
        for a in answers:
            off, length, nbytes = a["arena"]
            a["body"] = arena[off:off + nbytes]
        # The first span is given back by a free frame, the second by closing the link.
        first, second = answers[0]["arena"], answers[1]["arena"]
        writer.write(pool.pack({"op": "free", "span": first[:2]}))
        await writer.drain()
        for _ in range(100):
            if worker.arena.used == second[1]:
                break
            await asyncio.sleep(0.01)
        assert worker.arena.used == second[1]
        arena.close()
        writer.close()
        for _ in range(100):
            if worker.arena.used == 0:
                break
            await asyncio.sleep(0.01)
        assert worker.arena.used == 0
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return answers, held, worker.handles.load[0]

    answers, held, left = asyncio.run(go())
    assert (held, left) == (2, 0)  # jobs 1 and 2 held; every job answered or dropped counts back
    assert sorted(a["id"] for a in answers) == [1, 3] and all(a["ok"] for a in answers)
    for a in answers:
        assert "path" not in a and codec.decode_clip(a["body"]).meta["seed"] == {1: 0, 3: 2}[a["id"]]
    cancelled = worker.metrics.registry.get_sample_value("puzzles_warp_jobs_total", {"outcome": "cancelled"})
    assert cancelled == 1  # skipped by the worker, never computed
    assert worker.metrics.registry.get_sample_value("puzzles_warp_jobs_total", {"outcome": "ok"}) == 2
    assert not [p for p in exchange.iterdir() if p.suffix == ".body"]


def test_a_body_the_arena_has_no_room_for_goes_through_a_file(tmp_path):
    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", body_arena_mb=1)
    worker = PipelineWorker(settings, 0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    aug = Augmentor("cpu")
    frames = sample_frames(1, 48, 64)
    scene = aug.scene(frames)
    job = ClipJob("b" * 32, ClipParams(num_views=2, resolution=(32, 32)), 0, 1e18, encoding=ClipEncoding())
    big = ClipJob("b" * 32, ClipParams(num_views=12, resolution=(128, 128)), 0, 1e18, encoding=ClipEncoding())

    def finish(j):
        clip = aug.scene_clips(scene, j.params, [0])[0]
        expected = codec.encode_clip(clip_with_id(clip))
        done = worker.executor._finish_clip(j, ClipResult(clip=clip, sources=frames, queue_wait_s=0, compute_s=0,
                                                          batch_size=1))
        return done, expected

    def clip_with_id(clip):
        import copy
        c = copy.deepcopy(clip)
        c.meta["scene_id"] = "b" * 32
        return c

    small, small_bytes = finish(job)  # 2 views of 32x32: a span
    off, length, nbytes = small.body_span
    assert small.body_path is None and worker.arena.view(off, nbytes).tobytes() == small_bytes
    assert worker.arena.used == length
    large, large_bytes = finish(big)  # 12 views of 128x128 (1.4 MB) do not fit in 1 MiB
    assert large.body_span is None and pool.take_file(large.body_path) == large_bytes
    worker._discard(small.body_span[:2])
    assert worker.arena.used == 0


def test_a_body_made_for_a_job_cancelled_meanwhile_is_freed_at_once(tmp_path):
    # The request goes away while its clip is being encoded: the span must come back without
    # waiting for the sweep (which never frees spans a job may still claim).
    import threading
    import time

    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", warmup=False)
    worker = PipelineWorker(settings, 0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    encoding = threading.Event()
    finish = worker.executor._finish_clip

    def slow_finish(job, result):
        encoding.set()
        time.sleep(0.3)
        return finish(job, result)

    worker.executor._finish_clip = slow_finish
    frames = sample_frames(1, 48, 64)
    sid = codec.scene_id(frames)
    worker.store.save(sid, frames)

    async def go():
        worker.executor.start()
        job = ClipJob(sid, ClipParams(num_views=2, resolution=(32, 32)), 0, time.monotonic() + 60, encoding=ClipEncoding())
        task = asyncio.ensure_future(worker.executor.submit(job))
        while not encoding.is_set():
            await asyncio.sleep(0.01)
        task.cancel()  # while the worker thread encodes
        for _ in range(100):
            await asyncio.sleep(0.02)
            if worker.metrics.registry.get_sample_value("puzzles_warp_body_arena_bodies_total") == 1:
                break
        await asyncio.sleep(0.05)  # the answer reaches the loop and is dropped there
        await worker.executor.close(10)

    asyncio.run(go())
    assert worker.metrics.registry.get_sample_value("puzzles_warp_body_arena_bodies_total") == 1
    assert worker.arena.used == 0 and not worker._unclaimed


def test_a_link_that_sends_a_bad_frame_keeps_its_spans_until_the_sweep(tmp_path, monkeypatch):
    # The worker drops the link, but the HTTP process may still read the answers it has: their
    # spans are freed only by the sweep, later.
    import time

    from puzzles_warp.server import pipeline_worker

    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", warmup=False)
    worker = PipelineWorker(settings, 0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    frames = sample_frames(1, 48, 64)
    sid = codec.scene_id(frames)
    worker.store.save(sid, frames)
    path = str(exchange / "link.sock")

    async def go():
        listener, arena, reader, writer = await _open_link(worker, path)
        writer.write(pool.pack({"id": 1, "op": "clip", "scene": sid, "deadline": time.monotonic() + 60,
                                "enqueued": time.monotonic(), "params": ClipParams(num_views=2, resolution=(32, 32))
                                .model_dump_json(), "seed": 4, "cache": True, "enc": ClipEncoding().to_wire()}))
        answer = await asyncio.wait_for(pool.read_doc(reader), 30)
        writer.write((pool.MAX_FRAME_BYTES + 1).to_bytes(4, "little"))  # not a frame of ours
        assert await reader.read() == b""  # the worker closed the link
        held = worker.arena.used
        body = arena[answer["arena"][0]:answer["arena"][0] + answer["arena"][2]]  # still readable
        arena.close()
        writer.close()
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return held, body

    held, body = asyncio.run(go())
    assert held > 0 and codec.decode_clip(body).meta["seed"] == 4
    monkeypatch.setattr(pipeline_worker, "UNCLAIMED_S", 0.0)
    worker._sweep()
    assert worker.arena.used == 0 and not worker._unclaimed


def test_http_processes_publish_each_pipeline_workers_health_from_its_slot(tmp_path):
    # With labelled metrics, a dead worker's own series goes with it; the HTTP processes' 0 stays.
    from puzzles_warp.server.store import SceneStore

    handles = pool.make_handles(multiprocessing.get_context("spawn"), 3, str(tmp_path))
    handles.set_device(0, "cuda:0")
    handles.set_device(1, "cuda:1")  # worker 2 never started: no device name, no series yet
    handles.status[0], handles.status[1] = pool.READY, pool.EXITED
    settings = Settings(store=tmp_path / "store", pipeline_workers=3, devices="cuda:0,cuda:1")
    metrics = pool.http_metrics(settings, multiprocess=False)
    executor = pool.PoolExecutor(handles, SceneStore(tmp_path / "store"), metrics=metrics)

    async def go():
        executor.start()
        text = metrics.exposition().decode()
        await executor.close(0)
        return text

    text = asyncio.run(go())
    assert 'puzzles_warp_worker_healthy{device="cuda:0",worker="0"} 1.0' in text
    assert 'puzzles_warp_worker_healthy{device="cuda:1",worker="1"} 0.0' in text
    assert 'worker="2"' not in text


def test_jobs_go_to_the_worker_holding_fewest_jobs_of_all_http_processes(tmp_path):
    # Worker 0 holds many jobs of other HTTP processes, which this process's own count cannot see.
    handles, executor = _routing_pool(tmp_path, 3)
    handles.load[0], handles.load[1], handles.load[2] = 9, 2, 4
    assert {executor._choose().index for _ in range(6)} == {1}
    # Its own jobs on their way count too: five sent to worker 1, which has counted two so far.
    executor.links[1].pending.update({i: None for i in range(5)})
    assert {executor._choose().index for _ in range(6)} == {2}
    handles.load[2] = 5
    assert {executor._choose().index for _ in range(6)} == {1, 2}  # equals take turns


def test_http_processes_start_their_turns_among_idle_workers_at_different_workers(tmp_path, monkeypatch):
    # Each process breaks ties from its own place (its index among the HTTP processes, else its
    # pid), so that idle workers are not herded.
    from puzzles_warp.server.store import SceneStore

    handles = pool.make_handles(multiprocessing.get_context("spawn"), 4, str(tmp_path))
    for i in range(4):
        handles.status[i] = pool.READY

    def first_choice(**kw) -> int:
        executor = pool.PoolExecutor(handles, SceneStore(tmp_path / "store"), **kw)
        for link in executor.links:
            link.writer = _Open()
        return executor._choose().index

    assert {first_choice(first_turn=i) for i in range(4)} == {0, 1, 2, 3}
    firsts = set()
    for pid in (1000, 1001, 1002, 1003):
        with monkeypatch.context() as m:  # (only while it is made: multiprocessing checks pids too)
            m.setattr(pool.os, "getpid", lambda pid=pid: pid)
            firsts.add(first_choice())
    assert firsts == {0, 1, 2, 3}


@pytest.mark.parametrize("inline", [True, False], ids=["inline copy", "copy in a thread"])
def test_an_http_process_copies_arena_bodies_out_and_gives_the_spans_back(tmp_path, monkeypatch, inline, h):
    # Bodies above INLINE_COPY_BYTES are copied out in a thread (the loop keeps serving); either way
    # the HTTP process's executor returns the worker's exact body and every span comes back.
    import time

    from puzzles_warp.server.store import SceneStore

    if not inline:
        monkeypatch.setattr(pool, "INLINE_COPY_BYTES", 0)
    exchange = tmp_path / "exchange"
    exchange.mkdir()
    settings = Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", warmup=False)
    handles = pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange))
    worker = PipelineWorker(settings, 0, handles, None)
    frames = sample_frames(1, 48, 64)
    sid = codec.scene_id(frames)
    worker.store.save(sid, frames)
    params = ClipParams(num_views=3, resolution=(40, 48))

    async def go():
        worker.executor.start()
        listener = worker.listen(handles.socket_path(0))
        handles.status[0] = pool.READY
        executor = pool.PoolExecutor(handles, SceneStore(tmp_path / "store"))
        executor.start()
        for _ in range(200):
            if executor.ready:
                break
            await asyncio.sleep(0.01)
        results = await asyncio.gather(*(executor.submit(ClipJob(sid, params, s, time.monotonic() + 60,
                                                                 encoding=ClipEncoding())) for s in range(4)))
        for _ in range(100):
            if worker.arena.used == 0:
                break
            await asyncio.sleep(0.01)
        used = worker.arena.used
        await executor.close(1)
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return results, used

    results, used = asyncio.run(go())
    aug = Augmentor("cpu")
    want = aug.scene_clips(aug.scene(frames), params, list(range(4)))
    for r, w in zip(results, want):
        w.meta["scene_id"] = sid
        # (the same clip; the header is padded up to the images that were placed in the span)
        assert isinstance(r.body, (memoryview, bytes)) and h.same_clip(bytes(r.body), codec.encode_clip(w))
        assert isinstance(r.body, memoryview) != inline
    assert used == 0
    # Their images went straight into their spans (the CPU device: no page-locking needed).
    assert worker.placement is not None and worker.placement.placed == 4 and worker.placement.held == 0


def _read_frame(sock) -> dict:
    """One answer frame from a blocking link socket."""
    import json

    def exactly(n):
        data = b""
        while len(data) < n:
            more = sock.recv(n - len(data))
            assert more, "the link closed"
            data += more
        return data

    (n,) = pool._LEN.unpack(exactly(pool._LEN.size))
    return json.loads(exactly(n))


def _direct_worker(tmp_path, **settings):
    exchange = tmp_path / "exchange"
    exchange.mkdir()
    worker = PipelineWorker(Settings(store=tmp_path / "store", pipeline_workers=1, device="cpu", warmup=False, **settings),
                            0, pool.make_handles(multiprocessing.get_context("spawn"), 1, str(exchange)), None)
    frames = sample_frames(1, 48, 64)
    sid = codec.scene_id(frames)
    worker.store.save(sid, frames)
    params = ClipParams(num_views=2, resolution=(32, 32)).model_dump_json()

    def job(job_id: int, seed: int, timeout_s: float = 60.0) -> bytes:
        import time

        return pool.pack({"id": job_id, "op": "clip", "scene": sid, "deadline": time.monotonic() + timeout_s,
                          "enqueued": time.monotonic(), "params": params, "seed": seed, "cache": True,
                          "enc": ClipEncoding().to_wire()})

    return worker, exchange, job


@pytest.mark.parametrize("copy_thread", [True, False])
def test_the_worker_thread_answers_a_clip_on_its_link_while_the_event_loop_is_blocked(tmp_path, copy_thread):
    # The point of answering on the worker thread: an answer does not wait for the event loop. The
    # loop reads the job, then is held for 1.5 s; the batch (0.3 s of delay, then the clip) ends
    # well before that, and its answer must arrive meanwhile.
    import threading
    import time

    worker, exchange, job = _direct_worker(tmp_path, worker_delay_ms=300, body_copy_thread=copy_thread)
    got: dict = {}

    def client():
        sock, arena = pool._connect(path)
        sock.settimeout(30)
        got["sent"] = time.monotonic()
        sock.sendall(job(1, 5))
        answer = _read_frame(sock)
        got["at"] = time.monotonic()
        off, _, nbytes = answer["arena"]
        got["seed"] = codec.decode_clip(arena[off:off + nbytes]).meta["seed"]
        sock.sendall(pool.pack({"op": "free", "span": answer["arena"][:2]}))
        got["answer"] = answer
        sock.close()
        arena.close()

    path = str(exchange / "link.sock")

    async def go():
        worker.executor.start()
        listener = worker.listen(path)
        thread = threading.Thread(target=client)
        thread.start()
        while not worker.handles.load[0]:  # the loop has read the job
            await asyncio.sleep(0.005)
        held = time.monotonic()
        # Meanwhile the worker thread publishes its running batch for the HTTP processes' routing.
        while not worker.handles.forecast[1]:
            time.sleep(0.005)
        # (from the job's sending: the loop may see the job only after its batch started)
        got["forecast"] = (worker.handles.forecast[0] - got["sent"], worker.handles.forecast[1])
        time.sleep(1.5)  # the event loop is blocked: no callback of it runs
        released = time.monotonic()
        await asyncio.to_thread(thread.join, 30)
        for _ in range(200):
            if worker.arena.used == 0 and worker.handles.load[0] == 0:
                break
            await asyncio.sleep(0.01)
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return held, released

    held, released = asyncio.run(go())
    assert got["answer"]["ok"] and got["seed"] == 5
    assert held < got["at"] < released - 0.5, (held, got["at"], released)
    ends_in, running = got["forecast"]
    assert running == 1 and 0 < ends_in < 1.0, got["forecast"]  # (a batch of one, ending soon)
    assert worker.handles.forecast[1] == 0 and worker.handles.forecast[2] > 0  # idle again; its cost learned
    assert worker.arena.used == 0 and worker.handles.load[0] == 0


def test_a_clip_still_queued_at_its_deadline_is_answered_504_then(tmp_path):
    # Job 1 holds the worker for its 0.6 s of delay; job 2, queued behind it with a 0.2 s deadline,
    # is answered 504 at that deadline (by the worker's one expiry timer), not once the worker
    # reaches it, and is never computed.
    import time

    worker, exchange, job = _direct_worker(tmp_path, worker_delay_ms=600, batch_window_ms=0)
    path = str(exchange / "link.sock")

    async def go():
        listener, arena, reader, writer = await _open_link(worker, path)
        writer.write(job(1, 0))
        await asyncio.sleep(0.1)  # job 1 is in the worker's batch
        sent = time.monotonic()
        writer.write(job(2, 1, timeout_s=0.2))
        first = await asyncio.wait_for(pool.read_doc(reader), 30)
        first_at = time.monotonic() - sent
        second = await asyncio.wait_for(pool.read_doc(reader), 30)
        writer.write(pool.pack({"op": "free", "span": second["arena"][:2]}))
        await writer.drain()
        for _ in range(100):
            if worker.arena.used == 0:
                break
            await asyncio.sleep(0.01)
        used, load = worker.arena.used, worker.handles.load[0]
        writer.close()
        arena.close()
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return first, first_at, second, used, load

    first, first_at, second, used, load = asyncio.run(go())
    assert (first["id"], first["ok"], first["status"], first["code"]) == (2, False, 504, "deadline_exceeded")
    assert 0.15 < first_at < 0.45, first_at
    assert second["id"] == 1 and second["ok"]
    assert (used, load) == (0, 0)
    sample = worker.metrics.registry.get_sample_value
    assert sample("puzzles_warp_jobs_total", {"outcome": "expired"}) == 1
    assert sample("puzzles_warp_compute_seconds_count") == 1  # job 2 was skipped, not computed
    assert not sample("puzzles_warp_jobs_total", {"outcome": "cancelled"})


def test_a_job_the_worker_cannot_read_is_answered_400_and_the_link_stays(tmp_path):
    worker, exchange, job = _direct_worker(tmp_path)
    path = str(exchange / "link.sock")
    bad = pool.pack({"id": 7, "op": "clip", "scene": "x", "deadline": 1e18, "params": '{"num_views": -3}',
                     "seed": 0, "cache": True, "enc": ClipEncoding().to_wire()})
    bad += pool.pack({"id": 9, "op": "clip", "scene": "x", "deadline": 1e18, "params": "{}", "seed": 0,
                      "cache": True, "enc": ["safetensors"]})  # an encoding of the wrong length

    async def go():
        listener, arena, reader, writer = await _open_link(worker, path)
        writer.write(bad + job(8, 2))
        answers = [await asyncio.wait_for(pool.read_doc(reader), 30) for _ in range(3)]
        writer.close()
        arena.close()
        worker.stop_listening(listener)
        await worker.executor.close(10)
        return answers

    refused, unreadable, made = asyncio.run(go())
    assert (refused["id"], refused["ok"], refused["status"], refused["code"]) == (7, False, 400, "malformed")
    assert (unreadable["id"], unreadable["status"], unreadable["code"]) == (9, 400, "malformed")
    assert made["id"] == 8 and made["ok"]


def test_a_job_goes_to_the_worker_that_answers_it_soonest_not_the_one_holding_fewest_jobs(tmp_path):
    # Worker 0 is about to finish a batch of 4; worker 1 has just begun a batch of 1. By jobs held,
    # worker 1 would win; by expected wait (1 ms left, then a batch of one) worker 0 does.
    import time

    from puzzles_warp.server.forecast import CostModel, Forecast

    handles, executor = _routing_pool(tmp_path, 2)
    forecasts = [Forecast(handles.forecast, i, CostModel(fixed_s=0.010, per_clip_s=0.003)) for i in range(2)]
    now = time.monotonic()
    forecasts[0].started(4, now - 0.021)  # expected to end at now + 1 ms
    forecasts[1].started(1, now)  # expected to end at now + 13 ms
    handles.load[0], handles.load[1] = 4, 1
    assert {executor._choose().index for _ in range(4)} == {0}
    # Five jobs queued at worker 0 make its next batch longer (1 + 10 + 6 x 3 = 29 ms) than
    # waiting for worker 1 (13 + 10 + 3 = 26 ms).
    handles.load[0] = 9
    assert {executor._choose().index for _ in range(4)} == {1}


def test_idle_workers_take_turns_whatever_costs_they_have_learned(tmp_path):
    # A quiet service's jobs are spread over its idle workers: their expected waits use the mean
    # cost model, so a worker that learned a cheaper model (noise, or its scene's preparation in
    # another's first batch) does not take every job.
    from puzzles_warp.server.forecast import CostModel, Forecast

    handles, executor = _routing_pool(tmp_path, 3)
    Forecast(handles.forecast, 0, CostModel(fixed_s=0.004, per_clip_s=0.001))
    Forecast(handles.forecast, 1, CostModel(fixed_s=0.030, per_clip_s=0.009))  # (2 never published)
    assert {executor._choose().index for _ in range(6)} == {0, 1, 2}


def test_an_accept_that_fails_for_want_of_descriptors_pauses_instead_of_spinning(tmp_path, monkeypatch):
    # The listener stays readable while the connection waits in its backlog: after EMFILE the
    # worker stops watching it for ACCEPT_RETRY_S, then accepts again.
    import errno
    import socket
    import time

    from puzzles_warp.server import pipeline_worker

    monkeypatch.setattr(pipeline_worker, "ACCEPT_RETRY_S", 0.1)
    worker, exchange, _ = _direct_worker(tmp_path)
    ours, theirs = socket.socketpair()
    calls = []

    class Listener:  # readable (a byte waits on ``ours``), and out of descriptors once
        def fileno(self):
            return ours.fileno()

        def accept(self):
            calls.append(time.monotonic())
            if len(calls) == 1:
                raise OSError(errno.EMFILE, "Too many open files")
            ours.recv(1)  # (nothing readable any more)
            raise BlockingIOError

    async def go():
        worker._loop = loop = asyncio.get_running_loop()
        theirs.send(b"x")
        listener = Listener()
        loop.add_reader(ours.fileno(), worker._accept, listener)
        await asyncio.sleep(0.3)
        loop.remove_reader(ours.fileno())

    try:
        asyncio.run(go())
    finally:
        ours.close()
        theirs.close()
    assert len(calls) == 2 and 0.09 < calls[1] - calls[0] < 0.25, calls
