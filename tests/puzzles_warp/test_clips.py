"""Clips-to-Clips end to end: overlap matrix, keyframes on trajectories, union-cloud views,
pose-consistent 2D augmentation, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, Frame
from puzzles_warp.errors import InputError
from puzzles_warp.kernels import reference as ref
from puzzles_warp.samples import sample_frames


@pytest.fixture(scope="module")
def aug():
    return Augmentor("cpu")


@pytest.fixture(scope="module")
def orbit():
    return sample_frames(5, 90, 120, kind="orbit")


def _stack(frames):
    return (np.stack([f.depth for f in frames]), np.stack([f.K for f in frames]), np.stack([f.pose for f in frames]))


def test_overlap_matrix_matches_twin_and_reduced_resolution(aug, orbit):
    d, K, P = _stack(orbit)
    full = aug.overlap_matrix(orbit, depth_threshold=0.1)
    np.testing.assert_allclose(full, ref.overlap_matrix(d, K, P, 0.1), atol=2e-3)  # a few border samples
    assert np.all(np.diag(full) == 1)
    # Neighbouring orbit frames overlap strongly and overlap falls with the angle between them.
    assert full[0, 1] > 0.6 and full[0, 4] < full[0, 1]

    # Reduced working resolution: where a region's edge cuts across the grid, the sampled fraction
    # moves by less than one grid step, stride / min(H, W): 4 / 480 < 0.01 at the demo size.
    big = sample_frames(4, 480, 640, kind="orbit")
    full = aug.overlap_matrix(big, 0.1)
    assert np.abs(aug.overlap_matrix(big, 0.1, stride=4) - full).max() < 0.01
    assert ClipParams().overlap_stride is None  # auto: 4 at 640x480, 1 at this test's 90x120


def test_overlap_matrix_defaults_to_the_depth_test_of_clips(aug, orbit):
    # Eq. 9 counts a point only where the depths agree; the default is ClipParams' tau, so the
    # matrix handed out is the one Clips-to-Clips chooses keyframes from (the default was None:
    # frustum inclusion only, up to 0.27 apart on a sample loop and other keyframes).
    tau = ClipParams().overlap_depth_threshold
    np.testing.assert_array_equal(aug.overlap_matrix(orbit), aug.overlap_matrix(orbit, tau))
    d, K, P = _stack(orbit)
    np.testing.assert_allclose(aug.overlap_matrix(orbit, None), ref.overlap_matrix(d, K, P, None), atol=2e-3)


def test_keyframes_on_loop_and_cut(aug):
    loop = sample_frames(8, 60, 80, kind="loop")
    O = aug.overlap_matrix(loop, 0.1, stride=2)
    assert O[0, -1] > 0.3 and O[-1, 0] > 0.3  # the loop returns next to its start
    keys = aug.select_keyframes(O)
    sym = np.maximum(O, O.T)
    assert all(sym[a, b] > 0.1 for a, b in zip(keys[:-1], keys[1:]))
    assert all(max(O[a, b], O[b, a]) < 0.7 for a in keys for b in keys if a != b)
    cut = sample_frames(6, 60, 80, kind="cut")
    O = aug.overlap_matrix(cut, 0.1, stride=2)
    assert np.all(O[:3, 3:] == 0) and np.all(O[3:, :3] == 0)
    keys = aug.select_keyframes(O)
    # The cover set of the seed lies in one group: keyframes never jump across the cut.
    assert set(keys) <= {0, 1, 2} or set(keys) <= {3, 4, 5}


def test_clip_groups_follow_keyframes(aug, orbit, check_view):
    params = ClipParams(num_views=7, resolution=(40, 40), rho=0.8)
    clip = aug.clips_to_clips(orbit, params, seed=3)
    keys = clip.meta["keyframes"]
    assert len(keys) >= 2 and len(clip.views) == 7
    sources = [v.meta["source_frame"] for v in clip.views]
    # Contiguous groups in keyframe order, each keyframe with at least one view.
    groups = [s for i, s in enumerate(sources) if i == 0 or s != sources[i - 1]]
    assert groups == keys
    assert np.array(clip.meta["overlap_matrix"]).shape == (5, 5)
    for v in clip.views:
        check_view(v, orbit)


def test_union_cloud_fills_disocclusions(aug, orbit, check_view):
    # Rotated views splat every frame's points: pixels the keyframe never saw come from others.
    params = ClipParams(num_views=8, resolution=(48, 48), rotation_prob=1.0, fixed_intrinsics_prob=1.0,
                        max_hole_fraction=1.0, rho=0.9, affine_prob=0.0)
    from_others = 0
    for seed in range(3):
        clip = aug.clips_to_clips(orbit, params, seed=seed)
        for v in clip.views:
            check_view(v, orbit)
            if v.meta["render"] != "splat" or not v.valid.any():
                continue
            key = orbit[v.meta["source_frame"]]
            # Valid pixels that the keyframe does not see at that depth (behind, outside, occluded).
            X = v.pts3d[v.valid].astype(np.float64)
            from puzzles_warp.camera import project

            uv, z = project(X, key.K, key.pose)
            q = np.floor(uv + 0.5).astype(int)
            inside = (z > 0) & (q[:, 0] >= 0) & (q[:, 0] < key.width) & (q[:, 1] >= 0) & (q[:, 1] < key.height)
            D = np.zeros(len(X))
            D[inside] = key.depth[q[inside, 1], q[inside, 0]]
            seen = inside & (np.abs(D - z) < 0.02 * np.maximum(D, 1e-6))
            from_others += int((~seen).sum())
    assert from_others > 0


def test_two_d_augmentation_keeps_consistency(aug, orbit, check_view):
    params = ClipParams(num_views=6, resolution=(40, 56), affine_prob=1.0, perspective_prob=1.0, rotation_prob=0.5)
    for seed in range(3):
        clip = aug.clips_to_clips(orbit, params, seed=seed)
        assert all(v.meta["augment_2d"] for v in clip.views)
        for v in clip.views:
            check_view(v, orbit)


def test_determinism_and_dispatch(aug, orbit):
    params = ClipParams(num_views=5, resolution=(32, 32))
    a = aug.clips_to_clips(orbit, params, seed=9)
    b = aug.augment(orbit, params, seed=9)
    c = aug.clips_to_clips_many(aug.scene(orbit), params, [8, 9])[1]
    for x, y, z in zip(a.views, b.views, c.views):
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, z.depth)
        assert np.array_equal(x.camera_pose, z.camera_pose)
    single = aug.augment(orbit[:1], params, seed=9)
    assert single.meta["mode"] == "image_to_clips" and a.meta["mode"] == "clips_to_clips"


def test_fewer_views_than_keyframes(aug):
    cut = sample_frames(6, 40, 60, kind="line")
    params = ClipParams(num_views=2, resolution=(24, 24), rho=0.99, eta=0.0, tau=0.0)
    clip = aug.clips_to_clips(cut, params, seed=1)
    assert len(clip.views) == 2
    assert len(clip.meta["keyframes"]) <= 2
    assert len(clip.meta["keyframes_selected"]) >= len(clip.meta["keyframes"])


def test_fewer_views_than_keyframes_keep_consecutive_keyframes(aug):
    # A run of consecutive keyframes of the order: each next one overlaps the one before (the
    # order's links stay above eta). Evenly spaced keyframes of a 16-frame loop for 2 views
    # overlapped 0.05 and the views shared no point.
    frames = sample_frames(16, 96, 128, kind="loop", seed=0)
    windows = set()
    for seed in range(6):
        c = aug.clips_to_clips(frames, ClipParams(num_views=2, resolution=(32, 32)), seed=seed)
        O = np.array(c.meta["overlap_matrix"])
        sym = np.maximum(O, O.T)
        chain, keys = c.meta["keyframes_selected"], c.meta["keyframes"]
        assert len(chain) > 2 and len(keys) == 2
        i = chain.index(keys[0])
        assert chain[i:i + 2] == keys
        assert sym[keys[0], keys[1]] > c.meta["params"]["eta"]
        windows.add(i)
    assert len(windows) > 1  # seeded per clip: clips cover different parts of the chain


def test_dust3r_views_collate(aug, orbit):
    torch = pytest.importorskip("torch")
    from torch.utils.data import default_collate

    params = ClipParams(num_views=3, resolution=(24, 32))
    clips = [aug.clips_to_clips(orbit, params, seed=s) for s in (0, 1)]
    views = [c.to_dust3r_views() for c in clips]
    batch = default_collate(views)
    assert len(batch) == 3
    assert batch[0]["img"].shape == (2, 3, 24, 32) and batch[0]["img"].dtype == torch.float32
    for key in ("depthmap", "camera_intrinsics", "camera_pose", "pts3d"):
        assert batch[0][key].dtype == torch.float32
    assert batch[0]["true_shape"].dtype == torch.int32 and batch[0]["valid_mask"].dtype == torch.bool


def test_several_unposed_frames_are_refused(aug, orbit):
    # Without poses the frames would all sit at the origin and fuse into one wrong cloud.
    unposed = [Frame(rgb=f.rgb, depth=f.depth, K=f.K) for f in orbit[:2]]
    for frames, where in ((unposed, 0), ([orbit[0], unposed[1]], 1)):
        with pytest.raises(InputError) as e:
            aug.clips_to_clips(frames, ClipParams(num_views=2, resolution=(16, 16)))
        assert e.value.field == f"frames[{where}].camera_pose"
        with pytest.raises(InputError):
            aug.overlap_matrix(frames)
    # Image-to-Clips of independent unposed frames is fine.
    assert len(aug.image_to_clips(unposed, ClipParams(num_views=2, resolution=(16, 16)), [0, 1])) == 2


def test_an_empty_first_frame_is_not_the_fallback_keyframe(aug, orbit, check_view):
    empty = Frame(rgb=orbit[0].rgb, depth=np.zeros_like(orbit[0].depth), K=orbit[0].K, camera_pose=orbit[0].pose)
    far = orbit[2]  # (the overlap matrix of the pair is the identity: no valid frame)
    clip = aug.clips_to_clips([empty, far], ClipParams(num_views=3, resolution=(24, 24)), seed=0)
    assert clip.meta["keyframes"] == [1]
    assert all(v.valid.any() for v in clip.views)
    for v in clip.views:
        check_view(v, [empty, far])


def test_the_cached_overlap_matrix_cannot_be_edited_and_its_arguments_are_checked(aug, orbit):
    scene = aug.scene(orbit)
    O = scene.overlap_matrix(0.1, 4)
    with pytest.raises(ValueError):
        O[0, 1] = 0.0
    for kwargs in (dict(depth_threshold="0.1"), dict(depth_threshold=True), dict(depth_threshold=-1.0),
                   dict(stride=None), dict(stride=0)):
        with pytest.raises(InputError):
            aug.overlap_matrix(scene, **{"depth_threshold": 0.1, **kwargs})


def test_a_scenes_keyframes_are_chosen_once(aug, orbit, monkeypatch):
    # Ordering many keyframes is cubic in their number; a service asks for the same ones on
    # every batch of a scene.
    from puzzles_warp import scene as scene_mod

    calls = []
    real = scene_mod.select_keyframes
    monkeypatch.setattr(scene_mod, "select_keyframes", lambda *a, **k: calls.append(1) or real(*a, **k))
    scene = aug.scene(orbit)
    params = ClipParams(num_views=4, resolution=(16, 16))
    first = aug.scene_clips(scene, params, [0, 1])
    again = aug.scene_clips(scene, params, [0, 1])
    assert len(calls) == 1
    assert [c.meta["keyframes_selected"] for c in first] == [c.meta["keyframes_selected"] for c in again]
    keys = scene.keyframes(0.1, 4, 0.1, 0.2, 0.7)
    keys.append(99)
    assert 99 not in scene.keyframes(0.1, 4, 0.1, 0.2, 0.7)


def test_a_scene_keeps_a_bounded_number_of_overlap_matrices(aug, orbit):
    # The thresholds come from a service's clients: one matrix each would grow without bound.
    from puzzles_warp import scene as scene_mod

    scene = aug.scene(orbit[:2])
    for i in range(scene_mod.CACHE_ENTRIES + 5):
        scene.overlap_matrix(0.05 + 0.01 * i, 8)
        scene.keyframes(0.05 + 0.01 * i, 8, 0.1, 0.2, 0.7)
    assert len(scene._overlap_cache) == len(scene._keyframe_cache) == scene_mod.CACHE_ENTRIES
    recent = scene.overlap_matrix(0.05 + 0.01 * (scene_mod.CACHE_ENTRIES + 4), 8)
    assert scene.overlap_matrix(0.05 + 0.01 * (scene_mod.CACHE_ENTRIES + 4), 8) is recent
