"""Clip bodies laid out in the arena before their images leave the device (server/placement.py,
``PipelineWorker._write_body``): the bodies are the clips, misses and failures give every span back."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.arena import BodyArena
from puzzles_warp.server.encoding import ClipEncoding
from puzzles_warp.server.executor import ClipJob, ClipResult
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
    worker.placement = BodyPlacement(arena)
    worker._copier = ThreadPoolExecutor(1)
    worker.settings = Settings(body_copy_thread=True)
    worker.metrics = SimpleNamespace(arena_bodies=SimpleNamespace(inc=lambda: None))
    worker._unclaimed = {}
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
