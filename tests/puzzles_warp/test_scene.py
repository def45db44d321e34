"""The scene's own frame (puzzles_warp.scene.Scene.origin): far from the world origin, clips keep the
precision they have near it, and poses come back in the world exactly."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, Frame
from puzzles_warp.samples import sample_frames
from puzzles_warp.scene import ORIGIN_GRID, Scene

# Rotated and dollied views: the rendered (splat + surface) path, where float32 world coordinates
# lost their precision far from the origin.
PARAMS = ClipParams(num_views=6, resolution=(64, 64), rotation_prob=1.0, fixed_intrinsics_prob=0.5)


def _moved(frames, offset):
    out = []
    for f in frames:
        pose = f.pose.astype(np.float64)
        pose[:3, 3] += offset
        out.append(Frame(rgb=f.rgb, depth=f.depth, K=f.K, camera_pose=pose.astype(np.float32)))
    return out


@pytest.fixture(scope="module")
def frames():
    return sample_frames(3, 96, 128)


def test_near_scenes_keep_the_world_frame_and_far_ones_round_trip_exactly(frames):
    assert np.array_equal(Scene(frames, "cpu").origin, np.zeros(3))  # bit-identical to the world frame
    far = _moved(frames, np.array([1.0e5, -2.0e4, 3.3e3]))
    sc = Scene(far, "cpu")
    assert np.all(sc.origin % ORIGIN_GRID == 0) and np.all(np.abs(sc.origin - [1.0e5, -2.0e4, 3.3e3]) <= ORIGIN_GRID)
    assert np.abs(sc.pose[:, :3, 3]).max() < ORIGIN_GRID + 10  # the scene's frame is near its cameras
    np.testing.assert_array_equal(sc.to_world(sc.pose), np.stack([f.pose for f in far]))


@pytest.mark.parametrize("offset", [1.0e4, 1.0e5, 9.0e5])
def test_far_scenes_render_as_well_as_near_ones(frames, offset):
    aug = Augmentor("cpu")
    move = np.array([offset, -0.3 * offset, 0.1 * offset])
    for group in ([frames[0]], frames):  # Image-to-Clips and Clips-to-Clips
        near = aug.augment(group, PARAMS, seed=3)
        far = aug.augment(_moved(group, move), PARAMS, seed=3)
        assert any(v.meta["render"] == "splat" for v in near.views)
        for a, b in zip(near.views, far.views):
            assert a.meta["render"] == b.meta["render"] and a.meta["rotation_status"] == b.meta["rotation_status"]
            # The same views: the frames' float32 poses moved by the offset are the inputs' own
            # rounding (0.06 m at 1e6), so compare what the clip sees, not bits.
            np.testing.assert_allclose(b.camera_pose[:3, 3] - move, a.camera_pose[:3, 3], rtol=0, atol=0.07)
            np.testing.assert_allclose(b.camera_pose[:3, :3], a.camera_pose[:3, :3], atol=1e-5)
            # As many pixels as near the origin, and none masked for disagreeing with the source
            # (15 % of the rendered pixels were at 1e5 when the kernels worked in world coordinates).
            assert abs(int(b.valid.sum()) - int(a.valid.sum())) <= 0.01 * a.valid.size
            assert b.meta["agreement"]["masked_pixels"] <= a.meta["agreement"]["masked_pixels"] + 0.002 * a.valid.size
            if b.meta["rotation"] is not None:
                np.testing.assert_allclose(np.array(b.meta["rotation"]["centroid"]) - move,
                                           a.meta["rotation"]["centroid"], atol=0.07)


def test_image_to_clips_of_far_apart_frames_do_not_depend_on_their_batch(frames):
    # Unrelated frames of one Image-to-Clips batch each keep the origin they have alone: with one
    # origin for the batch, a frame 100 m from another rendered other pixels (157 here).
    aug = Augmentor("cpu")
    group = [_moved([frames[0]], np.array(t))[0] for t in ([10.0, 0, 0], [1000.0, 0, 0], [-3.0e4, 0, 50.0])]
    sc = Scene(group, "cpu", own_origins=True)
    assert sc.origin is None and len({tuple(o) for o in sc.frame_origin}) == 3
    np.testing.assert_array_equal(sc.to_world(sc.pose, np.arange(3)), np.stack([f.pose for f in group]))
    with pytest.raises(ValueError, match="own origins"):
        sc.to_world(sc.pose)
    together = aug.image_to_clips(group, PARAMS, seeds=[4, 5, 6])
    for f, seed, clip in zip(group, (4, 5, 6), together):
        alone = aug.image_to_clip(f, PARAMS, seed=seed)
        for a, b in zip(alone.views, clip.views):
            for name in ("rgb", "depth", "valid", "K", "camera_pose"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            assert a.meta == b.meta
