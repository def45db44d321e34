"""Fixtures of the service tests: small sample frames, a real server on a free loopback port."""

from __future__ import annotations

import contextlib
import re
import time

import httpx
import numpy as np
import pytest

from puzzles_warp import codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PARAMS = {"num_views": 4, "resolution": [64, 64]}
"""Small clips: the point of these tests is the service, not the augmentation."""

# Limits of the main test server (small, so that limit tests need small bodies).
LIMITS = ["--max-body-bytes", str(1 << 20), "--max-json-bytes", "4096", "--max-frames", "4",
          "--max-pixels", str(320 * 240), "--max-views", "8", "--max-resolution", "128",
          "--max-clip-pixels", str(8 * 128 * 64), "--body-timeout-s", "2"]


@pytest.fixture(scope="session")
def frames1():
    """One posed 120x160 frame (Image-to-Clips scenes)."""
    return sample_frames(1, 120, 160)


@pytest.fixture(scope="session")
def frames3():
    """Three posed 120x160 frames (Clips-to-Clips scenes)."""
    return sample_frames(3, 120, 160)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A server subprocess (CPU, token, store, small limits), started once per test module."""
    store = tmp_path_factory.mktemp("store")
    proc = ServerProcess(["--device", "cpu", "--store", str(store), "--batch-window-ms", "5", *LIMITS],
                         env={"PUZZLES_WARP_TOKEN": TOKEN})
    proc.start()
    proc.store = store
    yield proc
    proc.close()


@pytest.fixture
def fresh(server):
    """A client that opens a new connection for every request, so that the requests to a server of
    several HTTP processes reach all of them (a kept-alive connection stays with one)."""
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60,
                      limits=httpx.Limits(max_keepalive_connections=0)) as c:
        yield c


@pytest.fixture
def http(server):
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60.0) as c:
        yield c


def upload(http: httpx.Client, frames) -> httpx.Response:
    return http.post("/v1/scenes", content=codec.encode_frames(frames), headers={"Content-Type": codec.FRAMES_MEDIA_TYPE})


def clip_request(http: httpx.Client, scene_id: str, seed: int, params=None, **extra) -> httpx.Response:
    headers = extra.pop("headers", {})
    return http.post(f"/v1/scenes/{scene_id}/clips", json={"seed": seed, "params": params or PARAMS, **extra},
                     headers=headers)


def assert_error(r: httpx.Response, status: int, field: str | None = ..., code: str | None = None) -> dict:
    """The response has ``status`` and the service's JSON error shape (field/code checked if given)."""
    assert r.status_code == status, (r.status_code, r.text[:500])
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "field"}, body
    assert isinstance(body["error"]["message"], str) and body["error"]["message"]
    if field is not ...:
        assert body["error"]["field"] == field, body
    if code is not None:
        assert body["error"]["code"] == code, body
    return body["error"]


_SAMPLE = re.compile(r'^puzzles_warp_http_requests_total\{(.*)\} (\S+)$')


def request_counts(metrics_text: str) -> dict[tuple[str, str, str], float]:
    """``{(route, method, status): count}`` from a /metrics page."""
    out = {}
    for line in metrics_text.splitlines():
        m = _SAMPLE.match(line)
        if m:
            labels = dict(re.findall(r'(\w+)="([^"]*)"', m.group(1)))
            out[(labels["route"], labels["method"], labels["status"])] = float(m.group(2))
    return out


def server_errors(metrics_text: str) -> dict:
    """Counts of 5xx answers, except /readyz's 503 while warming up (that is its job)."""
    return {k: v for k, v in request_counts(metrics_text).items() if k[2].startswith("5") and k[0] != "/readyz"}


def faults(metrics_text: str) -> dict:
    """Counts of 5xx answers that are server faults (not the deliberate 503 busy/draining and 504
    deadline answers)."""
    return {k: v for k, v in server_errors(metrics_text).items() if k[2] not in ("503", "504")}


def metric(metrics_text: str, name: str) -> float:
    """Value of an unlabelled sample (``puzzles_warp_queue_depth``)."""
    for line in metrics_text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise KeyError(name)


def views_consistent(clip) -> None:
    """valid == depth > 0 and every exact (crop/homography) view agrees fully with its source."""
    for v in clip.views:
        assert np.array_equal(v.valid, v.depth > 0)
        assert np.all(np.isfinite(v.depth))
        agreement = v.meta["agreement"]
        if agreement["mode"] == "exact":
            assert agreement["agree_fraction"] == 1.0, agreement


def same_clip(a: bytes, b: bytes) -> bool:
    """Two clip bodies hold the same clip: equal arrays and metadata.

    (Bodies are not compared as bytes: safetensors writes its metadata map in hash order, so two
    encodings of one clip may order the header's keys differently.)
    """
    ca, cb = codec.decode_clip(a), codec.decode_clip(b)
    if len(ca) != len(cb) or ca.meta != cb.meta:
        return False
    for x, y in zip(ca.views, cb.views):
        if x.meta != y.meta:
            return False
        for k in ("rgb", "depth", "valid", "K", "camera_pose"):
            if not np.array_equal(getattr(x, k), getattr(y, k)):
                return False
    return True


def read_response(sock) -> bytes:
    """One HTTP/1.1 response with a Content-Length body, read to its end (headers and body may
    arrive in separate segments; a reset connection ends it)."""
    data = b""
    while b"\r\n\r\n" not in data:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            return data
        data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    length = next((int(line.split(b":", 1)[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")), 0)
    while len(rest) < length:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        rest += chunk
    return head + b"\r\n\r\n" + rest


def clips_in_threads(url: str, scene_id: str, seeds, params) -> tuple[list, list]:
    """Start one thread per seed, each asking for a clip on a new connection; returns the started
    threads and the list their responses land in (join the threads before reading it)."""
    import threading

    results: list[httpx.Response] = []

    def send(seed: int) -> None:
        with httpx.Client(base_url=url, headers=AUTH, timeout=60, limits=httpx.Limits(max_keepalive_connections=0)) as c:
            results.append(clip_request(c, scene_id, seed, params))

    threads = [threading.Thread(target=send, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    return threads, results


def stuck_server(store_dir, frames, layout: list[str]) -> tuple[ServerProcess, str]:
    """A started server (``layout``: its process arguments) whose every batch sleeps 4 s, four times
    its stall limit, with ``frames`` stored before it starts, so that a clip's batch is its first:
    (the server, the scene id)."""
    from puzzles_warp.server.store import SceneStore

    sid = codec.scene_id(frames)
    SceneStore(store_dir).save(sid, frames)
    proc = ServerProcess(["--device", "cpu", *layout, "--store", str(store_dir), "--worker-delay-ms", "4000",
                          "--worker-stall-s", "1"], env={"PUZZLES_WARP_TOKEN": TOKEN}, port=0)
    return proc.start(), sid


def run_executor(ex, coro_fn):
    """Start an executor, await ``coro_fn()`` on a fresh event loop, then close it (drain 30 s)."""
    import asyncio

    async def main():
        ex.start()
        try:
            return await coro_fn()
        finally:
            await ex.close(30)

    return asyncio.run(main())


@contextlib.contextmanager
def app_server(settings):
    """The app of ``settings`` on a real uvicorn in a thread of this process, on a free loopback port,
    for tests that patch the server's internals (a store that fails): yields (url, the app's Service).
    """
    import threading

    import uvicorn

    from puzzles_warp.server import create_app
    from puzzles_warp.server.process import free_port

    app = create_app(settings)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, lifespan="on", log_level="warning"))
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + 120
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < end and thread.is_alive(), "the in-process server did not become ready"
            time.sleep(0.05)
        yield url, app.state.service
    finally:
        server.should_exit = True
        thread.join(60)


@pytest.fixture(scope="session")
def h():
    """The helpers above, for test modules (conftest is not importable under --import-mode=importlib)."""
    import types

    return types.SimpleNamespace(TOKEN=TOKEN, AUTH=AUTH, PARAMS=PARAMS, LIMITS=LIMITS, upload=upload,
                                 clip_request=clip_request, assert_error=assert_error, request_counts=request_counts, server_errors=server_errors, faults=faults,
                                 metric=metric, views_consistent=views_consistent,
                                 same_clip=same_clip, read_response=read_response, run_executor=run_executor,
                                 clips_in_threads=clips_in_threads, stuck_server=stuck_server, app_server=app_server)
