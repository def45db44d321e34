"""Several workers (``--devices cpu,cpu``): routing, scene placement and replication, identical clips
from either worker, failover of a failed worker (nothing lost, each request answered once), readiness,
per-device metrics, drain on SIGTERM, and the device settings.

Two CPU workers stand in for two GPUs: Warp CPU launches of two threads are independent. Failures
are injected with the documented testing aid ``fail_worker`` / ``fault_at_batch`` (worker K's device
fails on its N-th batch: the batch raises and the device probe fails from then on), and made
deterministic with ``worker_delay_ms`` (each worker sleeps before each batch, so that "one job
running, others queued" holds while the test looks).
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import re
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server import run
from puzzles_warp.server.errors import ApiError, Draining, SceneNotFound
from puzzles_warp.server.executor import ClipJob, ClipResult, PrepareJob, SceneInfo
from puzzles_warp.server.multi import MultiExecutor, NoHealthyWorker, parse_fail_worker
from puzzles_warp.server.process import ServerProcess
from puzzles_warp.server.settings import Settings

P2 = ClipParams(num_views=2, resolution=(32, 32))
SMALL = {"num_views": 2, "resolution": [32, 32]}
A, B, C = "a" * 32, "b" * 32, "c" * 32


def _far() -> float:
    return time.monotonic() + 60.0


@pytest.fixture(scope="module")
def scenes():
    return {A: sample_frames(1, 60, 80, seed=1), B: sample_frames(1, 60, 80, seed=2), C: sample_frames(2, 60, 80, seed=3)}


@pytest.fixture(scope="module")
def aug():
    return Augmentor("cpu")


def _same(a, b) -> bool:
    return a.meta == b.meta and all(
        x.meta == y.meta and all(np.array_equal(getattr(x, k), getattr(y, k)) for k in ("rgb", "depth", "K", "camera_pose"))
        for x, y in zip(a.views, b.views))


def _served(r: httpx.Response, want, scene_id: str) -> bool:
    """A served clip body is the in-process clip (the service adds the scene id to its metadata)."""
    want.meta["scene_id"] = scene_id
    return _same(codec.decode_clip(r.content), want)


def _sample(ex: MultiExecutor, name: str, **labels) -> float:
    return ex.metrics.registry.get_sample_value(name, labels) or 0.0


# --- in process -------------------------------------------------------------------------------
def test_uploads_spread_over_idle_workers_and_clips_follow_their_scene(scenes, aug, h):
    ex = MultiExecutor(["cpu", "cpu"], replicate_load=0)

    async def go():
        # Both idle: the first scene goes to worker 0, the next to the worker with fewer resident bytes.
        ia = await ex.submit(PrepareJob(A, scenes[A], _far()))
        await ex.submit(PrepareJob(B, scenes[B], _far()))
        assert isinstance(ia, SceneInfo)
        assert ex.worker(0).has_scene(A) and not ex.worker(0).has_scene(B)
        assert ex.worker(1).has_scene(B) and not ex.worker(1).has_scene(A)
        ra = await asyncio.gather(*(ex.submit(ClipJob(A, P2, s, _far())) for s in range(3)))
        rb = await asyncio.gather(*(ex.submit(ClipJob(B, P2, s, _far())) for s in range(3)))
        # A miss with frames (as the route sends a stored scene): both idle, so it is placed on the
        # worker with fewer resident bytes (A and B differ in their number of valid points).
        fewer = 0 if ex.worker(0).resident()[1] <= ex.worker(1).resident()[1] else 1
        rc = await ex.submit(ClipJob(C, P2, 0, _far(), frames=scenes[C]))
        assert ex.worker(fewer).has_scene(C) and ex.has_scene(C)
        # An upload of a scene already held goes to its holder and is not duplicated.
        await ex.submit(PrepareJob(B, scenes[B], _far()))
        resident = (ex.worker(0).resident()[0], ex.worker(1).resident()[0])
        # DELETE evicts it from every worker.
        assert ex.drop_scene(C) and not ex.has_scene(C) and not ex.drop_scene(C)
        return ra, rb, rc, resident, fewer

    ra, rb, rc, resident, fewer = h.run_executor(ex, go)
    assert [r.worker for r in ra] == [0, 0, 0] and [r.worker for r in rb] == [1, 1, 1] and rc.worker == fewer
    assert resident == ((2, 1) if fewer == 0 else (1, 2))
    assert all(isinstance(r, ClipResult) and r.device == "cpu" for r in ra + rb)
    ref = aug.scene_clips(aug.scene(scenes[B]), P2, [0, 1, 2])
    assert all(_same(r.clip, want) for r, want in zip(rb, ref))
    assert _sample(ex, "puzzles_warp_batch_size_sum", worker="0", device="cpu") == 3 + (fewer == 0)
    assert _sample(ex, "puzzles_warp_batch_size_sum", worker="1", device="cpu") == 3 + (fewer == 1)


def test_hot_scene_replicates_and_the_same_seed_gives_the_same_clip_on_either_worker(scenes, aug, h):
    # Each worker holds a batch of one for 0.3 s, so the loads seen by routing are the jobs submitted.
    ex = MultiExecutor(["cpu", "cpu"], replicate_load=2, delay_s=0.3, max_batch=1, batch_window_s=0.0)

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))
        return await asyncio.gather(*(ex.submit(ClipJob(A, P2, 7, _far())) for _ in range(6)))

    results = h.run_executor(ex, go)
    # Loads (holder w0 - other w1) at each routing: 0-0, 1-0, 2-0 -> replicate, 2-1, 3-1 -> replicate, 3-2.
    assert [r.worker for r in results] == [0, 0, 1, 0, 1, 0]
    assert _sample(ex, "puzzles_warp_replica_jobs_total", worker="1", device="cpu") == 2
    assert ex.worker(1).has_scene(A), "the replica stays resident"
    (want,) = aug.scene_clips(aug.scene(scenes[A]), P2, [7])
    assert all(_same(r.clip, want) for r in results)


def test_a_delete_while_a_replica_is_being_made_does_not_bring_the_scene_back(scenes, h):
    # No store: the replica's frames are the holder's. Each worker sleeps 0.5 s before each batch,
    # so the replica's clip is in worker 1's batch, its scene not yet prepared, when the scene goes.
    ex = MultiExecutor(["cpu", "cpu"], replicate_load=1, delay_s=0.5, max_batch=1, batch_window_s=0.0)

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))
        while ex.worker(0).load():  # (answered from inside its batch: let the batch end)
            await asyncio.sleep(0.01)
        first = asyncio.ensure_future(ex.submit(ClipJob(A, P2, 1, _far())))  # the holder
        await asyncio.sleep(0.1)
        replica = asyncio.ensure_future(ex.submit(ClipJob(A, P2, 2, _far())))  # loads 1-0: worker 1
        await asyncio.sleep(0.1)
        assert ex.worker(1).load() == 1 and not ex.worker(1).has_scene(A)
        assert ex.drop_scene(A)  # what DELETE does
        return await asyncio.gather(first, replica, return_exceptions=True)

    first, replica = h.run_executor(ex, go)
    # Both were accepted before the DELETE: the holder's needed its resident copy (gone: 404), the
    # replica's carried its frames (made). Neither keeps the scene.
    assert isinstance(first, SceneNotFound) and replica.worker == 1
    assert not ex.has_scene(A) and not any(w.has_scene(A) for w in (ex.worker(0), ex.worker(1)))


def test_failed_worker_hands_over_in_flight_and_queued_jobs(scenes, aug, h):
    ex = MultiExecutor(["cpu", "cpu"], replicate_load=0, delay_s=0.2, max_batch=1, batch_window_s=0.0,
                       fault_at_batch={1: 2})

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))  # worker 0, its batch 1
        await ex.submit(PrepareJob(B, scenes[B], _far()))  # worker 1, its batch 1
        assert ex.ready and [w.healthy for w in ex.workers()] == [True, True]
        # Four clips of B queue on worker 1; its second batch (the first of them) fails the device.
        jobs = [asyncio.ensure_future(ex.submit(ClipJob(B, P2, s, _far()))) for s in range(4)]
        await asyncio.sleep(0.05)
        assert ex.worker(1).load() == 4 and ex.worker(0).load() == 0
        results = await asyncio.gather(*jobs)
        status = ex.workers()
        assert ex.ready and ex.failure is None, "one healthy worker is enough"
        # The failed worker is never routed to again; B is resident on worker 0 now.
        again = await ex.submit(ClipJob(B, P2, 9, _far()))
        new = await ex.submit(PrepareJob(C, scenes[C], _far()))
        return results, status, again, new

    results, status, again, new = h.run_executor(ex, go)
    assert [r.worker for r in results] == [0, 0, 0, 0] and again.worker == 0 and new.num_frames == 2
    assert not status[1].healthy and "injected device fault" in status[1].failure and status[0].healthy
    ref = aug.scene_clips(aug.scene(scenes[B]), P2, [0, 1, 2, 3])
    assert all(_same(r.clip, want) for r, want in zip(results, ref))
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="rerouted", worker="1", device="cpu") == 4
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="ok", worker="0", device="cpu") == 1 + 4 + 1 + 1
    assert _sample(ex, "puzzles_warp_worker_healthy", worker="1", device="cpu") == 0


def test_orphaned_scene_is_served_without_upload_and_no_healthy_worker_is_503(scenes, h):
    # Both devices fail on their second batch: A's clip fails worker 0, moves to worker 1 (which
    # prepares A from worker 0's host frames), fails it too, and is answered 503 once.
    ex = MultiExecutor(["cpu", "cpu"], fault_at_batch=parse_fail_worker("0:2,1:2"))

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))
        await ex.submit(PrepareJob(B, scenes[B], _far()))
        with pytest.raises(NoHealthyWorker) as e:
            await ex.submit(ClipJob(A, P2, 0, _far()))
        assert e.value.status == 503 and e.value.headers["Retry-After"] == "1"
        assert not ex.ready and "worker 0" in ex.failure and "worker 1" in ex.failure
        # The scenes are still known (host frames), so the routes do not answer 404 for them.
        assert ex.has_scene(A) and ex.has_scene(B) and ex.scene_info(B).num_frames == 1
        with pytest.raises(NoHealthyWorker):
            await ex.submit(ClipJob(B, P2, 0, _far()))

    h.run_executor(ex, go)
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="rerouted", worker="0", device="cpu") == 1
    assert _sample(ex, "puzzles_warp_jobs_total", outcome="rerouted", worker="1", device="cpu") == 1


def test_a_job_that_fails_on_a_working_device_is_answered_500_and_the_worker_stays(scenes, h):
    ex = MultiExecutor(["cpu", "cpu"])

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))
        w0 = ex.worker(0)
        real = w0.aug.scene_clips

        def flaky(scene, params, seeds, into=None):
            if 13 in seeds:
                raise RuntimeError("a bug that only seed 13 triggers")
            return real(scene, params, seeds, into)

        w0.aug.scene_clips = flaky
        results = await asyncio.gather(*(ex.submit(ClipJob(A, P2, s, _far())) for s in (12, 13, 14)),
                                       return_exceptions=True)
        return results, [w.healthy for w in ex.workers()]

    (ok1, bad, ok2), healthy = h.run_executor(ex, go)
    assert isinstance(bad, ApiError) and bad.status == 500 and bad.code == "internal"
    assert ok1.clip.meta["seed"] == 12 and ok2.clip.meta["seed"] == 14
    assert healthy == [True, True], "the probe found the device working: not a device failure"


def test_drain_refuses_new_jobs_and_finishes_every_workers_queue(scenes, h):
    ex = MultiExecutor(["cpu", "cpu"], replicate_load=0, delay_s=0.2, max_batch=1, batch_window_s=0.0)

    async def go():
        await ex.submit(PrepareJob(A, scenes[A], _far()))
        await ex.submit(PrepareJob(B, scenes[B], _far()))
        jobs = [asyncio.ensure_future(ex.submit(ClipJob(sid, P2, s, _far()))) for s in range(2) for sid in (A, B)]
        await asyncio.sleep(0.05)
        ex.begin_drain()
        assert ex.draining and not ex.ready
        with pytest.raises(Draining):
            await ex.submit(ClipJob(A, P2, 5, _far()))
        await ex.close(30)
        return await asyncio.gather(*jobs)

    results = h.run_executor(ex, go)
    assert [r.worker for r in results] == [0, 1, 0, 1]


def test_constructor_checks_and_a_bad_device_fails_the_start():
    with pytest.raises(ValueError, match="worker 2"):
        MultiExecutor(["cpu", "cpu"], fault_at_batch={2: 1})
    ex = MultiExecutor(["cpu", "cuda:7"])
    with pytest.raises(Exception):
        ex.start()
    asyncio.run(ex.close(10))
    assert parse_fail_worker("1") == {1: 1} and parse_fail_worker("0:3,1") == {0: 3, 1: 1} and parse_fail_worker(None) == {}


# --- settings ---------------------------------------------------------------------------------
def test_devices_setting_and_its_interplay_with_device(monkeypatch, capsys):
    monkeypatch.delenv("PUZZLES_WARP_DEVICE", raising=False)
    monkeypatch.setenv("PUZZLES_WARP_DEVICES", "cpu, cpu")
    assert Settings().resolved_devices() == ["cpu", "cpu"]
    monkeypatch.delenv("PUZZLES_WARP_DEVICES")
    assert Settings().resolved_devices() == [None], "no --devices: the one --device (auto)"
    assert Settings(devices="cuda").resolved_devices() == ["cuda:0"]
    assert Settings(device="cuda", devices="cuda:0").resolved_devices() == ["cuda:0"], "the same one device: fine"
    assert Settings(devices="all").resolved_devices() == ["cpu"], "no CUDA device on this machine"
    for argv in (["--device", "cpu", "--devices", "cpu,cpu"], ["--devices", "gpu0"], ["--devices", "cpu,"],
                 ["--fail-worker", "1:0"], ["--replicate-load", "-1"]):
        assert run.main(argv) == 2, argv
        assert "invalid settings" in capsys.readouterr().err
    assert run.main(["--device", "cpu", "--fail-worker", "0"]) == 2
    assert "two or more devices" in capsys.readouterr().err
    assert run.main(["--devices", "cpu,cpu", "--fail-worker", "2"]) == 2
    assert "worker 2" in capsys.readouterr().err
    assert run.main(["--warmup-only", "--devices", "cpu,cpu"]) == 0
    assert capsys.readouterr().out.count("warm-up on cpu done") == 1, "a repeated device is warmed once"


# --- real servers -----------------------------------------------------------------------------
TWO = ["--devices", "cpu,cpu", "--max-batch", "1", "--batch-window-ms", "0"]


def _labelled(text: str, name: str) -> dict[str, float]:
    """``{worker: value}`` of a per-device sample (device label checked)."""
    out = {}
    for line in text.splitlines():
        m = re.match(rf'^{name}\{{(.*)\}} (\S+)$', line)
        if m:
            labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            if set(labels) == {"worker", "device"}:
                assert labels["device"] == "cpu"
                out[labels["worker"]] = float(m.group(2))
    return out


def _clip(url, h, sid, seed):
    with httpx.Client(base_url=url, headers=h.AUTH, timeout=60) as c:
        return h.clip_request(c, sid, seed, SMALL)


def test_server_routes_replicates_and_reports_per_device(frames1, frames3, h):
    args = TWO + ["--worker-delay-ms", "300", "--replicate-load", "1"]
    with ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as srv, \
            httpx.Client(base_url=srv.url, headers=h.AUTH, timeout=60) as c:
        ready = c.get("/readyz").json()
        assert ready["device"] == "cpu,cpu" and ready["unhealthy"] == []
        assert [(w["worker"], w["device"], w["healthy"]) for w in ready["workers"]] == [(0, "cpu", True), (1, "cpu", True)]
        a = h.upload(c, frames1).json()["id"]
        b = h.upload(c, frames3).json()["id"]
        assert [w["resident_scenes"] for w in c.get("/readyz").json()["workers"]] == [1, 1], "one scene each"
        rb = h.clip_request(c, b, 3, SMALL)
        assert rb.status_code == 200 and rb.headers["x-worker"] == "1" and rb.headers["x-device"] == "cpu"
        # The same seed twice at once: the second finds worker 0 busy with the first, replicates A on
        # worker 1, and both bodies hold the same clip.
        with cf.ThreadPoolExecutor(2) as pool:
            first = pool.submit(_clip, srv.url, h, a, 11)
            time.sleep(0.1)
            second = pool.submit(_clip, srv.url, h, a, 11)
            r1, r2 = first.result(), second.result()
        assert (r1.status_code, r2.status_code) == (200, 200)
        assert {r1.headers["x-worker"], r2.headers["x-worker"]} == {"0", "1"}
        assert h.same_clip(r1.content, r2.content)
        aug = Augmentor("cpu")
        (want,) = aug.scene_clips(aug.scene(frames1), ClipParams(**SMALL), [11])
        assert _served(r1, want, a)
        assert c.get(f"/v1/scenes/{a}").json()["resident"]
        text = c.get("/metrics").text
        assert _labelled(text, "puzzles_warp_worker_healthy") == {"0": 1.0, "1": 1.0}
        assert _labelled(text, "puzzles_warp_resident_scenes") == {"0": 1.0, "1": 2.0}
        assert _labelled(text, "puzzles_warp_queue_depth") == {"0": 0.0, "1": 0.0}
        assert _labelled(text, "puzzles_warp_batch_size_count") == {"0": 1.0, "1": 2.0}
        assert _labelled(text, "puzzles_warp_replica_jobs_total") == {"0": 0.0, "1": 1.0}
        assert set(_labelled(text, "puzzles_warp_compute_seconds_count")) == {"0", "1"}
        assert set(_labelled(text, "puzzles_warp_queue_wait_seconds_count")) == {"0", "1"}
        assert h.metric(text, "puzzles_warp_ready") == 1.0
        # Deleting evicts every replica.
        assert c.delete(f"/v1/scenes/{a}").status_code == 204
        assert [w["resident_scenes"] for w in c.get("/readyz").json()["workers"]] == [0, 1]
        assert h.faults(c.get("/metrics").text) == {}


def test_server_failover_loses_nothing(frames1, frames3, h):
    args = TWO + ["--worker-delay-ms", "300", "--replicate-load", "0", "--fail-worker", "1:2"]
    with ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as srv, \
            httpx.Client(base_url=srv.url, headers=h.AUTH, timeout=60) as c:
        h.upload(c, frames1)
        b = h.upload(c, frames3).json()["id"]  # on worker 1
        seeds = [20, 21, 22, 23]
        with cf.ThreadPoolExecutor(4) as pool:
            rs = list(pool.map(lambda s: _clip(srv.url, h, b, s), seeds))
        assert [r.status_code for r in rs] == [200] * 4
        assert [r.headers["x-worker"] for r in rs] == ["0"] * 4
        aug = Augmentor("cpu")
        ref = aug.scene_clips(aug.scene(frames3), ClipParams(**SMALL), seeds)
        for r, want in zip(rs, ref):
            assert _served(r, want, b)
        ready = c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["unhealthy"] == [1]
        bad = ready.json()["workers"][1]
        assert not bad["healthy"] and "injected device fault" in bad["failure"]
        text = c.get("/metrics").text
        assert _labelled(text, "puzzles_warp_worker_healthy") == {"0": 1.0, "1": 0.0}
        assert h.faults(text) == {}
        assert c.get(f"/v1/scenes/{b}").json()["resident"]
        assert "is unhealthy; its 4 unanswered job(s) went to worker 0: 4" in srv.log()


def test_server_with_no_healthy_worker_is_not_ready(frames1, frames3, h):
    args = TWO + ["--fail-worker", "0:2,1:2"]
    with ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as srv, \
            httpx.Client(base_url=srv.url, headers=h.AUTH, timeout=60) as c:
        a = h.upload(c, frames1).json()["id"]
        h.upload(c, frames3)
        r = h.clip_request(c, a, 0, SMALL)
        h.assert_error(r, 503, None, "no_healthy_worker")
        assert r.headers["retry-after"] == "1"
        ready = c.get("/readyz")
        err = h.assert_error(ready, 503, None, "no_healthy_worker")
        assert "worker 0 (cpu)" in err["message"] and "worker 1 (cpu)" in err["message"]
        assert c.get("/healthz").status_code == 200


def test_sigterm_drains_every_worker(frames1, frames3, h):
    args = TWO + ["--worker-delay-ms", "1500", "--replicate-load", "0", "--drain-timeout-s", "20"]
    proc = ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}).start()
    try:
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            ids = [h.upload(c, frames1).json()["id"], h.upload(c, frames3).json()["id"]]
            results: dict[tuple, httpx.Response] = {}

            def send(key, sid, seed):
                results[key] = _clip(proc.url, h, sid, seed)

            threads = []
            for step in ("in_flight", "queued"):
                for k, sid in enumerate(ids):
                    t = threading.Thread(target=send, args=((step, k), sid, len(threads)))
                    t.start()
                    threads.append(t)
                time.sleep(0.25)
            # SIGTERM only once all four are in the server (a request still connecting when it
            # comes is refused, rightly): each worker computes one and holds one queued.
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                text = c.get("/metrics").text
                depth = sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
                            if line.startswith("puzzles_warp_queue_depth{"))
                if depth >= 2:
                    break
                time.sleep(0.02)
            else:
                raise AssertionError("the four requests did not all reach the server within 10 s")
        t_term = time.monotonic()
        proc.signal()
        for t in threads:
            t.join(30)
        assert {k: r.status_code for k, r in results.items()} == {(s, k): 200 for s in ("in_flight", "queued") for k in (0, 1)}
        assert {(k, r.headers["x-worker"]) for (_, k), r in results.items()} == {(0, "0"), (1, "1")}
        rc = proc.proc.wait(30)
        assert rc == -signal.SIGTERM, proc.log()
        assert time.monotonic() - t_term < 20
        log = proc.log()
        assert "Application shutdown complete" in log and "Traceback" not in log
    finally:
        proc.close()


def test_the_batch_clock_of_several_workers_reports_the_oldest_batch_running(scenes, h):
    ex = MultiExecutor(["cpu", "cpu"], delay_s=0.6, batch_window_s=0.0, replicate_load=0)
    marks: list[tuple[float, float, bool]] = []
    ex.watch_batches(lambda started, warming: marks.append((time.monotonic(), started, warming)))

    async def go():
        while not ex.ready:  # (both warm up first)
            await asyncio.sleep(0.01)
        # One upload to each idle worker, the second sent while the first worker's batch runs.
        first = asyncio.ensure_future(ex.submit(PrepareJob(A, scenes[A], _far())))
        await asyncio.sleep(0.2)
        second = asyncio.ensure_future(ex.submit(PrepareJob(B, scenes[B], _far())))
        await asyncio.sleep(0.2)
        during = ex.busy()
        await asyncio.gather(first, second)
        return during

    during = h.run_executor(ex, go)
    assert 0.3 < during[0] < 0.6 and not during[1]  # the older of the two batches
    ready_at = next(i for i, (_, started, warming) in enumerate(marks) if started and not warming)
    starts = [started for _, started, _ in marks[ready_at:]]
    assert starts[-1] == 0.0 and starts.count(0.0) == 1, starts  # 0 only once both had ended
    # While both ran, the clock kept the first one's start.
    assert starts[0] > 0 and starts[1] == starts[0], starts
