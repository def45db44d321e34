"""puzzles_warp.client: retries and errors on a mock transport, and the API against a real server."""

from __future__ import annotations

import email.utils
import gzip
import json
import pickle
import socket
import threading
import time

import cv2
import httpx
import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp import client as client_mod
from puzzles_warp.client import BadResponse, Client, NotFound, ServiceError, Unavailable
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess

TOKEN = "client-test-token"
PARAMS = {"num_views": 4, "resolution": [64, 64]}


# --- retries and errors, on a mock transport -------------------------------------------------
@pytest.fixture
def sleeps(monkeypatch):
    calls: list[float] = []
    monkeypatch.setattr(client_mod.Client, "pause", lambda self, s: calls.append(s))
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


def test_errors_no_retry_can_mend_are_raised_at_once(sleeps):
    calls = []

    def local_error(request):
        calls.append(1)
        raise httpx.LocalProtocolError("Illegal header value")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(local_error)) as c:
        with pytest.raises(httpx.LocalProtocolError):
            c.healthz()
    assert len(calls) == 1 and sleeps == []
    # The usual sources of those errors are refused up front, or mended: a secret file's newline.
    for url in ("127.0.0.1:8000", "ftp://127.0.0.1:1", None):
        with pytest.raises(ValueError, match="http://"):
            Client(url)
    for token in ("a b", "sec\r\nX-Evil: 1", "s\u00e9cret"):
        with pytest.raises(ValueError, match="token"):
            Client("http://127.0.0.1:1", token=token)
    seen = []
    with Client("http://127.0.0.1:1", token="secret\n", transport=httpx.MockTransport(
            lambda r: seen.append(r.headers.get("authorization")) or httpx.Response(200, json={}))) as c:
        c.healthz()
    assert seen == ["Bearer secret"]


def test_retries_end_within_retry_for_s(monkeypatch):
    clock = [0.0]
    waits: list[float] = []

    def pause(self, seconds):
        waits.append(seconds)
        clock[0] += seconds

    monkeypatch.setattr(client_mod.Client, "pause", pause)
    monkeypatch.setattr(client_mod.time, "monotonic", lambda: clock[0])

    def refuse(request):
        raise httpx.ConnectError("refused", request=request)

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(refuse), retries=1000, retry_for_s=30,
                backoff_s=1.0, max_backoff_s=4.0) as c:
        with pytest.raises(httpx.ConnectError):
            c.healthz()
    # Backoff 1, 2, 4, 4, ... (x [0.5, 1] jitter): every retry began within the 30 s window, and
    # the window was used, not a fixed count.
    assert sum(waits) <= 30 and sum(waits) > 30 - 4 and len(waits) >= 7, waits


def test_stop_ends_the_retries_of_other_threads():
    started = threading.Event()

    def refuse(request):
        started.set()
        raise httpx.ConnectError("refused", request=request)

    c = Client("http://127.0.0.1:1", transport=httpx.MockTransport(refuse), backoff_s=2.0, max_backoff_s=5.0)
    errors: list[BaseException] = []
    t = threading.Thread(target=lambda: errors.append(pytest.raises(RuntimeError, c.healthz).value))
    t0 = time.monotonic()
    t.start()
    assert started.wait(5)
    c.close()
    t.join(5)
    # It was sleeping a backoff of 1-2 s; the close woke it, and no further attempt was made.
    assert not t.is_alive() and time.monotonic() - t0 < 1.0 and "stopped" in str(errors[0])
    with pytest.raises(RuntimeError):
        c.healthz()


@pytest.mark.parametrize("reply", [
    httpx.Response(200, json={"status": "alive"}),
    httpx.Response(200, content=b"<html>proxy</html>", headers={"content-type": "text/html"}),
    httpx.Response(200, content=b"\x00" * 64, headers={"content-type": codec.CLIP_MEDIA_TYPE}),
], ids=["json", "html", "garbage clip"])
def test_a_success_that_is_not_a_clip_is_a_bad_response(sleeps, reply):
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: reply)) as c:
        with pytest.raises(BadResponse) as e:
            c.clip("a" * 32, 0)
    assert e.value.status == 200 and e.value.code == "bad_response" and "/v1/scenes/" in e.value.message


def test_numpy_integer_seeds_are_seeds(sleeps):
    seen = []

    def handler(request):
        seen.append(json.loads(request.content)["seed"])
        return _err(404, "scene_not_found")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler)) as c:
        for seed in (np.int64(3), np.uint32(4), 5):
            with pytest.raises(NotFound):
                c.clip("a" * 32, seed)
        with pytest.raises(TypeError):
            c.clip("a" * 32, True)
        with pytest.raises(TypeError):
            c.clip("a" * 32, 1.5)
    assert seen == [3, 4, 5]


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


SMALL = {"num_views": 1, "resolution": [16, 16]}
"""The shape of :func:`_clip_body`'s clip."""


def _clip_reply(body: bytes, **headers: str) -> httpx.Response:
    return httpx.Response(200, content=body, headers={"content-type": codec.CLIP_MEDIA_TYPE, **headers})


def test_a_clip_of_other_views_or_resolution_is_a_bad_response(sleeps):
    body = _clip_body()
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _clip_reply(body))) as c:
        assert len(c.clip("a" * 32, 3, SMALL)) == 1
        assert len(c.clip("a" * 32, 3, ClipParams(**SMALL))) == 1
        for asked in ({"num_views": 2, "resolution": [16, 16]}, {"num_views": 1, "resolution": [16, 8]}, None):
            with pytest.raises(BadResponse, match="asked for") as e:
                c.clip("a" * 32, 3, asked)
            assert e.value.code == "bad_response"
    # A view of no area but 2**27 rows, in 500-odd bytes: refused before anything builds its rows.
    hostile = bytes(codec.write_safetensors(
        {"rgb": np.zeros((1, 2 ** 27, 0, 3), np.uint8), "depth": np.zeros((1, 2 ** 27, 0), np.float32),
         "K": np.eye(3, dtype=np.float32)[None], "camera_pose": np.eye(4, dtype=np.float32)[None]},
        {"format": "puzzles-warp.clip"}))
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _clip_reply(hostile))) as c:
        with pytest.raises(BadResponse, match="does not decode"):
            c.clip("a" * 32, 0, {"num_views": 1, "resolution": [8, 8]})


def test_answers_are_read_within_a_size_limit_and_never_decompressed(sleeps):
    body = _clip_body()
    seen = []
    # A valid clip, gzipped: httpx would expand it unasked (and a 0.5 MB bomb into 512 MB).
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(
            lambda r: seen.append(r) or _clip_reply(gzip.compress(body), **{"content-encoding": "gzip"}))) as c:
        with pytest.raises(BadResponse, match="Content-Encoding"):
            c.clip("a" * 32, 3, SMALL)
    assert seen[0].headers["accept-encoding"] == "identity"
    # An endless body is read only up to what a clip of 1 view of 16x16 can need (its header's
    # allowance included), however long the server goes on.
    sent = []

    def endless():
        chunk = bytes(1 << 20)
        for _ in range(160):
            sent.append(len(chunk))
            yield chunk

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _clip_reply(endless()))) as c:
        with pytest.raises(BadResponse, match="bytes, more than") as e:
            c.clip("a" * 32, 3, SMALL)
    limit = client_mod._clip_bytes((1, 16, 16), "float32", False, False)
    assert e.value.status == 200 and limit < sum(sent) <= limit + (1 << 20)
    # A Content-Length beyond the limit is refused before any of the body is read.
    sent.clear()
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(
            lambda r: _clip_reply(endless(), **{"content-length": str(256 << 20)}))) as c:
        with pytest.raises(BadResponse, match="announced"):
            c.clip("a" * 32, 3, SMALL)
    assert sent == []
    # A clip of a long video carries its scene's N x N overlap matrix in its metadata: 16.6 MiB
    # at 1,400 frames, which the server allows, was refused when 16 MiB was allowed for it.
    aug = Augmentor("cpu")
    clip = aug.image_to_clip(sample_frames(1, 32, 40)[0], SMALL, 3)
    clip.meta["overlap_matrix"] = np.round(np.random.default_rng(0).random((1400, 1400)), 6).tolist()
    big = codec.encode_clip(clip)
    assert len(big) > 16 << 20
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _clip_reply(big))) as c:
        assert len(c.clip("a" * 32, 3, SMALL).meta["overlap_matrix"]) == 1400
    # The options that grow the body grow the limit.
    sizes = [client_mod._clip_bytes((4, 64, 64), *opts) for opts in
             (("float16", False, False), ("float32", False, False), ("float32", True, False), ("float32", True, True))]
    assert sizes == sorted(sizes) and len(set(sizes)) == 4


def test_service_errors_pickle_with_their_type_and_fields():
    for err in (ServiceError(422, "invalid_value", "num_views: too small", "params.num_views"),
                NotFound(404, "scene_not_found", "unknown scene", "scene_id"), Unavailable(503, "draining", "bye"),
                BadResponse(200, "bad_response", "not a clip")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)
        assert (back.status, back.code, back.message, back.field) == (err.status, err.code, err.message, err.field)
    # torch's DataLoader re-raises a worker's exception as type(text), the text ending with the
    # worker's traceback: the fields come back from its last line.
    try:
        raise NotFound(404, "scene_not_found", "unknown scene", "scene_id")
    except NotFound:
        import traceback

        text = "Caught NotFound in DataLoader worker process 0.\nOriginal " + traceback.format_exc()
    again = NotFound(text)
    assert (again.status, again.code, again.message, again.field) == (
        404, "scene_not_found", "unknown scene", "scene_id")
    assert str(again) == text


def _trickling_server(head: bytes, body: bytes, pieces: int, every_s: float) -> int:
    """A one-connection server answering ``head`` at once, then ``body`` in ``pieces``, one every
    ``every_s`` seconds (each piece well within a read timeout); returns its port."""
    lsock = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = lsock.accept()
        with conn, lsock:
            conn.recv(65536)
            conn.sendall(head)
            step = -(-len(body) // pieces)
            for i in range(0, len(body), step):
                time.sleep(every_s)
                try:
                    conn.sendall(body[i:i + step])
                except OSError:  # the client gave up
                    return

    threading.Thread(target=serve, daemon=True).start()
    return lsock.getsockname()[1]


def test_an_attempt_ends_at_its_timeout_however_slowly_the_answer_trickles():
    body = _clip_body()
    head = (f"HTTP/1.1 200 OK\r\nContent-Type: {codec.CLIP_MEDIA_TYPE}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    port = _trickling_server(head, body, pieces=16, every_s=0.2)  # 3.2 s in all, 0.2 s a read
    with Client(f"http://127.0.0.1:{port}", timeout=0.5, retries=0) as c:
        t0 = time.monotonic()
        with pytest.raises(httpx.ReadTimeout):
            c.clip("a" * 32, 3, SMALL)
        assert time.monotonic() - t0 < 1.5


def test_a_retried_delete_that_finds_the_scene_gone_succeeds(sleeps):
    calls = []

    def lost_answer(request):
        # The first attempt deletes the scene, and its answer is lost on the way back.
        calls.append(request.method)
        if len(calls) == 1:
            raise httpx.ReadError("connection reset", request=request)
        return _err(404, "scene_not_found", field="scene_id")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lost_answer)) as c:
        assert c.delete_scene("a" * 32) is None
    assert calls == ["DELETE", "DELETE"]
    # Without a lost attempt, a 404 is an unknown scene; and only DELETE is so lenient.
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lambda r: _err(404, "scene_not_found"))) as c:
        with pytest.raises(NotFound):
            c.delete_scene("a" * 32)
    calls.clear()
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(lost_answer)) as c:
        with pytest.raises(NotFound):
            c.scene("a" * 32)


def test_url_credentials_stay_out_of_messages(sleeps):
    url = "http://trainer:s3cret-pass@127.0.0.1:1"
    page = httpx.Response(200, content=b"<html>proxy</html>", headers={"content-type": "text/html"})
    with Client(url, transport=httpx.MockTransport(lambda r: page)) as c:
        with pytest.raises(BadResponse) as e:
            c.clip("a" * 32, 0, SMALL)
    assert "s3cret" not in str(e.value) and "trainer" not in str(e.value) and "127.0.0.1" in str(e.value)
    with Client(url, transport=httpx.MockTransport(lambda r: _clip_reply(b"\0" * 64))) as c:
        with pytest.raises(BadResponse) as e:
            c.clip("a" * 32, 0, SMALL)
    assert "does not decode" in str(e.value) and "s3cret" not in str(e.value)
    with Client(url, transport=httpx.MockTransport(lambda r: _err(503, "starting"))) as c:
        with pytest.raises(TimeoutError) as e:
            c.wait_ready(0.05)
    assert "s3cret" not in str(e.value)


def test_the_constructor_refuses_numbers_that_cannot_work():
    for bad in (dict(retries=-1), dict(retries=1.5), dict(retries=True), dict(timeout=0), dict(timeout=-1),
                dict(timeout=float("nan")), dict(retry_for_s=-1), dict(backoff_s=float("inf")),
                dict(max_backoff_s="soon")):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Client("http://127.0.0.1:1", **bad)
    calls = []

    def refuse(request):
        calls.append(1)
        raise httpx.ConnectError("refused", request=request)

    # retries=0: one attempt, then the error itself.
    with Client("http://127.0.0.1:1", retries=0, transport=httpx.MockTransport(refuse)) as c:
        with pytest.raises(httpx.ConnectError):
            c.healthz()
    assert calls == [1]


def test_wait_ready_keeps_to_its_timeout_against_a_server_that_never_answers():
    with socket.create_server(("127.0.0.1", 0), backlog=16) as lsock:  # never accepts: no answer ever
        with Client(f"http://127.0.0.1:{lsock.getsockname()[1]}", timeout=5.0) as c:
            t0 = time.monotonic()
            with pytest.raises(TimeoutError):
                c.wait_ready(timeout=0.5)
            assert time.monotonic() - t0 < 1.5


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
