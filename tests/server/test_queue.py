"""Back-pressure and shutdown against real servers: a full queue answers 429 with Retry-After, an
expired job 504 without being computed, the client retries through 429s, and SIGTERM drains.

These servers use the documented test setting ``--worker-delay-ms``: the worker sleeps that long
before each batch, so that "one job computing, one queued" is a state the tests can rely on.
"""

from __future__ import annotations

import concurrent.futures as cf
import signal
import socket
import threading
import time

import httpx
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.client import Client
from puzzles_warp.server.process import ServerProcess

DELAY_MS = 800
SLOW = ["--device", "cpu", "--queue-size", "1", "--max-batch", "1", "--batch-window-ms", "0",
        "--worker-delay-ms", str(DELAY_MS), "--retry-after-s", "1"]


@pytest.fixture(scope="module")
def slow(h):
    proc = ServerProcess(SLOW, env={"PUZZLES_WARP_TOKEN": h.TOKEN}).start()
    yield proc
    proc.close()


@pytest.fixture(scope="module")
def slow_scene(slow, frames1, h):
    with httpx.Client(base_url=slow.url, headers=h.AUTH, timeout=60) as c:
        r = h.upload(c, frames1)  # the upload itself is a job: it waits one delay
        assert r.status_code == 201, r.text
        return r.json()["id"]


def test_full_queue_answers_429_with_retry_after(slow, slow_scene, h):
    def one(seed):
        with httpx.Client(base_url=slow.url, headers=h.AUTH, timeout=60) as c:
            return h.clip_request(c, slow_scene, seed)

    with cf.ThreadPoolExecutor(6) as pool:
        rs = list(pool.map(one, range(6)))
    ok = [r for r in rs if r.status_code == 200]
    full = [r for r in rs if r.status_code == 429]
    # One job in the worker, one in the queue of size 1: everything else is refused at once.
    assert 1 <= len(ok) <= 2 and len(ok) + len(full) == 6, [r.status_code for r in rs]
    for r in full:
        h.assert_error(r, 429, None, "queue_full")
        assert r.headers["retry-after"] == "1"
    with httpx.Client(base_url=slow.url, headers=h.AUTH) as c:
        counts = h.request_counts(c.get("/metrics").text)
    assert counts[("/v1/scenes/{scene_id}/clips", "POST", "429")] >= 4


def test_expired_job_is_answered_504_without_computing(slow, slow_scene, h):
    with httpx.Client(base_url=slow.url, headers=h.AUTH, timeout=60) as c:
        before = c.get("/metrics").text
        with cf.ThreadPoolExecutor(2) as pool:
            first = pool.submit(h.clip_request, c, slow_scene, 1)
            time.sleep(0.2)  # the first job is in the worker now
            late = pool.submit(h.clip_request, c, slow_scene, 2, headers={"X-Request-Timeout-Ms": "100"})
            r = late.result()
            # Answered at its deadline (~0.1 s), not once the worker reached it behind the first
            # job (~0.8 s): the first is still being made.
            assert not first.done()
            assert first.result().status_code == 200
        h.assert_error(r, 504, None, "deadline_exceeded")
        after = c.get("/metrics").text
    compute = lambda t: h.metric(t, "puzzles_warp_compute_seconds_count")
    expired = lambda t: float(next((l.split()[1] for l in t.splitlines() if l.startswith('puzzles_warp_jobs_total{outcome="expired"}')), 0))
    assert expired(after) == expired(before) + 1
    assert compute(after) == compute(before) + 1, "only the first job was computed"


def test_a_client_that_disconnects_while_queued_leaves_no_work_behind(slow, slow_scene, h):
    # uvicorn does not cancel a handler whose client went away; the route watches for the
    # disconnect and cancels the job, which the worker then skips.
    host, port = slow.url.removeprefix("http://").split(":")
    jobs = lambda t, outcome: float(next((l.split()[1] for l in t.splitlines()
                                          if l.startswith(f'puzzles_warp_jobs_total{{outcome="{outcome}"}}')), 0))
    with httpx.Client(base_url=slow.url, headers=h.AUTH, timeout=60) as c:
        before = c.get("/metrics").text
        with cf.ThreadPoolExecutor(1) as pool:
            first = pool.submit(h.clip_request, c, slow_scene, 11)
            time.sleep(0.2)  # the first job is in the worker now
            body = b'{"seed": 12, "params": {"num_views": 2, "resolution": [32, 32]}}'
            with socket.create_connection((host, int(port))) as s:
                s.sendall(b"POST /v1/scenes/%s/clips HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
                          b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n%s"
                          % (slow_scene.encode(), h.TOKEN.encode(), len(body), body))
                time.sleep(0.2)  # queued behind the first job
            assert first.result().status_code == 200
        time.sleep(DELAY_MS / 1000 + 0.3)  # past the moment the queued job would have run
        after = c.get("/metrics").text
        assert h.clip_request(c, slow_scene, 13).status_code == 200  # and the server carries on
    assert jobs(after, "cancelled") == jobs(before, "cancelled") + 1
    assert jobs(after, "ok") == jobs(before, "ok") + 1  # only the first was made
    assert h.request_counts(after).get(("/v1/scenes/{scene_id}/clips", "POST", "499"), 0) == \
        h.request_counts(before).get(("/v1/scenes/{scene_id}/clips", "POST", "499"), 0) + 1


def test_a_client_that_disconnects_while_sending_its_body_is_a_499_not_a_500(slow, slow_scene, h):
    host, port = slow.url.removeprefix("http://").split(":")
    route = ("/v1/scenes/{scene_id}/clips", "POST")
    with httpx.Client(base_url=slow.url, headers=h.AUTH, timeout=60) as c:
        before = h.request_counts(c.get("/metrics").text)
        with socket.create_connection((host, int(port))) as s:
            s.sendall(b"POST /v1/scenes/%s/clips HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer %s\r\n"
                      b"Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"seed\": 1"
                      % (slow_scene.encode(), h.TOKEN.encode()))
            time.sleep(0.2)  # the handler is reading the body
        time.sleep(0.3)
        after = h.request_counts(c.get("/metrics").text)
        assert c.get("/healthz").status_code == 200
    assert after.get((*route, "500"), 0) == before.get((*route, "500"), 0)
    assert after.get((*route, "499"), 0) == before.get((*route, "499"), 0) + 1
    assert "Exception in ASGI application" not in slow.log() and "ClientDisconnect" not in slow.log()


def test_client_retries_through_429_and_gets_the_same_clips(slow, slow_scene, frames1, h):
    """Four concurrent clients against a queue of one: all succeed after honouring Retry-After,
    with exactly the clips an in-process Augmentor makes for the same seeds."""
    seeds = [40, 41, 42, 43]
    with Client(slow.url, token=h.TOKEN, retries=20, backoff_s=0.05) as client:
        with cf.ThreadPoolExecutor(4) as pool:
            clips = list(pool.map(lambda s: client.clip(slow_scene, s, h.PARAMS), seeds))
    aug = Augmentor("cpu")
    ref = aug.scene_clips(aug.scene(frames1), ClipParams(**h.PARAMS), seeds)
    for got, want in zip(clips, ref):
        assert got.meta["seed"] == want.meta["seed"]
        for a, b in zip(got.views, want.views):
            assert (a.rgb == b.rgb).all() and (a.depth == b.depth).all() and (a.camera_pose == b.camera_pose).all()
    with httpx.Client(base_url=slow.url, headers=h.AUTH) as c:
        assert h.faults(c.get("/metrics").text) == {}


def test_sigterm_drains_in_flight_and_queued_requests(frames1, h):
    proc = ServerProcess(SLOW + ["--drain-timeout-s", "20"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}).start()
    try:
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            sid = h.upload(c, frames1).json()["id"]
        results: dict[str, httpx.Response] = {}

        def send(name, seed):
            with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
                results[name] = h.clip_request(c, sid, seed)

        in_flight = threading.Thread(target=send, args=("in_flight", 7))
        in_flight.start()
        time.sleep(0.25)  # in the worker
        queued = threading.Thread(target=send, args=("queued", 8))
        queued.start()
        time.sleep(0.1)  # in the queue
        # A third request whose body is still on its way when SIGTERM arrives.
        body = b'{"seed": 9, "params": {"num_views": 4, "resolution": [64, 64]}}'
        partial = socket.create_connection(("127.0.0.1", proc.port), timeout=20)
        partial.sendall(b"POST /v1/scenes/%s/clips HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer %s\r\n"
                        b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n" % (sid.encode(), h.TOKEN.encode(), len(body))
                        + body[:10])
        time.sleep(0.1)
        t_term = time.monotonic()
        proc.signal()
        time.sleep(0.3)
        partial.sendall(body[10:])
        reply = h.read_response(partial)
        partial.close()
        assert reply.startswith(b"HTTP/1.1 503"), reply[:300]
        assert b"retry-after: 1" in reply.lower() and b'"code":"draining"' in reply
        # New connections are refused once the listener is closed.
        with pytest.raises(httpx.TransportError):
            httpx.get(proc.url + "/healthz", timeout=2)
        in_flight.join(30)
        queued.join(30)
        for name in ("in_flight", "queued"):
            r = results[name]
            assert r.status_code == 200, (name, r.status_code, r.text[:200])
            h.views_consistent(codec.decode_clip(r.content))
        rc = proc.proc.wait(30)
        # uvicorn re-raises the signal once shut down, so the exit is "by SIGTERM" (143 in a
        # container), after the complete drain that the log shows.
        assert rc == -signal.SIGTERM, proc.log()
        assert time.monotonic() - t_term < 20
        log = proc.log()
        assert "Application shutdown complete" in log and "Finished server process" in log
        assert "Traceback" not in log
    finally:
        proc.close()


@pytest.mark.parametrize("layout", [[], ["--pipeline-workers", "1"]], ids=["one-process", "pipeline-workers"])
def test_requests_still_running_when_the_drain_time_is_up_are_answered_503_draining(frames1, h, layout):
    # Each batch sleeps 3 s, three times the drain timeout: uvicorn cancels the clip in the batch and
    # the one queued behind it, and they get the JSON 503 the client retries, not uvicorn's
    # plain-text 500.
    proc = ServerProcess(["--device", "cpu", *layout, "--worker-delay-ms", "3000", "--drain-timeout-s", "1",
                          "--batch-window-ms", "0"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0).start()
    try:
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            sid = h.upload(c, frames1).json()["id"]
        in_batch, first = h.clips_in_threads(proc.url, sid, [1], h.PARAMS)
        time.sleep(0.5)
        queued, second = h.clips_in_threads(proc.url, sid, [2], h.PARAMS)
        time.sleep(0.3)
        proc.signal(signal.SIGTERM)
        for t in in_batch + queued:
            t.join(30)
        for r in first + second:
            h.assert_error(r, 503, None, "draining")
            assert r.headers["retry-after"] == "1"
        assert proc.proc.wait(30) == -signal.SIGTERM
        log = proc.log()
        assert "Cancel 2 running task(s)" in log and "Exception in ASGI application" not in log
    finally:
        proc.close()


def test_a_worker_in_one_step_beyond_the_stall_limit_fails_the_liveness_probe_until_it_ends(h, frames1):
    # Each batch sleeps 3 s before its first step, three times the stall limit: a stand-in for a
    # hung device call. (The watch is off on CPU devices unless set.)
    proc = ServerProcess(["--device", "cpu", "--worker-delay-ms", "3000", "--worker-stall-s", "1"],
                         env={"PUZZLES_WARP_TOKEN": h.TOKEN}).start()
    try:
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            assert c.get("/healthz").status_code == 200
            with cf.ThreadPoolExecutor(1) as pool:
                upload = pool.submit(h.upload, c, frames1)  # (the upload is a batch)
                deadline = time.monotonic() + 10
                while (r := c.get("/healthz")).status_code == 200 and time.monotonic() < deadline:
                    time.sleep(0.05)
                h.assert_error(r, 503, None, "stalled")
                assert r.headers["retry-after"] == "1" and "(limit 1 s, worker_stall_s)" in r.json()["error"]["message"]
                h.assert_error(c.get("/readyz"), 503, None, "stalled")
                assert upload.result(30).status_code == 201  # the batch ended after all
            deadline = time.monotonic() + 10  # (the batch ends just after its answer)
            while c.get("/healthz").status_code != 200 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
    finally:
        proc.close()
