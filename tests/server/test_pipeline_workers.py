"""Shared pipeline worker processes (``--http-workers 2 --pipeline-workers 2``): a real supervisor,
two HTTP processes and two pipeline processes on a free loopback port, CPU device, small clips.

The HTTP process that answers is the kernel's choice for each new connection, so the tests that need
both send requests on new connections (``fresh``); the pipeline worker that made a clip is in
``X-Worker``.
"""

from __future__ import annotations

import json
import os
import re
import struct
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, Frame, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess
from puzzles_warp.server.settings import Settings

PARAMS = {"num_views": 2, "resolution": [32, 32]}


@pytest.fixture(scope="module")
def server(tmp_path_factory, h):
    store = tmp_path_factory.mktemp("pool-store")
    proc = ServerProcess(["--device", "cpu", "--http-workers", "2", "--pipeline-workers", "2", "--store", str(store),
                          "--batch-window-ms", "5"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    proc.store = store
    yield proc
    proc.close()


def _exchange(server) -> Path:
    return Path(re.search(r"clip bodies in (\S+)", server.log()).group(1))


def _pipeline_pids(server) -> dict[int, int]:
    """{pipeline worker index: pid of its latest process} from the supervisor's log."""
    pids = {}
    for index, pid in re.findall(r"started pipeline worker (\d+) \(pid (\d+)\)", server.log()):
        pids[int(index)] = int(pid)
    return pids


def _clips_at_once(url: str, h, frames, seeds) -> list[httpx.Response]:
    """Upload ``frames``, then ask for a clip of each seed, 8 requests at a time, each on its own
    connection."""
    with httpx.Client(base_url=url, headers=h.AUTH, timeout=60) as c:
        sid = h.upload(c, frames).json()["id"]

    def one(seed):
        with httpx.Client(base_url=url, headers=h.AUTH, timeout=60) as c:
            return h.clip_request(c, sid, seed, PARAMS)

    with ThreadPoolExecutor(8) as pool:
        return list(pool.map(one, seeds))


def _reference(frames, seed: int, scene_id: str) -> bytes:
    """The clip made in this process, as one serving process would make it."""
    aug = Augmentor("cpu")
    clip = aug.scene_clips(aug.scene(frames), ClipParams.parse(PARAMS), [seed])[0]
    clip.meta["scene_id"] = scene_id
    return codec.encode_clip(clip)


def test_readyz_lists_the_ready_pipeline_workers(server, fresh):
    r = fresh.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert [w["worker"] for w in body["workers"]] == [0, 1]
    assert all(w["ready"] and w["healthy"] and w["device"] == "cpu" for w in body["workers"]), body
    assert body["unhealthy"] == []
    assert "2 pipeline workers shared by the HTTP workers" in server.log()
    assert str(_exchange(server)).startswith("/dev/shm/") == os.access("/dev/shm", os.W_OK)


def _descendants(pid: int) -> list[int]:
    """Every live process below ``pid``, from /proc."""
    children: dict[int, list[int]] = {}
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            text = Path(f"/proc/{d}/stat").read_text()
        except (OSError, ValueError):
            continue
        ppid = int(text[text.rfind(")") + 2:].split()[1])
        children.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


@pytest.mark.skipif(not Path("/proc/self/comm").exists(), reason="process names are read from Linux's /proc")
def test_each_process_is_named_for_its_role(server, fresh):
    # ps and top tell the roles apart, and the load test sums its cores by them.
    names = set()
    for pid in [server.proc.pid, *_descendants(server.proc.pid)]:
        try:
            names.add(Path(f"/proc/{pid}/comm").read_text().strip())
        except OSError:
            pass
    assert {"puzzles-super", "puzzles-http-0", "puzzles-http-1", "puzzles-pipe-0", "puzzles-pipe-1"} <= names, names


def test_every_serving_process_freezes_its_heap_once_ready(server, fresh, h):
    # Each HTTP process before it serves and after its executor is ready; each pipeline worker
    # before it reports ready. The gauge sums the live processes' counts.
    deadline = time.monotonic() + 10
    while len(re.findall(r"heap after its warm-up", server.log())) < 2:
        assert time.monotonic() < deadline, server.log()[-3000:]
        time.sleep(0.1)
    workers = [int(n) for n in re.findall(r"pipeline worker \d+: froze (\d+) objects", server.log())]
    http_final = [int(n) for n in re.findall(r"froze (\d+) objects of this process's heap after its warm-up", server.log())]
    assert len(workers) == 2 and len(http_final) == 2 and min(workers + http_final) > 150_000
    while (frozen := h.metric(fresh.get("/metrics").text, "puzzles_warp_gc_frozen_objects")) != sum(workers + http_final):
        assert time.monotonic() < deadline, (frozen, workers, http_final)  # (refreshed every 0.5 s)
        time.sleep(0.1)


def test_clips_equal_the_in_process_clip_whatever_worker_and_batch_made_them(server, fresh, h, frames1):
    r = h.upload(fresh, frames1)
    assert r.status_code in (200, 201)
    sid = r.json()["id"]
    assert r.json()["stored"] is True
    seeds = list(range(24))

    def one(seed):
        with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
            return seed, h.clip_request(c, sid, seed, PARAMS)

    # 12 at once: the pipeline workers batch requests of both HTTP processes.
    with ThreadPoolExecutor(12) as pool:
        answers = dict(pool.map(one, seeds))
    assert all(r.status_code == 200 for r in answers.values()), [r.text[:200] for r in answers.values()]
    workers = {r.headers["x-worker"] for r in answers.values()}
    batches = [int(r.headers["x-batch-size"]) for r in answers.values()]
    http_pids = {r.headers["x-worker-pid"] for r in answers.values()}
    assert workers == {"0", "1"}, workers
    assert max(batches) > 1, batches
    assert len(http_pids) == 2, http_pids
    for seed in (0, 7, 23):
        assert h.same_clip(answers[seed].content, _reference(frames1, seed, sid)), seed
        h.views_consistent(codec.decode_clip(answers[seed].content))
    timing = answers[0].headers["server-timing"]
    assert re.fullmatch(r"queue;dur=[\d.]+, compute;dur=[\d.]+, encode;dur=[\d.]+, link;dur=[\d.]+, app;dur=[\d.]+",
                        timing), timing
    parts = {k: float(v) for k, v in re.findall(r"(\w+);dur=([\d.]+)", timing)}
    assert sum(parts[k] for k in ("queue", "compute", "encode", "link")) <= parts["app"]  # (the handler holds them all)
    # The bodies came through the arenas, and every span went back; no body file was needed.
    assert not list(_exchange(server).glob("*.body")) and not list(_exchange(server).glob("*.frames"))
    deadline = time.monotonic() + 10
    while True:  # (the workers publish their gauges every half second)
        text = fresh.get("/metrics").text
        if h.metric(text, "puzzles_warp_body_arena_bytes") == 0 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert h.metric(text, "puzzles_warp_body_arena_bytes") == 0
    assert h.metric(text, "puzzles_warp_body_files_total") == 0
    assert h.metric(text, "puzzles_warp_body_arena_bodies_total") >= len(seeds)


def test_clients_that_vanish_mid_request_leave_the_arenas_whole_and_the_server_healthy(server, fresh, h, frames1):
    # 48 requests (a third for contact sheets) whose clients close their sockets at random moments:
    # before, during and after their clip is made. Nothing may leak, crash or answer 500.
    import random
    import socket
    import threading

    sid = h.upload(fresh, frames1).json()["id"]
    route = ("/v1/scenes/{scene_id}/clips", "POST")
    before = h.request_counts(fresh.get("/metrics").text)
    rng = random.Random(5)
    waits = [rng.random() * 0.08 for _ in range(48)]
    host, port = server.url.removeprefix("http://").split(":")

    def vanish(i: int) -> None:
        body = json.dumps({"seed": 1000 + i, "params": PARAMS}).encode()
        accept = b"Accept: image/png\r\n" if i % 3 == 0 else b""
        with socket.create_connection((host, int(port))) as s:
            s.sendall(b"POST /v1/scenes/%s/clips HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
                      b"Content-Type: application/json\r\n%sContent-Length: %d\r\n\r\n%s"
                      % (sid.encode(), h.TOKEN.encode(), accept, len(body), body))
            time.sleep(waits[i])

    threads = [threading.Thread(target=vanish, args=(i,)) for i in range(48)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    deadline = time.monotonic() + 15
    while True:  # every span back (the workers publish the gauge every half second)
        text = fresh.get("/metrics").text
        if h.metric(text, "puzzles_warp_body_arena_bytes") == 0 or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert h.metric(text, "puzzles_warp_body_arena_bytes") == 0
    after = h.request_counts(text)
    assert after.get((*route, "500"), 0) == before.get((*route, "500"), 0)
    assert "Traceback" not in server.log()
    assert h.clip_request(fresh, sid, 7, PARAMS).status_code == 200
    assert not list(_exchange(server).glob("*.body"))


def test_encodings_travel_to_the_workers(server, fresh, h, frames1):
    sid = h.upload(fresh, frames1).json()["id"]
    r = h.clip_request(fresh, sid, 3, PARAMS, depth_dtype="float16", include_valid=True, include_pts3d=True)
    assert r.status_code == 200
    (n,) = struct.unpack("<Q", r.content[:8])
    header = json.loads(r.content[8:8 + n])
    assert header["depth"]["dtype"] == "F16" and "valid" in header and "pts3d" in header
    assert len(codec.decode_clip(r.content).views) == 2
    r = fresh.post(f"/v1/scenes/{sid}/clips", json={"seed": 3, "params": PARAMS}, headers={"Accept": "image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_errors_come_back_from_the_workers_with_their_status(server, fresh, h):
    # Depth beyond float16's range: the worker refuses the float16 body it was asked for (422).
    f = sample_frames(1, 60, 80)[0]
    frames = [Frame(rgb=f.rgb, depth=np.full_like(f.depth, 70000.0), K=f.K, camera_pose=f.pose)]
    sid = h.upload(fresh, frames).json()["id"]
    r = h.clip_request(fresh, sid, 0, PARAMS, depth_dtype="float16")
    h.assert_error(r, 422, "depth_dtype")
    # Validation in the HTTP process, and a scene nobody has.
    h.assert_error(h.clip_request(fresh, sid, -1, PARAMS), 422, "seed")
    h.assert_error(h.clip_request(fresh, "0" * 32, 0, PARAMS), 404, code="scene_not_found")
    assert h.faults(fresh.get("/metrics").text) == {}


def test_frames_of_two_sizes_are_refused_422_before_the_http_process_encodes_them(server, fresh, h):
    # An HTTP process of this layout serialises the frames for the store or the worker; frames of
    # two sizes do not stack, and that was a 500 here (a serving process refuses them in its Scene).
    import cv2

    big, small = sample_frames(1, 60, 80)[0], sample_frames(1, 40, 48)[0]

    def npy(a):
        import io
        b = io.BytesIO()
        np.save(b, a)
        return b.getvalue()

    parts = []
    for f in (big, small):
        parts += [("color", ("c.png", cv2.imencode(".png", f.rgb[:, :, ::-1])[1].tobytes(), "image/png")),
                  ("depth", ("d.npy", npy(f.depth), "application/octet-stream"))]
    parts.append(("cameras", ("c.json", json.dumps([{"K": f.K.tolist(), "camera_pose": f.pose.tolist()}
                                                    for f in (big, small)]), "application/json")))
    r = fresh.post("/v1/scenes", files=parts)
    h.assert_error(r, 422, "frames[1]")
    assert "share one size" in r.json()["error"]["message"]
    request = ("request", ("r", json.dumps({"seed": 0, "params": PARAMS}).encode(), "application/json"))
    h.assert_error(fresh.post("/v1/clips", files=parts + [request]), 422, "frames[1]")
    assert fresh.get("/readyz").status_code == 200
    assert h.faults(fresh.get("/metrics").text) == {}


def test_upload_is_idempotent_and_delete_reaches_every_worker(server, fresh, h):
    frames = sample_frames(1, 64, 96)
    first = h.upload(fresh, frames)
    assert first.status_code == 201, first.text
    sid = first.json()["id"]
    assert (server.store / f"{sid}.safetensors").exists()
    again = h.upload(fresh, frames)
    assert again.status_code == 200 and again.json()["id"] == sid
    # Both pipeline workers hold it after enough clips.
    made = {h.clip_request(fresh, sid, s, PARAMS).headers["x-worker"] for s in range(12)}
    assert made == {"0", "1"}
    # Every HTTP process says so, not only the one that took the upload: it asks the workers.
    summaries = [fresh.get(f"/v1/scenes/{sid}") for _ in range(8)]
    assert len({r.headers["x-worker-pid"] for r in summaries}) == 2
    for r in summaries:
        body = r.json()
        assert body["resident"] is True and body["device_bytes"] == first.json()["device_bytes"] > 0, body
        assert (body["num_frames"], body["height"], body["width"], body["stored"]) == (1, 64, 96, True)
    assert fresh.delete(f"/v1/scenes/{sid}").status_code == 204
    for seed in range(6):  # both HTTP processes, both workers
        h.assert_error(h.clip_request(fresh, sid, seed, PARAMS), 404, code="scene_not_found")
    h.assert_error(fresh.get(f"/v1/scenes/{sid}"), 404)


def test_one_shot_clips_carry_their_frames_to_the_worker(server, fresh, h, frames1):
    frames = sample_frames(1, 56, 72)
    r = fresh.post("/v1/clips", files={"frames": ("f.safetensors", codec.encode_frames(frames), codec.FRAMES_MEDIA_TYPE),
                                       "request": ("r.json", b'{"seed": 4, "params": {"num_views": 2, "resolution": [32, 32]}}',
                                                   "application/json")})
    assert r.status_code == 200, r.text[:300]
    sid = r.headers["x-scene-id"]
    assert h.same_clip(r.content, _reference(frames, 4, sid))
    assert not (server.store / f"{sid}.safetensors").exists()  # nothing kept
    assert not list(_exchange(server).glob("*.frames"))


def test_a_killed_pipeline_worker_is_replaced_and_the_service_carries_on(server, fresh, h, frames1):
    sid = h.upload(fresh, frames1).json()["id"]
    victim = _pipeline_pids(server)[1]
    os.kill(victim, signal.SIGKILL)
    # Meanwhile every request is answered: by the survivor, or 503 + Retry-After if it was on the lost link.
    statuses = []
    deadline = time.monotonic() + 60
    replaced = False
    while time.monotonic() < deadline:
        r = h.clip_request(fresh, sid, 1, PARAMS)
        statuses.append(r.status_code)
        if r.status_code == 503:
            assert r.headers["retry-after"] and r.json()["error"]["code"] == "unavailable"
        ready = fresh.get("/readyz").json()
        if _pipeline_pids(server)[1] != victim and all(w["ready"] for w in ready.get("workers", [])):
            replaced = True
            break
        time.sleep(0.05)
    assert replaced, server.log()[-3000:]
    assert set(statuses) <= {200, 503}, statuses
    assert f"pipeline worker 1 (pid {victim}) died unexpectedly (killed by SIGKILL)" in server.log()
    # Both workers serve again (each HTTP process linked to the replacement).
    made = set()
    for seed in range(40):
        r = h.clip_request(fresh, sid, seed, PARAMS)
        assert r.status_code == 200, r.text[:200]
        made.add(r.headers["x-worker"])
        if made == {"0", "1"}:
            break
    assert made == {"0", "1"}
    assert server.proc.poll() is None


def test_sigterm_drains_in_flight_clips_then_stops_the_workers(h, frames1):
    proc = ServerProcess(["--device", "cpu", "--http-workers", "2", "--pipeline-workers", "1", "--worker-delay-ms", "1000",
                          "--drain-timeout-s", "20"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    try:
        exchange = _exchange(proc)
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            sid = h.upload(c, frames1).json()["id"]
        threads, results = h.clips_in_threads(proc.url, sid, range(3), PARAMS)
        time.sleep(0.4)
        proc.signal(signal.SIGTERM)
        for t in threads:
            t.join(40)
        assert [r.status_code for r in results] == [200, 200, 200], [r.text[:200] for r in results]
        assert proc.proc.wait(40) == -signal.SIGTERM
        log = proc.log()
        # The pipeline worker outlived the HTTP processes, then stopped cleanly.
        http_exits = [m.end() for m in re.finditer(r"HTTP worker \d \(pid \d+\) exited", log)]
        assert len(http_exits) == 2
        assert log.index("every HTTP worker has exited: stopping the 1 pipeline workers") > max(http_exits)
        assert re.search(r"pipeline worker 0 \(pid \d+\) exited \(exit status 0\)", log), log[-2000:]
        assert "Traceback" not in log and "died unexpectedly" not in log
        assert not exchange.exists()
    finally:
        proc.close()


def test_a_full_queue_is_answered_429(h, frames1):
    proc = ServerProcess(["--device", "cpu", "--pipeline-workers", "1", "--queue-size", "1", "--worker-delay-ms", "400"],
                         env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    try:
        answers = _clips_at_once(proc.url, h, frames1, range(6))
        sid = codec.scene_id(frames1)
        codes = sorted(r.status_code for r in answers)
        assert 200 in codes and 429 in codes and set(codes) <= {200, 429}, codes
        for r in answers:
            if r.status_code == 429:
                h.assert_error(r, 429, code="queue_full")
                assert r.headers["retry-after"] == "1"
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            assert h.clip_request(c, sid, 9, PARAMS).status_code == 200
    finally:
        proc.close()


def test_an_upload_whose_preparation_fails_for_a_passing_reason_stays_stored(h, tmp_path):
    # An upload is stored before a pipeline worker prepares it, and another HTTP process may answer
    # 200 for it on seeing the file. So a preparation that fails for a passing reason (504 queued
    # past its deadline, 503 its worker killed) keeps the file, and the upload is answered as stored.
    # Every batch sleeps 2 s first and a job's deadline is 2.8 s: an upload alone is prepared in
    # time, one queued behind it is not.
    store = tmp_path / "store"
    proc = ServerProcess(["--device", "cpu", "--pipeline-workers", "1", "--store", str(store), "--worker-delay-ms", "2000",
                          "--request-timeout-s", "2.8", "--batch-window-ms", "0"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()

    def upload(frames):
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            return h.upload(c, frames)

    try:
        with ThreadPoolExecutor(1) as pool, httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            blocker = pool.submit(upload, sample_frames(1, 60, 80, seed=31))
            time.sleep(0.3)  # its preparation holds the worker
            late = upload(sample_frames(1, 60, 80, seed=32))
            assert blocker.result().status_code == 201
            assert late.status_code == 201, late.text
            assert "preparing it failed (deadline_exceeded" in proc.log()
            time.sleep(2.0)  # (the worker skips the expired job once its batch's sleep is over)
            victim = _pipeline_pids(proc)[0]
            killed = pool.submit(upload, sample_frames(1, 60, 80, seed=33))
            time.sleep(1.0)  # its preparation is in the worker's batch
            os.kill(victim, signal.SIGKILL)
            killed = killed.result()
            assert killed.status_code == 201, killed.text
            for r in (late, killed):
                body = r.json()
                assert body["stored"] and not body["resident"], body
                assert (store / f"{body['id']}.safetensors").exists()
                assert c.get(f"/v1/scenes/{body['id']}").status_code == 200
            # The HTTP process counts the job its worker took with it (the worker cannot any more).
            assert h.metric(c.get("/metrics").text, 'puzzles_warp_jobs_total{outcome="lost"}') == 1
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (
                    _pipeline_pids(proc)[0] != victim and c.get("/readyz").status_code == 200):
                time.sleep(0.1)
            for r in (late, killed):  # the replacement prepares them from the store
                assert h.clip_request(c, r.json()["id"], 0, PARAMS).status_code == 200
    finally:
        proc.close()


def test_with_several_devices_the_workers_metrics_are_labelled_by_worker_and_device(h, frames1):
    proc = ServerProcess(["--devices", "cpu,cpu", "--http-workers", "2", "--pipeline-workers", "2",
                          "--batch-window-ms", "5"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    try:
        answers = _clips_at_once(proc.url, h, frames1, range(16))
        assert all(r.status_code == 200 for r in answers)
        served = {r.headers["x-worker"] for r in answers}
        time.sleep(1.2)  # the workers publish their gauges every half second
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            text = c.get("/metrics").text
    finally:
        proc.close()
    ok = {m.group(1): float(m.group(2)) for m in re.finditer(
        r'^puzzles_warp_jobs_total\{device="cpu",outcome="ok",worker="(\d)"\} ([\d.e+]+)$', text, re.M)}
    assert set(ok) == served and sum(ok.values()) == 16 + 1, ok  # (one job prepared the upload's scene)
    for name in ("puzzles_warp_queue_depth", "puzzles_warp_batch_size_count", "puzzles_warp_compute_seconds_count",
                 "puzzles_warp_worker_healthy"):
        assert re.search(rf'^{name}\{{device="cpu",worker="\d"\}} ', text, re.M), name
        assert not re.search(rf"^{name} ", text, re.M), name  # no unlabelled series beside them
    assert re.search(r'^puzzles_warp_worker_healthy\{device="cpu",worker="0"\} 1\.0$', text, re.M)


def test_pipeline_worker_settings():
    assert Settings(pipeline_workers=4).supervised and not Settings().supervised
    assert Settings(pipeline_workers=4, http_workers=1, cpu_threads=None).resolved_cpu_threads() >= 1
    with pytest.raises(ValueError, match="fail_worker"):
        Settings(pipeline_workers=2, devices="cpu,cpu", fail_worker="1")


def test_a_pipeline_worker_stuck_in_a_batch_is_killed_and_its_jobs_answered_503_at_once(h, frames1, tmp_path):
    proc, sid = h.stuck_server(tmp_path / "store", frames1, ["--pipeline-workers", "1"])
    try:
        victim = _pipeline_pids(proc)[0]
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            t0 = time.monotonic()
            r = h.clip_request(c, sid, 1, PARAMS)
            waited = time.monotonic() - t0
            h.assert_error(r, 503, None, "unavailable")
            assert r.headers["retry-after"] == "1"
            assert waited < 3.5, waited  # answered once the worker was killed, not when its batch would have ended
            # The replacement serves (the HTTP process links to it and is ready again).
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not (
                    _pipeline_pids(proc)[0] != victim and c.get("/readyz").status_code == 200):
                time.sleep(0.1)
            assert c.get("/readyz").status_code == 200, proc.log()[-2000:]
            log = proc.log()
            assert re.search(rf"pipeline worker 0 \(pid {victim}\) has been in one step for \d+ s \(limit 1 s, "
                             r"worker_stall_s\): killing it", log)
            assert re.search(rf"pipeline worker 0 \(pid {victim}\) died unexpectedly \(killed after \d+ s in one step\)", log)
            assert proc.proc.poll() is None
    finally:
        proc.close()


def test_a_body_copied_on_the_copy_thread_is_answered_or_freed_only_after_the_copy():
    """The copy thread fills a body's arrays (--body-copy-thread): its job waits for it, and a job that
    goes away meanwhile (or whose copy fails) frees its span only once the copy stopped writing."""
    import asyncio
    import threading

    from puzzles_warp.server.arena import BodyArena
    from puzzles_warp.server.executor import ClipResult
    from puzzles_warp.server.pipeline_worker import PipelineWorker, _copy_arrays

    worker = object.__new__(PipelineWorker)  # (only its arena and copy thread are used here)
    worker.arena = BodyArena(1 << 20)
    worker._copier = ThreadPoolExecutor(1)
    gate = threading.Event()

    def slow_copy(pairs):
        gate.wait(5)
        _copy_arrays(pairs)

    def result_copying(fill: int):
        off, length = worker.arena.alloc(4096)
        dst = np.frombuffer(worker.arena.view(off, 4096), np.uint8)
        r = ClipResult(clip=None, sources=[], queue_wait_s=0.0, compute_s=0.0, batch_size=1)
        r.body_span = (off, length, 4096)
        r.copy_done = worker._copier.submit(slow_copy, [(dst, np.full(4096, fill, np.uint8))])
        return r, dst

    async def go():
        # Answered once the copy is done, with the bytes in place.
        r, dst = result_copying(7)
        waiter = asyncio.ensure_future(worker._copied(r))
        await asyncio.sleep(0.05)
        assert not waiter.done()
        gate.set()
        await waiter
        assert r.copy_done is None and (dst == 7).all()
        worker.arena.free(*r.body_span[:2])
        gate.clear()
        # Cancelled while copying: the span stays taken until the copy ends.
        r, dst = result_copying(9)
        waiter = asyncio.ensure_future(worker._copied(r))
        await asyncio.sleep(0.05)
        waiter.cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiter
        assert r.body_span is None and worker.arena.used == 4096
        gate.set()
        await asyncio.sleep(0.1)
        assert worker.arena.used == 0
        gate.clear()
        # Dropped (cancelled after its result came): the same.
        r, dst = result_copying(3)
        worker._drop_body(r)
        assert worker.arena.used == 4096
        gate.set()
        await asyncio.sleep(0.1)
        assert worker.arena.used == 0 and r.body_span is None

    try:
        asyncio.run(go())
    finally:
        gate.set()
        worker._copier.shutdown(wait=True)
        worker.arena.close()


@pytest.mark.parametrize("copy_thread", [True, False])
def test_a_body_built_in_the_arena_is_the_clip_whichever_thread_copies_its_images(copy_thread):
    """_write_span with --body-copy-thread and --no-body-copy-thread: once its copy is done (at once
    without the thread), the span holds exactly codec.encode_clip's bytes."""
    from types import SimpleNamespace

    from puzzles_warp.server.arena import BodyArena
    from puzzles_warp.server.encoding import ClipEncoding
    from puzzles_warp.server.executor import ClipResult
    from puzzles_warp.server.pipeline_worker import PipelineWorker

    aug = Augmentor("cpu")
    clip = aug.image_to_clip(sample_frames(1, 60, 80, seed=3)[0], ClipParams(num_views=3, resolution=(64, 96)), seed=5)
    want = codec.encode_clip(clip)
    worker = object.__new__(PipelineWorker)  # (only what _write_span uses)
    worker.arena = BodyArena(4 << 20)
    worker._copier = ThreadPoolExecutor(1)
    worker.settings = Settings(body_copy_thread=copy_thread)
    worker.metrics = SimpleNamespace(arena_bodies=SimpleNamespace(inc=lambda: None))
    try:
        r = ClipResult(clip=clip, sources=[], queue_wait_s=0.0, compute_s=0.0, batch_size=1)
        assert worker._write_span(r, ClipEncoding())
        assert (r.copy_done is not None) == copy_thread  # (64x96x3 rgb: over the 64 KiB of a deferred copy)
        if r.copy_done is not None:
            r.copy_done.result(timeout=10)
        off, _, nbytes = r.body_span
        assert bytes(worker.arena.map[off:off + nbytes]) == want
    finally:
        worker._copier.shutdown(wait=True)
        worker.arena.close()
