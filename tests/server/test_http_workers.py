"""Several HTTP worker processes (``--http-workers 2``): a real supervisor and its two children on a
free loopback port (port 0, read back from the log), CPU device, small clips.

Which child answers is the kernel's choice for each new connection, so the tests that need both
children send requests on new connections until both have answered (``_from_both``, bounded); a
test fails if that takes more than ``TRIES`` connections. The module's server gives each child a
listening socket of its own (the default); the drain test's server shares one socket.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from puzzles_warp.samples import sample_frames
from puzzles_warp.server import run
from puzzles_warp.server.process import ServerProcess
from puzzles_warp.server.settings import Settings

PARAMS = {"num_views": 2, "resolution": [32, 32]}
TRIES = 60
"""New connections allowed to reach both children: each lands on either with about even odds (the
chance that 60 all land on one is 2^-59)."""
CLIPS_ROUTE = ("/v1/scenes/{scene_id}/clips", "POST", "200")


@pytest.fixture(scope="module")
def server(tmp_path_factory, h):
    store = tmp_path_factory.mktemp("shared-store")
    proc = ServerProcess(["--device", "cpu", "--http-workers", "2", "--store", str(store), "--batch-window-ms", "2"],
                         env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    proc.store = store
    yield proc
    proc.close()


def _pid(r: httpx.Response) -> int:
    return int(r.headers["x-worker-pid"])


def _from_both(send, pids: set[int]) -> dict[int, httpx.Response]:
    """``send()`` on new connections until each of ``pids`` has answered once: {pid: its response}."""
    got: dict[int, httpx.Response] = {}
    for _ in range(TRIES):
        r = send()
        got.setdefault(_pid(r), r)
        if set(got) >= pids:
            return got
    raise AssertionError(f"only {sorted(got)} of {sorted(pids)} answered in {TRIES} connections")


def _children(server) -> set[int]:
    assert len(server.ready_pids) == 2
    return set(server.ready_pids)


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_port_zero_children_and_the_pid_header(server, fresh):
    log = server.log()
    assert server.port and re.search(rf"Uvicorn running on http://127\.0\.0\.1:{server.port} ", log), log[-2000:]
    assert "--port" in server.command and server.command[server.command.index("--port") + 1] == "0"
    children = _children(server)
    # The supervisor serves no HTTP: every answer comes from one of its children.
    assert server.proc.pid not in children and all(_ppid(pid) == server.proc.pid for pid in children)
    got = _from_both(lambda: fresh.get("/readyz"), children)
    assert all(r.status_code == 200 and r.json()["status"] == "ready" for r in got.values())
    # The supervisor logs it once both children have told it (they do so within ~50 ms of being ready).
    deadline = time.monotonic() + 10
    while "all 2 HTTP workers are ready" not in server.log():
        assert time.monotonic() < deadline, server.log()[-2000:]
        time.sleep(0.05)


def test_a_burst_of_new_connections_reaches_both_children(server):
    import asyncio

    async def burst() -> list[int]:
        clients = [httpx.AsyncClient(base_url=server.url, timeout=30) for _ in range(24)]
        try:
            answers = await asyncio.gather(*(c.get("/healthz") for c in clients))
        finally:
            await asyncio.gather(*(c.aclose() for c in clients))
        return [_pid(r) for r in answers]

    pids = asyncio.run(burst())
    # One socket per child (SO_REUSEPORT): the kernel hashes each connection to one, so 24 at once
    # split about evenly (fewer than 4 on one child: probability 3e-4), where a shared socket often
    # gives the whole burst to whichever child wakes first.
    assert set(pids) == _children(server) and min(pids.count(p) for p in set(pids)) >= 4, pids
    assert "2 HTTP workers on a listening socket each (SO_REUSEPORT)" in server.log()


def test_children_guard_their_connections(server, h):
    """The children serve with the connection guards (server/connections.py) too: a request that
    does not parse is answered in the JSON error shape, not in uvicorn's plain text."""
    import socket

    for _ in range(6):  # new connections, hashed over both children
        with socket.create_connection(("127.0.0.1", server.port), timeout=15) as s:
            s.sendall(b"NOT HTTP\r\n\r\n")
            reply = h.read_response(s)
        assert reply.startswith(b"HTTP/1.1 400") and b'"code":"bad_request"' in reply, reply[:300]


def test_many_clips_over_several_connections_agree_whichever_child_made_them(server, fresh, h, frames1):
    up = h.upload(fresh, frames1)
    assert up.status_code in (200, 201)
    sid = up.json()["id"]
    # The upload is answered once the scene is in the shared store.
    assert (server.store / f"{sid}.safetensors").is_file()
    results: list[tuple[int, httpx.Response]] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60,
                          limits=httpx.Limits(max_keepalive_connections=0)) as c:
            for i in range(6):
                seed = (k + i) % 3
                r = h.clip_request(c, sid, seed, PARAMS)
                with lock:
                    results.append((seed, r))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(results) == 24 and all(r.status_code == 200 for _, r in results), [r.status_code for _, r in results]
    children = _children(server)
    assert {_pid(r) for _, r in results} <= children
    for seed in range(3):
        got = _from_both(lambda: h.clip_request(fresh, sid, seed, PARAMS), children)
        a, b = (got[p] for p in sorted(children))
        assert a.status_code == b.status_code == 200
        assert h.same_clip(a.content, b.content), f"seed {seed} differs between the children"
        # ... and so does every clip of that seed made under concurrent load, batched or not.
        for s, r in results:
            if s == seed:
                assert h.same_clip(r.content, a.content), (seed, _pid(r), r.headers["x-batch-size"])


def test_a_scene_uploaded_to_one_child_is_served_by_the_other(server, fresh, h):
    frames = sample_frames(1, 120, 160, seed=5)
    up = h.upload(fresh, frames)
    assert up.status_code == 201, up.text
    sid, uploader = up.json()["id"], _pid(up)
    (other,) = _children(server) - {uploader}
    got = _from_both(lambda: h.clip_request(fresh, sid, 11, PARAMS), {other})
    assert got[other].status_code == 200, got[other].text
    # The other child now holds it too, and a second upload there finds it (200, not 201).
    again = _from_both(lambda: h.upload(fresh, frames), {other})[other]
    assert again.status_code == 200 and again.json()["id"] == sid and again.json()["stored"]


def test_delete_answers_404_from_every_child(server, fresh, h):
    frames = sample_frames(1, 120, 160, seed=7)
    sid = h.upload(fresh, frames).json()["id"]
    children = _children(server)
    # Make the scene resident in both children.
    for r in _from_both(lambda: h.clip_request(fresh, sid, 1, PARAMS), children).values():
        assert r.status_code == 200
    for r in _from_both(lambda: fresh.get(f"/v1/scenes/{sid}"), children).values():
        assert r.status_code == 200 and r.json()["resident"]
    gone = fresh.delete(f"/v1/scenes/{sid}")
    assert gone.status_code == 204
    assert not (server.store / f"{sid}.safetensors").exists()
    for r in _from_both(lambda: fresh.get(f"/v1/scenes/{sid}"), children).values():
        h.assert_error(r, 404, "scene_id", "scene_not_found")
    for r in _from_both(lambda: h.clip_request(fresh, sid, 1, PARAMS), children).values():
        h.assert_error(r, 404, code="scene_not_found")
    for r in _from_both(lambda: fresh.delete(f"/v1/scenes/{sid}"), children).values():
        h.assert_error(r, 404, "scene_id", "scene_not_found")
    # Uploaded again, it is new (201) and served by both.
    assert h.upload(fresh, frames).status_code == 201
    for r in _from_both(lambda: h.clip_request(fresh, sid, 1, PARAMS), children).values():
        assert r.status_code == 200


def _clip_count(text: str, h) -> float:
    return h.request_counts(text).get(CLIPS_ROUTE, 0.0)


def test_metrics_aggregate_every_child(server, fresh, h, frames1):
    children = _children(server)
    sid = h.upload(fresh, frames1).json()["id"]
    before = _clip_count(fresh.get("/metrics").text, h)
    answered: dict[int, int] = {}
    for _ in range(TRIES):
        r = h.clip_request(fresh, sid, 3, PARAMS)
        assert r.status_code == 200
        answered[_pid(r)] = answered.get(_pid(r), 0) + 1
        if set(answered) == children and sum(answered.values()) >= 8:
            break
    assert set(answered) == children, answered
    sent = sum(answered.values())
    # Each child's scrape counts the requests of both (a count lands just after its response is
    # sent, so allow a moment for the last one; the other child's gauges are as fresh as its last
    # periodic refresh, so allow for that too).
    deadline = time.monotonic() + 5
    while True:
        pages = _from_both(lambda: fresh.get("/metrics"), children)
        counts = {pid: _clip_count(r.text, h) - before for pid, r in pages.items()}
        resident = {pid: h.metric(r.text, "puzzles_warp_resident_scenes") for pid, r in pages.items()}
        idle = all(h.metric(r.text, "puzzles_warp_queue_depth") == 0.0 for r in pages.values())
        if (all(c == sent for c in counts.values()) and all(v >= 2 for v in resident.values()) and idle) \
                or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert counts == {pid: sent for pid in children}, (counts, answered)
    for r in pages.values():
        text = r.text
        assert h.metric(text, "puzzles_warp_ready") == 1.0  # the minimum over the live children
        assert h.metric(text, "puzzles_warp_queue_depth") == 0.0
        assert 'pid="' not in text  # summed or minimum gauges, no per-process series
        # Both children hold the scene: the resident-scene gauge sums them.
        assert h.metric(text, "puzzles_warp_resident_scenes") >= 2, resident
        assert h.metric(text, "puzzles_warp_batch_size_count") >= sent
        assert h.faults(text) == {}


def test_a_killed_child_is_replaced(server, fresh, h, frames1):
    children = _children(server)
    sid = h.upload(fresh, frames1).json()["id"]
    before = _clip_count(fresh.get("/metrics").text, h)
    victim = min(children)
    os.kill(victim, signal.SIGKILL)
    survivor = (children - {victim}).pop()
    deadline = time.monotonic() + 60
    replacement = None
    while replacement is None and time.monotonic() < deadline:
        try:
            r = fresh.get("/readyz")
        except httpx.TransportError:  # the killed child's accepted connection
            continue
        if r.status_code == 200 and _pid(r) not in (victim, survivor):
            replacement = _pid(r)
        time.sleep(0.05)
    assert replacement is not None, server.log()[-3000:]
    assert _ppid(replacement) == server.proc.pid
    log = server.log()
    assert f"(pid {victim}) died unexpectedly (killed by SIGKILL)" in log
    assert f"replacing pid {victim}" in log
    server.ready_pids = {survivor, replacement}
    # The new child serves stored scenes, and the dead child's requests still count.
    r = _from_both(lambda: h.clip_request(fresh, sid, 5, PARAMS), {replacement})[replacement]
    assert r.status_code == 200
    assert _clip_count(fresh.get("/metrics").text, h) >= before + 1
    assert server.proc.poll() is None


def test_an_http_worker_stuck_in_a_batch_is_killed_and_replaced(h, frames1, tmp_path):
    proc, sid = h.stuck_server(tmp_path / "store", frames1, ["--http-workers", "2"])
    try:
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            victim = _pid(c.get("/readyz"))
            t0 = time.monotonic()
            with pytest.raises(httpx.TransportError):  # its connection goes with it
                h.clip_request(c, sid, 1, PARAMS)
            assert time.monotonic() - t0 < 3.5  # killed, not left to end its batch
        deadline = time.monotonic() + 60
        while f"replacing pid {victim}" not in proc.log() and time.monotonic() < deadline:
            time.sleep(0.1)
        log = proc.log()
        assert re.search(rf"HTTP worker \d \(pid {victim}\) has been in one step for \d+ s \(limit 1 s, worker_stall_s\): "
                         "killing it", log)
        assert re.search(rf"\(pid {victim}\) died unexpectedly \(killed after \d+ s in one step\)", log)
        assert f"replacing pid {victim}" in log
        assert proc.proc.poll() is None
    finally:
        proc.close()


def test_sigterm_drains_in_flight_requests_and_the_supervisor_exits_by_it(h, frames1):
    # The worker sleeps before each batch, so a request is in flight for a while. This server's
    # children share one listening socket (the other layout of the module's server).
    proc = ServerProcess(["--device", "cpu", "--http-workers", "2", "--worker-delay-ms", "1200",
                          "--drain-timeout-s", "20", "--no-http-reuse-port"], env={"PUZZLES_WARP_TOKEN": h.TOKEN}, port=0)
    proc.start()
    try:
        log = proc.log()
        store = Path(re.search(r"private scene store (\S+)", log).group(1))
        metrics_dir = Path(re.search(r"PROMETHEUS_MULTIPROC_DIR=(\S+)", log).group(1))
        assert store.is_dir() and metrics_dir.is_dir() and "one shared listening socket" in log
        children = set(proc.ready_pids)
        with httpx.Client(base_url=proc.url, headers=h.AUTH, timeout=60) as c:
            sid = h.upload(c, frames1).json()["id"]
        threads, results = h.clips_in_threads(proc.url, sid, range(3), PARAMS)
        time.sleep(0.4)  # accepted, in a child's worker
        t_term = time.monotonic()
        proc.signal(signal.SIGTERM)
        time.sleep(0.4)
        # Draining: the listener is closed (every child's copy and the supervisor's), while the
        # requests accepted before the signal are still running.
        with pytest.raises(httpx.TransportError):
            httpx.get(proc.url + "/healthz", timeout=2)
        assert all(t.is_alive() for t in threads)
        for t in threads:
            t.join(30)
        assert [r.status_code for r in results] == [200, 200, 200], [r.text[:200] for r in results]
        rc = proc.proc.wait(30)
        assert rc == -signal.SIGTERM, proc.log()[-3000:]
        assert time.monotonic() - t_term < 20
        log = proc.log()
        for pid in children:
            assert f"(pid {pid}) exited (killed by SIGTERM)" in log
            assert not Path(f"/proc/{pid}").exists()
        assert log.count("Application shutdown complete") == 2 and "Traceback" not in log
        assert "died unexpectedly" not in log
        # The private store and the metric files went with the supervisor.
        assert not store.exists() and not metrics_dir.exists()
        with pytest.raises(httpx.TransportError):
            httpx.get(proc.url + "/healthz", timeout=2)
    finally:
        proc.close()


def test_a_child_that_cannot_start_stops_the_supervisor():
    # fail_worker needs several devices: each child refuses it at startup, before serving.
    out = subprocess.run([sys.executable, "-m", "puzzles_warp.server", "--device", "cpu", "--http-workers", "2",
                          "--port", "0", "--fail-worker", "1"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert "invalid settings" in out.stderr and "failed to start (exit status 2)" in out.stderr
    assert "restarting" not in out.stderr


def test_http_workers_setting(monkeypatch, capsys):
    assert Settings().http_workers == 1
    monkeypatch.setenv("PUZZLES_WARP_HTTP_WORKERS", "3")
    assert Settings().http_workers == 3
    assert run.load_settings(["--http-workers", "2"])[0].http_workers == 2
    assert run.main(["--http-workers", "0"]) == 2
    assert "--http-workers" in capsys.readouterr().err


def test_restarts_back_off_and_are_bounded(monkeypatch, tmp_path):
    from puzzles_warp.server import supervisor as sv

    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(tmp_path))

    class Exited:
        """What the supervisor reads of a child process that has exited."""

        def __init__(self, pid: int, exitcode: int):
            self.pid, self.exitcode = pid, exitcode

        def close(self) -> None:
            pass

    sup = sv.Supervisor(Settings(http_workers=2), listeners=None)
    slot = sup.slots[0]
    delays = []
    for k in range(sv.RESTART_LIMIT):
        slot.proc, slot.started, slot.generation = Exited(1000 + k, -signal.SIGKILL), k % 2 == 0, k + 1
        t0 = time.monotonic()
        sup._exited(slot)
        assert slot.proc is None and not sup._stopping
        delays.append(slot.restart_at - t0)
        slot.restart_at = None
    # Doubling from BACKOFF_BASE_S (a restarted child that fails to start counts as a restart too).
    assert delays == pytest.approx([0.5, 1.0, 2.0, 4.0, 8.0], abs=0.05)
    slot.proc, slot.started, slot.generation = Exited(2000, 1), True, sv.RESTART_LIMIT + 1
    sup._exited(slot)
    assert sup._stopping and slot.restart_at is None and sup.run() == 1
    # The first child of a slot that exits before its server started is fatal, with its status.
    sup = sv.Supervisor(Settings(http_workers=2), listeners=None)
    sup.slots[1].proc, sup.slots[1].generation = Exited(3000, 3), 1
    sup._exited(sup.slots[1])
    assert sup._stopping and sup.slots[1].restart_at is None and sup._status == 3


def test_a_stalled_child_is_killed_once_and_one_that_will_not_exit_is_abandoned(monkeypatch):
    from puzzles_warp.server import supervisor as sv

    idle_read, idle_write = os.pipe()  # (a sentinel that never becomes ready)

    class Running:
        exitcode = None
        sentinel = idle_read

        def __init__(self, pid: int):
            self.pid = pid

        def close(self) -> None:
            pass

    a_proc, b_proc = Running(4000), Running(4001)
    kills = []

    def fake_kill(pid, sig):
        kills.append((pid, sig))
        if pid == b_proc.pid:  # b exits when told; a is stuck where no signal reaches it
            b_proc.exitcode = -sig

    monkeypatch.setattr(sv.os, "kill", fake_kill)
    try:
        sup = sv.Supervisor(Settings(http_workers=2), listeners=None)
        a, b = sup.slots
        a.proc, b.proc = a_proc, b_proc
        a.started = b.started = True
        now = time.monotonic()
        a.clock.set(now - 10.0, 5.0)  # in one step for 10 s, limit 5 s
        b.clock.set(now - 10.0, 0.0)  # no watch (a CPU device, unset)
        sup._watch_stalls(now)
        sup._watch_stalls(now + 1)
        assert kills == [(4000, signal.SIGKILL)] and a.stalled_s == pytest.approx(10.0) and not sup._stopping
        # Still running STALL_EXIT_S after the kill: abandoned, the others stopped, and the loop
        # no longer waits for it.
        sup._watch_stalls(now + sv.STALL_EXIT_S + 1)
        assert sup._stopping and sup._status == 1 and a.proc is None and a.abandoned == [a_proc] and sup.abandoned
        assert (4001, signal.SIGTERM) in kills
        t0 = time.monotonic()
        assert sup.run() == 1 and time.monotonic() - t0 < 5
    finally:
        os.close(idle_read)
        os.close(idle_write)
    # A first child killed for a stall before it said it started is restarted, not a startup failure.
    sup = sv.Supervisor(Settings(http_workers=2), listeners=None)
    slot = sup.slots[0]
    slot.proc, slot.generation, slot.started, slot.stalled_s = Running(5000), 1, False, 12.0
    slot.proc.exitcode = -signal.SIGKILL
    sup._exited(slot)
    assert not sup._stopping and slot.restart_at is not None


def test_a_supervisor_with_an_abandoned_child_exits_1_without_waiting_for_it(monkeypatch, tmp_path):
    from puzzles_warp.server import supervisor as sv

    class Stuck:  # what _watch_stalls leaves in a slot's abandoned list
        pid = 7000

    def run_abandoning(self):
        self.slots[0].abandoned.append(Stuck())
        self._status = 1
        return 1

    exits = []

    def fake_exit(code):  # (os._exit would end the test process)
        exits.append(code)
        raise SystemExit(code)

    monkeypatch.setattr(sv.Supervisor, "run", run_abandoning)
    monkeypatch.setattr(sv.os, "_exit", fake_exit)
    monkeypatch.setattr(sv.logging, "shutdown", lambda *a: None)
    with pytest.raises(SystemExit):
        sv.serve(Settings(http_workers=2, port=0, store=tmp_path / "store"))
    assert exits == [1]


def test_a_pipeline_worker_killed_for_a_stall_is_routed_to_no_more(monkeypatch, tmp_path):
    from puzzles_warp.server import pool as pl
    from puzzles_warp.server import supervisor as sv

    class Running:
        exitcode = None
        pid = 6000

    monkeypatch.setattr(sv.os, "kill", lambda pid, sig: None)
    handles = pl.make_handles(sv._SPAWN, 1, str(tmp_path))
    handles.status[0] = pl.READY
    sup = sv.Supervisor(Settings(http_workers=1, pipeline_workers=1), listeners=None, pool=handles)
    worker = sup.slots[-1]
    worker.proc = Running()
    worker.clock.set(time.monotonic() - 10.0, 5.0)
    sup._watch_stalls(time.monotonic())
    assert handles.status[0] == pl.EXITED


def test_one_process_is_unchanged_and_children_name_themselves():
    import asyncio

    from puzzles_warp.server import create_app

    async def healthz(app) -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            return await c.get("/healthz")

    one = create_app(Settings(device="cpu", warmup=False))
    r = asyncio.run(healthz(one))
    assert r.status_code == 200 and "x-worker-pid" not in r.headers
    assert not one.state.service.metrics.multiprocess and not one.state.service.shared
    # A child's app (here without the supervisor's metric directory: it keeps its own registry).
    child = create_app(Settings(device="cpu", warmup=False, http_workers=2))
    r = asyncio.run(healthz(child))
    assert int(r.headers["x-worker-pid"]) == os.getpid()
    assert not child.state.service.metrics.multiprocess
