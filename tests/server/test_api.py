"""The API against a real uvicorn subprocess: upload, clip, decode, consistency, formats, scenes."""

from __future__ import annotations

import concurrent.futures as cf
import io
import json
import re
import time

import cv2
import httpx
import numpy as np
import pytest
import safetensors.numpy as stn

from puzzles_warp import Augmentor, ClipParams, Frame, codec
from puzzles_warp.samples import sample_frames


def _served_id(frames) -> str:
    """The content address of the frames the server decodes from an upload of ``frames``.

    (Equal to ``codec.scene_id(frames)`` once Frame validation is bit-idempotent; today a pose's
    rotation is re-projected onto SO(3) on every validation, which moves float32 bits.)
    """
    return codec.scene_id(codec.decode_frames(codec.encode_frames(frames)))


@pytest.fixture(scope="module")
def aug():
    return Augmentor("cpu")


@pytest.fixture(scope="module")
def scene1(server, frames1, h):
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        r = h.upload(c, frames1)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


def test_health_ready_docs(http):
    r = http.get("/healthz")
    assert r.status_code == 200 and r.json()["status"] == "alive"
    r = http.get("/readyz")
    assert r.status_code == 200 and r.json()["status"] == "ready" and r.json()["device"] == "cpu"
    assert http.get("/docs").status_code == 200
    spec = http.get("/openapi.json").json()
    for path in ("/v1/scenes", "/v1/scenes/{scene_id}", "/v1/scenes/{scene_id}/clips", "/v1/clips", "/healthz",
                 "/readyz", "/metrics"):
        assert path in spec["paths"], path
    clip_body = spec["paths"]["/v1/scenes/{scene_id}/clips"]["post"]["requestBody"]["content"]["application/json"]
    assert "seed" in clip_body["schema"]["properties"]


def test_upload_is_content_addressed_and_idempotent(http, frames1, h):
    other = sample_frames(1, 120, 160, seed=7)
    first = h.upload(http, other)
    assert first.status_code == 201, first.text
    body = first.json()
    assert body["id"] == _served_id(other)
    assert first.headers["location"] == f"/v1/scenes/{body['id']}"
    assert body["num_frames"] == 1 and (body["height"], body["width"]) == (120, 160)
    assert body["mode"] == "image_to_clips" and body["resident"] and body["stored"] and body["device_bytes"] > 0
    again = h.upload(http, other)
    assert again.status_code == 200 and again.json() == body
    got = http.get(f"/v1/scenes/{body['id']}")
    assert got.status_code == 200 and got.json() == body


def test_clip_decodes_consistent_and_matches_the_library(http, scene1, frames1, aug, h):
    params = ClipParams(**h.PARAMS)
    scene = aug.scene(frames1)
    exact_views = 0
    for seed in (0, 1, 2):
        r = h.clip_request(http, scene1, seed)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == codec.CLIP_MEDIA_TYPE
        clip = codec.decode_clip(r.content)
        assert len(clip) == 4 and all(v.rgb.shape == (64, 64, 3) for v in clip.views)
        assert clip.meta["seed"] == seed and clip.meta["scene_id"] == scene1
        h.views_consistent(clip)
        exact_views += sum(v.meta["agreement"]["mode"] == "exact" for v in clip.views)
        ref = aug.scene_clips(scene, params, [seed])[0]
        for got, want in zip(clip.views, ref.views):
            assert np.array_equal(got.rgb, want.rgb)
            assert np.array_equal(got.depth, want.depth)
            assert np.array_equal(got.K, want.K) and np.array_equal(got.camera_pose, want.camera_pose)
            assert got.meta == json.loads(json.dumps(want.meta))
    assert exact_views > 0, "no exact view in three clips: the consistency check above checked nothing exact"


def test_same_seed_same_clip_also_when_batched(http, scene1, h):
    seeds = [10, 11, 12, 13, 10, 11, 12, 13]
    sequential = {s: h.clip_request(http, scene1, s).content for s in set(seeds)}
    with cf.ThreadPoolExecutor(8) as pool:
        rs = list(pool.map(lambda s: h.clip_request(http, scene1, s), seeds))
    assert all(r.status_code == 200 for r in rs)
    for s, r in zip(seeds, rs):
        assert h.same_clip(r.content, sequential[s])
    assert not h.same_clip(sequential[10], sequential[11])


def test_float16_valid_and_pts3d_on_request(http, scene1, h):
    base = h.clip_request(http, scene1, 5)
    half = h.clip_request(http, scene1, 5, depth_dtype="float16")
    full = h.clip_request(http, scene1, 5, include_valid=True, include_pts3d=True)
    tb, th, tf = (stn.load(r.content) for r in (base, half, full))
    assert set(tb) == {"rgb", "depth", "K", "camera_pose"}
    assert tb["depth"].dtype == np.float32 and th["depth"].dtype == np.float16
    assert len(half.content) < len(base.content)
    assert set(tf) == {"rgb", "depth", "K", "camera_pose", "valid", "pts3d"}
    d32, d16 = tb["depth"], th["depth"].astype(np.float32)
    assert np.array_equal(d16 > 0, d32 > 0)
    # float16 keeps 11 significant bits: relative error at most 2^-11 (about 4.9e-4).
    assert np.all(np.abs(d16 - d32) <= 2.0 ** -11 * d32 + 1e-7)
    assert np.array_equal(tf["valid"], d32 > 0)
    clip = codec.decode_clip(base.content)
    for i, v in enumerate(clip.views):
        # The server's pts3d and the client's derivation from depth, K and pose are the same function.
        np.testing.assert_allclose(tf["pts3d"][i], v.pts3d, rtol=0, atol=1e-6)


def test_contact_sheet_png(http, scene1, h):
    r = h.clip_request(http, scene1, 3, headers={"Accept": "image/png"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 64 and img.shape[1] > 64
    q = h.clip_request(http, scene1, 3, headers={"Accept": "image/png;q=0.5, application/vnd.puzzles-warp.clip+safetensors"})
    assert q.headers["content-type"] == codec.CLIP_MEDIA_TYPE


def test_contact_sheet_of_thin_views_stays_small(http, scene1, h):
    # A 128x1 view used to make a 224 x 28,672 tile (a 1024x1 one ~1.5 GB of server memory): the
    # sheet now fits every view in a tile_width square.
    r = h.clip_request(http, scene1, 4, {"num_views": 8, "resolution": [128, 1]}, headers={"Accept": "image/png"})
    assert r.status_code == 200, r.text
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    sources_row = 120 + 4  # the 120x160 source frame and its border
    assert img.shape[0] <= sources_row + 2 * 224 + 6 + 4, img.shape


def test_clips_to_clips_scene(http, frames3, h):
    r = h.upload(http, frames3)
    assert r.status_code in (200, 201) and r.json()["mode"] == "clips_to_clips"
    c = h.clip_request(http, r.json()["id"], 0)
    assert c.status_code == 200, c.text
    clip = codec.decode_clip(c.content)
    assert clip.meta["mode"] == "clips_to_clips" and len(clip) == 4
    h.views_consistent(clip)


def test_a_frame_without_depth_beside_valid_ones_is_accepted_and_left_out(http, frames3, h):
    # Only a scene with no valid depth at all is refused (test_errors); a dropped-out frame of a
    # video is a frame the overlap matrix leaves out of the keyframes.
    f0, f1, f2 = frames3
    frames = [f0, Frame(rgb=f1.rgb, depth=np.zeros_like(f1.depth), K=f1.K, camera_pose=f1.pose), f2]
    r = h.upload(http, frames)
    assert r.status_code in (200, 201), r.text
    c = h.clip_request(http, r.json()["id"], 0)
    assert c.status_code == 200, c.text
    clip = codec.decode_clip(c.content)
    assert 1 not in clip.meta["keyframes"] and all(v.valid.any() for v in clip.views)
    h.views_consistent(clip)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _npy(a: np.ndarray) -> bytes:
    f = io.BytesIO()
    np.save(f, a, allow_pickle=False)
    return f.getvalue()


def _cameras(frames) -> str:
    return json.dumps([{"K": f.K.tolist(), "camera_pose": f.pose.tolist()} for f in frames])


def test_multipart_upload_png_and_npy_depth_give_the_same_ids(http, frames3, h):
    from puzzles_warp import Frame

    scale = 5000.0
    raw = [np.round(f.depth * scale).astype(np.uint16) for f in frames3]
    # The frames the server builds from a 16-bit PNG: raw / scale in float32.
    quantised = [Frame(rgb=f.rgb, depth=r.astype(np.float32) / np.float32(scale), K=f.K, camera_pose=f.camera_pose)
                 for f, r in zip(frames3, raw)]
    files = [("color", (f"c{i}.png", _png(f.rgb[:, :, ::-1]), "image/png")) for i, f in enumerate(frames3)]
    files += [("depth", (f"d{i}.png", _png(r), "image/png")) for i, r in enumerate(raw)]
    files += [("cameras", ("cameras.json", _cameras(frames3), "application/json"))]
    r = http.post("/v1/scenes", files=files, data={"depth_scale": str(scale)})
    assert r.status_code in (200, 201), r.text
    assert r.json()["id"] == codec.scene_id(quantised)

    npy = [("color", (f"c{i}.png", _png(f.rgb[:, :, ::-1]), "image/png")) for i, f in enumerate(frames3)]
    npy += [("depth", (f"d{i}.npy", _npy(f.depth), "application/octet-stream")) for i, f in enumerate(frames3)]
    npy += [("cameras", ("cameras.json", _cameras(frames3), "application/json"))]
    r = http.post("/v1/scenes", files=npy)
    assert r.status_code in (200, 201), r.text
    assert r.json()["id"] == _served_id(frames3)

    single = [("frames", ("f.safetensors", codec.encode_frames(frames3), codec.FRAMES_MEDIA_TYPE))]
    r = http.post("/v1/scenes", files=single)
    assert r.status_code == 200 and r.json()["id"] == _served_id(frames3)


def test_multipart_jpeg_colour_and_intrinsics_shorthand(http, frames1):
    f = frames1[0]
    ok, jpg = cv2.imencode(".jpg", f.rgb[:, :, ::-1])
    K = f.K
    cams = json.dumps([{"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}])
    files = [("color", ("c.jpg", jpg.tobytes(), "image/jpeg")), ("depth", ("d.npy", _npy(f.depth), "application/octet-stream")),
             ("cameras", ("cameras.json", cams, "application/json"))]
    r = http.post("/v1/scenes", files=files)
    assert r.status_code in (200, 201), r.text
    assert r.json()["num_frames"] == 1
    c = http.post(f"/v1/scenes/{r.json()['id']}/clips", json={"seed": 0, "params": {"num_views": 2, "resolution": [32, 32]}})
    assert c.status_code == 200


def test_one_shot_equals_the_uploaded_scene_clip(http, scene1, frames1, h):
    request = json.dumps({"seed": 21, "params": h.PARAMS})
    files = [("frames", ("f.safetensors", codec.encode_frames(frames1), codec.FRAMES_MEDIA_TYPE)),
             ("request", ("r.json", request, "application/json"))]
    r = http.post("/v1/clips", files=files)
    assert r.status_code == 200, r.text
    assert r.headers["x-scene-id"] == scene1
    assert h.same_clip(r.content, h.clip_request(http, scene1, 21).content)
    # PNG parts work for the one-shot too.
    f = frames1[0]
    files = [("color", ("c.png", _png(f.rgb[:, :, ::-1]), "image/png")), ("depth", ("d.npy", _npy(f.depth), "application/x-npy")),
             ("cameras", ("c.json", _cameras(frames1), "application/json")), ("request", ("r.json", request, "application/json"))]
    r2 = http.post("/v1/clips", files=files)
    assert r2.status_code == 200 and h.same_clip(r2.content, r.content)


def test_delete_scene(http, h):
    frames = sample_frames(1, 48, 64, seed=3)
    sid = h.upload(http, frames).json()["id"]
    r = http.delete(f"/v1/scenes/{sid}")
    assert r.status_code == 204 and r.content == b""
    h.assert_error(http.get(f"/v1/scenes/{sid}"), 404, "scene_id", "scene_not_found")
    h.assert_error(h.clip_request(http, sid, 0), 404, "scene_id", "scene_not_found")
    h.assert_error(http.delete(f"/v1/scenes/{sid}"), 404, "scene_id")
    assert h.upload(http, frames).status_code == 201, "a deleted scene is created anew"


def test_bearer_token_on_every_v1_route(server, scene1, frames1, h):
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        assert anon.get("/healthz").status_code == 200 and anon.get("/readyz").status_code == 200
        assert anon.get("/metrics").status_code == 200
        calls = [
            lambda c: c.post("/v1/scenes", content=codec.encode_frames(frames1), headers={"Content-Type": codec.FRAMES_MEDIA_TYPE}),
            lambda c: c.get(f"/v1/scenes/{scene1}"),
            lambda c: c.delete(f"/v1/scenes/{scene1}"),
            lambda c: c.post(f"/v1/scenes/{scene1}/clips", json={"seed": 0}),
            lambda c: c.post("/v1/clips", files={"request": ("r.json", "{}", "application/json")}),
        ]
        for call in calls:
            r = call(anon)
            h.assert_error(r, 401, "Authorization", "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
        for bad in ("Bearer wrong", f"Basic {h.TOKEN}", f"Bearer {h.TOKEN}x", "Bearer"):
            h.assert_error(anon.get(f"/v1/scenes/{scene1}", headers={"Authorization": bad}), 401)
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=30) as c:
        assert c.get(f"/v1/scenes/{scene1}").status_code == 200, "the scene survived the unauthenticated DELETE"


def test_the_ready_server_has_frozen_its_heap_and_reports_its_collector_pauses(server, http, scene1, h):
    # Frozen twice: with a full collection before it serves, then (without one) after its warm-up.
    deadline = time.monotonic() + 10
    while not re.search(r"froze \d+ objects of this process's heap after its warm-up", server.log()):
        assert time.monotonic() < deadline, server.log()[-2000:]
        time.sleep(0.05)
    before, after = (int(n) for n in re.findall(r"froze (\d+) objects of this process's heap", server.log())[:2])
    assert 150_000 < before <= after  # its imports alone are ~170,000 objects (150,000: room for other versions)
    assert h.clip_request(http, scene1, 7).status_code == 200
    text = http.get("/metrics").text
    assert h.metric(text, "puzzles_warp_gc_frozen_objects") == after
    young = re.search(r'^puzzles_warp_gc_pause_seconds_count\{generation="0"\} (\S+)$', text, re.M)
    assert young is not None and float(young.group(1)) > 0


def test_metrics_cover_requests_queue_batches_and_scenes(http, scene1, h):
    for s in range(3):
        assert h.clip_request(http, scene1, 100 + s).status_code == 200
    text = http.get("/metrics").text
    counts = h.request_counts(text)
    assert counts[("/v1/scenes/{scene_id}/clips", "POST", "200")] >= 3
    assert h.metric(text, "puzzles_warp_queue_depth") == 0
    assert h.metric(text, "puzzles_warp_resident_scenes") >= 1
    assert h.metric(text, "puzzles_warp_resident_scene_bytes") > 0
    assert h.metric(text, "puzzles_warp_ready") == 1
    for name in ("puzzles_warp_batch_size_count", "puzzles_warp_queue_wait_seconds_count",
                 "puzzles_warp_compute_seconds_count", "puzzles_warp_encode_seconds_count"):
        assert h.metric(text, name) >= 3, name
    assert h.server_errors(text) == {}
