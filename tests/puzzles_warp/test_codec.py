"""Wire format (puzzles_warp.codec): round trips, hostile bodies, content-addressed scene ids."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import safetensors.numpy as stn

from puzzles_warp import Augmentor, codec
from puzzles_warp.codec import (
    decode_clip,
    decode_frames,
    encode_clip,
    encode_frames,
    scene_id,
)
from puzzles_warp.errors import InputError
from puzzles_warp.samples import sample_frames
from puzzles_warp.types import Clip, Frame, View

H, W = 12, 16
K0 = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]], np.float32)


def pose(a: float, t=(0.1, 0.2, 0.3)) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4, dtype=np.float32)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def make_clip(rng, M=3) -> Clip:
    views = []
    for i in range(M):
        depth = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.25] = 0
        views.append(View(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth, valid=depth > 0,
                          K=K0.copy(), camera_pose=pose(0.2 * i),
                          meta={"index": i, "box": [1.5, 2.0, 9.0, 7.5], "rotation": None,
                                "agreement": {"agree_fraction": 1.0}, "note": "ünïcode"}))
    return Clip(views=views, meta={"seed": 7, "params": {"num_views": M, "box_scale": [0.3, 0.9]},
                                   "keyframes": [0, 2], "overlap_matrix": [[1.0, 0.5], [0.25, 1.0]]})


def make_frames(rng, N=2, posed=True) -> list[Frame]:
    return [
        Frame(rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
              depth=rng.uniform(0.5, 4.0, (H, W)).astype(np.float32), K=K0,
              camera_pose=pose(0.3 * n, (n, 0, 0)) if posed else None)
        for n in range(N)
    ]


def body(tensors: dict, metadata: dict | None = None) -> bytes:
    return stn.save(tensors, metadata=metadata)


def frames_tensors(rng, N=1, H=H, W=W) -> dict:
    return {
        "rgb": rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
        "depth": rng.uniform(0.5, 4.0, (N, H, W)).astype(np.float32),
        "K": np.broadcast_to(K0, (N, 3, 3)).copy(),
        "camera_pose": np.stack([pose(0.1 * n) for n in range(N)]),
    }


def raw_body(header: dict, data_len: int) -> bytes:
    hb = json.dumps(header).encode()
    return struct.pack("<Q", len(hb)) + hb + bytes(data_len)


# --------------------------------------------------------------------------------------------------
# clip round trips
# --------------------------------------------------------------------------------------------------


def test_clip_round_trip_float32(rng):
    clip = make_clip(rng)
    data = encode_clip(clip)
    back = decode_clip(data)
    assert len(back) == 3
    for a, b in zip(clip.views, back.views):
        np.testing.assert_array_equal(b.rgb, a.rgb)
        np.testing.assert_array_equal(b.depth, a.depth)
        np.testing.assert_array_equal(b.valid, a.valid)  # implied by depth > 0
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.camera_pose, a.camera_pose)
        assert b.depth.dtype == np.float32 and b.K.dtype == np.float32 and b.valid.dtype == bool
        assert b.meta == a.meta
        # pts3d derived on the client from depth, K and pose.
        np.testing.assert_array_equal(b.pts3d, a.pts3d)
    assert back.meta == clip.meta
    # No valid or pts3d tensors unless asked: implied by depth.
    assert set(stn.load(data)) == {"rgb", "depth", "K", "camera_pose"}


def test_clip_round_trip_float16_depth(rng):
    clip = make_clip(rng)
    data = encode_clip(clip, depth_dtype="float16")
    loaded = stn.load(data)
    assert loaded["depth"].dtype == np.float16
    back = decode_clip(data)
    for a, b in zip(clip.views, back.views):
        assert b.depth.dtype == np.float32
        # float16 keeps 11 significant bits: relative error <= 2**-11 ~ 4.9e-4 (rounding to nearest).
        np.testing.assert_allclose(b.depth, a.depth, rtol=2.0**-11, atol=0)
        np.testing.assert_array_equal(b.valid, a.valid)
    assert len(encode_clip(clip, depth_dtype="float16")) < len(encode_clip(clip))


def test_clip_optional_tensors(rng):
    clip = make_clip(rng)
    for v in clip.views:
        v.valid = v.valid.copy()
    data = encode_clip(clip, include_valid=True, include_pts3d=True)
    loaded = stn.load(data)
    assert loaded["valid"].dtype == bool and loaded["pts3d"].dtype == np.float32
    assert loaded["pts3d"].shape == (3, H, W, 3)
    back = decode_clip(data)
    for a, b in zip(clip.views, back.views):
        np.testing.assert_array_equal(b.valid, a.valid)
        np.testing.assert_array_equal(b._pts3d, a.pts3d)  # sent, not re-derived
        np.testing.assert_array_equal(b.pts3d, a.pts3d)


def test_clip_bytes_are_plain_safetensors(rng):
    clip = make_clip(rng)
    data = encode_clip(clip)
    t = stn.load(data)
    assert t["rgb"].shape == (3, H, W, 3) and t["rgb"].dtype == np.uint8
    assert t["depth"].shape == (3, H, W) and t["K"].shape == (3, 3, 3) and t["camera_pose"].shape == (3, 4, 4)
    n = struct.unpack("<Q", data[:8])[0]
    meta = json.loads(data[8:8 + n])["__metadata__"]
    assert meta["format"] == "puzzles-warp.clip"
    assert json.loads(meta["clip"]) == clip.meta
    assert json.loads(meta["views"])[1]["index"] == 1


@pytest.mark.parametrize("depth_dtype", ["float32", "float16"])
def test_deferred_copies_give_the_same_bytes(rng, monkeypatch, depth_dtype):
    """With ``copy`` the images are left to the caller (K and poses are written at once): once it
    copied them, the body is byte for byte the one built in one go (float16 converted on the copy)."""
    import puzzles_warp.codec as codec_mod

    monkeypatch.setattr(codec_mod, "DEFER_COPY_BYTES", 512)  # (this clip's rgb and depth are ~1-2 KB)
    clip = make_clip(rng)
    want = bytes(codec.encode_clip_buffer(clip, depth_dtype=depth_dtype, include_valid=True))
    handed = []
    buf = codec.encode_clip_buffer(clip, depth_dtype=depth_dtype, include_valid=True, copy=handed.append)
    (pairs,) = handed
    assert sorted(src.nbytes for _, src in pairs) == sorted([H * W * 3 * 3, H * W * 3 * 4, H * W * 3])
    for dst, src in pairs:
        np.copyto(dst, src, casting="unsafe")
    assert bytes(buf) == want


def test_encode_clip_bad_depth_dtype(rng):
    with pytest.raises(InputError) as ei:
        encode_clip(make_clip(rng), depth_dtype="int8")
    assert ei.value.field == "depth_dtype"


def test_decode_clip_rejects_frames_body_and_missing_tensors(rng):
    with pytest.raises(InputError) as ei:
        decode_clip(encode_frames(make_frames(rng)))
    assert ei.value.field == "body"
    with pytest.raises(InputError) as ei:
        decode_clip(body({"rgb": np.zeros((1, 2, 2, 3), np.uint8)}, {"format": "puzzles-warp.clip"}))
    assert ei.value.field == "depth"


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_float16_depth_never_decodes_to_inf(rng):
    clip = make_clip(rng, M=1)
    clip.views[0].depth[0, 0] = 70000.0  # e.g. 70 m in millimetres
    try:
        back = decode_clip(encode_clip(clip, depth_dtype="float16"))
    except InputError:
        return  # refusing the conversion is fine too
    assert np.all(np.isfinite(back.views[0].depth))


# --------------------------------------------------------------------------------------------------
# frames round trips
# --------------------------------------------------------------------------------------------------


def test_frames_round_trip(rng):
    frames = make_frames(rng, 3)
    back = decode_frames(encode_frames(frames))
    assert len(back) == 3
    for a, b in zip(frames, back):
        np.testing.assert_array_equal(b.rgb, a.rgb)
        np.testing.assert_array_equal(b.depth, a.depth)
        np.testing.assert_array_equal(b.K, a.K)
        np.testing.assert_array_equal(b.camera_pose, a.camera_pose)
    assert scene_id(back) == scene_id(frames)


def test_frames_round_trip_float16_and_unposed_single(rng):
    [f] = make_frames(rng, 1, posed=False)
    data = encode_frames([f], depth_dtype="float16")
    assert "camera_pose" not in stn.load(data)
    [b] = decode_frames(data)
    assert b.camera_pose is None
    np.testing.assert_allclose(b.depth, f.depth, rtol=2.0**-11)


def test_encode_frames_needs_poses_for_several(rng):
    frames = make_frames(rng, 2)
    frames[1] = Frame(rgb=frames[1].rgb, depth=frames[1].depth, K=frames[1].K)
    with pytest.raises(InputError):
        encode_frames(frames)
    with pytest.raises(InputError):
        encode_frames([])


def test_encode_frames_refuses_frames_of_two_sizes(rng):
    """As a Scene does (same message): a pool's HTTP process encodes uploads before any Scene."""
    small = make_frames(rng, 1)[0]
    small = Frame(rgb=small.rgb[:-2], depth=small.depth[:-2], K=small.K, camera_pose=small.camera_pose)
    with pytest.raises(InputError) as ei:
        encode_frames([make_frames(rng, 1)[0], small])
    assert ei.value.field == "frames[1]" and "share one size" in ei.value.message


@pytest.mark.parametrize("dtype", ["BF16", "F8_E4M3", "F8_E5M2"])
def test_decode_frames_names_a_dtype_numpy_cannot_hold(dtype):
    # safetensors' NumPy loader raises a bare KeyError on these.
    header = json.dumps({"rgb": {"dtype": dtype, "shape": [1, 2, 2, 3], "data_offsets": [0, 24]}}).encode()
    with pytest.raises(InputError) as ei:
        decode_frames(struct.pack("<Q", len(header)) + header + b"\0" * 24)
    assert ei.value.field == "rgb" and dtype in ei.value.message


def test_encode_frames_bad_depth_dtype(rng):
    with pytest.raises(InputError):
        encode_frames(make_frames(rng, 1), depth_dtype="float64")


def test_shared_K_and_float64_depth_accepted(rng):
    t = frames_tensors(rng, 2)
    t["K"] = K0
    t["depth"] = t["depth"].astype(np.float64)
    frames = decode_frames(body(t))
    assert len(frames) == 2 and frames[1].depth.dtype == np.float32
    np.testing.assert_array_equal(frames[1].K, K0)


def test_uint16_depth_with_scale(rng):
    t = frames_tensors(rng, 1)
    raw = rng.integers(0, 5000, (1, H, W), dtype=np.uint16)
    raw[0, 0, 0] = 0
    t["depth"] = raw
    [f] = decode_frames(body(t, {"depth_scale": "1000"}))
    np.testing.assert_allclose(f.depth, raw[0] / np.float32(1000), rtol=1e-7)
    assert f.depth[0, 0] == 0 and not f.valid[0, 0]
    for bad in (None, "abc", "0", "-5", "nan", "inf"):
        meta = None if bad is None else {"depth_scale": bad}
        with pytest.raises(InputError) as ei:
            decode_frames(body(t, meta))
        assert ei.value.field == "depth_scale"


# --------------------------------------------------------------------------------------------------
# hostile or broken bodies
# --------------------------------------------------------------------------------------------------


def test_decode_frames_rejects_truncated_bodies(rng):
    data = encode_frames(make_frames(rng, 2))
    for cut in (0, 4, 7, 8, 9, 20, len(data) // 2, len(data) - 8, len(data) - 1):
        with pytest.raises(InputError) as ei:
            decode_frames(data[:cut])
        assert ei.value.field == "body", cut


def test_decode_frames_rejects_garbage(rng):
    bodies = [
        rng.integers(0, 256, 1000, dtype=np.uint8).tobytes(),
        b"\x00" * 64,
        struct.pack("<Q", 5) + b"hello",
        struct.pack("<Q", 2) + b"[]",
        struct.pack("<Q", 4) + b"\xff\xfe\xfd\xfc",
        struct.pack("<Q", 2**62) + b"{}",
        b'{"rgb": 1}',
    ]
    for data in bodies:
        with pytest.raises(InputError) as ei:
            decode_frames(data)
        assert ei.value.field == "body"
    with pytest.raises(InputError):
        decode_frames("not bytes")  # type: ignore[arg-type]
    # Pickle is never unpickled: it is not safetensors.
    import pickle

    with pytest.raises(InputError):
        decode_frames(pickle.dumps(frames_tensors(rng)))


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda t: t.update(rgb=t["rgb"].astype(np.float32)), "rgb"),
        (lambda t: t.update(rgb=t["rgb"][..., :2].copy()), "rgb"),
        (lambda t: t.update(rgb=t["rgb"][0].copy()), "rgb"),
        (lambda t: t.update(depth=t["depth"].astype(np.int32)), "depth"),
        (lambda t: t.update(depth=t["depth"][:, :-1].copy()), "depth"),
        (lambda t: t.update(K=np.zeros((2, 3, 3), np.float32)), "K"),
        (lambda t: t.update(K=np.zeros((3, 4), np.float32)), "K"),
        (lambda t: t.update(camera_pose=np.zeros((1, 3, 4), np.float32)), "camera_pose"),
        (lambda t: t.update(extra=np.zeros(3, np.float32)), "extra"),
        (lambda t: t.pop("depth"), "depth"),
        (lambda t: t.pop("K"), "K"),
        (lambda t: t.update(rgb=t["rgb"][:0].copy(), depth=t["depth"][:0].copy(), K=K0,
                            camera_pose=t["camera_pose"][:0].copy()), "rgb"),
    ],
)
def test_decode_frames_rejects_wrong_dtypes_and_shapes(rng, change, field):
    t = frames_tensors(rng, 1)
    change(t)
    with pytest.raises(InputError) as ei:
        decode_frames(body(t))
    assert ei.value.field == field


def test_decode_frames_requires_poses_for_several(rng):
    t = frames_tensors(rng, 2)
    t.pop("camera_pose")
    with pytest.raises(InputError) as ei:
        decode_frames(body(t))
    assert ei.value.field == "camera_pose"


@pytest.mark.parametrize(
    "where, field",
    [(("K", (1, 0, 0)), "frames[1].K"), (("camera_pose", (1, 0, 3)), "frames[1].camera_pose"),
     (("K", (0, 1, 2)), "frames[0].K")],
)
def test_decode_frames_nan_in_cameras(rng, where, field):
    t = frames_tensors(rng, 2)
    name, idx = where
    t[name][idx] = np.nan
    with pytest.raises(InputError) as ei:
        decode_frames(body(t))
    assert ei.value.field == field
    assert "NaN" in ei.value.message


def test_decode_frames_non_rigid_pose_names_frame(rng):
    t = frames_tensors(rng, 3)
    t["camera_pose"][2, :3, :3] *= 1.5
    with pytest.raises(InputError) as ei:
        decode_frames(body(t))
    assert ei.value.field == "frames[2].camera_pose"


def test_huge_declared_shapes_in_tiny_body():
    """Shapes are checked before anything is allocated: a 100-byte body declaring 10^10 pixels."""
    header = {
        "rgb": {"dtype": "U8", "shape": [1, 100_000, 100_000, 3], "data_offsets": [0, 12]},
        "depth": {"dtype": "F32", "shape": [1, 2, 2], "data_offsets": [12, 28]},
        "K": {"dtype": "F32", "shape": [3, 3], "data_offsets": [28, 64]},
    }
    with pytest.raises(InputError) as ei:
        decode_frames(raw_body(header, 64))
    assert ei.value.field == "rgb" and "exceeds" in ei.value.message
    header["rgb"]["shape"] = [100_000, 2, 2, 3]
    with pytest.raises(InputError) as ei:
        decode_frames(raw_body(header, 64))
    assert ei.value.field == "rgb" and "frames" in ei.value.message
    # A huge shape on another tensor: its byte size cannot match its offsets (safetensors checks).
    header["rgb"]["shape"] = [1, 2, 2, 3]
    header["depth"]["shape"] = [1, 100_000, 100_000]
    with pytest.raises(InputError) as ei:
        decode_frames(raw_body(header, 64))
    assert ei.value.field == "body"
    # Negative or non-integer dimensions.
    for bad in ([1, -2, 2, 3], [1, 2.5, 2, 3], [1, "2", 2, 3], "12"):
        header["depth"]["shape"] = [1, 2, 2]
        header["rgb"]["shape"] = bad
        with pytest.raises(InputError):
            decode_frames(raw_body(header, 64))


def test_decode_frames_limits_are_parameters(rng):
    data = body(frames_tensors(rng, 3))
    assert len(decode_frames(data)) == 3
    with pytest.raises(InputError):
        decode_frames(data, max_frames=2)
    with pytest.raises(InputError):
        decode_frames(data, max_pixels=H * W - 1)


# --------------------------------------------------------------------------------------------------
# scene ids
# --------------------------------------------------------------------------------------------------


def test_scene_id_content_addressed(rng):
    frames = make_frames(rng, 2)
    sid = scene_id(frames)
    assert isinstance(sid, str) and len(sid) == 32 and int(sid, 16) >= 0
    # Same content, separately constructed: same id.
    copies = [Frame(rgb=f.rgb.copy(), depth=f.depth.copy(), K=f.K.copy(), camera_pose=f.camera_pose.copy()) for f in frames]
    assert scene_id(copies) == sid
    assert scene_id(frames) == sid

    def changed(i, **kw):
        fs = list(copies)
        f = fs[i]
        args = dict(rgb=f.rgb, depth=f.depth, K=f.K, camera_pose=f.camera_pose)
        args.update(kw)
        fs[i] = Frame(**args)
        return scene_id(fs)

    rgb = copies[1].rgb.copy()
    rgb[3, 4, 1] ^= 1
    depth = copies[0].depth.copy()
    depth[5, 5] = np.nextafter(depth[5, 5], np.float32(10))
    K = copies[0].K.copy()
    K[0, 2] += 0.001
    T = copies[1].camera_pose.copy()
    T[0, 3] += 1e-4
    others = {
        changed(1, rgb=rgb), changed(0, depth=depth), changed(0, K=K), changed(1, camera_pose=T),
        scene_id(copies[::-1]), scene_id(copies[:1]),
    }
    assert sid not in others and len(others) == 6
    # Frames of another shape holding the same bytes do not collide.
    a = Frame(rgb=np.zeros((2, 6, 3), np.uint8), depth=np.ones((2, 6), np.float32), K=K0)
    b = Frame(rgb=np.zeros((3, 4, 3), np.uint8), depth=np.ones((3, 4), np.float32), K=K0)
    assert scene_id([a]) != scene_id([b])


def test_clip_bodies_are_byte_identical_and_strided_sources_ok(rng):
    clip = make_clip(rng, M=3)
    a, b = encode_clip(clip), encode_clip(clip)
    assert a == b  # our writer keeps key order: equal clips give equal bytes (cacheable, ETag-able)
    from puzzles_warp.codec import write_safetensors

    base = rng.random((4, 6)).astype(np.float32)
    body = bytes(write_safetensors({"x": base[:, ::2], "y": (base, np.float16)}, {"k": "v"}))
    back = stn.load(body)
    np.testing.assert_array_equal(back["x"], base[:, ::2])
    np.testing.assert_array_equal(back["y"], base.astype(np.float16))


def test_frames_beyond_float16_are_refused_not_made_inf():
    f = sample_frames(1, 12, 16)[0]
    far = Frame(rgb=f.rgb, depth=np.where(f.depth > 0, 70000.0, 0.0).astype(np.float32), K=f.K, camera_pose=f.pose)
    with pytest.raises(InputError) as e:
        codec.encode_frames([far], depth_dtype="float16")
    assert e.value.field == "depth_dtype"
    assert codec.decode_frames(codec.encode_frames([far]))[0].valid.sum() == far.valid.sum()


def test_decode_clip_checks_shapes_and_metadata():
    clip = Augmentor("cpu").image_to_clip(sample_frames(1, 24, 32)[0], {"num_views": 2, "resolution": (8, 8)}, 0)
    t = {k: np.ascontiguousarray(v) for k, v in clip.stacked().items() if k != "valid"}
    meta = {"format": "puzzles-warp.clip", "version": codec.WIRE_VERSION, "clip": "{}", "views": "[]"}
    bad = [
        (dict(t, K=np.zeros((6, 3), np.float32)), meta, "K"),
        (dict(t, depth=t["depth"].reshape(-1)), meta, "depth"),
        (dict(t, rgb=t["rgb"][:1]), meta, "rgb"),
        (dict(t, camera_pose=t["camera_pose"].astype(np.int32)), meta, "camera_pose"),
        (t, dict(meta, clip="{not json"), "body"),
        (t, dict(meta, views='{"a": 1}'), "body"),
    ]
    for tensors, md, field in bad:
        with pytest.raises(InputError) as e:
            codec.decode_clip(stn.save(tensors, metadata=md))
        assert e.value.field == field, (field, e.value)
    assert len(codec.decode_clip(stn.save(t, metadata=meta))) == 2




def _empty_views_body(m: int, h: int, w: int) -> bytes:
    """A clip body of ``m`` views of ``h x w`` pixels, where h or w is 0: no pixel data at all."""
    tensors = {"rgb": np.zeros((m, h, w, 3), np.uint8), "depth": np.zeros((m, h, w), np.float32),
               "K": np.tile(np.eye(3, dtype=np.float32), (m, 1, 1)),
               "camera_pose": np.tile(np.eye(4, dtype=np.float32), (m, 1, 1))}
    return bytes(codec.write_safetensors(tensors, {"format": "puzzles-warp.clip", "views": "[{}]"}))

def test_decode_clip_refuses_views_without_pixels_or_beyond_the_limit(rng):
    """Zero-byte tensors satisfy safetensors whatever their other dimensions: a ~500-byte body
    declaring views of 2**27 x 0 pixels would send whoever builds per-row arrays of them
    (``to_dust3r_views``' pixel grids) into gigabytes, and 2**40 rows into a MemoryError."""
    for m, h, w in ((1, 2 ** 27, 0), (1, 0, 2 ** 40), (0, 8, 8)):
        data = _empty_views_body(m, h, w)
        assert len(data) < 1000
        with pytest.raises(InputError) as e:
            decode_clip(data)
        assert e.value.field == "depth", (m, h, w, e.value)
    data = encode_clip(make_clip(rng))
    assert len(decode_clip(data, max_pixels=H * W)) == 3
    with pytest.raises(InputError) as e:
        decode_clip(data, max_pixels=H * W - 1)
    assert e.value.field == "depth" and str(H * W - 1) in e.value.message


@pytest.mark.parametrize("opts", [{}, {"include_valid": True}, {"depth_dtype": "float16", "include_pts3d": True}])
def test_clip_data_layout_is_where_encode_clip_writes_each_tensor(rng, opts):
    clip = make_clip(rng, M=3)
    data = encode_clip(clip, **opts)
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    layout, size = codec.clip_data_layout(3, H, W, **opts)
    assert list(layout) == [k for k in header if k != "__metadata__"]
    for name, (off, shape, dt) in layout.items():
        entry = header[name]
        assert entry["data_offsets"] == [off, off + int(np.prod(shape)) * dt.itemsize], name
        assert tuple(entry["shape"]) == shape
    assert size == len(data) - 8 - n
    with pytest.raises(InputError):
        codec.clip_data_layout(3, H, W, depth_dtype="int8")


def test_a_body_with_its_images_placed_first_is_finished_without_copying_them(rng):
    """``data_at``: the header is padded with spaces up to the images, which the caller put at
    :func:`clip_data_layout`'s offsets; they are not copied (same address), and the body is the
    clip (also to the safetensors library, which allows the header's trailing spaces)."""
    clip = make_clip(rng, M=3)
    layout, size = codec.clip_data_layout(3, H, W)
    data_at = 4096
    buf = np.zeros(data_at + size, np.uint8)
    for name in ("rgb", "depth"):
        off, shape, dt = layout[name]
        dst = np.frombuffer(buf, dt, int(np.prod(shape)), data_at + off).reshape(shape)
        dst[...] = np.stack([getattr(v, name) for v in clip.views])
        for i, v in enumerate(clip.views):  # the clip's views are now slices of the body
            setattr(v, name, dst[i])
    clip._blocks = None
    before = buf.copy()
    copied = []
    body = codec.encode_clip_buffer(clip, alloc=lambda n: memoryview(buf)[:n], data_at=data_at,
                                    copy=lambda pairs: copied.extend(pairs))
    assert body is not None and body.nbytes == data_at + size
    assert copied == []  # (the images were in place: nothing deferred either)
    data = bytes(body)
    (n,) = struct.unpack("<Q", data[:8])
    assert n == data_at - 8 and data[8:data_at].rstrip(b" ").endswith(b"}")
    assert data[data_at:data_at + layout["K"][0]] == before[data_at:data_at + layout["K"][0]].tobytes()
    got = decode_clip(data)
    ref = decode_clip(encode_clip(clip))
    assert got.meta == ref.meta
    for a, b in zip(got.views, ref.views):
        assert a.meta == b.meta
        for k in ("rgb", "depth", "valid", "K", "camera_pose"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    lib = stn.load(data)
    np.testing.assert_array_equal(lib["depth"], np.stack([v.depth for v in clip.views]))
    # A header longer than the room: nothing allocated, None.
    asked = []
    assert codec.encode_clip_buffer(clip, alloc=lambda n: asked.append(n), data_at=64) is None and asked == []
    assert codec.clip_header_length(clip) == len(data[8:data_at].rstrip(b" "))
