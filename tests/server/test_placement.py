"""Clip bodies laid out in the arena before their images leave the device (server/placement.py,
``PipelineWorker._write_body``): the bodies are the clips, misses and failures give every span back."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.arena import BodyArena
from puzzles_warp.server.encoding import ClipEncoding
from puzzles_warp.server.errors import ApiError
from puzzles_warp.server.executor import ClipJob, ClipResult, PrepareJob, ThreadExecutor
from puzzles_warp.server.metrics import Metrics
from puzzles_warp.server.pipeline_worker import PipelineWorker
from puzzles_warp.server.placement import BodyPlacement
from puzzles_warp.server.settings import Settings

PARAMS = ClipParams(num_views=3, resolution=(40, 48))


def _job(seed=0, **enc) -> ClipJob:
    return ClipJob("c" * 32, PARAMS, seed, 1e18, encoding=ClipEncoding(**enc))


@pytest.fixture
def arena():
    a = BodyArena(4 << 20)
    yield a
    a.close()


def test_a_reservation_is_the_body_layout_of_its_encoding(arena):
    place = BodyPlacement(arena)
    M, (H, W) = PARAMS.num_views, PARAMS.resolution
    job = _job()
    got = place.reserve(job, (M, H, W))
    assert sorted(got) == ["depth", "rgb"] and place.held == 1
    layout, size = codec.clip_data_layout(M, H, W)
    room = place.room(M)
    assert room % 8 == 0 and arena.used >= room + size
    base = np.frombuffer(arena.map, np.uint8).ctypes.data
    res = place.take(job)
    assert res.data_at == room and place.held == 0 and place.take(job) is None
    for name in ("rgb", "depth"):
        off, shape, dt = layout[name]
        assert got[name].shape == shape and got[name].dtype == dt
        assert got[name].ctypes.data == base + res.offset + room + off
    arena.free(res.offset, res.length)
    # valid travels placed when asked for; float16 depth is converted by the encode's copy.
    assert sorted(place.reserve(_job(1, include_valid=True), (M, H, W))) == ["depth", "rgb", "valid"]
    assert sorted(place.reserve(_job(2, depth_dtype="float16", include_pts3d=True), (M, H, W))) == ["rgb"]
    assert place.reserve(_job(3, kind="png"), (M, H, W)) is None
    assert place.held == 2


def test_reserving_again_releasing_and_a_full_arena_leave_no_span_behind(arena):
    place = BodyPlacement(arena)
    job = _job()
    place.reserve(job, (3, 40, 48))
    used = arena.used
    place.reserve(job, (3, 40, 48))  # (a batch rerun one by one: the job's first span goes back)
    assert arena.used == used and place.held == 1
    place.release(job)
    place.release(job)
    assert arena.used == 0 and place.held == 0
    assert place.reserve(_job(), (64, 224, 224)) is None and arena.used == 0  # (no room: the copy path)


def test_header_room_is_learnt_and_only_grows(arena):
    place = BodyPlacement(arena)
    first = place.room(8)
    place.learn(8, 8000)
    assert place.room(8) >= 8 + 8000 and place.room(8) % 8 == 0
    grown = place.room(8)
    place.learn(8, 100)
    assert place.room(8) == grown
    place.learn(8, 9000)
    assert place.room(8) > grown
    assert place.room(1) < first  # (another view count keeps its own first guess)


def _worker(arena) -> PipelineWorker:
    worker = object.__new__(PipelineWorker)  # (only what _write_body uses)
    worker.arena = arena
    worker.metrics = Metrics()
    worker.placement = BodyPlacement(arena, worker.metrics.bodies_placed)
    worker._copier = ThreadPoolExecutor(1)
    worker.settings = Settings(body_copy_thread=True)
    worker._unclaimed = {}
    worker._arena_full_warned = float("-inf")
    worker.index = 0
    return worker


@pytest.mark.parametrize("fits", [True, False], ids=["header fits", "header misses its room"])
def test_placed_bodies_are_the_clips_and_a_miss_is_copied_out_of_its_reservation(arena, h, fits):
    aug = Augmentor("cpu")
    frames = sample_frames(1, 48, 64, seed=2)
    scene = aug.scene(frames)
    worker = _worker(arena)
    jobs = [_job(s) for s in range(3)]
    if not fits:
        worker.placement._room[PARAMS.num_views] = 64
    clips = aug.scene_clips(scene, PARAMS, [0, 1, 2], lambda c, shape: worker.placement.reserve(jobs[c], shape))
    want = aug.scene_clips(scene, PARAMS, [0, 1, 2])
    try:
        spans = []
        for job, clip, w in zip(jobs, clips, want):
            r = ClipResult(clip=clip, sources=frames, queue_wait_s=0.0, compute_s=0.0, batch_size=3)
            worker._write_body(job, r, job.encoding)
            if r.copy_done is not None:
                r.copy_done.result(timeout=10)
            assert r.body_span is not None and r.body_path is None
            off, length, nbytes = r.body_span
            assert h.same_clip(bytes(arena.map[off:off + nbytes]), codec.encode_clip(w))
            spans.append((off, length))
        assert worker.placement.held == 0
        # (reserved before any was encoded: every one of the batch misses, and teaches the room)
        assert (worker.placement.placed, worker.placement.missed) == ((3, 0) if fits else (0, 3))
        reg = worker.metrics.registry
        assert reg.get_sample_value("puzzles_warp_bodies_placed_total", {"outcome": "placed" if fits else "missed"}) == 3
        assert worker.placement.room(PARAMS.num_views) >= 8 + max(codec.clip_header_length(w) for w in want)
        assert arena.used == sum(length for _, length in spans)  # (no reservation left behind)
        for off, length in spans:
            arena.free(off, length)
        assert arena.used == 0
    finally:
        worker._copier.shutdown(wait=True)


def test_a_placed_body_that_fails_to_encode_gives_its_span_back(arena):
    """float16 depth beyond its range: the job's 422, and its reservation freed."""
    from puzzles_warp.errors import InputError

    aug = Augmentor("cpu")
    from puzzles_warp.types import Frame

    f = sample_frames(1, 48, 64, seed=2)[0]
    frames = [Frame(rgb=f.rgb, depth=f.depth * np.float32(1e5), K=f.K)]  # (beyond float16's 65504)
    worker = _worker(arena)
    job = _job(0, depth_dtype="float16")
    (clip,) = aug.scene_clips(aug.scene(frames), PARAMS, [0], lambda c, shape: worker.placement.reserve(job, shape))
    try:
        with pytest.raises(InputError):
            worker._write_body(job, ClipResult(clip=clip, sources=frames, queue_wait_s=0.0, compute_s=0.0,
                                               batch_size=1), job.encoding)
        assert arena.used == 0 and worker.placement.held == 0
    finally:
        worker._copier.shutdown(wait=True)


def test_a_batch_places_its_images_in_the_arena_on_every_device(device, arena, h):
    """The worker's path on each device: on CUDA the arena is page-locked first and the device
    copies straight into the bodies' spans (a DMA); the bodies are the clips of an unplaced batch."""
    import warp as wp

    aug = Augmentor(device)
    if aug.device.is_cuda:
        assert arena.register_cuda(aug.device.context) and arena.page_locked
        assert arena.register_cuda(aug.device.context)  # (once is enough)
    frames = sample_frames(1, 48, 64, seed=4)
    scene = aug.scene(frames)
    worker = _worker(arena)
    worker.settings = Settings()
    jobs = [_job(s, include_valid=s == 1) for s in range(3)]
    clips = aug.scene_clips(scene, PARAMS, [0, 1, 2], lambda c, shape: worker.placement.reserve(jobs[c], shape))
    want = Augmentor(device).scene_clips(scene, PARAMS, [0, 1, 2])
    try:
        for job, clip, w in zip(jobs, clips, want):
            r = ClipResult(clip=clip, sources=frames, queue_wait_s=0.0, compute_s=0.0, batch_size=3)
            worker._write_body(job, r, job.encoding)
            off, length, nbytes = r.body_span
            assert h.same_clip(bytes(arena.map[off:off + nbytes]),
                               codec.encode_clip(w, include_valid=job.encoding.include_valid))
            arena.free(off, length)
        assert (worker.placement.placed, worker.placement.held, arena.used) == (3, 0, 0)
    finally:
        worker._copier.shutdown(wait=True)
        wp.synchronize()


def test_a_header_that_misses_with_the_arena_full_goes_to_a_file_after_its_reservation_is_copied(arena, h, tmp_path):
    aug = Augmentor("cpu")
    frames = sample_frames(1, 48, 64, seed=2)
    scene = aug.scene(frames)
    worker = _worker(arena)
    worker.settings = Settings()
    worker._body_path = lambda suffix: str(tmp_path / f"body.{suffix}")
    worker.placement._room[PARAMS.num_views] = 64
    job = _job(0)
    (clip,) = aug.scene_clips(scene, PARAMS, [0], lambda c, shape: worker.placement.reserve(job, shape))
    filler = arena.alloc(arena.size - arena.used)  # (no room left for a new span)
    try:
        r = ClipResult(clip=clip, sources=frames, queue_wait_s=0.0, compute_s=0.0, batch_size=1)
        worker._write_body(job, r, job.encoding)
        assert r.body_span is None and r.body_path == str(tmp_path / "body.body")
        assert h.same_clip((tmp_path / "body.body").read_bytes(), codec.encode_clip(aug.scene_clips(scene, PARAMS, [0])[0]))
        arena.free(*filler)
        assert arena.used == 0 and worker.placement.held == 0 and worker.placement.missed == 1
    finally:
        worker._copier.shutdown(wait=True)


def test_the_executor_releases_what_a_failed_or_refused_job_kept(arena, h):
    """A batch that fails after placing its clips is rerun one by one (each job placed again, its
    first span given back first); a job whose finisher refuses it without taking its reservation
    has it released after the batch: no span is left, none is freed twice."""
    place = BodyPlacement(arena)
    sid = "d" * 32
    frames = sample_frames(1, 48, 64, seed=5)
    taken = []

    def finish(job, result):
        if job.seed == 13:
            raise ApiError(503, "refused without taking its span", code="unavailable")
        res = place.take(job)
        assert res is not None  # (placed: the clip's images are views of its span)
        assert np.shares_memory(result.clip.views[0].rgb, np.frombuffer(arena.map, np.uint8))
        taken.append(res)
        arena.free(res.offset, res.length)
        return result

    ex = ThreadExecutor("cpu", warm=False, delay_s=0.3, batch_window_s=0.0, place_clip=place.reserve,
                        release_clip=place.release, finish_clip=finish)
    failed = []

    async def go():
        await ex.submit(PrepareJob(sid, frames, 1e18))
        real = ex.aug.scene_clips

        def flaky(scene, params, seeds, into=None):
            clips = real(scene, params, seeds, into)
            if len(seeds) > 1:
                failed.append(arena.used)
                raise RuntimeError("a batch that fails after its images were placed")
            return clips

        ex.aug.scene_clips = flaky
        first = asyncio.ensure_future(ex.submit(ClipJob(sid, PARAMS, 1, 1e18)))
        await asyncio.sleep(0.1)
        jobs = [ClipJob(sid, PARAMS, s, 1e18) for s in (11, 12, 13, 14)]
        results = await asyncio.gather(*(ex.submit(j) for j in jobs), return_exceptions=True)
        return await first, results

    first, results = h.run_executor(ex, go)
    assert failed and failed[0] > 0  # (the failing batch held its four spans)
    assert first.clip.meta["seed"] == 1
    assert [getattr(r, "status", None) for r in results] == [None, None, 503, None]
    assert [r.clip.meta["seed"] for i, r in enumerate(results) if i != 2] == [11, 12, 14]
    assert len(taken) == 4 and place.held == 0 and arena.used == 0


def test_registering_reports_a_driver_that_refuses(monkeypatch, arena):
    """register_cuda's ctypes calls: a failed context push or registration is False (the worker
    then stages and copies), a success is kept, and closing unregisters."""
    import ctypes

    calls = []

    class FakeCuda:
        def __init__(self, push=0, register=0):
            self.push, self.register = push, register

        def cuCtxPushCurrent_v2(self, ctx):
            calls.append(("push", ctx.value))
            return self.push

        def cuCtxPopCurrent_v2(self, out):
            calls.append(("pop",))
            return 0

        def cuMemHostRegister_v2(self, ptr, size, flags):
            calls.append(("register", ptr.value, size.value, flags.value))
            return self.register

        def cuMemHostUnregister(self, ptr):
            calls.append(("unregister", ptr.value))
            return 0

    for fake, ok in ((FakeCuda(push=201), False), (FakeCuda(register=2), False), (FakeCuda(), True)):
        calls.clear()
        monkeypatch.setattr(ctypes, "CDLL", lambda name, fake=fake: fake)
        assert arena.register_cuda(0x1234) is ok and arena.page_locked is ok
        if fake.push:
            assert calls == [("push", 0x1234)]
        else:
            assert calls == [("push", 0x1234), ("register", arena.address, arena.size, 1), ("pop",)]
    calls.clear()
    arena.close()
    assert calls == [("push", 0x1234), ("unregister", arena.address), ("pop",)] and not arena.page_locked
