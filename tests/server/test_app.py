"""The app in process (httpx ASGI transport): readiness states, draining answers, and the executor
interface (a stand-in executor replaces the worker without the routes noticing)."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np

from puzzles_warp import codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server import Settings, create_app
from puzzles_warp.server.errors import Draining
from puzzles_warp.server.executor import ClipJob, ClipResult, Executor, PrepareJob, SceneInfo
from puzzles_warp.types import Clip, View


class StandIn(Executor):
    """An executor that makes a constant 1-view clip: what the routes need, and nothing more."""

    def __init__(self, ready=True, failure=None):
        self._ready, self._failure, self._draining = ready, failure, False
        self.jobs: list = []
        self.scenes: dict[str, SceneInfo] = {}

    def start(self):
        pass

    async def submit(self, job):
        if self._draining:
            raise Draining(2)
        self.jobs.append(job)
        if isinstance(job, PrepareJob):
            f = job.frames[0]
            info = SceneInfo(job.scene_id, len(job.frames), f.height, f.width, 123)
            self.scenes[job.scene_id] = info
            return info
        assert isinstance(job, ClipJob)
        depth = np.ones((4, 4), np.float32)
        view = View(rgb=np.zeros((4, 4, 3), np.uint8), depth=depth, valid=depth > 0, K=np.eye(3, dtype=np.float32),
                    camera_pose=np.eye(4, dtype=np.float32), meta={"agreement": {"mode": "exact", "agree_fraction": 1.0}})
        return ClipResult(Clip(views=[view], meta={"seed": job.seed}), [], 0.0, 0.0, 1)

    def begin_drain(self):
        self._draining = True

    async def close(self, timeout):
        pass

    @property
    def ready(self):
        return self._ready and not self._draining

    @property
    def draining(self):
        return self._draining

    @property
    def failure(self):
        return self._failure

    def queue_depth(self):
        return 0

    def resident(self):
        return len(self.scenes), 123 * len(self.scenes)

    def has_scene(self, scene_id):
        return scene_id in self.scenes

    def scene_info(self, scene_id):
        return self.scenes.get(scene_id)

    def drop_scene(self, scene_id):
        return self.scenes.pop(scene_id, None) is not None


def _call(app, *requests):
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return [await c.request(m, u, **kw) for m, u, kw in requests]

    return asyncio.run(go())


def test_routes_run_on_any_executor_implementation():
    ex = StandIn()
    app = create_app(Settings(device="cpu"), executor=ex)
    frames = sample_frames(1, 24, 32)
    body = codec.encode_frames(frames)
    up, again = _call(app, ("POST", "/v1/scenes", {"content": body, "headers": {"Content-Type": codec.FRAMES_MEDIA_TYPE}}),
                      ("POST", "/v1/scenes", {"content": body, "headers": {"Content-Type": codec.FRAMES_MEDIA_TYPE}}))
    assert up.status_code == 201 and again.status_code == 200
    sid = up.json()["id"]
    assert up.json()["device_bytes"] == 123 and up.json()["resident"] and not up.json()["stored"]
    (clip,) = _call(app, ("POST", f"/v1/scenes/{sid}/clips", {"json": {"seed": 5, "params": {"num_views": 1}}}))
    assert clip.status_code == 200 and codec.decode_clip(clip.content).meta == {"seed": 5, "scene_id": sid}
    assert [type(j).__name__ for j in ex.jobs] == ["PrepareJob", "ClipJob"]
    job = ex.jobs[-1]
    assert job.scene_id == sid and job.seed == 5 and job.params.num_views == 1 and job.frames is None


def test_readiness_states():
    ready, warming, failed = (create_app(Settings(device="cpu"), executor=StandIn(r, f))
                              for r, f in ((True, None), (False, None), (False, "warm-up failed: boom")))
    assert _call(ready, ("GET", "/readyz", {}))[0].json()["status"] == "ready"
    r = _call(warming, ("GET", "/readyz", {}))[0]
    assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready" and r.headers["retry-after"] == "1"
    r = _call(failed, ("GET", "/readyz", {}))[0]
    assert r.status_code == 503 and r.json()["error"]["code"] == "warmup_failed" and "boom" in r.json()["error"]["message"]
    for app in (warming, failed):
        assert _call(app, ("GET", "/healthz", {}))[0].status_code == 200


def test_draining_answers_503_with_retry_after_everywhere():
    ex = StandIn()
    app = create_app(Settings(device="cpu", retry_after_s=2), executor=ex)
    frames = sample_frames(1, 24, 32)
    body = codec.encode_frames(frames)
    (up,) = _call(app, ("POST", "/v1/scenes", {"content": body, "headers": {"Content-Type": codec.FRAMES_MEDIA_TYPE}}))
    sid = up.json()["id"]
    ex.begin_drain()
    files = [("frames", ("f", body, codec.FRAMES_MEDIA_TYPE)), ("request", ("r", json.dumps({"seed": 0}), "application/json"))]
    rs = _call(app, ("POST", "/v1/scenes", {"content": body, "headers": {"Content-Type": codec.FRAMES_MEDIA_TYPE}}),
               ("POST", f"/v1/scenes/{sid}/clips", {"json": {"seed": 0}}),
               ("POST", "/v1/clips", {"files": files}),
               ("GET", "/readyz", {}))
    for r in rs:
        assert r.status_code == 503 and r.json()["error"]["code"] == "draining", r.text
        assert r.headers["retry-after"] == "2"
    assert _call(app, ("GET", "/healthz", {}))[0].status_code == 200
    assert _call(app, ("GET", f"/v1/scenes/{sid}", {}))[0].status_code == 200, "reads still work while draining"
