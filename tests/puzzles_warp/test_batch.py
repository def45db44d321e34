"""ClipBatch: the device-resident form of a pipeline call gives exactly the clips of scene_clips."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipBatch, ClipParams, InputError
from puzzles_warp.samples import sample_frames

PARAMS = ClipParams(num_views=4, resolution=(32, 40), rotation_prob=0.7, fixed_intrinsics_prob=0.5, max_hole_fraction=1.0)


@pytest.fixture(scope="module")
def frames():
    return sample_frames(3, 96, 128, seed=3, kind="orbit")


@pytest.mark.parametrize("n_frames", [1, 3])
def test_batch_matches_scene_clips(device, frames, check_view, n_frames):
    aug = Augmentor(device)
    scene = aug.scene(frames[:n_frames])
    seeds = [5, 6, 7]
    batch = aug.render_batch(scene, PARAMS, seeds)
    assert isinstance(batch, ClipBatch) and len(batch) == 3 and batch.num_views == 12
    np.testing.assert_array_equal(batch.offsets, [0, 4, 8, 12])
    assert batch.seeds == seeds
    got = batch.clips()
    want = Augmentor(device, pinned=False).scene_clips(Augmentor(device).scene(frames[:n_frames]), PARAMS, seeds)
    for g, w in zip(got, want):
        assert g.meta["mode"] == w.meta["mode"] == ("image_to_clips" if n_frames == 1 else "clips_to_clips")
        assert g.meta["seed"] == w.meta["seed"]
        for gv, wv in zip(g.views, w.views):
            for name in ("rgb", "depth", "valid", "K", "camera_pose"):
                np.testing.assert_array_equal(getattr(gv, name), getattr(wv, name))
            assert gv.meta == wv.meta
            check_view(gv, frames)


def test_torch_views_equal_host(device, frames):
    torch = pytest.importorskip("torch")
    aug = Augmentor(device)
    batch = aug.render_batch(aug.scene(frames[0]), PARAMS, [1, 2])
    t = batch.torch()
    host = batch.host_arrays()
    assert t["rgb"].dtype == torch.uint8 and tuple(t["rgb"].shape) == (8, 32, 40, 3)
    assert t["depth"].dtype == torch.float32 and t["valid"].dtype == torch.bool
    assert t["rgb"].device.type == ("cuda" if device.startswith("cuda") else "cpu")
    for name in ("rgb", "depth", "valid"):
        np.testing.assert_array_equal(t[name].cpu().numpy(), host[name])
    np.testing.assert_array_equal(t["K"].cpu().numpy(), batch.K)
    np.testing.assert_array_equal(t["camera_pose"].cpu().numpy(), batch.camera_pose)
    assert torch.equal(t["valid"], t["depth"] > 0)
    assert t["offsets"].tolist() == [0, 4, 8]


def test_empty_batch_and_bad_input(frames):
    aug = Augmentor("cpu")
    batch = aug.render_batch(aug.scene(frames[0]), PARAMS, [])
    assert len(batch) == 0 and batch.num_views == 0 and batch.clips() == []
    with pytest.raises(InputError):
        aug.render_batch(frames[0], PARAMS, [0])
    with pytest.raises(InputError):
        aug.render_batch(aug.scene(frames[0]), PARAMS, [-1])


def test_device_dust3r_views_match_the_host_ones(device, frames):
    torch = pytest.importorskip("torch")
    aug = Augmentor(device)
    batch = aug.render_batch(aug.scene(frames[0]), PARAMS, [3, 4])
    on_device = batch.to_dust3r_views(label="room")
    on_host = [c.to_dust3r_views(label="room") for c in batch.clips()]
    assert len(on_device) == 2 and [len(c) for c in on_device] == [4, 4]
    assert all(v["img"].is_contiguous() for c in on_device for v in c)
    for dc, hc in zip(on_device, on_host):
        for d, h in zip(dc, hc):
            assert set(d) == set(h)
            for k in ("dataset", "label", "instance"):
                assert d[k] == h[k]
            for k in ("img", "depthmap", "camera_intrinsics", "camera_pose", "valid_mask", "true_shape"):
                assert d[k].dtype == torch.from_numpy(np.asarray(h[k])).dtype, k
                if k == "img":
                    # One float32 rounding of uint8 / 127.5 - 1: a CUDA build of torch may round
                    # the division differently from NumPy (seen on an H100 with a plain scalar
                    # divisor: 1 ulp, <= 1.2e-7 in [-1, 1]); the values are otherwise the same.
                    np.testing.assert_allclose(d[k].cpu().numpy(), h[k], rtol=0, atol=1.2e-7, err_msg=k)
                else:
                    np.testing.assert_array_equal(d[k].cpu().numpy(), h[k], err_msg=k)
            # The host derives pts3d in float64 and rounds once; the device computes in float32.
            # Metre-scale scenes: 1e-5 m absolute is a few float32 ulps of the coordinates.
            np.testing.assert_allclose(d["pts3d"].cpu().numpy(), h["pts3d"], rtol=1e-5, atol=1e-5)
    # Through torch's default collate, as a trainer's loader does.
    from torch.utils.data import default_collate

    views = default_collate([on_device[0], on_device[1]])
    assert views[0]["img"].shape == (2, 3, 32, 40)


def test_staging_pool_only_on_cuda(device):
    aug = Augmentor(device, pinned_idle_bytes=12345)
    if device.startswith("cuda"):
        assert aug.pool is not None and aug.pool.max_idle_bytes == 12345
        assert Augmentor(device, pinned=False).pool is None
    else:
        assert aug.pool is None  # CPU outputs are never copied


def test_clips_placed_into_the_callers_arrays_equal_the_pooled_ones(device, frames):
    """``clips(into=...)``: the clips whose images were copied into the caller's arrays are the
    clips of ``clips()``, their views slices of those arrays; clips with no destination, and images
    not asked for, come from the batch's own copy."""
    import warp as wp

    aug = Augmentor(device)
    scene = aug.scene(frames[:1])
    seeds = [3, 4, 5]
    want = aug.render_batch(scene, PARAMS, seeds).clips()
    held = []  # (pinned blocks must outlive the arrays made from them)

    def dest(shape, dtype):
        if device == "cpu":
            return np.full(shape, 7, dtype)
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        block = wp.empty(n, dtype=wp.uint8, device="cpu", pinned=True)
        held.append(block)
        out = block.numpy().view(dtype).reshape(shape)
        out[...] = 7
        return out

    given = {}

    def into(c, shape):
        M, H, W = shape
        assert (H, W) == PARAMS.resolution and M == PARAMS.num_views
        if c == 1:
            return None
        d = {"rgb": dest((M, H, W, 3), np.uint8), "depth": dest((M, H, W), np.float32)}
        if c == 2:
            d["valid"] = dest((M, H, W), np.bool_)
        given[c] = d
        return d

    got = aug.render_batch(scene, PARAMS, seeds).clips(into)
    assert sorted(given) == [0, 2]
    for c, (g, w) in enumerate(zip(got, want)):
        assert g.meta == w.meta
        for i, (gv, wv) in enumerate(zip(g.views, w.views)):
            for name in ("rgb", "depth", "valid", "K", "camera_pose"):
                np.testing.assert_array_equal(getattr(gv, name), getattr(wv, name))
            assert gv.meta == wv.meta
            for name, arr in given.get(c, {}).items():
                assert np.shares_memory(getattr(gv, name), arr[i]), (c, name)
        stacked = g.stacked()  # (still slices: no copy when encoded)
        for name, arr in given.get(c, {}).items():
            assert stacked[name] is arr


def test_a_placement_that_does_not_fit_is_refused_before_anything_is_copied(frames):
    aug = Augmentor("cpu")
    batch = aug.render_batch(aug.scene(frames[:1]), PARAMS, [1])
    M, (H, W) = PARAMS.num_views, PARAMS.resolution
    for bad in ({"rgb": np.zeros((M, H, W), np.uint8)}, {"depth": np.zeros((M, H, W), np.float64)},
                {"depth": np.zeros((M, W, H), np.float32)}, {"pts3d": np.zeros((M, H, W, 3), np.float32)},
                {"rgb": np.zeros((M, H, W, 3, 2), np.uint8)[..., 0]}):
        with pytest.raises(ValueError):
            batch.clips(lambda c, shape: bad)
    ro = np.zeros((M, H, W), np.float32)
    ro.setflags(write=False)
    with pytest.raises(ValueError):
        batch.clips(lambda c, shape: {"depth": ro})
    assert len(batch.clips(lambda c, shape: {})) == 1


def test_a_failure_after_placing_waits_for_the_placed_copies(device, frames, monkeypatch):
    """Copies already queued into the caller's memory finish before the error leaves ``clips``
    (the caller then frees or reuses that memory)."""
    import warp as wp

    aug = Augmentor(device)
    batch = aug.render_batch(aug.scene(frames[:1]), PARAMS, [1, 2])
    M, (H, W) = PARAMS.num_views, PARAMS.resolution
    synced = []
    real = wp.synchronize_device
    monkeypatch.setattr(wp, "synchronize_device", lambda d=None: (synced.append(d), real(d)))

    def broken(*a, **k):
        raise RuntimeError("the staging copy failed")

    monkeypatch.setattr(batch, "_host", broken)
    with pytest.raises(RuntimeError, match="staging copy"):
        batch.clips(lambda c, shape: {"depth": np.zeros((M, H, W), np.float32)})
    assert len(synced) == (1 if batch.device.is_cuda else 0)
