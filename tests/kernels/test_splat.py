"""splat: Warp kernel vs NumPy twin (bit-exact), real-frame round trip, z-buffer rules, edge cases.

Why bit-exactness is expected: the kernel module is compiled without FMA contraction
(``fuse_fp=False``) and evaluates the projection in the same float32 operations and order as the
twin, each IEEE round-to-nearest (no fast math, so division and floor are exact-rounded on CPU and
CUDA). Both then reduce the same 64-bit keys with a minimum, which is order independent. So the
same pixels, the same winners and the same float32 depths come out, and every comparison with the
twin below is exact equality (depth compared as bit patterns).
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from puzzles_warp.kernels.splat import splat, splat_reference


def look_at(eye, target) -> np.ndarray:
    """Camera-to-world pose (OpenCV axes) at ``eye`` with its z axis towards ``target``."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T.astype(np.float32)


def rotation(axis, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def intrinsics(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


def unproject_np(depth: np.ndarray, K: np.ndarray, pose: np.ndarray):
    """World points of the valid pixels (row-major order) and the valid mask, in float64 -> float32."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    ok = (depth > 0) & np.isfinite(depth)
    z = depth[ok].astype(np.float64)
    x = (u[ok] - float(K[0, 2])) / float(K[0, 0]) * z
    y = (v[ok] - float(K[1, 2])) / float(K[1, 1]) * z
    cam = np.stack([x, y, z], axis=1)
    world = cam @ pose[:3, :3].astype(np.float64).T + pose[:3, 3].astype(np.float64)
    return world.astype(np.float32), ok


def assert_same(got, ref):
    """Exact equality of every output; float arrays compared bit for bit."""
    assert len(got) == len(ref)
    for g, r in zip(got, ref):
        assert g.shape == r.shape and g.dtype == r.dtype
        if g.dtype == np.float32:
            np.testing.assert_array_equal(g.view(np.uint32), r.view(np.uint32))
        else:
            np.testing.assert_array_equal(g, r)


def random_scene(rng, P=4000):
    """Points around (0, 0, 2) (some behind the origin camera, some far outside its image), with
    non-finite points and exact duplicates (depth ties), and matching random colours."""
    pts = rng.normal(loc=(0.0, 0.0, 2.0), scale=1.5, size=(P, 3)).astype(np.float32)
    pts[rng.choice(P, 6, replace=False)] = [
        [np.nan, 0, 1],
        [0, np.inf, 1],
        [0, 0, np.nan],
        [0, 0, -np.inf],
        [1e30, 0, 1],
        [0, 0, 0],
    ]
    dup = rng.choice(P, 200, replace=False)
    pts[dup[100:]] = pts[dup[:100]]
    colors = rng.integers(0, 256, size=(P, 3), dtype=np.uint8)
    return pts, colors


def random_cameras(rng, V, H, W):
    K = np.stack(
        [intrinsics(*(rng.uniform(0.6, 1.5) * np.array([W, W])), W / 2 - 0.5, H / 2 - 0.5) for _ in range(V)]
    )
    poses = [np.eye(4, dtype=np.float32)]  # at the origin: part of the cloud is behind it
    for _ in range(V - 1):
        eye = rng.normal(size=3) * 3.0 + [0, 0, 2]
        poses.append(look_at(eye, rng.normal(size=3) * 0.3 + [0, 0, 2]))
    return K, np.stack(poses)


def test_matches_reference_random(device, rng):
    P, V, H, W = 4000, 6, 36, 48
    pts, colors = random_scene(rng, P)
    K, T = random_cameras(rng, V, H, W)
    radius = np.array([0, 1, 2, 0, 3, 1])
    ranges = np.array([[0, P], [0, 2500], [1000, 4000], [3999, 4000], [0, 0], [200, 3900]])
    got = splat(
        pts,
        colors,
        K,
        T,
        H,
        W,
        radius,
        point_ranges=ranges,
        background=(1, 2, 3),
        return_index=True,
        device=device,
    )
    ref = splat_reference(
        pts, colors, K, T, H, W, radius, point_ranges=ranges, background=(1, 2, 3), return_index=True
    )
    assert_same(got, ref)
    rgb, depth, valid, index = got
    assert 0.05 < valid.mean() < 0.95  # the case exercises both hits and holes
    assert np.all(np.isfinite(depth)) and np.all(depth[valid] > 0) and np.all(depth[~valid] == 0)
    assert np.all(rgb[~valid] == (1, 2, 3)) and np.all(index[~valid] == -1)
    np.testing.assert_array_equal(rgb[valid], colors[index[valid]])
    # Index 3999 is the only point of view 3; view 4 has none.
    assert set(np.unique(index[3])) <= {-1, 3999} and not valid[4].any()

    # Scalar radius, all points for every view.
    got = splat(pts, colors, K, T, H, W, 1, device=device)
    assert_same(got, splat_reference(pts, colors, K, T, H, W, 1))


def test_repeated_runs_bit_identical(device, rng):
    # Many points fighting over few pixels, with quantised depths so that ties are frequent: the
    # case where a thread-order dependence would show.
    P, V, H, W = 20000, 3, 6, 8
    pts = rng.uniform((-1, -1, 1), (1, 1, 3), size=(P, 3)).astype(np.float32)
    pts[:, 2] = np.round(pts[:, 2] * 4) / 4
    colors = rng.integers(0, 256, size=(P, 3), dtype=np.uint8)
    K = np.stack([intrinsics(4, 3, W / 2 - 0.5, H / 2 - 0.5)] * V)
    T = np.stack(
        [np.eye(4, dtype=np.float32), look_at([0.2, 0, -0.5], [0, 0, 2]), look_at([-0.3, 0.1, 0], [0, 0, 2])]
    )
    runs = [splat(pts, colors, K, T, H, W, 1, return_index=True, device=device) for _ in range(3)]
    for run in runs[1:]:
        assert_same(run, runs[0])
    assert_same(runs[0], splat_reference(pts, colors, K, T, H, W, 1, return_index=True))


def test_real_frame_vs_reference(device, tum_frame):
    depth, K, rgb = tum_frame["depth"], tum_frame["K"], tum_frame["rgb"]
    H, W = depth.shape
    pts, ok = unproject_np(depth, K, np.eye(4, dtype=np.float32))
    colors = rgb[ok]
    centroid = pts.astype(np.float64).mean(axis=0)
    poses = [np.eye(4)]
    for axis, deg in (([0, 1, 0], 20.0), ([1, 0.3, 0], -15.0)):  # rotations about the centroid
        T = np.eye(4)
        T[:3, :3] = rotation(axis, deg)
        T[:3, 3] = centroid - T[:3, :3] @ centroid
        poses.append(T)
    mid = np.eye(4)  # in the middle of the scene: part of the cloud is behind it, part off-image
    mid[:3, 3] = centroid
    poses.append(mid)
    away = np.eye(4)  # turned around: every point is behind it
    away[:3, :3] = rotation([0, 1, 0], 180.0)
    poses.append(away)
    T = np.stack(poses).astype(np.float32)
    Ks = np.stack([K] * len(poses))
    radius = np.array([0, 1, 0, 2, 0])
    got = splat(pts, colors, Ks, T, H, W, radius, return_index=True, device=device)
    assert_same(got, splat_reference(pts, colors, Ks, T, H, W, radius, return_index=True))
    valid = got[2]
    assert valid[0].sum() == ok.sum() and not valid[4].any()
    assert 0.3 < valid[1].mean() < 1.0 and 0.05 < valid[3].mean() < 0.95


@pytest.mark.parametrize("moved", [False, True])
def test_round_trip_pin(device, tum_frame, moved):
    """Each valid pixel's own point, splatted back into its own camera, lands on that pixel with
    that pixel's depth and colour; invalid pixels stay empty."""
    depth, K, rgb = tum_frame["depth"], tum_frame["K"], tum_frame["rgb"]
    H, W = depth.shape
    pose = np.eye(4)
    if moved:
        pose[:3, :3] = rotation([0.3, -1.0, 0.2], 35.0)
        pose[:3, 3] = [0.7, -1.2, 2.5]
    pose = pose.astype(np.float32)
    pts, ok = unproject_np(depth, K, pose)
    out_rgb, out_depth, valid, index = splat(
        pts, rgb[ok], K[None], pose[None], H, W, return_index=True, device=device
    )
    np.testing.assert_array_equal(valid[0], ok)
    np.testing.assert_array_equal(index[0][ok], np.arange(ok.sum()))
    np.testing.assert_array_equal(out_rgb[0][ok], rgb[ok])
    assert np.all(out_rgb[0][~ok] == 255) and np.all(out_depth[0][~ok] == 0)
    if moved:
        # World points went through float32 (|p| up to ~7 m): the camera z comes back within a few
        # float32 ulps of the coordinates' magnitude, far below 1e-5 relative at depths >= 0.4 m.
        np.testing.assert_allclose(out_depth[0][ok], depth[ok], rtol=1e-5, atol=0)
    else:
        # Identity pose: z goes through 1 * z + 0 * x + 0 * y, which is exact.
        np.testing.assert_array_equal(out_depth[0][ok], depth[ok])


def test_radius_footprint(device):
    H, W = 21, 21
    K = intrinsics(10, 10, 10, 10)
    centre = np.array([[0.0, 0.0, 1.0]], dtype=np.float32)  # projects to pixel (10, 10)
    colors = np.array([[9, 8, 7]], dtype=np.uint8)
    radii = np.array([0, 1, 3, 10, 30])
    V = len(radii)
    _, _, valid = splat(
        centre,
        colors,
        np.stack([K] * V),
        np.stack([np.eye(4, dtype=np.float32)] * V),
        H,
        W,
        radii,
        device=device,
    )
    for view, r in enumerate(radii):
        expect = np.zeros((H, W), bool)
        expect[max(10 - r, 0) : 10 + r + 1, max(10 - r, 0) : 10 + r + 1] = True
        np.testing.assert_array_equal(valid[view], expect)
        assert valid[view].sum() == min(2 * r + 1, W) ** 2

    # At the corner pixel (0, 0): clipped to (r + 1)^2. One pixel off the left edge (u = -1):
    # only the columns 0..r-1 of its footprint are inside.
    for u_pix, r, count in ((0, 2, 9), (-1, 2, 2 * 5), (-1, 0, 0), (-3, 2, 0), (W + 1, 2, 5)):
        v_pix = 0 if u_pix == 0 else 10
        p = np.array([[(u_pix - 10) / 10, (v_pix - 10) / 10, 1.0]], dtype=np.float32)
        _, _, valid = splat(p, colors, K[None], np.eye(4, dtype=np.float32)[None], H, W, r, device=device)
        assert valid.sum() == count, (u_pix, r)


def test_pixel_centres_and_camera_plane(device):
    # fx = fy = 1, c = 0, z = 1: u = x exactly, so these x values sit on pixel borders.
    H, W = 4, 6
    K = intrinsics(1, 1, 0, 0)[None]
    T = np.eye(4, dtype=np.float32)[None]
    xs = np.array([-0.5, 2.49, 2.5, W - 0.5, -0.51], dtype=np.float32)
    pts = np.stack([xs, np.full(5, 1.0), np.ones(5)], axis=1).astype(np.float32)
    # Points on the camera plane (z = 0), behind it, and just in front of it at the optical axis.
    extra = np.array([[0, 1, 0], [0, 1, -1], [0, 0, 1e-30]], dtype=np.float32)
    pts = np.concatenate([pts, extra])
    colors = np.arange(len(pts) * 3, dtype=np.uint8).reshape(-1, 3)
    _, depth, valid, index = splat(pts, colors, K, T, H, W, return_index=True, device=device)
    assert index[0, 1, 0] == 0  # u = -0.5 is inside pixel 0 (pixels span [u - 0.5, u + 0.5))
    assert index[0, 1, 2] == 1 and index[0, 1, 3] == 2  # 2.49 -> 2, 2.5 -> 3
    assert index[0, 0, 0] == 7 and depth[0, 0, 0] == np.float32(1e-30)  # z > 0, however small
    assert valid.sum() == 4  # u = W - 0.5, u = -0.51, z = 0 and z < 0 are all dropped


def test_ties_lower_index_wins(device):
    H, W = 8, 8
    K = intrinsics(4, 4, 3.5, 3.5)[None]
    T = np.eye(4, dtype=np.float32)[None]

    def at(u, v, z):  # the point of depth z seen at pixel (u, v)
        return [(u - 3.5) / 4 * z, (v - 3.5) / 4 * z, z]

    pts = np.array(
        [at(2, 2, 3.0), at(2, 2, 2.0), at(2, 2, 2.0), at(2, 2, 2.0), at(5, 5, 2.0), at(6, 5, 2.0)],
        dtype=np.float32,
    )
    assert np.all(pts[1] == pts[2])
    colors = np.array(
        [[0, 0, 0], [10, 10, 10], [20, 20, 20], [30, 30, 30], [40, 40, 40], [50, 50, 50]], dtype=np.uint8
    )
    rgb, depth, _, index = splat(pts, colors, K, T, H, W, return_index=True, device=device)
    assert index[0, 2, 2] == 1 and tuple(rgb[0, 2, 2]) == (10, 10, 10) and depth[0, 2, 2] == 2.0
    # Reversed storage order: the same three points at pixel (2, 2); now the nearest ones are at
    # indices 2, 3 and 4 and the lowest of them wins.
    order = [5, 4, 3, 2, 1, 0]
    _, _, _, index_rev = splat(pts[order], colors[order], K, T, H, W, return_index=True, device=device)
    assert index_rev[0, 2, 2] == 2
    # Overlapping radius-1 footprints at equal depth: the shared columns 5, 6 go to the lower index.
    _, _, _, index_r = splat(pts[4:], colors[4:], K, T, H, W, 1, return_index=True, device=device)
    np.testing.assert_array_equal(index_r[0, 4:7, 4:8], [[0, 0, 0, 1]] * 3)


def test_point_ranges_match_separate_renders(device, rng):
    H, W = 24, 32
    a, ca = random_scene(rng, 1500)
    b, cb = random_scene(rng, 900)
    pts, colors = np.concatenate([a, b]), np.concatenate([ca, cb])
    K, T = random_cameras(rng, 4, H, W)
    ranges = np.array([[0, 1500], [1500, 2400], [700, 700], [0, 2400]])
    rgb, depth, valid, index = splat(
        pts, colors, K, T, H, W, 1, point_ranges=ranges, return_index=True, device=device
    )
    for view, (cloud, cols, offset) in enumerate(((a, ca, 0), (b, cb, 1500))):
        alone = splat(
            cloud, cols, K[view : view + 1], T[view : view + 1], H, W, 1, return_index=True, device=device
        )
        np.testing.assert_array_equal(rgb[view], alone[0][0])
        np.testing.assert_array_equal(depth[view].view(np.uint32), alone[1][0].view(np.uint32))
        np.testing.assert_array_equal(index[view], np.where(alone[3][0] >= 0, alone[3][0] + offset, -1))
    assert not valid[2].any() and np.all(rgb[2] == 255)
    full = splat(pts, colors, K[3:], T[3:], H, W, 1, return_index=True, device=device)
    np.testing.assert_array_equal(index[3], full[3][0])


def test_host_and_device_ranges_agree(device, rng):
    """On the CPU NumPy ranges go through a work list (one thread per view and point), Warp
    ranges (and every range on CUDA) through a launch as wide as the longest range: same result,
    with several ranges a view, empty and overlapping ones included, against the reference."""
    P, V, H, W = 800, 4, 12, 16
    pts, colors = random_scene(rng, P)
    K, T = random_cameras(rng, V, H, W)
    ranges = np.array([[[0, 300], [250, 400]], [[400, 400], [0, 0]], [[10, 800], [700, 800]], [[5, 6], [799, 800]]],
                      dtype=np.int32)
    ref = splat_reference(pts, colors, K, T, H, W, 1, point_ranges=ranges, return_index=True)
    host = splat(pts, colors, K, T, H, W, 1, point_ranges=ranges, return_index=True, device=device)
    dev = splat(pts, colors, K, T, H, W, 1, point_ranges=wp.array(ranges, dtype=wp.int32, device=device),
                return_index=True, device=device)
    assert_same(host, ref)
    assert_same(tuple(np.asarray(d.numpy() if hasattr(d, "numpy") else d) for d in dev), ref)


@pytest.mark.parametrize("P,V,H,W", [(0, 2, 3, 4), (5, 0, 3, 4), (5, 2, 1, 1), (5, 2, 0, 4), (5, 2, 3, 0)])
def test_empty_sizes(device, rng, P, V, H, W):
    pts = rng.uniform((-0.5, -0.5, 1), (0.5, 0.5, 2), size=(P, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(P, 3), dtype=np.uint8)
    K = np.tile(intrinsics(1, 1, (W - 1) / 2, (H - 1) / 2), (V, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
    got = splat(pts, colors, K, T, H, W, 1, return_index=True, device=device)
    assert [g.shape for g in got] == [(V, H, W, 3), (V, H, W), (V, H, W), (V, H, W)]
    assert_same(got, splat_reference(pts, colors, K, T, H, W, 1, return_index=True))
    if P and V and H == W == 1:
        assert got[2].all()  # every point is in front, radius 1 covers the single pixel


def test_warp_inputs_give_warp_outputs(device, rng):
    P, V, H, W = 500, 3, 10, 12
    pts, colors = random_scene(rng, P)
    K, T = random_cameras(rng, V, H, W)
    ranges = np.array([[0, 500], [100, 300], [250, 500]], dtype=np.int32)
    ref = splat_reference(pts, colors, K, T, H, W, 1, point_ranges=ranges, return_index=True)
    got = splat(
        wp.array(pts, dtype=wp.vec3, device=device),
        wp.array(colors, dtype=wp.vec3ub, device=device),
        wp.array(K, dtype=wp.mat33, device=device),
        wp.array(T, dtype=wp.float32, device=device),  # float32 [V, 4, 4] layout is accepted too
        H,
        W,
        wp.array(np.ones(V, np.int32), dtype=wp.int32, device=device),
        point_ranges=wp.array(ranges, dtype=wp.int32, device=device),
        return_index=True,
    )
    assert all(isinstance(g, wp.array) for g in got)
    assert got[0].dtype == wp.vec3ub
    assert_same(tuple(g.numpy() for g in got), ref)


def test_rejects_bad_input():
    pts = np.zeros((4, 3), np.float32)
    pts[:, 2] = 1
    colors = np.zeros((4, 3), np.uint8)
    K = intrinsics(10, 10, 5, 5)[None]
    T = np.eye(4, dtype=np.float32)[None]
    ok = dict(points=pts, colors=colors, K=K, camera_pose=T, height=8, width=8)
    cases = [
        (dict(points=pts[:, :2]), "points"),
        (dict(colors=colors[:3]), "colors"),
        (dict(colors=colors.astype(np.float32)), "colors"),
        (dict(K=np.stack([K[0]] * 2)), "camera_pose"),
        (dict(height=-1), "height"),
        (dict(width=2.5), "width"),
        (dict(K=intrinsics(0, 10, 5, 5)[None]), "K"),
        (dict(K=intrinsics(10, -1, 5, 5)[None]), "K"),
        (dict(K=intrinsics(np.nan, 10, 5, 5)[None]), "K"),
        (dict(camera_pose=np.where(np.eye(4) == 1, np.inf, 0).astype(np.float32)[None]), "camera_pose"),
        (dict(camera_pose=(2 * np.eye(4, dtype=np.float32))[None]), "camera_pose"),
    ]
    for change, field in cases:
        with pytest.raises(ValueError, match=field):
            splat(**{**ok, **change}, device="cpu")
    for kwargs, field in (
        (dict(radius=-1), "radius"),
        (dict(radius=np.array([1, 2])), "radius"),
        (dict(radius=0.5), "radius"),
        (dict(point_ranges=np.array([[0, 5]])), "point_ranges"),
        (dict(point_ranges=np.array([[3, 2]])), "point_ranges"),
        (dict(point_ranges=np.array([[-1, 2]])), "point_ranges"),
        (dict(point_ranges=np.array([[0, 2], [0, 2]])), "point_ranges"),
        (dict(background=(0, 0, 256)), "background"),
        (dict(background=(0, 0)), "background"),
    ):
        with pytest.raises(ValueError, match=field):
            splat(**ok, **kwargs, device="cpu")


def test_several_ranges_per_view(device, rng):
    # [V, R, 2]: a view renders the union of its ranges, exactly as if the points were contiguous.
    P = 600
    pts = (rng.normal(size=(P, 3)) * [1, 1, 0.3] + [0, 0, 4]).astype(np.float32)
    colors = rng.integers(0, 256, size=(P, 3), dtype=np.uint8)
    K = np.tile(np.array([[30, 0, 15.5], [0, 30, 11.5], [0, 0, 1]], np.float32), (3, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    ranges = np.array([[[0, 100], [300, 450]], [[450, 450], [0, 600]], [[10, 10], [20, 20]]], np.int32)
    got = splat(pts, colors, K, T, 24, 32, 1, point_ranges=ranges, return_index=True, device=device)
    ref = splat_reference(pts, colors, K, T, 24, 32, 1, point_ranges=ranges, return_index=True)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    idx = got[3]
    sel = idx[0][idx[0] >= 0]
    assert np.all(((sel >= 0) & (sel < 100)) | ((sel >= 300) & (sel < 450)))
    assert np.all(idx[2] == -1)
    single = splat(pts, colors, K[:1], T[:1], 24, 32, 1, point_ranges=np.array([[0, 600]]), return_index=True, device=device)
    np.testing.assert_array_equal(single[3][0], idx[1])
