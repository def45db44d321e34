"""Image-to-Clips end to end: every view consistent with its source, on every code path.

The consistency check here is independent of the agreement kernel: it re-derives each valid
pixel's world point in float64 NumPy and looks it up in the source frame (DESIGN.md section 1).
"""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp import Augmentor, ClipParams, Frame
from puzzles_warp.camera import invert_pose
from puzzles_warp.samples import SampleScene, intrinsics, sample_frames, trajectory

# Exact views (crops, homographies): float32 storage of depth, K and pose limits the agreement to
# ~1e-6 relative; DESIGN asks for 1e-4.
EXACT_RTOL = 1e-4
# Pixel-border ties: the view's resampler and this check reach the source position by different
# float paths; within this band either neighbour may be the nearest pixel.
TIE_PX = 4e-3


def source_lookup(view, frame):
    """Per valid pixel of ``view``: position ``p`` and depth ``z`` in ``frame`` (float64)."""
    H, W = view.depth.shape
    v, u = np.nonzero(view.valid)
    d = view.depth[v, u].astype(np.float64)
    K = view.K.astype(np.float64)
    Xc = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    T = view.camera_pose.astype(np.float64)
    Xw = Xc @ T[:3, :3].T + T[:3, 3]
    Ts = invert_pose(frame.pose.astype(np.float64))
    Xs = Xw @ Ts[:3, :3].T + Ts[:3, 3]
    zs = Xs[:, 2]
    Ks = frame.K.astype(np.float64)
    with np.errstate(all="ignore"):
        px = Ks[0, 0] * Xs[:, 0] / zs + Ks[0, 2]
        py = Ks[1, 1] * Xs[:, 1] / zs + Ks[1, 2]
    return (v, u), np.stack([px, py], -1), zs, Xw


def check_view(view, frames, *, colour=True):
    """Assert DESIGN.md section 1 for one view; return the fraction of agreeing valid pixels."""
    assert view.rgb.dtype == np.uint8 and view.depth.dtype == np.float32 and view.valid.dtype == bool
    assert np.all(np.isfinite(view.depth)) and np.array_equal(view.valid, view.depth > 0)
    assert view.K.dtype == np.float32 and view.camera_pose.dtype == np.float32
    R = view.camera_pose[:3, :3].astype(np.float64)
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-5 and np.linalg.det(R) > 0
    n = int(view.valid.sum())
    if n == 0:
        return 1.0
    exact = view.meta["render"] == "homography"
    # Colour is compared with the source's bilinear colour, which a downscaled view (averaging
    # taps x taps samples per pixel) legitimately departs from on fine texture: check it where the
    # view samples the source at about its own resolution or finer.
    colour = colour and view.K[0, 0] >= 0.75 * frames[view.meta["source_frame"]].K[0, 0]
    sources = [frames[view.meta["source_frame"]]] if exact or len(frames) == 1 else frames
    ok = np.zeros(n, bool)
    col_err = np.full(n, np.inf)
    for f in sources:
        (vv, uu), p, zs, _ = source_lookup(view, f)
        Hs, Ws = f.depth.shape
        inside = (zs > 0) & (p[:, 0] >= -0.5) & (p[:, 0] < Ws - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] < Hs - 0.5)
        px = np.where(inside, p[:, 0], 0)
        py = np.where(inside, p[:, 1], 0)
        if exact:
            good = np.zeros(n, bool)
            for dx in (-TIE_PX, 0.0, TIE_PX):
                for dy in (-TIE_PX, 0.0, TIE_PX):
                    qx = np.clip(np.floor(px + dx + 0.5), 0, Ws - 1).astype(int)
                    qy = np.clip(np.floor(py + dy + 0.5), 0, Hs - 1).astype(int)
                    D = f.depth[qy, qx].astype(np.float64)
                    good |= (D > 0) & (np.abs(zs - D) <= EXACT_RTOL * D)
        else:
            x0 = np.floor(px).astype(int)
            y0 = np.floor(py).astype(int)
            lo = np.full(n, np.inf)
            hi = np.full(n, -np.inf)
            for ox in (0, 1):
                for oy in (0, 1):
                    xi, yi = x0 + ox, y0 + oy
                    inb = (xi >= 0) & (xi < Ws) & (yi >= 0) & (yi < Hs)
                    D = f.depth[np.clip(yi, 0, Hs - 1), np.clip(xi, 0, Ws - 1)].astype(np.float64)
                    use = inb & (D > 0)
                    lo = np.where(use, np.minimum(lo, D), lo)
                    hi = np.where(use, np.maximum(hi, D), hi)
            good = (zs >= lo * (1 - EXACT_RTOL)) & (zs <= hi * (1 + EXACT_RTOL))
        good &= inside
        ok |= good
        if colour:
            # Colour "up to resampling": compare with the source's bilinear colour at p.
            x0 = np.clip(np.floor(px), 0, Ws - 2).astype(int) if Ws > 1 else np.zeros(n, int)
            y0 = np.clip(np.floor(py), 0, Hs - 2).astype(int) if Hs > 1 else np.zeros(n, int)
            ax = np.clip(px - x0, 0, 1)[:, None] if Ws > 1 else np.zeros((n, 1))
            ay = np.clip(py - y0, 0, 1)[:, None] if Hs > 1 else np.zeros((n, 1))
            img = f.rgb.astype(np.float64)
            x1 = np.minimum(x0 + 1, Ws - 1)
            y1 = np.minimum(y0 + 1, Hs - 1)
            bil = (img[y0, x0] * (1 - ax) * (1 - ay) + img[y0, x1] * ax * (1 - ay)
                   + img[y1, x0] * (1 - ax) * ay + img[y1, x1] * ax * ay)
            e = np.abs(view.rgb[vv, uu].astype(np.float64) - bil).mean(axis=1)
            col_err = np.where(good, np.minimum(col_err, e), col_err)
    frac = ok.mean()
    assert frac == 1.0, f"view {view.meta['index']} ({view.meta['render']}): {1 - frac:.2%} of valid pixels disagree"
    if colour:
        # Bilinear vs barycentric or supersampled (downscaled views average taps x taps samples)
        # colour differ on the procedural textures' fine detail; a wrong source pixel would be off
        # by tens of levels, the median pixel of a right one is within a few.
        assert np.median(col_err) < 8.0, f"view {view.meta['index']}: median colour error {np.median(col_err):.1f}"
    a = view.meta["agreement"]
    assert a["valid_pixels"] == n and a["agree_fraction"] == 1.0
    return frac


def all_views_consistent(clip, frames):
    for v in clip.views:
        check_view(v, frames)


@pytest.fixture(scope="module")
def aug():
    return Augmentor("cpu")


@pytest.fixture(scope="module")
def room():
    return sample_frames(1, 120, 160, seed=0)[0]


@pytest.fixture(scope="module")
def scene0():
    return SampleScene(0)


MODES = {
    "varying": dict(fixed_intrinsics_prob=0.0, rotation_prob=0.0),
    "fixed": dict(fixed_intrinsics_prob=1.0, rotation_prob=0.0),
    "rotated": dict(fixed_intrinsics_prob=0.5, rotation_prob=1.0),
}


@pytest.mark.parametrize("mode", sorted(MODES))
@pytest.mark.parametrize("resolution", [(48, 48), (40, 64)])
def test_consistency_sample_scene(aug, room, mode, resolution):
    params = ClipParams(num_views=6, resolution=resolution, max_hole_fraction=1.0, **MODES[mode])
    clips = aug.image_to_clips([room], params, list(range(8)))
    renders = set()
    for clip in clips:
        assert len(clip.views) == 6
        for v in clip.views:
            assert v.rgb.shape == resolution + (3,)
            check_view(v, [room])
            renders.add(v.meta["render"])
        if mode == "rotated":
            assert any(v.meta["rotation"] for v in clip.views[1:]) or all(
                v.meta["rotation_status"] in ("no_valid_candidate", "too_many_holes") for v in clip.views[1:]
            )
    if mode == "varying":
        assert renders == {"homography"}
    if mode == "rotated":
        assert "splat" in renders


@pytest.mark.parametrize("mode", sorted(MODES))
def test_surface_fidelity(aug, scene0, mode):
    # Every valid world point of every view lies on the room's surfaces within 1 cm. At the
    # demo's 640x480 source the nearest-pixel depth of crops is off the surface by at most half a
    # source pixel's depth step (~5 mm on the most slanted walls) and rendered views lie on the
    # source's triangles (chords of at most a pixel across creases).
    frame = sample_frames(1, 480, 640, seed=0)[0]
    params = ClipParams(num_views=6, resolution=(48, 48), max_hole_fraction=1.0, **MODES[mode])
    for clip in aug.image_to_clips([frame], params, [0, 1, 2]):
        for v in clip.views:
            X = v.pts3d[v.valid]
            if len(X):
                assert scene0.surface_distance(X).max() < 0.01, v.meta["render"]


def test_consistency_real_frame(aug, tum_frame):
    frame = Frame(rgb=tum_frame["rgb"], depth=tum_frame["depth"], K=tum_frame["K"])
    params = ClipParams(num_views=8, resolution=(96, 128), rotation_prob=0.7)
    clips = aug.image_to_clips([frame], params, [0, 1, 2])
    seen = {"homography": 0, "splat": 0, "rotated": 0}
    for clip in clips:
        for v in clip.views:
            check_view(v, [frame])
            seen[v.meta["render"]] += 1
            seen["rotated"] += bool(v.meta["rotation"])
    assert all(seen.values()), seen


def test_every_view_has_metadata(aug, room):
    clip = aug.image_to_clip(room, ClipParams(num_views=5, resolution=(32, 32)), seed=4)
    assert clip.meta["seed"] == 4 and clip.meta["params"]["num_views"] == 5 and "version" in clip.meta
    keys = {"source_frame", "box", "calibration", "rotation", "rotation_status", "front_cov", "img_cov",
            "hole_fraction", "agreement", "render", "iou", "augment_2d"}
    for i, v in enumerate(clip.views):
        assert keys <= set(v.meta)
        assert v.meta["index"] == i
    assert clip.views[0].meta["rotation_status"] == "first_view" and clip.views[0].meta["rotation"] is None


def test_determinism_and_batch_independence(aug, room):
    params = ClipParams(num_views=5, resolution=(40, 40), rotation_prob=0.8)
    a = aug.image_to_clip(room, params, seed=11)
    b = aug.image_to_clip(room, params, seed=11)
    batch = aug.image_to_clips([room, room, room], params, [3, 11, 5])
    other = aug.image_to_clip(room, params, seed=12)
    for x, y, z in zip(a.views, b.views, batch[1].views):
        for name in ("rgb", "depth", "K", "camera_pose"):
            assert np.array_equal(getattr(x, name), getattr(y, name))
            assert np.array_equal(getattr(x, name), getattr(z, name))
        assert x.meta == y.meta == z.meta
    assert any(not np.array_equal(x.rgb, y.rgb) for x, y in zip(a.views, other.views))


def test_edge_cases(aug, room):
    # num_views = 1, output larger than the source, tiny frames, mostly and wholly invalid depth.
    one = aug.image_to_clip(room, ClipParams(num_views=1, resolution=(16, 16)), seed=0)
    assert len(one.views) == 1
    big = aug.image_to_clip(room, ClipParams(num_views=3, resolution=(200, 240)), seed=1)
    all_views_consistent(big, [room])
    tiny = sample_frames(1, 4, 5)[0]
    clip = aug.image_to_clip(tiny, ClipParams(num_views=4, resolution=(8, 8)), seed=2)
    all_views_consistent(clip, [tiny])
    depth = room.depth.copy()
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.95] = 0
    sparse = Frame(rgb=room.rgb, depth=depth, K=room.K)
    clip = aug.image_to_clip(sparse, ClipParams(num_views=6, resolution=(32, 32), rotation_prob=1.0), seed=3)
    assert len(clip.views) == 6
    all_views_consistent(clip, [sparse])
    empty = Frame(rgb=room.rgb, depth=np.zeros_like(room.depth), K=room.K)
    clip = aug.image_to_clip(empty, ClipParams(num_views=4, resolution=(32, 32), rotation_prob=1.0), seed=4)
    assert len(clip.views) == 4
    for v in clip.views:
        assert not v.valid.any() and v.meta["calibration"] == "varying" and v.meta["rotation"] is None


def test_rotated_views_drop_rotation_when_holes_exceed(aug, room):
    params = ClipParams(num_views=6, resolution=(32, 32), rotation_prob=1.0, min_front_cov=0.0, min_img_cov=0.0,
                        max_hole_fraction=0.0, fixed_intrinsics_prob=0.0, affine_prob=0.0)
    clip = aug.image_to_clip(room, params, seed=5)
    for v in clip.views[1:]:
        assert v.meta["rotation"] is None
        assert v.meta["rotation_status"] in ("too_many_holes", "no_valid_candidate", "too_few_points")
    assert any(v.meta["rotation_status"] == "too_many_holes" for v in clip.views[1:])
    all_views_consistent(clip, [room])


def test_posed_source_frame(aug):
    frames = sample_frames(3, 60, 80, kind="orbit")
    params = ClipParams(num_views=4, resolution=(32, 40), rotation_prob=0.8)
    for f in frames:
        all_views_consistent(aug.image_to_clip(f, params, seed=7), [f])
