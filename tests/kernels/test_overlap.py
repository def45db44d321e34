"""overlap_matrix: Warp kernel vs NumPy twin, analytic two-camera scenes, conventions, edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from puzzles_warp.kernels.overlap import overlap_matrix, overlap_matrix_reference


def rotation(axis: str, degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def small_rotations(n: int, rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """Rotations by angles up to max_deg about random axes (Rodrigues)."""
    out = np.empty((n, 3, 3))
    for k in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        th = math.radians(rng.uniform(0, max_deg))
        A = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        out[k] = np.eye(3) + math.sin(th) * A + (1 - math.cos(th)) * A @ A
    return out


def pose(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T.astype(np.float32)


def intrinsics(f: float, H: int, W: int) -> np.ndarray:
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=np.float32)


def random_scene(N: int, H: int, W: int, rng: np.random.Generator):
    """Cameras scattered around a common view (so that overlaps are neither 0 nor 1), random
    depth with 20% invalid, random sane intrinsics, a random world offset of the whole rig."""
    K = np.zeros((N, 3, 3), np.float32)
    K[:, 0, 0] = rng.uniform(0.5, 1.0, N) * W
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.9, 1.1, N)
    K[:, 0, 2] = rng.uniform(0.4, 0.6, N) * W
    K[:, 1, 2] = rng.uniform(0.4, 0.6, N) * H
    K[:, 2, 2] = 1
    base = small_rotations(1, rng, 180.0)[0]
    offset = rng.uniform(-20, 20, 3)
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, :3, :3] = base @ small_rotations(N, rng, 10.0)
    T[:, :3, 3] = offset + rng.uniform(-0.3, 0.3, (N, 3))
    depth = rng.uniform(2.0, 4.0, (N, H, W)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0
    return depth, K, T.astype(np.float32)


def fronto_plane_depth(N: int, H: int, W: int, z: float) -> np.ndarray:
    return np.full((N, H, W), z, dtype=np.float32)


@pytest.mark.parametrize("tau", [None, 0.3])
@pytest.mark.parametrize("stride", [1, 3])
def test_matches_reference_random(device, rng, tau, stride):
    # W = 160 makes rows long enough to be split into several chunks (the small-N launch shape).
    N, H, W = 4, 21, 160
    depth, K, T = random_scene(N, H, W, rng)
    depth.reshape(-1)[rng.choice(depth.size, 40, replace=False)] = [np.nan, np.inf, -np.inf, -1.0] * 10
    got = overlap_matrix(depth, K, T, tau, stride=stride, device=device)
    ref = overlap_matrix_reference(depth, K, T, tau, stride=stride)
    assert got.shape == (N, N) and got.dtype == np.float32
    np.testing.assert_array_equal(np.diag(got), 1)
    off = ~np.eye(N, dtype=bool)
    if tau is None:  # a scene where most pairs overlap partially, so the counts are tested
        assert np.mean((ref[off] > 0.02) & (ref[off] < 0.98)) >= 0.5
    # Rounding: the kernel maps pixels in float32, the twin in float64. A projected coordinate
    # below 2W = 320 px carries a float32 error of ~20 roundings * 2^-24 * 320 ~ 4e-4 px, so a
    # sample can flip (in/out of the image, or to the neighbouring target pixel, whose random depth
    # decides the threshold test) only within 4e-4 px of a pixel boundary: ~4 * 4e-4 of the
    # samples, i.e. 1.3 of the ~840 valid samples of a stride-1 pair. We allow 3 samples per pair.
    n_valid = ((depth > 0) & np.isfinite(depth))[:, ::stride, ::stride].sum(axis=(1, 2))
    np.testing.assert_array_less(np.abs(got - ref) * n_valid[:, None], 3.0 + 1e-3)


def test_matches_reference_real_frame(device, tum_frame):
    depth0, K0 = tum_frame["depth"], tum_frame["K"]
    # The same frame seen from three nearby poses (its depth reused for all three, as a static
    # scene seen from moved cameras would not be exactly, which is what the threshold detects).
    T = np.stack(
        [
            pose(),
            pose(rotation("y", 4.0), (0.05, 0.0, 0.0)),
            pose(rotation("x", -3.0) @ rotation("z", 5.0), (0.0, 0.1, -0.05)),
        ]
    )
    depth = np.stack([depth0] * 3)
    K = np.stack([K0] * 3)
    for tau in (None, 0.1):
        got = overlap_matrix(depth, K, T, tau, device=device)
        ref = overlap_matrix_reference(depth, K, T, tau)
        # ~250k valid samples per frame; float32 position error ~4e-4 px at 640 px flips ~1e-3 of
        # the samples' target pixel, of which only those at depth edges (a few %) change the
        # threshold outcome: ~1e-4 of the samples; 2e-4 leaves a factor 2.
        np.testing.assert_allclose(got, ref, rtol=0, atol=2e-4)
        assert np.all(ref[~np.eye(3, dtype=bool)] > (0.3 if tau is None else 0.05))


def test_stride_reduces_samples_but_not_overlap_on_smooth_scenes(device, tum_frame):
    H, W = 480, 640
    K = np.stack([intrinsics(525.0, H, W)] * 3)
    T = np.stack(
        [pose(), pose(rotation("y", 8.0), (0.2, 0.0, 0.0)), pose(rotation("x", 6.0), (0.0, -0.15, 0.1))]
    )
    depth = fronto_plane_depth(3, H, W, 2.5)
    full = overlap_matrix(depth, K, T, 0.2, device=device)
    assert np.all(full[~np.eye(3, dtype=bool)] < 0.95)
    for s, tol in ((2, 0.01), (4, 0.01), (8, 0.02)):
        # Striding samples the same smooth region on a coarser grid: where the region's edge cuts
        # across rows (columns), the share of grid rows (columns) inside moves by less than one
        # grid step, s / H = s / 480 (s / W for columns): 0.0083 at s = 4, 0.017 at s = 8.
        strided = overlap_matrix(depth, K, T, 0.2, stride=s, device=device)
        np.testing.assert_allclose(strided, full, rtol=0, atol=tol)
    # The sample grid starts at row 0 and column 0: a frame valid only on odd rows has no
    # samples at stride 2 (zero row), and all its samples at stride 1.
    odd = depth.copy()
    odd[:, 0::2, :] = 0
    o2 = overlap_matrix(odd, K, T, None, stride=2, device=device)
    np.testing.assert_array_equal(o2, np.eye(3, dtype=np.float32))
    o1 = overlap_matrix(odd, K, T, None, stride=1, device=device)
    assert np.all(o1[~np.eye(3, dtype=bool)] > 0.5)


def test_analytic_translation_along_x_and_pose_direction(device):
    """Two cameras 2 m from a fronto-parallel plane, the second translated by +tx.

    A point at camera-1 column u1 is at camera-2 column u2 = u1 - fx * tx / z (camera-to-world
    pose: camera 2 sees the world shifted by -tx). Frame 1 pixels whose nearest frame-2 pixel
    floor(u2 + 0.5) lies in [0, W - 1] are the columns u1 >= ceil(s - 0.5) with s = fx * tx / z.
    """
    H, W, f, z, tx = 30, 80, 60.0, 2.0, 0.81
    K = np.stack([intrinsics(f, H, W)] * 2)
    T = np.stack([pose(), pose(t=(tx, 0.0, 0.0))])
    depth = fronto_plane_depth(2, H, W, z)
    s = f * tx / z  # 24.3 px
    exact = (W - math.ceil(s - 0.5)) / W  # 56 / 80 columns
    for tau in (None, 0.01):  # frame 2's depth at the hit is the same plane: |z2 - D2| = 0
        got = overlap_matrix(depth, K, T, tau, device=device)
        # Continuous fraction (W - s) / W; the nearest-pixel grid moves it by < 1 column (1/W).
        assert abs(got[0, 1] - (W - s) / W) < 1 / W
        assert got[0, 1] == pytest.approx(exact, abs=1e-6)
        assert got[1, 0] == pytest.approx(exact, abs=1e-6)  # symmetric scene, mirrored columns
    # Direction pin: valid depth only on frame 1's left half. Camera 2 is right of camera 1, so the
    # left half drifts further left (out of frame 2) and only columns >= ceil(s - 0.5) survive;
    # with the pose read the wrong way round (world-to-camera) the left half would stay inside.
    half = depth.copy()
    half[0, :, W // 2 :] = 0
    got = overlap_matrix(half, K, T, None, device=device)
    assert got[0, 1] == pytest.approx((W // 2 - math.ceil(s - 0.5)) / (W // 2), abs=1e-6)


def test_analytic_rotation_and_depth_threshold(device):
    """Camera 2 yawed by +theta about y (towards +x) at the same centre: visibility depends on the
    ray direction only, through the rotation homography K R^T K^-1 (no depth, no unprojection),
    and a sample counts when its nearest pixel floor(x + 0.5) lies inside frame 2.
    """
    H, W, f, theta = 20, 100, 50.0, 30.0
    K = np.stack([intrinsics(f, H, W)] * 2)
    T = np.stack([pose(), pose(rotation("y", theta))])
    depth = fronto_plane_depth(2, H, W, 3.0)
    cx, cy = (W - 1) / 2, (H - 1) / 2
    v1, u1 = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u1 - cx) / f, (v1 - cy) / f, np.ones_like(u1)], axis=-1)
    r2 = rays @ rotation("y", theta)  # R^T applied to each ray (row vectors)
    assert np.all(r2[..., 2] > 0)  # |angle| < 45 deg in frame 1, so all are in front of camera 2
    u2 = np.floor(cx + f * r2[..., 0] / r2[..., 2] + 0.5)
    v2 = np.floor(cy + f * r2[..., 1] / r2[..., 2] + 0.5)
    inside = (u2 >= 0) & (u2 <= W - 1) & (v2 >= 0) & (v2 <= H - 1)
    got = overlap_matrix(depth, K, T, None, device=device)
    # Exact up to samples within float32 rounding (~1e-4 px) of a pixel boundary: none expected,
    # one allowed.
    assert abs(got[0, 1] - inside.mean()) <= 1 / (H * W) + 1e-7
    assert 0.2 < got[0, 1] < 0.8
    # Camera 2 sees the right part of frame 1 (it turned towards +x): the left half gives fewer hits.
    left = depth.copy()
    left[0, :, W // 2 :] = 0
    right = depth.copy()
    right[0, :, : W // 2] = 0
    o_left = overlap_matrix(left, K, T, None, device=device)[0, 1]
    assert o_left < overlap_matrix(right, K, T, None, device=device)[0, 1]
    # Depth test: frame 2 holds its own z-depth of the same world plane z = 3, lambda =
    # 3 / (cos(theta) - sin(theta) x_n) along its ray (x_n, y_n, 1). The target depth is read at
    # the nearest pixel, half a pixel off at most: |d lambda / du| / 2 = 3 sin(theta) / f /
    # (cos(theta) - sin(theta) x_n)^2 / 2 <= 0.028 m over the hit pixels (x_n <= 0.26), so a
    # 0.08 m threshold keeps every hit.
    world_dir = rays @ rotation("y", theta).T  # camera-2 rays (same pixel grid) in the world
    consistent = depth.copy()
    consistent[1] = (3.0 / world_dir[..., 2]).astype(np.float32)
    o_consistent = overlap_matrix(consistent, K, T, 0.08, device=device)[0, 1]
    assert abs(o_consistent - inside.mean()) <= 1 / (H * W) + 1e-7
    # Frame 2's surface 0.5 m behind the true one: no sample passes a 0.1 m threshold.
    far = consistent.copy()
    far[1] += 0.5
    assert overlap_matrix(far, K, T, 0.1, device=device)[0, 1] == 0
    assert overlap_matrix(far, K, T, None, device=device)[0, 1] == got[0, 1]


def test_points_behind_the_camera_or_outside_do_not_count(device):
    H, W = 16, 24
    K = np.stack([intrinsics(20.0, H, W)] * 3)
    # Camera 2 at the same centre turned 180 degrees: every point is behind it, yet the mirrored
    # projection (-x/-z, -y/-z) = (x/z, y/z) would land inside; z_j > 0 must reject them.
    # Camera 3 moved 100 m sideways: everything projects outside its image.
    T = np.stack([pose(), pose(rotation("y", 180.0)), pose(t=(100.0, 0, 0))])
    depth = fronto_plane_depth(3, H, W, 2.0)
    got = overlap_matrix(depth, K, T, None, device=device)
    assert got[0, 1] == 0 and got[0, 2] == 0 and got[2, 0] == 0
    np.testing.assert_array_equal(got, overlap_matrix_reference(depth, K, T, None))


def test_edge_cases(device, rng):
    H, W = 8, 10
    K2 = np.stack([intrinsics(10.0, H, W)] * 2)
    T2 = np.stack([pose(), pose(t=(0.23, 0, 0))])  # shift s = f * tx / z = 2.3 px at z = 1
    # N = 0 and N = 1.
    z = np.float32
    empty = overlap_matrix(np.zeros((0, H, W), z), np.zeros((0, 3, 3), z), np.zeros((0, 4, 4), z), device=device)
    assert empty.shape == (0, 0) and empty.dtype == np.float32
    one = overlap_matrix(fronto_plane_depth(1, H, W, 1.0), K2[:1], T2[:1], 0.1, device=device)
    np.testing.assert_array_equal(one, [[1.0]])
    # No valid depth in frame 0: zero row, 1 on the diagonal; frame 1 sees nothing valid in frame 0
    # under a threshold, but its points still project into frame 0 without one.
    d = fronto_plane_depth(2, H, W, 1.0)
    d[0] = 0
    np.testing.assert_array_equal(overlap_matrix(d, K2, T2, 0.1, device=device), [[1, 0], [0, 1]])
    assert overlap_matrix(d, K2, T2, None, device=device)[1, 0] > 0.5
    # One valid pixel: the ratio is 0 or 1 exactly.
    d = fronto_plane_depth(2, H, W, 1.0)
    d[0] = 0
    d[0, 4, 5] = 1.0
    assert overlap_matrix(d, K2, T2, 0.1, device=device)[0, 1] == 1.0
    d[0, 4, 5], d[0, 4, 0] = 0, 1.0  # column 0 leaves frame 2's image (u2 = -2.3)
    assert overlap_matrix(d, K2, T2, 0.1, device=device)[0, 1] == 0.0
    # NaN/inf depth is invalid, as a source sample (same as 0) and as target depth (no hit).
    d = fronto_plane_depth(2, H, W, 1.0)
    d[0, 1, :] = np.nan
    d[0, 2, :] = np.inf
    d[0, 3, :] = -np.inf
    zeroed = d.copy()
    zeroed[0, 1:4, :] = 0
    np.testing.assert_array_equal(
        overlap_matrix(d, K2, T2, 0.1, device=device), overlap_matrix(zeroed, K2, T2, 0.1, device=device)
    )
    src = fronto_plane_depth(2, H, W, 1.0)
    src[1] = np.nan
    assert overlap_matrix(src, K2, T2, 0.1, device=device)[0, 1] == 0
    assert np.all(np.isfinite(overlap_matrix(d, K2, T2, 0.1, device=device)))
    # 1x1 and empty images.
    K1 = np.stack([intrinsics(1.0, 1, 1)] * 2)
    tiny = overlap_matrix(np.ones((2, 1, 1), np.float32), K1, np.stack([pose()] * 2), 0.1, device=device)
    np.testing.assert_array_equal(tiny, np.ones((2, 2)))
    for shape in ((2, 0, W), (2, H, 0)):
        o = overlap_matrix(np.zeros(shape, np.float32), K2, T2, device=device)
        np.testing.assert_array_equal(o, np.eye(2))


def test_warp_inputs_give_warp_output(device, rng):
    N, H, W = 3, 12, 16
    depth, K, T = random_scene(N, H, W, rng)
    as_np = overlap_matrix(depth, K, T, 0.3, device=device)
    out = overlap_matrix(
        wp.array(depth, dtype=wp.float32, device=device),
        wp.array(K, dtype=wp.mat33, device=device),
        wp.array(T, dtype=wp.mat44, device=device),
        0.3,
    )
    assert isinstance(out, wp.array) and out.shape == (N, N) and out.dtype == wp.float32
    np.testing.assert_array_equal(out.numpy(), as_np)
    # A degenerate camera given as Warp (no host-side check) gets zero overlap, never NaN.
    Kb = K.copy()
    Kb[1, 0, 0] = 0
    Kb_w = wp.array(Kb, dtype=wp.mat33, device=device)
    out = overlap_matrix(wp.array(depth, device=device), Kb_w, wp.array(T, dtype=wp.mat44, device=device)).numpy()
    assert np.all(out[1, [0, 2]] == 0) and np.all(out[[0, 2], 1] == 0) and np.all(np.diag(out) == 1)
    rest = np.ix_([0, 2], [0, 2])
    np.testing.assert_array_equal(out[rest], overlap_matrix(depth, K, T, device=device)[rest])


def test_boundary_checks(rng):
    N, H, W = 2, 6, 7
    depth, K, T = random_scene(N, H, W, rng)
    with pytest.raises(ValueError, match="K: dimension N=3"):
        overlap_matrix(depth, np.concatenate([K, K[:1]]), T, device="cpu")
    with pytest.raises(ValueError, match="camera_pose"):
        overlap_matrix(depth, K, T[:, :3], device="cpu")
    with pytest.raises(ValueError, match="depth"):
        overlap_matrix(depth[0], K, T, device="cpu")
    for bad_stride in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="stride"):
            overlap_matrix(depth, K, T, stride=bad_stride, device="cpu")
    for bad_tau in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="depth_threshold"):
            overlap_matrix(depth, K, T, bad_tau, device="cpu")
    Kb = K.copy()
    Kb[1, 1, 1] = 0
    with pytest.raises(ValueError, match="fx and fy"):
        overlap_matrix(depth, Kb, T, device="cpu")
    Kb = K.copy()
    Kb[0, 0, 2] = np.inf
    with pytest.raises(ValueError, match="K: contains NaN"):
        overlap_matrix(depth, Kb, T, device="cpu")
    Tb = T.copy()
    Tb[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="camera_pose: contains NaN"):
        overlap_matrix(depth, K, Tb, device="cpu")
    Tb = T.copy()
    Tb[0, :3, :3] = 0
    with pytest.raises(ValueError, match="singular"):
        overlap_matrix(depth, K, Tb, device="cpu")
