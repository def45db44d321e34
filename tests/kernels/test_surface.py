"""resolve_surface, mask_disagreeing and count_per_view against their twins and the geometry."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp import kernels
from puzzles_warp.kernels import reference as ref
from puzzles_warp.samples import SampleScene, intrinsics, trajectory


def _scene_inputs(rgb, depth, K, pose):
    """Union-cloud arrays of one frame, as the pipeline builds them."""
    pts = ref.unproject(depth[None], K[None], pose[None])
    valid = depth[None] > 0
    nrm = ref.normals(pts, valid, pose[None, :3, 3])
    flat = np.flatnonzero(valid.reshape(-1))
    return {
        "points": pts.reshape(-1, 3)[flat],
        "normals": nrm.reshape(-1, 3)[flat],
        "colors": rgb.reshape(-1, 3)[flat],
        "point_frame": np.zeros(len(flat), np.int32),
        "point_pixel": flat.astype(np.int32),
        "src_pts": pts,
        "planes": ref.surface_planes(pts, depth[None], pose[None]),
        "src_depth": depth[None],
        "src_rgb": rgb[None],
        "src_K": K[None],
        "src_pose": pose[None],
    }


def _render(inp, Kv, Pv, H, W, device, radius=0):
    _, zs, _, idx = kernels.splat(inp["points"], inp["colors"], Kv, Pv, H, W, radius=radius, return_index=True, device=device)
    args = (idx, zs, inp["points"], inp["normals"], inp["point_frame"], inp["point_pixel"], inp["planes"],
            inp["src_rgb"], inp["src_K"], inp["src_pose"], Kv, Pv)
    return args, kernels.resolve_surface(*args, device=device)


def _orbit(pose, centre, angle_deg, axis=(0.0, 1.0, 0.0)):
    from puzzles_warp.camera import make_pose, rodrigues

    R = rodrigues(np.asarray(axis, float), np.radians(angle_deg))
    T = make_pose(R, centre - R @ centre)
    return (T @ pose).astype(np.float32)


@pytest.fixture(scope="module")
def small_scene():
    scene = SampleScene(0)
    H, W = 36, 48
    K = intrinsics(H, W)
    pose = trajectory(1, "orbit")[0]
    rgb, depth = scene.render(pose, K, H, W)
    return scene, rgb, depth, K, pose


def test_matches_twin_on_sample_scene(small_scene, device):
    scene, rgb, depth, K, pose = small_scene
    inp = _scene_inputs(rgb, depth, K, pose)
    centre = inp["points"].mean(0)
    Pv = np.stack([pose, _orbit(pose, centre, 25), _orbit(pose, centre, -40, (1, 0, 0))])
    Kv = np.stack([K, K * np.array([[1.6, 1, 1.6], [1, 1.6, 1.6], [1, 1, 1]], np.float32), K])
    args, (d, c, v, s) = _render(inp, Kv, Pv, 36, 48, device)
    rd, rc, rv, rs = ref.resolve_surface(*args)
    # float32 kernel vs float64 twin: a ray within ~1e-6 of a triangle edge or of the edge_rel
    # bound can be decided differently, so allow 1 % of pixels to differ in validity; where both
    # resolve, depths agree to float32 rounding of a ~3 m ray (1e-5 relative) and colours to 1
    # level (barycentric weights rounded the other way).
    assert np.mean(v != rv) < 0.01
    both = v & rv
    assert both.sum() > 0.5 * v.size
    np.testing.assert_allclose(d[both], rd[both], rtol=1e-5)
    assert np.abs(c[both].astype(int) - rc[both].astype(int)).max() <= 1
    assert np.mean(s == rs) > 0.99


def test_twin_counts_the_work_without_changing_the_result(small_scene):
    """The twin's ``stats`` count the kernel's work (benchmarks/walk_stats.py reads them) and leave
    the outputs as they are."""
    scene, rgb, depth, K, pose = small_scene
    inp = _scene_inputs(rgb, depth, K, pose)
    centre = inp["points"].mean(0)
    Pv = np.stack([_orbit(pose, centre, 25), _orbit(pose, centre, -40, (1, 0, 0))])
    Kv = np.stack([K * np.array([[1.6, 1, 1.6], [1, 1.6, 1.6], [1, 1, 1]], np.float32), K])
    args, _ = _render(inp, Kv, Pv, 36, 48, "cpu")
    stats = {}
    counted = ref.resolve_surface(*args, stats=stats)
    for a, b in zip(counted, ref.resolve_surface(*args)):
        np.testing.assert_array_equal(a, b)
    assert stats["pixels"] == 2 * 36 * 48
    assert 0 < stats["fallbacks"] < stats["walks"] <= stats["cells"]
    assert 0 <= stats["fallback_hits"] <= stats["fallbacks"]
    # Every walk tests one cell or more before it may fall back to (at most) four around a corner.
    assert stats["corner_cells"] <= 4 * stats["fallbacks"]
    assert stats["cells"] >= stats["walks"] + stats["corner_cells"]


def test_resolved_pixels_lie_on_the_source_surface(small_scene, device):
    scene, rgb, depth, K, pose = small_scene
    H, W = 72, 96
    K2 = intrinsics(H, W)
    rgb, depth = scene.render(pose, K2, H, W)
    inp = _scene_inputs(rgb, depth, K2, pose)
    centre = inp["points"].mean(0)
    Pv = np.stack([_orbit(pose, centre, a) for a in (0, 20, 45, -35)])
    Kv = np.stack([K2] * 4)
    _, (d, c, v, s) = _render(inp, Kv, Pv, H, W, device)
    # Every resolved pixel lies on a source triangle between exact surface samples: on the
    # procedural room's planes that is the surface itself, up to the chord of a 2x2 cell across
    # a box edge (cells straddling a crease stay within a few mm at this resolution).
    for i in range(4):
        X = np.asarray(ref.unproject(d[i:i + 1], Kv[i:i + 1], Pv[i:i + 1]))[0][v[i]]
        dist = scene.surface_distance(X.reshape(-1, 3))
        assert np.median(dist) < 1e-4
        assert np.quantile(dist, 0.99) < 0.01
    # ... and agrees with its source in the agreement kernel's neighbourhood mode, every pixel.
    _, _, stats = kernels.agreement(d, Kv, Pv, s, inp["src_depth"], inp["src_K"], inp["src_pose"],
                                    neighbourhood=True, device=device)
    assert np.all(stats[:, 1] == stats[:, 0])


def test_real_frame_agrees_everywhere(tum_frame, device):
    rgb = np.ascontiguousarray(tum_frame["rgb"][::4, ::4])
    depth = np.ascontiguousarray(tum_frame["depth"][::4, ::4])
    K = tum_frame["K"].copy()
    K[:2] /= 4  # every 4th pixel: pixel j of the subsampled frame is pixel 4j of the original
    pose = np.eye(4, dtype=np.float32)
    inp = _scene_inputs(rgb, depth, K, pose)
    centre = inp["points"].mean(0)
    Pv = np.stack([_orbit(pose, centre, a, ax) for a, ax in ((0, (0, 1, 0)), (30, (0, 1, 0)), (25, (1, 0, 0)))])
    Kv = np.stack([K] * 3)
    _, (d, c, v, s) = _render(inp, Kv, Pv, 120, 160, device)
    # Real Kinect depth is noisy and quantised; the triangles are the source's own samples, so
    # the agreement is still exact in neighbourhood mode (float rounding only).
    _, _, stats = kernels.agreement(d, Kv, Pv, s, inp["src_depth"], inp["src_K"], inp["src_pose"],
                                    neighbourhood=True, device=device)
    assert np.all(stats[:, 1] == stats[:, 0])
    # The source camera itself sees its own valid pixels back: almost all resolve.
    assert v[0].sum() >= 0.95 * (depth > 0).sum() - 4 * (120 + 160)


@pytest.mark.parametrize("data", ["sample", "tum"])
def test_deferred_suspects_give_the_same_pixels(small_scene, tum_frame, device, data):
    # Two launches (suspects queued, then resolved) must give exactly what one launch gives, on
    # every device: each pixel is the same pure function of the splat, whichever pass makes it.
    if data == "sample":
        _, rgb, depth, K, pose = small_scene
        H, W = 36, 48
    else:
        rgb = np.ascontiguousarray(tum_frame["rgb"][::4, ::4])
        depth = np.ascontiguousarray(tum_frame["depth"][::4, ::4])
        K = tum_frame["K"].copy()
        K[:2] /= 4
        pose = np.eye(4, dtype=np.float32)
        H, W = 120, 160
    inp = _scene_inputs(rgb, depth, K, pose)
    centre = inp["points"].mean(0)
    Pv = np.stack([_orbit(pose, centre, a, ax) for a, ax in ((10, (0, 1, 0)), (35, (0, 1, 0)), (-30, (1, 0, 0)))])
    # Magnified views: gaps between splats make many suspects.
    Kv = np.stack([K * np.array([[z, 1, z], [1, z, z], [1, 1, 1]], np.float32) for z in (1.0, 1.7, 2.5)])
    args, _ = _render(inp, Kv, Pv, H, W, device)
    assert (args[0] < 0).mean() > 0.1, "the test needs suspects"
    one = kernels.resolve_surface(*args, deferred=False, device=device)
    two = kernels.resolve_surface(*args, deferred=True, device=device)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)


def test_gap_filling_closes_magnified_surfaces_and_stops_bleed_through(device):
    # The view moves 0.5 forward, so the near plane is magnified 2x (its splats land on every
    # other pixel) while the far plane only grows 1.14x (dense splats): at radius 0 far points win
    # in the gaps between near ones.
    args, (d, c, v, s), _, _ = _near_far(device, 2.0)
    zs = args[1][0]
    near = np.zeros(zs.shape, bool)
    near[8:16, 10:22] = True  # inside the near plane's image: u' = 2u - 15.5, v' = 2v - 11.5
    assert (zs[near] > 3.0).any(), "the test needs bleed-through in the raw splat"
    np.testing.assert_allclose(d[0][near], 0.5, rtol=1e-5)
    assert np.all(c[0][near] == [255, 0, 0])


_K_SMALL = np.array([[20, 0, 15.5], [0, 20, 11.5], [0, 0, 1]], np.float32)


def _near_far_frame(near: tuple[slice, ...]):
    """A 24x32 source frame at the origin: a far plane (z = 4, blue) with near plates (z = 1,
    red) where ``near`` index; its depth and kernel inputs."""
    depth = np.full((24, 32), 4.0, np.float32)
    for box in near:
        depth[box] = 1.0
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[depth == 1.0] = (255, 0, 0)
    rgb[depth == 4.0] = (0, 0, 255)
    return depth, _scene_inputs(rgb, depth, _K_SMALL, np.eye(4, dtype=np.float32))


def _near_far(device, magnify):
    """A near plane (z = 1, red) in front of a far one (z = 4, blue), seen by a view that moves
    forward so that the near plane is magnified ``magnify`` times; splat radius 0."""
    H, W = 24, 32
    K = _K_SMALL
    _, inp = _near_far_frame([np.s_[9:15, 12:20]])
    pose = np.eye(4, dtype=np.float32)
    Pv = pose.copy()
    Pv[2, 3] = 1.0 - 1.0 / magnify
    args, out = _render(inp, K[None], Pv[None], H, W, device)
    z_near = 1.0 / magnify
    # Pixels whose rays meet the near plane well inside it (u' = m (u - cx) + cx).
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    us = (u - 15.5) / magnify + 15.5
    vs = (v - 11.5) / magnify + 11.5
    inside = (us > 12.5) & (us < 18.5) & (vs > 9.5) & (vs < 13.5)
    return args, out, inside, z_near


def test_far_splats_in_wide_gaps_are_occluded(device):
    # 3x magnification: the near plane's splats land on every third pixel, so most far points in
    # the gaps have empty or far neighbours on one side of every opposite pair; the nearest
    # neighbour's surface occludes them all the same. (Gaps of three pixels and more, beyond 3x,
    # are not closed: the neighbourhood searched is 3x3.)
    args, (d, c, v, s), inside, z_near = _near_far(device, 3.0)
    zs = args[1][0]
    assert (zs[inside] > 2.0).mean() > 0.2, "the test needs far splats in the gaps"
    assert v[0][inside].all()
    np.testing.assert_allclose(d[0][inside], z_near, rtol=1e-5)
    assert np.all(c[0][inside] == [255, 0, 0])
    ref_d, ref_c, ref_v, _ = ref.resolve_surface(*args)
    assert ref_v[0][inside].all() and np.all(ref_c[0][inside] == [255, 0, 0])
    np.testing.assert_allclose(ref_d[0][inside], z_near, rtol=1e-6)


def test_the_source_sees_its_own_concave_corner(device):
    # An L-shaped near plate (z = 1) over a far plane (z = 4), seen by the source camera itself:
    # at the L's inside corner a far pixel lies behind both neighbours of a diagonal pair, and
    # behind its nearest neighbour, yet the far plane really is visible there. The near surface's
    # triangles do not meet its ray, so it keeps its own hit: every pixel resolves at its own depth.
    depth, inp = _near_far_frame([np.s_[8:16, 10:14], np.s_[12:16, 10:22]])
    pose = np.eye(4, dtype=np.float32)
    args, (d, c, v, s) = _render(inp, _K_SMALL[None], pose[None], 24, 32, device)
    for x, y in ((14, 11), (15, 11), (14, 10)):  # the far pixels in the corner
        assert v[0][y, x] and d[0][y, x] == pytest.approx(4.0, rel=1e-5), (x, y)
        assert np.all(c[0][y, x] == [0, 0, 255])
    np.testing.assert_allclose(d[0][v[0]], depth[v[0]], rtol=1e-5)
    rd, _, rv, _ = ref.resolve_surface(*args)
    np.testing.assert_array_equal(rv, v)
    np.testing.assert_allclose(rd[0][rv[0]], depth[rv[0]], rtol=1e-5)


def test_empty_and_degenerate(device):
    K = np.eye(3, dtype=np.float32)
    eye = np.eye(4, dtype=np.float32)
    planes = np.zeros((1, 0, 0, 2, 4), np.float32)  # a 1x1 source frame has no cells
    args = (np.full((2, 1, 1), -1, np.int32), np.zeros((2, 1, 1), np.float32), np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32), planes,
            np.zeros((1, 1, 1, 3), np.uint8), K[None], eye[None], np.stack([K, K]), np.stack([eye, eye]))
    d, c, v, s = kernels.resolve_surface(*args, device=device)
    assert d.shape == (2, 1, 1) and not v.any() and np.all(s == -1) and np.all(c == 255)
    zero = (np.zeros((0, 4, 4), np.int32), np.zeros((0, 4, 4), np.float32)) + args[2:10] + (
        np.zeros((0, 3, 3), np.float32), np.zeros((0, 4, 4), np.float32))
    d, c, v, s = kernels.resolve_surface(*zero, device=device)
    assert d.shape == (0, 4, 4)
    assert kernels.surface_planes(np.zeros((1, 1, 1, 3), np.float32), np.ones((1, 1, 1), np.float32), eye[None],
                                  device=device).shape == (1, 0, 0, 2, 4)


def test_surface_planes_match_twin(small_scene, tum_frame, device):
    _, rgb, depth, K, pose = small_scene
    for d, k, p in ((depth, K, pose), (tum_frame["depth"][::8, ::8], tum_frame["K"] / np.float32(8), np.eye(4, dtype=np.float32))):
        k = k.copy()
        k[2, 2] = 1
        pts = ref.unproject(d[None], k[None], p[None])
        got = kernels.surface_planes(pts, d[None], p[None], device=device)
        want = ref.surface_planes(pts, d[None], p[None])
        # float32 normals of ~1e-2 m edges: components within 1e-5; d within 1e-5 m of ~3 m offsets
        # (a few float32 ulps). Validity can differ only at the edge_rel / min_cos bounds.
        same = (np.abs(got).sum(-1) > 0) == (np.abs(want).sum(-1) > 0)
        assert same.mean() > 0.999
        both = same & (np.abs(want).sum(-1) > 0)
        np.testing.assert_allclose(got[both], want[both], atol=2e-5)
        # Occlusion edges of the scene have no surface triangles; flat walls do.
        assert 0.5 < both.mean() < 1.0


def test_mask_and_count(device, rng):
    import warp as wp

    valid = rng.random((3, 5, 7)) < 0.6
    agree = rng.random((3, 5, 7)) < 0.7
    depth = np.where(valid, 2.0, 0.0).astype(np.float32)
    wd = wp.array(depth, dtype=wp.float32, device=device)
    wv = wp.array(valid, dtype=wp.bool, device=device)
    kernels.mask_disagreeing(agree, wd, wv, device=device)
    keep = valid & agree
    assert np.array_equal(wv.numpy(), keep)
    assert np.array_equal(wd.numpy() > 0, keep)
    np.testing.assert_array_equal(kernels.count_per_view(keep, device=device), keep.sum(axis=(1, 2)))
    np.testing.assert_array_equal(kernels.count_per_view(np.zeros((0, 2, 2), bool), device=device), np.zeros(0))


def test_count_index_maps(device):
    source = np.array([[[-1, 0, 2], [1, -1, -1]], [[-1, -1, -1], [-1, -1, 5]]], np.int32)
    np.testing.assert_array_equal(kernels.count_per_view(source, device=device), [3, 1])


def _roll(angle_deg, H, W, zoom=1.0, tilt=0.0):
    """Homography of a roll (and zoom, tilt) about the image centre: pixel -> reference pixel."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    T = np.array([[1, 0, (W - 1) / 2], [0, 1, (H - 1) / 2], [0, 0, 1]])
    R = np.array([[c * zoom, -s * zoom, 0], [s * zoom, c * zoom, 0], [tilt, 0, 1]])
    return T @ R @ np.linalg.inv(T)


def test_count_within_matches_its_twin(device, rng, tum_frame):
    import warp as wp

    H, W = 48, 64
    index = np.where(rng.random((5, H, W)) < 0.7, rng.integers(0, 1000, (5, H, W)), -1).astype(np.int32)
    to_ref = np.stack([np.eye(3), _roll(20, H, W), _roll(-35, H, W, 0.8), _roll(5, H, W, 1.1, 1e-3),
                       np.full((3, 3), np.nan)])
    want = ref.count_within(index, to_ref)
    got = kernels.count_within(index, to_ref, device=device)
    # Float64 on both sides; a pixel whose reference position lies within rounding of a border may
    # still count differently (fused multiply-adds on one side), so allow those pixels only.
    y, x = np.mgrid[0:H, 0:W]
    h = to_ref[:4] @ np.stack([x.ravel(), y.ravel(), np.ones(H * W)])
    with np.errstate(all="ignore"):
        px, py = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
    near = ((np.abs(px + 0.5) < 1e-9) | (np.abs(px - W + 0.5) < 1e-9) | (np.abs(py + 0.5) < 1e-9)
            | (np.abs(py - H + 0.5) < 1e-9)).sum(axis=1)
    assert (np.abs(got[:4] - want[:4]) <= near[:, None]).all()
    np.testing.assert_array_equal(got[:, 2], (index >= 0).sum(axis=(1, 2)))
    assert got[0, 1] == H * W and got[0, 0] == got[0, 2]  # identity: the whole view
    assert 0 < got[2, 1] < H * W  # the roll moves corners out
    np.testing.assert_array_equal(got[4, :2], [0, 0])  # a non-finite homography counts nothing inside
    # Real: the Kinect frame's valid mask as the map, rolled 25 degrees.
    valid = np.where(tum_frame["depth"] > 0, 0, -1).astype(np.int32)[None]
    Hr, Wr = valid.shape[1:]
    M = _roll(25, Hr, Wr, 0.9)[None]
    got = kernels.count_within(wp.array(valid, dtype=wp.int32, device=device), M, device=device).numpy()
    want = ref.count_within(valid, M)
    assert np.abs(got - want).max() <= 2 and got[0, 1] < Hr * Wr
    assert kernels.count_within(np.zeros((0, 4, 4), np.int32), np.zeros((0, 3, 3)), device=device).shape == (0, 3)
    assert ref.count_within(np.zeros((0, 4, 4), np.int32), np.zeros((0, 3, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match="to_ref"):
        kernels.count_within(index, to_ref[:3], device=device)


def test_scatter_views(device, rng):
    import warp as wp

    for dtype, make in ((wp.float32, lambda s: rng.random(s).astype(np.float32)), (wp.bool, lambda s: rng.random(s) < 0.5),
                        (wp.vec3ub, lambda s: rng.integers(0, 256, s + (3,), dtype=np.uint8))):
        src = make((3, 4, 5))
        dst = np.zeros_like(make((6, 4, 5)))
        wsrc = wp.array(src, dtype=dtype, device=device)
        wdst = wp.array(dst, dtype=dtype, device=device)
        # Host slots take the vectorised copy on the CPU, device slots always the kernel.
        for slots in (np.array([4, 0, 2], np.int32), wp.array([4, 0, 2], dtype=wp.int32, device=device)):
            wdst = wp.array(dst, dtype=dtype, device=device)
            kernels.scatter_views(wsrc, slots, wdst)
            out = wdst.numpy()
            np.testing.assert_array_equal(out[[4, 0, 2]], src)
            np.testing.assert_array_equal(out[[1, 3, 5]], dst[[1, 3, 5]])
    with pytest.raises(ValueError, match="distinct"):
        kernels.scatter_views(wsrc, np.array([1, 1, 2], np.int32), wdst)


def test_scatter_images_equals_three_scatters(device, rng):
    import warp as wp

    n, V, H, W = 3, 6, 4, 5
    rgb = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    depth = rng.random((n, H, W)).astype(np.float32)
    valid = rng.random((n, H, W)) < 0.5
    srcs = [wp.array(rgb, dtype=wp.vec3ub, device=device), wp.array(depth, dtype=wp.float32, device=device),
            wp.array(valid, dtype=wp.bool, device=device)]

    def blank():
        return {"rgb": wp.zeros((V, H, W), dtype=wp.vec3ub, device=device),
                "depth": wp.full((V, H, W), -1.0, dtype=wp.float32, device=device),
                "valid": wp.zeros((V, H, W), dtype=wp.bool, device=device)}

    # Host slots (the CPU's vectorised copies) and device slots (the kernel), against scatter_views.
    for slots in (np.array([4, 0, 2], np.int32), wp.array([4, 0, 2], dtype=wp.int32, device=device)):
        got, want = blank(), blank()
        kernels.scatter_images(*srcs, slots, got)
        for src, k in zip(srcs, ("rgb", "depth", "valid")):
            kernels.scatter_views(src, slots, want[k])
            np.testing.assert_array_equal(got[k].numpy(), want[k].numpy())
        np.testing.assert_array_equal(got["rgb"].numpy()[[4, 0, 2]], rgb)
        assert (got["depth"].numpy()[[1, 3, 5]] == -1).all()
    # Device slots out of range write nothing; host ones are refused; so are mismatched arrays.
    got = blank()
    kernels.scatter_images(*srcs, wp.array([1, 9, -2], dtype=wp.int32, device=device), got)
    assert (got["depth"].numpy()[[0, 2, 3, 4, 5]] == -1).all() and (got["depth"].numpy()[1] == depth[0]).all()
    with pytest.raises(ValueError, match="distinct"):
        kernels.scatter_images(*srcs, np.array([1, 1, 2]), blank())
    with pytest.raises(ValueError, match="depth"):
        kernels.scatter_images(srcs[0], srcs[2], srcs[2], np.array([0, 1, 2]), blank())
    with pytest.raises(ValueError, match="share one"):
        kernels.scatter_images(srcs[0], srcs[1][:2], srcs[2], np.array([0, 1, 2]), blank())
    with pytest.raises(ValueError, match="do not fit"):
        small = {k: wp.zeros((V, H, W - 1), dtype=a.dtype, device=device) for k, a in blank().items()}
        kernels.scatter_images(*srcs, np.array([0, 1, 2]), small)
    empty = [wp.zeros((0, H, W), dtype=a.dtype, device=device) for a in srcs]
    kernels.scatter_images(*empty, np.zeros(0, np.int32), blank())  # (nothing to do)


def test_out_of_range_indices_are_refused_or_guarded(small_scene, device):
    """NumPy indices out of range are a ValueError; Warp ones (not checked on the host) are no hit,
    never a read outside the arrays (found by running the kernels under Warp's bounds checks)."""
    import warp as wp

    scene, rgb, depth, K, pose = small_scene
    inp = _scene_inputs(rgb, depth, K, pose)
    args, (d0, c0, v0, s0) = _render(inp, K[None], pose[None], 36, 48, device)
    P, npix = len(inp["points"]), 36 * 48
    names = ("index", "point_frame", "point_pixel")
    for pos, name, bad in ((0, "index", P), (0, "index", -2), (4, "point_frame", 1), (4, "point_frame", -1),
                           (5, "point_pixel", npix), (5, "point_pixel", -1)):
        a = list(args)
        arr = np.array(a[pos], copy=True)
        arr.flat[arr.size // 2] = bad
        a[pos] = arr
        with pytest.raises(ValueError, match=names[(0, 4, 5).index(pos)]):
            kernels.resolve_surface(*a, device=device)
        # The same as Warp arrays: the kernel guards them.
        a[pos] = wp.array(arr, dtype=wp.int32, device=device)
        d, c, v, s = (np.asarray(x.numpy()) for x in kernels.resolve_surface(*a, device=device))
        assert np.isfinite(d).all() and set(np.unique(s)) <= {-1, 0}
        if name == "index":
            # That pixel's point does not exist: it is empty, the rest as before (its
            # neighbours may have used it as their nearest splat).
            y, x = divmod(arr.size // 2, 48)
            assert not v[0, y, x] and s[0, y, x] == -1
            assert (v != v0).sum() <= 9
    from puzzles_warp.kernels.surface import MAX_FILL_RADIUS

    for r in (-1, MAX_FILL_RADIUS + 1, 2.5, True):
        with pytest.raises(ValueError, match="fill_radius"):
            kernels.resolve_surface(*args, fill_radius=r, device=device)


def test_scatter_views_ignores_device_slots_out_of_range(device):
    import warp as wp

    src = wp.array(np.ones((3, 2, 2), np.float32), dtype=wp.float32, device=device)
    dst = wp.zeros((4, 2, 2), dtype=wp.float32, device=device)
    kernels.scatter_views(src, wp.array([1, 7, -3], dtype=wp.int32, device=device), dst)
    out = dst.numpy()
    assert out[1].all() and not out[[0, 2, 3]].any()
