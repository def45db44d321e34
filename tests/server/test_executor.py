"""The worker in process: batching and grouping, deadlines, cancellation, the byte-bounded LRU,
lazy loading, back-pressure and drain."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.errors import DeadlineExceeded, Draining, QueueFull, SceneNotFound
from puzzles_warp.server.executor import ClipJob, ClipResult, PrepareJob, SceneInfo, ThreadExecutor

P4 = ClipParams(num_views=4, resolution=(48, 48))
P2 = ClipParams(num_views=2, resolution=(32, 32))


def _far() -> float:
    return time.monotonic() + 60.0


def _sample(ex: ThreadExecutor, name: str, **labels) -> float:
    return ex.metrics.registry.get_sample_value(name, labels) or 0.0


@pytest.fixture(scope="module")
def scenes():
    return {"a" * 32: sample_frames(1, 60, 80, seed=1), "b" * 32: sample_frames(1, 60, 80, seed=2)}


def test_jobs_are_batched_and_grouped_by_scene_and_params(scenes, h):
    # The delay holds the worker on a first, lone job while the others queue up behind it.
    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0)
    a, b = "a" * 32, "b" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        await ex.submit(PrepareJob(b, scenes[b], _far()))
        first = asyncio.ensure_future(ex.submit(ClipJob(a, P4, 99, _far())))
        await asyncio.sleep(0.1)
        jobs = [ClipJob(a, P4, s, _far()) for s in range(5)] + [ClipJob(a, P2, s, _far()) for s in range(2)] \
            + [ClipJob(b, P4, s, _far()) for s in range(3)]
        results = await asyncio.gather(*(ex.submit(j) for j in jobs))
        return await first, jobs, results

    first, jobs, results = h.run_executor(ex, go)
    assert first.batch_size == 1
    sizes = [r.batch_size for r in results]
    assert sizes == [5] * 5 + [2] * 2 + [3] * 3, sizes
    aug = Augmentor("cpu")
    for key in {(j.scene_id, j.params) for j in jobs}:
        sid, params = key
        mine = [(j, r) for j, r in zip(jobs, results) if (j.scene_id, j.params) == key]
        ref = aug.scene_clips(aug.scene(scenes[sid]), params, [j.seed for j, _ in mine])
        for (j, r), want in zip(mine, ref):
            assert isinstance(r, ClipResult) and r.clip.meta["seed"] == j.seed
            for x, y in zip(r.clip.views, want.views):
                assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth)
    assert _sample(ex, "puzzles_warp_batch_size_sum") == 1 + 5 + 2 + 3


def test_a_batch_stops_before_the_job_that_would_pass_its_pixel_bound(scenes, h):
    # P4 clips are 4 x 48 x 48 = 9,216 output pixels: a bound of 20,000 holds two of them, and a
    # batch always takes its first job even when that alone is over the bound.
    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0, max_batch_pixels=20_000)
    big = ClipParams(num_views=4, resolution=(96, 96))
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        first = asyncio.ensure_future(ex.submit(ClipJob(a, P4, 99, _far())))
        await asyncio.sleep(0.1)
        jobs = [ClipJob(a, P4, s, _far()) for s in range(5)] + [ClipJob(a, big, 7, _far())]
        results = await asyncio.gather(*(ex.submit(j) for j in jobs))
        return await first, results

    first, results = h.run_executor(ex, go)
    assert first.batch_size == 1
    assert [r.batch_size for r in results] == [2, 2, 2, 2, 1, 1]


def test_only_an_idle_worker_waits_the_batch_window(scenes, h):
    # An idle worker holds its first job for the window and batches what arrives meanwhile; jobs
    # that queued while a batch ran have waited already and go at once, without a second window.
    window, delay = 1.5, 0.8
    ex = ThreadExecutor("cpu", warm=False, delay_s=delay, batch_window_s=window)
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        # The prepare's answer comes before its batch ends: let the worker go back to waiting idle.
        while ex._in_flight:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        t0 = time.monotonic()
        first = [asyncio.ensure_future(ex.submit(ClipJob(a, P2, s, _far()))) for s in (1, 2)]
        await asyncio.sleep(0.2)
        first.append(asyncio.ensure_future(ex.submit(ClipJob(a, P2, 3, _far()))))  # inside the window
        # The window ends at ~1.5 s and the batch then runs for at least the delay (to ~2.3 s).
        await asyncio.sleep(window + 0.3 - 0.2)
        queued = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 4, _far())))
        done_first = await asyncio.gather(*first)
        t_first = time.monotonic() - t0
        done_queued = await queued
        return done_first, t_first, done_queued, time.monotonic() - t0

    done_first, t_first, done_queued, t_all = h.run_executor(ex, go)
    assert [r.batch_size for r in done_first] == [3, 3, 3]
    assert t_first >= window + delay  # the idle worker waited the whole window for company
    assert done_queued.batch_size == 1
    # It queued while the first batch ran, so its own batch (the delay, ~0.8 s) began as that one
    # ended; waiting a second window first would make this >= window + delay (2.3 s).
    assert t_all - t_first < window, (t_first, t_all)


def test_expired_and_cancelled_jobs_are_not_computed(scenes, h):
    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0)
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        computed_before = _sample(ex, "puzzles_warp_batch_size_sum")
        hold = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 0, _far())))
        await asyncio.sleep(0.1)
        expired = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 1, time.monotonic() + 0.05)))
        cancelled = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 2, _far())))
        await asyncio.sleep(0.05)
        cancelled.cancel()
        await hold
        with pytest.raises(DeadlineExceeded):
            await expired
        with pytest.raises(asyncio.CancelledError):
            await cancelled
        return computed_before

    batches_before = h.run_executor(ex, go)
    assert _sample(ex, "puzzles_warp_batch_size_sum") - batches_before == 1, "only the held job was computed"
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="expired") == 1
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="cancelled") == 1


def test_await_answer_deadlines_taken_jobs_and_late_results():
    """await_answer alone: a job past its deadline before it was awaited is answered at once; a
    job a worker took is awaited past its deadline; a result that came just before the request went
    away is handed to drop; a request that goes away cancels its queued job."""
    from puzzles_warp.server.executor import _Pending, answer, await_answer

    async def go():
        loop = asyncio.get_running_loop()
        job = lambda dt: ClipJob("a" * 32, P2, 0, time.monotonic() + dt)  # noqa: E731
        expired = []
        late = _Pending(job(-1.0), loop.create_future(), loop, time.monotonic())
        with pytest.raises(DeadlineExceeded):
            await await_answer(late, lambda: expired.append(1))
        assert late.expired and late.future.cancelled() and expired == [1]

        taken = _Pending(job(0.02), loop.create_future(), loop, time.monotonic())
        taken.taken = True
        loop.call_later(0.1, answer, taken, "result")
        assert await await_answer(taken, lambda: expired.append(2)) == "result" and expired == [1]

        dropped = []
        done = _Pending(job(60.0), loop.create_future(), loop, time.monotonic())
        waiter = asyncio.ensure_future(await_answer(done, lambda: None, dropped.append))
        await asyncio.sleep(0)
        done.future.set_result("body")
        waiter.cancel()  # (before the waiter resumed with the result)
        with pytest.raises(asyncio.CancelledError):
            await waiter
        assert dropped == ["body"]

        queued = _Pending(job(60.0), loop.create_future(), loop, time.monotonic())
        waiter = asyncio.ensure_future(await_answer(queued, lambda: expired.append(3)))
        await asyncio.sleep(0)
        waiter.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiter
        assert queued.future.cancelled() and not queued.expired and expired == [1]

    asyncio.run(go())


def test_a_full_queue_of_cancelled_jobs_makes_room_for_a_live_one(scenes, h):
    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0, queue_size=1)
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        hold = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 0, _far())))
        await asyncio.sleep(0.1)  # computing: the queue is empty again
        gone = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 1, _far())))
        await asyncio.sleep(0.02)  # queued: the queue is full
        gone.cancel()
        await asyncio.sleep(0)
        live = await ex.submit(ClipJob(a, P2, 2, _far()))  # not QueueFull: the cancelled job is purged
        await hold
        return live

    live = h.run_executor(ex, go)
    assert live.clip.meta["seed"] == 2
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="cancelled") == 1  # counted once
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="ok") == 3  # prepare, hold, live


def test_queue_bound_raises_queue_full_and_drain_refuses_new_jobs(scenes, h):
    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0, queue_size=1, retry_after_s=3)
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        running = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 0, _far())))
        await asyncio.sleep(0.1)
        queued = asyncio.ensure_future(ex.submit(ClipJob(a, P2, 1, _far())))
        await asyncio.sleep(0.02)
        assert ex.queue_depth() == 1
        with pytest.raises(QueueFull) as full:
            await ex.submit(ClipJob(a, P2, 2, _far()))
        assert full.value.status == 429 and full.value.headers["Retry-After"] == "3"
        ex.begin_drain()
        assert ex.draining and not ex.ready
        with pytest.raises(Draining) as drain:
            await ex.submit(ClipJob(a, P2, 3, _far()))
        assert drain.value.status == 503
        # Work accepted before the drain still completes.
        return await running, await queued

    r0, r1 = h.run_executor(ex, go)
    assert r0.clip.meta["seed"] == 0 and r1.clip.meta["seed"] == 1


def test_lru_is_byte_bounded_and_reloads_through_the_loader(scenes, h):
    a, b = "a" * 32, "b" * 32
    loads = []

    def loader(sid):
        loads.append(sid)
        return scenes.get(sid)

    probe = Augmentor("cpu").scene(scenes[a]).nbytes
    ex = ThreadExecutor("cpu", warm=False, cache_bytes=int(probe * 1.5), loader=loader)

    async def go():
        info = await ex.submit(PrepareJob(a, scenes[a], _far()))
        assert isinstance(info, SceneInfo) and info.device_bytes == probe
        assert ex.resident() == (1, probe) and ex.has_scene(a)
        await ex.submit(PrepareJob(b, scenes[b], _far()))
        assert ex.resident() == (1, probe) and not ex.has_scene(a) and ex.has_scene(b), "a was evicted"
        r = await ex.submit(ClipJob(a, P2, 0, _far()))  # a miss: loaded back lazily
        assert loads == [a] and ex.has_scene(a) and not ex.has_scene(b)
        with pytest.raises(SceneNotFound):
            await ex.submit(ClipJob("c" * 32, P2, 0, _far()))
        assert ex.drop_scene(a) and not ex.drop_scene(a) and ex.resident() == (0, 0)
        # One-shot jobs (cache=False) do not enter the cache.
        await ex.submit(ClipJob(b, P2, 0, _far(), frames=scenes[b], cache=False))
        assert ex.resident() == (0, 0)
        return r

    assert h.run_executor(ex, go).clip.meta["seed"] == 0


def test_a_scene_prepared_from_stored_frames_is_kept_only_while_its_file_is_there(scenes, h):
    # The store is asked once such a copy is cached (a DELETE may have removed the file since the
    # frames were read), and only then: a clip of a resident scene, or of frames not from the
    # store, makes no stat.
    a, b = "a" * 32, "b" * 32
    files, asked = {a}, []

    def is_stored(sid):
        asked.append(sid)
        return sid in files

    ex = ThreadExecutor("cpu", warm=False, batch_window_s=0.0, is_stored=is_stored,
                        loader=lambda sid: scenes[sid] if sid in files else None)

    async def go():
        kept = await ex.submit(ClipJob(a, P2, 0, _far(), frames=scenes[a], stored=True))
        gone = await ex.submit(ClipJob(b, P2, 0, _far(), frames=scenes[b], stored=True))
        a_then, b_then = ex.has_scene(a), ex.has_scene(b)
        await ex.submit(ClipJob(a, P2, 1, _far()))  # resident: no stat
        ex.drop_scene(a)
        await ex.submit(ClipJob(a, P2, 2, _far()))  # through the loader: a stat
        await ex.submit(ClipJob(b, P2, 1, _far(), frames=scenes[b]))  # not from the store: kept, no stat
        return kept, gone, a_then, b_then

    kept, gone, a_then, b_then = h.run_executor(ex, go)
    assert kept.clip is not None and gone.clip is not None  # (both clips are made)
    assert a_then and not b_then
    assert asked == [a, b, a]
    assert ex.has_scene(a) and ex.has_scene(b)


def test_scene_larger_than_the_cache_is_refused(scenes, h):
    ex = ThreadExecutor("cpu", warm=False, cache_bytes=1000)

    async def go():
        with pytest.raises(Exception) as e:
            await ex.submit(PrepareJob("a" * 32, scenes["a" * 32], _far()))
        return e.value

    err = h.run_executor(ex, go)
    assert err.status == 422 and err.code == "scene_too_large"


def test_warmup_sets_ready_and_a_bad_device_fails_at_start(h):
    ex = ThreadExecutor("cpu", warm=True)

    async def go():
        for _ in range(600):
            if ex.ready:
                return True
            await asyncio.sleep(0.05)
        return False

    assert h.run_executor(ex, go)
    with pytest.raises(Exception):
        ThreadExecutor("cuda:7", warm=False).start()


def test_clips_are_encoded_on_the_worker_thread_when_asked(scenes, h):
    from puzzles_warp import codec
    from puzzles_warp.server.encoding import ClipEncoding, encode_on_worker
    from puzzles_warp.server.errors import ApiError

    threads = []
    inner = encode_on_worker()

    def finish(job, result):
        import threading

        threads.append(threading.current_thread().name)
        if job.seed == 13:
            raise ValueError("a broken encoder")
        return inner(job, result)

    ex = ThreadExecutor("cpu", warm=False, finish_clip=finish)
    a = "a" * 32

    async def go():
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        clip = await ex.submit(ClipJob(a, P2, 3, _far(), encoding=ClipEncoding(depth_dtype="float16")))
        sheet = await ex.submit(ClipJob(a, P2, 3, _far(), encoding=ClipEncoding("png")))
        with pytest.raises(ApiError) as broken:
            await ex.submit(ClipJob(a, P2, 13, _far()))
        return clip, sheet, broken.value

    clip, sheet, broken = h.run_executor(ex, go)
    assert set(threads) == {"puzzles-warp-worker-0"}
    # The safetensors body is made there; the clip itself is dropped once encoded.
    assert clip.clip is None and clip.body is not None and clip.encode_s > 0
    aug = Augmentor("cpu")
    want = aug.scene_clips(aug.scene(scenes[a]), P2, [3])[0]
    want.meta["scene_id"] = a
    assert h.same_clip(bytes(clip.body), codec.encode_clip(want, depth_dtype="float16"))
    # Contact sheets stay with the route (slow PNG compression off the worker thread).
    assert sheet.body is None and sheet.clip is not None
    assert broken.status == 500 and broken.code == "internal"


def test_the_batch_clock_restarts_at_each_step_and_stops_at_the_end_of_the_batch(scenes, h):
    # The delay holds each batch before its first step, long enough to look at it meanwhile. (The
    # window makes the idle worker wait for the second clip job: without it, the worker thread could
    # take the first alone before the event loop queued the second.)
    ex = ThreadExecutor("cpu", warm=False, delay_s=1.0, batch_window_s=0.2)
    a = "a" * 32
    marks: list[tuple[float, bool]] = []
    ex.watch_batches(lambda started, warming: marks.append((started, warming)))

    async def go():
        idle = ex.busy()
        await ex.submit(PrepareJob(a, scenes[a], _far()))
        before = time.monotonic()
        # Two groups (two params): two steps in one batch.
        jobs = [asyncio.ensure_future(ex.submit(ClipJob(a, p, 1, _far()))) for p in (P2, P4)]
        await asyncio.sleep(0.5)  # (the window, then 0.3 s into the batch's delay)
        during = ex.busy()
        await asyncio.gather(*jobs)  # (answered from inside their batch: the batch ends just after)
        return idle, before, during

    idle, before, during = h.run_executor(ex, go)
    assert idle == (0.0, False) and ex.busy() == (0.0, False)
    assert 0.25 < during[0] < 1.0 and not during[1]
    assert not any(w for _, w in marks)  # (no warm-up here)
    t = [m for m, _ in marks]
    # The upload's batch: its start, its one step, 0 at its end; the clips' batch: its start, one
    # step per group, 0.
    assert len(t) == 7 and t[2] == t[6] == 0.0, t
    assert 0 < t[0] < before <= t[3] < before + 0.5
    assert t[1] - t[0] >= 1.0 and t[4] - t[3] >= 1.0 and t[5] > t[4]  # (each first step after the delay)


def test_the_warm_up_is_a_step_of_its_own(h):
    ex = ThreadExecutor("cpu", warm=True)
    marks: list[tuple[float, bool]] = []
    ex.watch_batches(lambda started, warming: marks.append((started, warming)))

    async def go():
        while not ex.ready:
            await asyncio.sleep(0.01)

    h.run_executor(ex, go)
    assert len(marks) == 2 and marks[0][0] > 0 and marks[0][1] and marks[1] == (0.0, False), marks


def test_the_forecast_hears_of_each_batch_and_whether_it_prepared_a_scene(scenes, h):
    # The first clip of a scene not resident prepares it (the loader's frames): that batch is not
    # typical of the worker's costs; the next one is.
    calls = []

    class Recorder:
        def started(self, jobs, now):
            calls.append(("started", jobs))

        def unanswered(self, jobs):
            calls.append(("unanswered", jobs))

        def finished(self, jobs, seconds, typical=True):
            calls.append(("finished", jobs, typical))
            assert seconds > 0

    a = "a" * 32
    ex = ThreadExecutor("cpu", warm=False, batch_window_s=0.0, loader=scenes.get, forecast=Recorder())

    async def go():
        await ex.submit(ClipJob(a, P2, 1, _far()))
        await ex.submit(ClipJob(a, P2, 2, _far()))

    h.run_executor(ex, go)
    assert calls == [("started", 1), ("unanswered", 0), ("finished", 1, False),
                     ("started", 1), ("unanswered", 0), ("finished", 1, True)]
