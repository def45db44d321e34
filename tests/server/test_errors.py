"""Every error class, and a corpus of hostile inputs: 4xx in the JSON error shape, never a 5xx,
and the server healthy afterwards."""

from __future__ import annotations

import io
import json
import socket
import struct
import time

import cv2
import httpx
import numpy as np
import pytest
import safetensors.numpy as stn

from puzzles_warp import codec
from puzzles_warp.samples import sample_frames

FT = {"Content-Type": codec.FRAMES_MEDIA_TYPE}


@pytest.fixture(scope="module")
def scene1(server, frames1, h):
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        return h.upload(c, frames1).json()["id"]


def _tensors(frames, **replace):
    t = {
        "rgb": np.stack([f.rgb for f in frames]),
        "depth": np.stack([f.depth for f in frames]),
        "K": np.stack([f.K for f in frames]),
        "camera_pose": np.stack([f.pose for f in frames]),
    }
    t.update(replace)
    return {k: v for k, v in t.items() if v is not None}


def _st(frames, metadata=None, **replace) -> bytes:
    return stn.save(_tensors(frames, **replace), metadata=metadata)


def _declared(shape, dtype="U8") -> bytes:
    """A tiny safetensors body whose header declares an rgb tensor of ``shape``."""
    header = json.dumps({"rgb": {"dtype": dtype, "shape": shape, "data_offsets": [0, 16]}}).encode()
    return struct.pack("<Q", len(header)) + header + b"\0" * 16


def _png(img) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _npy(a) -> bytes:
    f = io.BytesIO()
    np.save(f, a, allow_pickle=True)
    return f.getvalue()


def _png_declaring(h: int, w: int) -> bytes:
    """A PNG signature and IHDR declaring h x w, and nothing else."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\0\0\0\0"


def _npy_declaring(shape) -> bytes:
    header = ("{'descr': '<f4', 'fortran_order': False, 'shape': %r, }" % (tuple(shape),)).encode()
    header += b" " * (63 - len(header) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 64


def _mp(frame, *, color=None, depth=None, cameras=None, depth_scale=None, extra=()):
    f = frame
    cams = cameras if cameras is not None else json.dumps([{"K": f.K.tolist(), "camera_pose": f.pose.tolist()}])
    files = [("color", ("c.png", color if color is not None else _png(f.rgb[:, :, ::-1]), "image/png")),
             ("depth", ("d.npy", depth if depth is not None else _npy(f.depth), "application/octet-stream")),
             ("cameras", ("c.json", cams, "application/json"))]
    if depth_scale is not None:
        files.append(("depth_scale", (None, depth_scale)))
    return files + list(extra)


def _corpus(f1, frames1, frames3):
    """(name, request kwargs for POST /v1/scenes, expected status, expected field or ...)."""
    f = frames1[0]
    small = sample_frames(1, 60, 80)[0]
    png = _png(f.rgb[:, :, ::-1])
    nan_K = f.K.copy()[None]
    nan_K[0, 0, 2] = np.nan
    inf_pose = f.pose.copy()[None]
    inf_pose[0, 0, 3] = np.inf
    scaled = f.pose.copy()[None]
    scaled[0, :3, :3] *= 2.0
    reflect = f.pose.copy()[None]
    reflect[0, :3, 0] *= -1.0
    bad_row = f.pose.copy()[None]
    bad_row[0, 3, 0] = 1.0
    skew_K = f.K.copy()[None]
    skew_K[0, 0, 1] = 3.0
    huge_K = f.K.copy()[None]
    huge_K[0, 0, 0] = huge_K[0, 1, 1] = 3e38
    cams = lambda **kw: json.dumps([{"K": f.K.tolist(), "camera_pose": f.pose.tolist(), **kw}])
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return [
        # --- safetensors bodies -------------------------------------------------------------
        ("garbage body", dict(content=b"\x00\xffnot a safetensors body at all" * 10, headers=FT), 400, "body"),
        ("empty body", dict(content=b"", headers=FT), 400, "body"),
        ("header length beyond body", dict(content=struct.pack("<Q", 1 << 40) + b"{}", headers=FT), 400, "body"),
        ("header not json", dict(content=struct.pack("<Q", 4) + b"{{{{", headers=FT), 400, "body"),
        ("truncated safetensors", dict(content=_st(frames1)[:-100], headers=FT), 400, "body"),
        ("huge dims declared in a tiny body", dict(content=_declared([1, 100000, 100000, 3]), headers=FT), 422, "rgb"),
        ("too many frames declared", dict(content=_declared([100000, 2, 2, 3]), headers=FT), 422, "rgb"),
        ("negative dims declared", dict(content=_declared([1, -5, 4, 3]), headers=FT), 422, ...),
        ("rgb float32", dict(content=_st(frames1, rgb=np.zeros((1, 120, 160, 3), np.float32)), headers=FT), 422, "rgb"),
        ("rgb uint16", dict(content=_st(frames1, rgb=np.zeros((1, 120, 160, 3), np.uint16)), headers=FT), 422, "rgb"),
        ("rgb two channels", dict(content=_st(frames1, rgb=np.zeros((1, 120, 160, 2), np.uint8)), headers=FT), 422, "rgb"),
        ("depth int32", dict(content=_st(frames1, depth=np.ones((1, 120, 160), np.int32)), headers=FT), 422, "depth"),
        ("uint16 depth without scale", dict(content=_st(frames1, depth=np.ones((1, 120, 160), np.uint16)), headers=FT), 422, "depth_scale"),
        ("uint16 depth negative scale", dict(content=_st(frames1, metadata={"depth_scale": "-3"}, depth=np.ones((1, 120, 160), np.uint16)), headers=FT), 422, "depth_scale"),
        ("mismatched depth shape", dict(content=_st(frames1, depth=np.ones((1, 100, 100), np.float32)), headers=FT), 422, "depth"),
        ("missing K", dict(content=_st(frames1, K=None), headers=FT), 422, "K"),
        ("K wrong shape", dict(content=_st(frames1, K=np.eye(4, dtype=np.float32)[None]), headers=FT), 422, "K"),
        ("NaN in K", dict(content=_st(frames1, K=nan_K), headers=FT), 422, "frames[0].K"),
        ("skewed K", dict(content=_st(frames1, K=skew_K), headers=FT), 422, "frames[0].K"),
        ("focal at float32's maximum", dict(content=_st(frames1, K=huge_K), headers=FT), 422, "frames[0].K"),
        ("bfloat16 tensor", dict(content=_declared([1, 2, 2, 3], dtype="BF16"), headers=FT), 422, "rgb"),
        ("inf in pose", dict(content=_st(frames1, camera_pose=inf_pose), headers=FT), 422, "frames[0].camera_pose"),
        ("non-rigid pose (scaled)", dict(content=_st(frames1, camera_pose=scaled), headers=FT), 422, "frames[0].camera_pose"),
        ("reflection pose", dict(content=_st(frames1, camera_pose=reflect), headers=FT), 422, "frames[0].camera_pose"),
        ("pose last row", dict(content=_st(frames1, camera_pose=bad_row), headers=FT), 422, "frames[0].camera_pose"),
        ("several frames without poses", dict(content=_st(frames3, camera_pose=None), headers=FT), 422, "camera_pose"),
        ("unexpected tensor", dict(content=_st(frames1, extra=np.zeros(3, np.float32)), headers=FT), 422, "extra"),
        ("wrong body kind", dict(content=stn.save({"rgb": np.zeros((1, 2, 2, 3), np.uint8)}, metadata={"format": "puzzles-warp.clip"}), headers=FT), 400, "body"),
        ("too large a frame", dict(content=codec.encode_frames(sample_frames(1, 250, 330)), headers=FT), 422, "rgb"),
        ("too many frames", dict(content=codec.encode_frames(sample_frames(5, 16, 16)), headers=FT), 422, "rgb"),
        ("no valid depth anywhere", dict(content=_st(frames3, depth=np.full((3, 120, 160), np.nan, np.float32)), headers=FT), 422, "depth"),
        ("depth zero or beyond 1e6 everywhere", dict(files=_mp(f, depth=_npy(np.full((120, 160), 2e6, np.float32)))), 422, "depth"),
        ("frames of different sizes", dict(files=_mp(f)[:2] + _mp(small)[:2] + [("cameras", ("c.json", json.dumps(
            [{"K": g.K.tolist(), "camera_pose": g.pose.tolist()} for g in (f, small)]), "application/json"))]), 422, "frames[1]"),
        # --- content types ------------------------------------------------------------------
        ("text/plain", dict(content=b"hello", headers={"Content-Type": "text/plain"}), 415, "Content-Type"),
        ("no content type", dict(content=b"hello", headers={"Content-Type": ""}), 415, "Content-Type"),
        ("json to the upload", dict(json={"rgb": [1, 2, 3]}), 415, "Content-Type"),
        ("form-urlencoded", dict(data={"a": "b"}), 415, "Content-Type"),
        # --- multipart ----------------------------------------------------------------------
        ("multipart without boundary", dict(content=b"--x\r\n", headers={"Content-Type": "multipart/form-data"}), 400, "Content-Type"),
        ("multipart never closed", dict(content=b"--bnd\r\nContent-Disposition: form-data; name=\"color\"\r\n\r\nabc",
                                        headers={"Content-Type": "multipart/form-data; boundary=bnd"}), 400, "body"),
        ("multipart garbage", dict(content=b"\x00\x01\x02" * 50, headers={"Content-Type": "multipart/form-data; boundary=bnd"}), 400, "body"),
        ("truncated PNG colour", dict(files=_mp(f, color=png[: len(png) // 2])), 400, "color[0]"),
        ("PNG header only", dict(files=_mp(f, color=png[:20])), 400, "color[0]"),
        ("GIF colour", dict(files=_mp(f, color=b"GIF89a" + b"\0" * 100)), 415, "color[0]"),
        ("huge PNG declared", dict(files=_mp(f, color=_png_declaring(100000, 100000))), 422, "color[0]"),
        ("8-bit PNG depth", dict(files=_mp(f, depth=_png(np.ones((120, 160), np.uint8)), depth_scale="1000")), 422, "depth[0]"),
        ("16-bit PNG depth without scale", dict(files=_mp(f, depth=_png(np.ones((120, 160), np.uint16)))), 422, "depth_scale"),
        ("depth scale not a number", dict(files=_mp(f, depth=_png(np.ones((120, 160), np.uint16)), depth_scale="abc")), 422, "depth_scale"),
        ("depth scale zero", dict(files=_mp(f, depth=_png(np.ones((120, 160), np.uint16)), depth_scale="0")), 422, "depth_scale"),
        ("JPEG depth", dict(files=_mp(f, depth=cv2.imencode(".jpg", np.ones((120, 160), np.uint8))[1].tobytes())), 415, "depth[0]"),
        ("npy int depth", dict(files=_mp(f, depth=_npy(np.ones((120, 160), np.int32)))), 422, "depth[0]"),
        ("npy 3-d depth", dict(files=_mp(f, depth=_npy(np.ones((120, 160, 1), np.float32)))), 422, "depth[0]"),
        ("npy object array (pickle)", dict(files=_mp(f, depth=pickled.getvalue())), 422, "depth[0]"),
        ("npy huge shape declared", dict(files=_mp(f, depth=_npy_declaring((100000, 100000)))), 422, "depth[0]"),
        ("npy shorter than declared", dict(files=_mp(f, depth=_npy_declaring((120, 160)))), 400, "depth[0]"),
        ("npy garbage header", dict(files=_mp(f, depth=b"\x93NUMPY\x01\x00\x10\x00{garbage}      \n")), 400, "depth[0]"),
        ("npy float depth of another size", dict(files=_mp(f, depth=_npy(np.ones((60, 80), np.float32)))), 422, "frames[0].depth"),
        ("cameras bad json", dict(files=_mp(f, cameras="[{")), 400, "cameras"),
        ("cameras not a list", dict(files=_mp(f, cameras='"K"')), 422, "cameras"),
        ("cameras 5000-digit number", dict(files=_mp(f, cameras='[{"fx": 1' + "0" * 5000 + ', "fy": 1, "cx": 1, "cy": 1}]')), 400, "cameras"),
        ("cameras not UTF-8", dict(files=_mp(f, cameras=b'[{"fx": "\xff"}]')), 400, "cameras"),
        ("cameras count", dict(files=_mp(f, cameras=json.dumps([{"fx": 1, "fy": 1, "cx": 1, "cy": 1}] * 2))), 422, "cameras"),
        ("cameras unknown field", dict(files=_mp(f, cameras=cams(focal=3))), 422, "cameras[0].focal"),
        ("cameras NaN in K", dict(files=_mp(f, cameras=json.dumps([{"K": [[float("nan"), 0, 80], [0, 100, 60], [0, 0, 1]]}]))), 422, "frames[0].K"),
        ("cameras inf in pose", dict(files=_mp(f, cameras=cams(camera_pose=[[1, 0, 0, float("inf")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))), 422, "frames[0].camera_pose"),
        ("cameras ragged K", dict(files=_mp(f, cameras=json.dumps([{"K": [[1, 0], [0, 1, 0], [0, 0, 1]]}]))), 422, "cameras[0].K"),
        ("cameras K strings", dict(files=_mp(f, cameras=json.dumps([{"K": "eye"}]))), 422, "cameras[0].K"),
        ("cameras missing K", dict(files=_mp(f, cameras=json.dumps([{}]))), 422, "cameras[0]"),
        # Finite as JSON (float64) but inf or zero as the stored float32: refused at upload, not
        # accepted as a scene that no clip can then be made of.
        ("cameras focal overflowing float32", dict(files=_mp(f, cameras=cams(K=[[1e39, 0, 80], [0, 1e39, 60], [0, 0, 1]]))), 422, "frames[0].K"),
        ("cameras focal underflowing float32", dict(files=_mp(f, cameras=cams(K=[[1e-320, 0, 80], [0, 1e-320, 60], [0, 0, 1]]))), 422, "frames[0].K"),
        ("cameras principal point overflowing float32", dict(files=_mp(f, cameras=json.dumps([{"fx": 50, "fy": 50, "cx": 1e39, "cy": 60}]))), 422, "frames[0].K"),
        ("cameras translation overflowing float32", dict(files=_mp(f, cameras=cams(camera_pose=[[1, 0, 0, 1e39], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))), 422, "frames[0].camera_pose"),
        ("unknown part", dict(files=_mp(f, extra=[("bogus", ("b", b"1", "text/plain"))])), 422, "bogus"),
        ("colour without depth", dict(files=[("color", ("c.png", png, "image/png"))]), 422, "depth"),
        ("frames part with colour", dict(files=[("frames", ("f", codec.encode_frames(frames1), codec.FRAMES_MEDIA_TYPE)),
                                                ("color", ("c.png", png, "image/png"))]), 422, "frames"),
        ("frames part garbage", dict(files=[("frames", ("f", b"nope", codec.FRAMES_MEDIA_TYPE))]), 400, "body"),
    ]


def _clip_corpus(scene_id, unknown_id):
    J = {"Content-Type": "application/json"}
    p = f"/v1/scenes/{scene_id}/clips"
    small = {"num_views": 2, "resolution": [32, 32]}
    return [
        ("bad json", p, dict(content=b'{"seed": 1,', headers=J), 400, "body"),
        ("empty json body", p, dict(content=b"", headers=J), 400, "body"),
        ("json not an object", p, dict(content=b"[1, 2]", headers=J), 422, ...),
        ("json nesting bomb", p, dict(content=b"[" * 2000 + b"]" * 2000, headers=J), 400, "body"),
        ("missing seed", p, dict(json={"params": {}}), 422, "seed"),
        ("negative seed", p, dict(json={"seed": -1}), 422, "seed"),
        ("seed beyond 2^63-1", p, dict(json={"seed": 2**63}), 422, "seed"),
        ("seed as string", p, dict(json={"seed": "1"}), 422, "seed"),
        ("seed as float", p, dict(json={"seed": 1.5}), 422, "seed"),
        ("seed as bool", p, dict(json={"seed": True}), 422, "seed"),
        ("unknown top-level field", p, dict(json={"seed": 0, "sed": 1}), 422, "sed"),
        ("unknown params field", p, dict(json={"seed": 0, "params": {"num_veiws": 4}}), 422, "params.num_veiws"),
        ("params not an object", p, dict(json={"seed": 0, "params": [1]}), 422, "params"),
        ("num_views zero", p, dict(json={"seed": 0, "params": {"num_views": 0}}), 422, "params.num_views"),
        ("num_views over the limit", p, dict(json={"seed": 0, "params": {"num_views": 9, "resolution": [32, 32]}}), 422, "params.num_views"),
        ("num_views absurd", p, dict(json={"seed": 0, "params": {"num_views": 10**9}}), 422, "params.num_views"),
        ("resolution over the limit", p, dict(json={"seed": 0, "params": {"num_views": 2, "resolution": [256, 64]}}), 422, "params.resolution"),
        # Planning knobs over the server's limits (defaults 256, 32, 24): one such clip planned
        # for 0.73 s with all three at the model's maxima, holding its worker's batch.
        ("box_candidates over the limit", p, dict(json={"seed": 0, "params": {**small, "box_candidates": 4096}}), 422, "params.box_candidates"),
        ("rotation_candidates over the limit", p, dict(json={"seed": 0, "params": {**small, "rotation_candidates": 256}}), 422, "params.rotation_candidates"),
        ("coverage_samples over the limit", p, dict(json={"seed": 0, "params": {**small, "coverage_samples": 64}}), 422, "params.coverage_samples"),
        ("views x resolution over the pixel limit", p, dict(json={"seed": 0, "params": {"num_views": 8, "resolution": [128, 128]}}), 422, "params"),
        ("resolution negative", p, dict(json={"seed": 0, "params": {"resolution": [-1, 64]}}), 422, "params.resolution.0"),
        ("resolution wrong arity", p, dict(json={"seed": 0, "params": {"resolution": [64]}}), 422, "params.resolution.1"),
        ("inverted range", p, dict(json={"seed": 0, "params": {"num_views": 2, "resolution": [32, 32], "box_scale": [0.9, 0.3]}}), 422, "params.box_scale"),
        # Positive but degenerate scales: they made cameras that are not finite in float32 (a 500).
        ("box_scale near zero", p, dict(json={"seed": 0, "params": {"num_views": 2, "resolution": [32, 32], "box_scale": [1e-20, 1e-20]}}), 422, "params.box_scale.0"),
        ("affine_scale near zero", p, dict(json={"seed": 0, "params": {"num_views": 2, "resolution": [32, 32], "affine_scale": [1e-40, 1e-40]}}), 422, "params.affine_scale.0"),
        ("fixed_focal_scale near zero", p, dict(json={"seed": 0, "params": {"num_views": 2, "resolution": [32, 32], "fixed_focal_scale": 1e-100}}), 422, "params.fixed_focal_scale"),
        ("probability above one", p, dict(json={"seed": 0, "params": {"rotation_prob": 1.5}}), 422, "params.rotation_prob"),
        ("NaN probability", p, dict(content=b'{"seed": 0, "params": {"rotation_prob": NaN}}', headers=J), 422, "params.rotation_prob"),
        ("depth_dtype float64", p, dict(json={"seed": 0, "depth_dtype": "float64"}), 422, "depth_dtype"),
        ("include_pts3d as string", p, dict(json={"seed": 0, "include_pts3d": "yes"}), 422, "include_pts3d"),
        ("text/plain clip request", p, dict(content=b'{"seed": 0}', headers={"Content-Type": "text/plain"}), 415, "Content-Type"),
        ("no content type", p, dict(content=b'{"seed": 0}', headers={"Content-Type": ""}), 415, "Content-Type"),
        ("json body over the limit", p, dict(content=b'{"seed": 0, "pad": "' + b"x" * 5000 + b'"}', headers=J), 413, "body"),
        ("Accept text/html", p, dict(json={"seed": 0}, headers={"Accept": "text/html"}), 406, "Accept"),
        ("bad timeout header", p, dict(json={"seed": 0}, headers={"X-Request-Timeout-Ms": "soon"}), 422, "X-Request-Timeout-Ms"),
        ("negative timeout header", p, dict(json={"seed": 0}, headers={"X-Request-Timeout-Ms": "-5"}), 422, "X-Request-Timeout-Ms"),
        ("unknown scene", f"/v1/scenes/{unknown_id}/clips", dict(json={"seed": 0, "params": small}), 404, "scene_id"),
        ("uppercase scene id", f"/v1/scenes/{scene_id.upper()}/clips", dict(json={"seed": 0, "params": small}), 400, "scene_id"),
        ("short scene id", "/v1/scenes/abc/clips", dict(json={"seed": 0, "params": small}), 400, "scene_id"),
        ("dotted scene id", "/v1/scenes/..%2F..%2Fetc%2Fpasswd/clips", dict(json={"seed": 0, "params": small}), ..., ...),
        ("one-shot without request part", "/v1/clips", dict(files=[("frames", ("f", b"x", codec.FRAMES_MEDIA_TYPE))]), 400, "body"),
        ("one-shot json", "/v1/clips", dict(json={"seed": 0}), 415, "Content-Type"),
    ]


def test_upload_corpus_is_refused_cleanly(server, frames1, frames3, h):
    corpus = _corpus(None, frames1, frames3)
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        for name, kwargs, status, field in corpus:
            r = c.post("/v1/scenes", **kwargs)
            assert r.status_code < 500, (name, r.status_code, r.text[:300])
            try:
                h.assert_error(r, status, field)
            except AssertionError as e:
                raise AssertionError(f"{name}: {e}") from None


def test_clip_corpus_is_refused_cleanly(server, scene1, h):
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        for name, path, kwargs, status, field in _clip_corpus(scene1, "0" * 32):
            r = c.post(path, **kwargs)
            assert 400 <= r.status_code < 500, (name, r.status_code, r.text[:300])
            if status is ...:
                continue
            try:
                h.assert_error(r, status, field)
            except AssertionError as e:
                raise AssertionError(f"{name}: {e}") from None


def test_one_shot_request_part_is_validated(server, frames1, h):
    frames = [("frames", ("f", codec.encode_frames(frames1), codec.FRAMES_MEDIA_TYPE))]
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        r = c.post("/v1/clips", files=frames + [("request", ("r", b'{"seed": -2}', "application/json"))])
        h.assert_error(r, 422, "request.seed")
        r = c.post("/v1/clips", files=frames + [("request", ("r", b'{"seed": 0, "params": {"x": 1}}', "application/json"))])
        h.assert_error(r, 422, "request.params.x")
        r = c.post("/v1/clips", files=frames + [("request", ("r", b"{", "application/json"))])
        h.assert_error(r, 400, "request")
        r = c.post("/v1/clips", files=frames)
        h.assert_error(r, 422, "request")


def test_framework_errors_come_out_in_the_json_shape(server, scene1, h):
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=30) as c:
        h.assert_error(c.get("/no/such/route"), 404, None, "not_found")
        h.assert_error(c.get(f"/v1/scenes/{scene1}/clips"), 405, None, "method_not_allowed")
        h.assert_error(c.put("/v1/scenes"), 405, None)
        h.assert_error(c.get("/v1/scenes/not-hex"), 400, "scene_id", "malformed")
        h.assert_error(c.delete("/v1/scenes/" + "g" * 32), 400, "scene_id")


def test_request_validation_error_handler_shape():
    """FastAPI's own RequestValidationError (from typed parameters) uses the same shape."""
    import asyncio

    from puzzles_warp.server import Settings, create_app

    app = create_app(Settings(device="cpu", warmup=False))

    @app.get("/typed/{n}")
    async def typed(n: int, flag: bool = False) -> dict:
        return {"n": n}

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return await c.get("/typed/notanumber"), await c.get("/typed/3?flag=maybe"), await c.get("/typed/3")

    bad_path, bad_query, good = asyncio.run(go())
    assert bad_path.status_code == 422
    assert bad_path.json()["error"]["field"] == "n" and bad_path.json()["error"]["code"] == "invalid_value"
    assert bad_query.status_code == 422 and bad_query.json()["error"]["field"] == "flag"
    assert good.status_code == 200 and good.json() == {"n": 3}


@pytest.mark.parametrize("path, ctype", [("/v1/scenes", codec.FRAMES_MEDIA_TYPE), ("/v1/scenes/" + "0" * 32 + "/clips", "application/json")])
def test_a_body_that_stops_arriving_is_answered_408_and_the_connection_closed(server, h, path, ctype):
    # (The test server's --body-timeout-s is 2.) A client that declares a body and stalls must not
    # hold the connection and its partial body forever.
    head = (b"POST %s HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer %s\r\nContent-Type: %s\r\n"
            b"Content-Length: 100\r\n\r\n" % (path.encode(), h.TOKEN.encode(), ctype.encode()))
    with socket.create_connection(("127.0.0.1", server.port), timeout=15) as s:
        t0 = time.monotonic()
        s.sendall(head + b"x" * 10)
        reply = h.read_response(s)
        waited = time.monotonic() - t0
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert b'"code":"request_timeout"' in reply and b'"field":"body"' in reply
    assert b"connection: close" in reply.lower()
    assert 1.5 < waited < 10
    with httpx.Client(base_url=server.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200


def test_body_limit_is_enforced_while_reading(server, h):
    """413 comes before the body: a declared 1 GB answered at once, a chunked body cut at the limit."""
    head = (b"POST /v1/scenes HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer " + h.TOKEN.encode()
            + b"\r\nContent-Type: " + codec.FRAMES_MEDIA_TYPE.encode())
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        t0 = time.monotonic()
        s.sendall(head + b"\r\nContent-Length: 1000000000\r\n\r\n" + b"x" * 1000)
        reply = h.read_response(s)
        assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
        assert time.monotonic() - t0 < 5
        assert b'"code":"body_too_large"' in reply
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(head + b"\r\nTransfer-Encoding: chunked\r\n\r\n")
        chunk = b"y" * 65536
        reply = b""
        sent = 0
        # Send just past the limit, never the final chunk, then stop sending and wait: the answer
        # must come although the body never ends. (Sending on after the server has answered and
        # closed would make the kernel reset the connection and drop the unread answer.)
        while sent <= (1 << 20):
            try:
                s.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        try:
            reply = s.recv(65536)
        except ConnectionResetError:
            reply = b""
        # The body never ended (no final chunk was sent), so the 413 was decided while reading.
        assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=30) as c:
        r = c.post("/v1/scenes", content=b"z" * ((1 << 20) + 1), headers=FT)
        h.assert_error(r, 413, "body", "body_too_large")


def test_server_stays_healthy_and_reports_no_5xx(server, scene1, h):
    """Runs after the corpora (file order): the server still serves, and never answered 5xx."""
    with httpx.Client(base_url=server.url, headers=h.AUTH, timeout=60) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/readyz").status_code == 200
        r = h.clip_request(c, scene1, 0)
        assert r.status_code == 200
        h.views_consistent(codec.decode_clip(r.content))
        text = c.get("/metrics").text
    assert h.server_errors(text) == {}, h.server_errors(text)
    counts = h.request_counts(text)
    assert sum(v for (route, _, status), v in counts.items() if status.startswith("4")) > 80
    assert "Traceback" not in server.log()
