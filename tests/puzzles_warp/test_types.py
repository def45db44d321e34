"""Frame validation, View.pts3d, Clip.stacked and the DUSt3R view dicts (puzzles_warp.types)."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp.errors import InputError
from puzzles_warp.types import MAX_DEPTH, MAX_SIDE, Clip, Frame, View

K0 = np.array([[50.0, 0.0, 15.5], [0.0, 52.0, 11.5], [0.0, 0.0, 1.0]])


def pose_of(angle: float, t) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def make_frame(rng, H=24, W=32, **kw) -> Frame:
    args = dict(
        rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        depth=rng.uniform(0.5, 3.0, (H, W)).astype(np.float32),
        K=K0,
    )
    args.update(kw)
    return Frame(**args)


def reference_points(depth, K, T) -> np.ndarray:
    """World points of pixel centres, x = (u - cx) / fx * z, in float64 (0 where depth <= 0)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = depth.astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    X = cam @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]
    X[~(z > 0)] = 0
    return X


# --------------------------------------------------------------------------------------------------
# Frame
# --------------------------------------------------------------------------------------------------


def test_frame_stores_validated_arrays(rng):
    depth = rng.uniform(0.5, 3.0, (24, 32))  # float64 in, float32 stored
    T = pose_of(0.3, [1.0, 2.0, 3.0])
    f = make_frame(rng, depth=depth, camera_pose=T)
    assert f.depth.dtype == np.float32 and f.K.dtype == np.float32 and f.camera_pose.dtype == np.float32
    assert (f.height, f.width) == (24, 32)
    np.testing.assert_allclose(f.depth, depth, rtol=1e-7)
    np.testing.assert_allclose(f.pose, T, atol=1e-7)
    assert f.valid.all()
    # Depth is a copy: changing the caller's array afterwards does not change the frame.
    depth[:] = 7.0
    assert not np.any(f.depth == 7.0)


def test_frame_without_pose_has_identity(rng):
    f = make_frame(rng)
    assert f.camera_pose is None
    np.testing.assert_array_equal(f.pose, np.eye(4, dtype=np.float32))


def test_frame_float16_depth_accepted(rng):
    d16 = rng.uniform(0.5, 3.0, (24, 32)).astype(np.float16)
    f = make_frame(rng, depth=d16)
    assert f.depth.dtype == np.float32
    np.testing.assert_array_equal(f.depth, d16.astype(np.float32))


def test_frame_invalid_depth_values_become_zero(rng):
    depth = rng.uniform(0.5, 3.0, (24, 32)).astype(np.float32)
    depth[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    depth[1, 0] = 0.0
    depth[1, 1] = -0.0
    f = make_frame(rng, depth=depth)
    assert np.all(np.isfinite(f.depth))
    np.testing.assert_array_equal(f.depth[0, :4], 0.0)
    assert f.depth[1, 0] == 0 and f.depth[1, 1] == 0
    assert f.valid.sum() == 24 * 32 - 6
    np.testing.assert_array_equal(f.valid, f.depth > 0)


def test_frame_depth_beyond_max_depth_is_invalid(rng):
    """A "no return" sentinel such as float32 max (or float64 values that overflow float32) is
    invalid depth, like inf: its world points would overflow float32."""
    depth = rng.uniform(0.5, 3.0, (8, 8))
    depth[0, :3] = [MAX_DEPTH, np.nextafter(np.float32(MAX_DEPTH), np.float32(np.inf)), 3e38]
    depth[1, 0] = 1e39  # inf once stored as float32
    f = make_frame(rng, H=8, W=8, depth=depth)
    assert f.depth[0, 0] == MAX_DEPTH
    np.testing.assert_array_equal(f.depth[0, 1:3], 0.0)
    assert f.depth[1, 0] == 0.0
    assert np.isfinite(f.pts3d).all()


def test_frame_one_pixel(rng):
    f = Frame(rgb=np.full((1, 1, 3), 7, np.uint8), depth=np.full((1, 1), 2.0, np.float32),
              K=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert (f.height, f.width) == (1, 1)
    np.testing.assert_allclose(f.pts3d, [[[0.0, 0.0, 2.0]]])


def test_frame_rgb_made_contiguous(rng):
    rgb = rng.integers(0, 256, (24, 64, 3), dtype=np.uint8)[:, ::2]
    f = make_frame(rng, rgb=rgb)
    assert f.rgb.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(f.rgb, rgb)


@pytest.mark.parametrize(
    "change, field, words",
    [
        (dict(rgb=[[[0, 0, 0]]]), "rgb", "numpy array"),
        (dict(rgb=np.zeros((24, 32), np.uint8)), "rgb", "(H, W, 3)"),
        (dict(rgb=np.zeros((24, 32, 4), np.uint8)), "rgb", "(H, W, 3)"),
        (dict(rgb=np.zeros((24, 32, 3), np.float32)), "rgb", "uint8"),
        (dict(rgb=np.zeros((0, 32, 3), np.uint8), depth=np.zeros((0, 32), np.float32)), "rgb", "outside"),
        (dict(rgb=np.zeros((1, MAX_SIDE + 1, 3), np.uint8)), "rgb", "outside"),
        (dict(depth=[[1.0]]), "depth", "numpy array"),
        (dict(depth=np.ones((32, 24), np.float32)), "depth", "does not match"),
        (dict(depth=np.ones((24, 32, 1), np.float32)), "depth", "does not match"),
        (dict(depth=np.ones((24, 32), np.uint16)), "depth", "floating point"),
        (dict(depth=np.ones((24, 32), np.int32)), "depth", "floating point"),
        (dict(depth=np.ones((24, 32), bool)), "depth", "floating point"),
        (dict(K=np.eye(4)), "K", "shape"),
        (dict(K=[[50.0, 0.0, 15.5], [0.0, 0.0, 11.5], [0.0, 0.0, 1.0]]), "K", "positive focal"),
        (dict(K=[[50.0, 2.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]]), "K", "zero-skew"),
        (dict(K=[[np.nan, 0.0, 15.5], [0.0, 50.0, 11.5], [0.0, 0.0, 1.0]]), "K", "NaN"),
        (dict(camera_pose=np.eye(3)), "camera_pose", "shape"),
        (dict(camera_pose=np.diag([1.0, 1.0, -1.0, 1.0])), "camera_pose", "reflection"),
        (dict(camera_pose=np.diag([1.1, 1.0, 1.0, 1.0])), "camera_pose", "orthonormal"),
        (dict(camera_pose=np.full((4, 4), np.nan)), "camera_pose", "NaN"),
    ],
)
def test_frame_rejects(rng, change, field, words):
    with pytest.raises(InputError) as ei:
        make_frame(rng, **change)
    assert ei.value.field == field
    assert words in ei.value.message
    assert isinstance(ei.value, ValueError)  # InputError is a ValueError for plain callers


def test_frame_pts3d_world_frame(rng):
    T = pose_of(-0.7, [0.5, -1.0, 2.0])
    f = make_frame(rng, camera_pose=T)
    X = f.pts3d
    assert X.dtype == np.float32 and X.shape == (24, 32, 3)
    # float32 output of float64 math: relative 2**-24 of coordinates up to ~5 m.
    np.testing.assert_allclose(X, reference_points(f.depth, K0, T), atol=2e-6)


def test_input_error_prefixed():
    e = InputError("K contains NaN or inf", "K").prefixed("frames[2]")
    assert (e.field, e.message) == ("frames[2].K", "K contains NaN or inf")
    assert InputError("x").prefixed("params").field == "params"


# --------------------------------------------------------------------------------------------------
# View and Clip
# --------------------------------------------------------------------------------------------------


def make_view(rng, H=12, W=16, seed_angle=0.0) -> View:
    depth = rng.uniform(0.5, 3.0, (H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.2] = 0
    K = np.array([[20.0, 0, (W - 1) / 2], [0, 21.0, (H - 1) / 2], [0, 0, 1]], np.float32)
    return View(
        rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        depth=depth,
        valid=depth > 0,
        K=K,
        camera_pose=pose_of(seed_angle, [0.1, 0.2, 0.3]).astype(np.float32),
        meta={"index": 0},
    )


def test_view_pts3d(rng):
    v = make_view(rng, seed_angle=0.4)
    X = v.pts3d
    assert X.dtype == np.float32 and X.shape == (12, 16, 3)
    np.testing.assert_allclose(X, reference_points(v.depth, v.K, v.camera_pose), atol=2e-6)
    assert np.all(X[~v.valid] == 0)
    assert v.pts3d is X  # derived once, then cached
    assert (v.height, v.width) == (12, 16)


def test_clip_stacked(rng):
    views = [make_view(rng, seed_angle=a) for a in (0.0, 0.1, 0.2)]
    c = Clip(views=views, meta={"seed": 4})
    s = c.stacked()
    assert len(c) == 3
    assert s["rgb"].shape == (3, 12, 16, 3) and s["rgb"].dtype == np.uint8
    assert s["depth"].shape == (3, 12, 16) and s["depth"].dtype == np.float32
    assert s["valid"].shape == (3, 12, 16) and s["valid"].dtype == bool
    assert s["K"].shape == (3, 3, 3) and s["camera_pose"].shape == (3, 4, 4)
    for i, v in enumerate(views):
        np.testing.assert_array_equal(s["depth"][i], v.depth)
        np.testing.assert_array_equal(s["camera_pose"][i], v.camera_pose)


def test_to_dust3r_views_format(rng):
    views = [make_view(rng, seed_angle=a) for a in (0.0, 0.3)]
    views[0].rgb[0, 0] = [0, 128, 255]
    c = Clip(views=views, meta={"seed": 11, "scene_id": "abc"})
    out = c.to_dust3r_views()
    assert len(out) == 2
    for i, (d, v) in enumerate(zip(out, views)):
        assert set(d) == {"img", "depthmap", "camera_intrinsics", "camera_pose", "pts3d", "valid_mask",
                          "true_shape", "dataset", "label", "instance"}
        for key in ("img", "depthmap", "camera_intrinsics", "camera_pose", "pts3d"):
            assert d[key].dtype == np.float32, key
        assert d["img"].shape == (3, 12, 16)
        assert d["depthmap"].shape == (12, 16)
        assert d["camera_intrinsics"].shape == (3, 3) and d["camera_pose"].shape == (4, 4)
        assert d["pts3d"].shape == (12, 16, 3)
        assert d["valid_mask"].dtype == bool and d["valid_mask"].shape == (12, 16)
        assert d["true_shape"].dtype == np.int32
        np.testing.assert_array_equal(d["true_shape"], [12, 16])
        assert d["img"].min() >= -1.0 and d["img"].max() <= 1.0
        # img = rgb / 127.5 - 1, channels first.
        np.testing.assert_allclose(d["img"], v.rgb.transpose(2, 0, 1) / 127.5 - 1.0, atol=1e-6)
        np.testing.assert_array_equal(d["valid_mask"], v.depth > 0)
        np.testing.assert_array_equal(d["pts3d"], v.pts3d)
        assert (d["dataset"], d["label"], d["instance"]) == ("puzzles", "abc", f"11_{i}")
    # 0 and 255 map to exactly -1 and 1; float32 rounding elsewhere (2**-24 relative).
    assert out[0]["img"][:, 0, 0].tolist() == pytest.approx([-1.0, 128 / 127.5 - 1, 1.0], abs=1e-6)
    assert out[0]["img"][0, 0, 0] == -1.0 and out[0]["img"][2, 0, 0] == 1.0
    named = c.to_dust3r_views(dataset="d", label="l", instance="x")
    assert (named[1]["dataset"], named[1]["label"], named[1]["instance"]) == ("d", "l", "x")


def test_to_dust3r_views_float64_inputs_become_float32(rng):
    v = make_view(rng)
    v.K = v.K.astype(np.float64)
    v.camera_pose = v.camera_pose.astype(np.float64)
    d = Clip([v]).to_dust3r_views()[0]
    assert d["camera_intrinsics"].dtype == np.float32 and d["camera_pose"].dtype == np.float32
    assert d["label"] == "clip" and d["instance"] == "0_0"


def test_to_dust3r_views_collate(rng):
    torch = pytest.importorskip("torch")
    from torch.utils.data import default_collate

    clips = [Clip([make_view(rng, seed_angle=a) for a in (0.0, 0.2, 0.4)], meta={"seed": s}) for s in (1, 2)]
    batch = default_collate([c.to_dust3r_views() for c in clips])
    assert isinstance(batch, list) and len(batch) == 3
    for m, views in enumerate(batch):
        assert views["img"].shape == (2, 3, 12, 16) and views["img"].dtype == torch.float32
        assert views["depthmap"].shape == (2, 12, 16) and views["depthmap"].dtype == torch.float32
        assert views["camera_pose"].shape == (2, 4, 4) and views["camera_pose"].dtype == torch.float32
        assert views["pts3d"].shape == (2, 12, 16, 3)
        assert views["valid_mask"].dtype == torch.bool
        assert views["true_shape"].shape == (2, 2) and views["true_shape"].dtype == torch.int32
        assert views["instance"] == [f"1_{m}", f"2_{m}"]
        assert views["dataset"] == ["puzzles", "puzzles"]
        np.testing.assert_array_equal(views["depthmap"][1].numpy(), clips[1].views[m].depth)


def test_pipeline_clip_stacks_without_a_copy_until_a_view_array_is_replaced():
    from puzzles_warp import Augmentor, ClipParams
    from puzzles_warp.samples import sample_frames

    aug = Augmentor("cpu")
    clip = aug.scene_clips(aug.scene(sample_frames(1, 48, 64)), ClipParams(num_views=3, resolution=(16, 24)), [5])[0]
    s = clip.stacked()
    for name in ("rgb", "depth", "valid"):
        # The views are slices of one batch array: their stack is a slice of it too.
        assert all(np.shares_memory(s[name], getattr(v, name)) for v in clip.views), name
    replaced = clip.views[1].depth.copy()
    replaced[0, 0] = 123.0
    clip.views[1].depth = replaced
    t = clip.stacked()
    assert not np.shares_memory(t["depth"], s["depth"]) and t["depth"][1, 0, 0] == 123.0
    np.testing.assert_array_equal(t["rgb"], s["rgb"])


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_pipeline_clip_stacks_its_own_views(how):
    import copy
    import pickle

    from puzzles_warp import Augmentor, ClipParams
    from puzzles_warp.samples import sample_frames

    aug = Augmentor("cpu")
    clip = aug.scene_clips(aug.scene(sample_frames(1, 48, 64)), ClipParams(num_views=2, resolution=(16, 24)), [3])[0]
    twin = copy.deepcopy(clip) if how == "deepcopy" else pickle.loads(pickle.dumps(clip))
    twin.views[0].rgb[...] = 7  # in place, in the copy only
    assert np.all(twin.stacked()["rgb"][0] == 7) and not np.all(clip.stacked()["rgb"][0] == 7)


def test_frame_owns_read_only_copies_of_its_arrays(rng):
    # A loader decoding into one reused buffer must not change frames it already made, and a
    # frame's content (its scene id) cannot change after construction.
    buf = rng.integers(0, 255, (6, 8, 3), dtype=np.uint8)
    depth = np.ones((6, 8), np.float32)
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]], np.float32)
    pose = np.eye(4, dtype=np.float32)
    f = Frame(rgb=buf, depth=depth, K=K, camera_pose=pose)
    first = f.rgb.copy()
    buf[:] = 0
    depth[:] = 5.0
    assert np.array_equal(f.rgb, first) and np.all(f.depth == 1.0)
    for a in (f.rgb, f.depth, f.K, f.camera_pose):
        with pytest.raises(ValueError):
            a[0] = 0
    assert buf.flags.writeable and K.flags.writeable and pose.flags.writeable  # the caller's stay writable
