"""puzzles_warp.client: retries and errors on a mock transport, and the API against a real server."""

from __future__ import annotations

import email.utils
import json
import time

import cv2
import httpx
import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp import client as client_mod
from puzzles_warp.client import Client, NotFound, ServiceError, Unavailable
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess

TOKEN = "client-test-token"
PARAMS = {"num_views": 4, "resolution": [64, 64]}


# --- retries and errors, on a mock transport -------------------------------------------------
@pytest.fixture
def sleeps(monkeypatch):
    calls: list[float] = []
    monkeypatch.setattr(client_mod.time, "sleep", lambda s: calls.append(s))
    return calls


def _clip_body() -> bytes:
    aug = Augmentor("cpu")
    return codec.encode_clip(aug.image_to_clip(sample_frames(1, 32, 40)[0], {"num_views": 1, "resolution": (16, 16)}, 3))


def _err(status, code, headers=None, field=None):
    return httpx.Response(status, json={"error": {"code": code, "message": code, "field": field}}, headers=headers)


def test_retries_on_503_and_429_honouring_retry_after(sleeps):
    body = _clip_body()
    replies = [_err(503, "draining", {"Retry-After": "2"}), _err(429, "queue_full", {"Retry-After": "1"}),
               httpx.Response(200, content=body, headers={"content-type": codec.CLIP_MEDIA_TYPE})]
    seen = []

    def handler(request):
        seen.append(request)
        return replies[len(seen) - 1]

    with Client("http://127.0.0.1:1", token="t", transport=httpx.MockTransport(handler), backoff_s=0.01) as c:
        clip = c.clip("a" * 32, 3, {"num_views": 1, "resolution": [16, 16]})
    assert clip.meta["seed"] == 3 and len(seen) == 3
    assert sleeps[0] >= 2 and sleeps[1] >= 1, sleeps
    bodies = [json.loads(r.content) for r in seen]
    assert all(b == bodies[0] for b in bodies) and bodies[0]["seed"] == 3, "a retry resends the same seed"
    assert all(r.headers["authorization"] == "Bearer t" for r in seen)
    assert seen[0].headers["accept"] == codec.CLIP_MEDIA_TYPE


def test_retries_on_connection_errors_with_exponential_backoff(sleeps):
    calls = []

    def handler(request):
        calls.append(1)
        if len(calls) <= 3:
            raise httpx.ConnectError("refused", request=request)
        return httpx.Response(200, json={"status": "alive"})

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler), backoff_s=0.1, max_backoff_s=10) as c:
        assert c.healthz() == {"status": "alive"}
    assert len(calls) == 4 and len(sleeps) == 3
    # Jittered in [0.5, 1] x 0.1 x 2^attempt.
    for attempt, s in enumerate(sleeps):
        assert 0.05 * 2 ** attempt <= s <= 0.1 * 2 ** attempt


def test_gives_up_after_the_retries(sleeps):
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _err(429, "queue_full", {"Retry-After": "0"})),
                retries=3) as c:
        with pytest.raises(Unavailable) as e:
            c.scene("a" * 32)
    assert e.value.status == 429 and e.value.code == "queue_full" and len(sleeps) == 3

    def refuse(request):
        raise httpx.ConnectError("refused", request=request)

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(refuse), retries=2) as c:
        with pytest.raises(httpx.ConnectError):
            c.healthz()


def test_client_errors_are_not_retried(sleeps):
    calls = []

    def handler(request):
        calls.append(1)
        if request.url.path.endswith("/clips"):
            return _err(422, "invalid_value", field="params.num_views")
        return _err(404, "scene_not_found", field="scene_id")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler)) as c:
        with pytest.raises(ServiceError) as e:
            c.clip("a" * 32, 0, {"num_views": 0})
        assert e.value.status == 422 and e.value.field == "params.num_views" and not isinstance(e.value, NotFound)
        with pytest.raises(NotFound):
            c.scene("b" * 32)
    assert len(calls) == 2 and sleeps == []


def test_retry_after_http_date():
    when = email.utils.formatdate(time.time() + 3, usegmt=True)
    assert 1.5 <= client_mod._retry_after(httpx.Response(503, headers={"Retry-After": when})) <= 3.5
    assert client_mod._retry_after(httpx.Response(503, headers={"Retry-After": "9999"})) == 60.0
    assert client_mod._retry_after(httpx.Response(503)) == 0.0
    assert client_mod._retry_after(httpx.Response(503, headers={"Retry-After": "soon"})) == 0.0


def test_params_on_the_wire():
    seen = []

    def handler(request):
        seen.append(json.loads(request.content))
        return _err(404, "scene_not_found")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler)) as c:
        for params in (ClipParams(num_views=3), {"num_views": 3}, None):
            with pytest.raises(NotFound):
                c.clip("a" * 32, 1, params, depth_dtype="float16", include_pts3d=True)
    assert seen[0]["params"] == ClipParams(num_views=3).model_dump(mode="json")
    assert seen[1]["params"] == {"num_views": 3} and seen[2]["params"] is None
    assert all(s["depth_dtype"] == "float16" and s["include_pts3d"] and not s["include_valid"] for s in seen)


# --- against a real server -----------------------------------------------------------------
@pytest.fixture(scope="module")
def server():
    proc = ServerProcess(["--device", "cpu"], env={"PUZZLES_WARP_TOKEN": TOKEN}).start()
    yield proc
    proc.close()


@pytest.fixture(scope="module")
def frames():
    return sample_frames(1, 120, 160, seed=11)


def _uploads(c: Client) -> float:
    text = c._http.get("/metrics").text
    return sum(float(l.split()[-1]) for l in text.splitlines()
               if l.startswith("puzzles_warp_http_requests_total") and 'route="/v1/scenes"' in l and 'method="POST"' in l)


def test_upload_clip_augment_and_delete(server, frames):
    aug = Augmentor("cpu")
    with Client(server.url, token=TOKEN) as c:
        c.wait_ready(30)
        assert c.ready() and c.healthz()["status"] == "alive"
        sid = c.upload_scene(frames)
        assert c.upload_scene(frames[0]) == sid
        n = _uploads(c)
        assert c.ensure_scene(frames) == sid and _uploads(c) == n, "ensure_scene does not upload a known scene"
        assert c.scene(sid)["resident"]
        clip = c.clip(sid, 4, PARAMS)
        ref = aug.image_to_clip(codec.decode_frames(codec.encode_frames(frames))[0], PARAMS, 4)
        for got, want in zip(clip.views, ref.views):
            assert np.array_equal(got.rgb, want.rgb) and np.array_equal(got.depth, want.depth)
            assert np.array_equal(got.valid, got.depth > 0)
        again = c.clip(sid, 4, ClipParams(**PARAMS), depth_dtype="float16", include_pts3d=True)
        assert np.allclose(again.views[0].depth, clip.views[0].depth, rtol=2 ** -11)
        # pts3d, when asked for, is the server's float32 point map, not derived from the float16 depth.
        np.testing.assert_allclose(again.views[0].pts3d, clip.views[0].pts3d, rtol=0, atol=1e-5)
        one_shot = c.augment(frames, PARAMS, 4)
        assert one_shot.meta["scene_id"] == sid
        assert all(np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth) for a, b in zip(one_shot.views, clip.views))
        png = c.contact_sheet(sid, 4, PARAMS)
        assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR) is not None
        with pytest.raises(ServiceError) as e:
            c.clip(sid, 0, {"num_views": 0})
        assert e.value.status == 422 and e.value.field == "params.num_views"
        c.delete_scene(sid)
        with pytest.raises(NotFound):
            c.clip(sid, 4, PARAMS)
        assert c.ensure_scene(frames) == sid, "ensure_scene uploads a scene the server lost"


def test_wrong_token_is_a_service_error(server):
    with Client(server.url, token="nope") as c:
        with pytest.raises(ServiceError) as e:
            c.scene("a" * 32)
    assert e.value.status == 401 and e.value.code == "unauthorized"
