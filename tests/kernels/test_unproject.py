"""unproject: Warp kernel vs NumPy twin, conventions, edge cases, boundary checks."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from puzzles_warp.kernels.unproject import unproject, unproject_reference

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random proper rotations (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def random_poses(n: int, rng: np.random.Generator, t_scale: float = 5.0) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = random_rotations(n, rng)
    T[:, :3, 3] = rng.uniform(-t_scale, t_scale, size=(n, 3))
    return T.astype(np.float32)


def random_intrinsics(n: int, H: int, W: int, rng: np.random.Generator) -> np.ndarray:
    K = np.zeros((n, 3, 3), dtype=np.float32)
    K[:, 0, 0] = rng.uniform(0.5, 2.0, n) * W
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.9, 1.1, n)
    K[:, 0, 2] = rng.uniform(0.4, 0.6, n) * W
    K[:, 1, 2] = rng.uniform(0.4, 0.6, n) * H
    K[:, 2, 2] = 1.0
    return K


def random_depth(shape: tuple[int, ...], rng: np.random.Generator, invalid: float = 0.2) -> np.ndarray:
    d = rng.uniform(0.1, 10.0, size=shape).astype(np.float32)
    d[rng.random(shape) < invalid] = 0.0
    return d


def test_matches_reference_random(device, rng):
    B, H, W = 3, 17, 23
    depth = random_depth((B, H, W), rng)
    flat = depth.reshape(-1)
    flat[rng.choice(flat.size, 12, replace=False)] = [np.nan, np.inf, -np.inf, -1.0] * 3
    K = random_intrinsics(B, H, W, rng)
    T = random_poses(B, rng)
    got = unproject(depth, K, T, device=device)
    ref = unproject_reference(depth, K, T)
    assert got.shape == (B, H, W, 3) and got.dtype == np.float32
    assert np.all(np.isfinite(got))
    # float32 vs float64: ~5 roundings (subtract, divide, multiply, rotate-and-add) of values up to
    # |X_cam| + |t| < 10 * 1.6 + 5 * sqrt(3) ~ 25 (|u - cx| / fx <= 1.2 at these intrinsics), each
    # within half an ulp of 32 (2^-19 ~ 1.9e-6): a bound of 1e-5.
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)
    invalid = ~((depth > 0) & np.isfinite(depth))
    assert np.all(got[invalid] == 0)


def test_warp_inputs_give_warp_output(device, rng):
    B, H, W = 2, 9, 11
    depth = random_depth((B, H, W), rng)
    K = random_intrinsics(B, H, W, rng)
    T = random_poses(B, rng)
    as_np = unproject(depth, K, T, device=device)
    d_w = wp.array(depth, dtype=wp.float32, device=device)
    K_w = wp.array(K, dtype=wp.mat33, device=device)
    T_w = wp.array(T, dtype=wp.float32, device=device)  # float32 [B,4,4] layout is accepted too
    out = unproject(d_w, K_w, T_w)
    assert isinstance(out, wp.array) and out.dtype == wp.vec3 and out.shape == (B, H, W)
    assert str(out.device) == str(wp.get_device(device))
    np.testing.assert_array_equal(out.numpy(), as_np)  # the same kernel on the same device


def test_pose_none_is_identity(device, rng):
    B, H, W = 2, 6, 8
    depth = random_depth((B, H, W), rng)
    K = random_intrinsics(B, H, W, rng)
    eye = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    np.testing.assert_array_equal(
        unproject(depth, K, None, device=device), unproject(depth, K, eye, device=device)
    )


def test_real_frame(device, tum_frame):
    depth, K = tum_frame["depth"][None], tum_frame["K"][None]
    rng = np.random.default_rng(7)
    T = random_poses(1, rng, t_scale=2.0)
    for pose in (None, T):
        got = unproject(depth, K, pose, device=device)
        ref = unproject_reference(depth, K, pose)
        # Kinect depth < 10 m, |u - cx| / fx < 0.6: |X_cam| < 12, plus |t| < 3.5: ~5 roundings of
        # half an ulp of 16 (9.5e-7) stay below 1e-5.
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)
        valid = depth > 0
        assert np.all(got[~valid] == 0)
        if pose is None:
            np.testing.assert_array_equal(got[valid][:, 2], depth[valid])  # z is the depth itself


def test_principal_point_lies_on_optical_axis(device):
    H, W = 7, 9
    K = np.array([[[50.0, 0, 4.0], [0, 60.0, 3.0], [0, 0, 1]]], dtype=np.float32)  # integer cx, cy
    depth = np.full((1, H, W), 2.5, dtype=np.float32)
    p = unproject(depth, K, device=device)
    np.testing.assert_array_equal(p[0, 3, 4], [0.0, 0.0, 2.5])
    # One focal length right and down of the principal point the ray has slope 1 in x and y.
    K_unit = np.array([[[2.0, 0, 4], [0, 3.0, 3], [0, 0, 1]]], np.float32)
    np.testing.assert_array_equal(unproject(depth, K_unit, device=device)[0, 6, 6], [2.5, 2.5, 2.5])
    # Through a pose the principal ray runs along the camera's z axis (third column of R) from t.
    T = random_poses(1, np.random.default_rng(3))
    q = unproject(depth, K, T, device=device)[0, 3, 4]
    # |t| <= 8.7, z R[:, 2] <= 2.5 per component: float32 rounding of a few ulps of 16.
    np.testing.assert_allclose(q, T[0, :3, 3] + 2.5 * T[0, :3, 2], rtol=0, atol=1e-5)


def test_camera_to_world_direction(device, rng):
    """A camera translated by +t (camera-to-world [I | t]) sees world point X at camera x = X - t."""
    H, W = 5, 6
    depth = random_depth((1, H, W), rng, invalid=0.0)
    K = random_intrinsics(1, H, W, rng)
    t = np.array([0.5, -1.25, 2.0], dtype=np.float32)
    T = np.eye(4, dtype=np.float32)[None].copy()
    T[0, :3, 3] = t
    cam = unproject(depth, K, device=device)
    world = unproject(depth, K, T, device=device)
    # One float32 addition of values < 12: half an ulp of 16 is 9.5e-7.
    np.testing.assert_allclose(world - t, cam, rtol=0, atol=2e-6)
    # A camera yawed by +90 degrees about y looks along world +x: its z axis maps to world x.
    T2 = np.eye(4, dtype=np.float32)[None].copy()
    T2[0, :3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    w2 = unproject(depth, K, T2, device=device)
    np.testing.assert_allclose(w2[..., 0], cam[..., 2], rtol=0, atol=1e-6)
    np.testing.assert_allclose(w2[..., 2], -cam[..., 0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("shape", [(0, 4, 5), (2, 0, 5), (2, 4, 0), (1, 1, 1), (3, 1, 1)])
def test_empty_and_tiny_shapes(device, rng, shape):
    B, H, W = shape
    depth = np.full(shape, 1.5, dtype=np.float32)
    K = random_intrinsics(B, max(H, 1), max(W, 1), rng)
    T = random_poses(B, rng)
    got = unproject(depth, K, T, device=device)
    assert got.shape == (B, H, W, 3) and got.dtype == np.float32
    # Same error budget as the random test (values < 25): 1e-5.
    np.testing.assert_allclose(got, unproject_reference(depth, K, T), rtol=0, atol=1e-5)
    if B * H * W:
        assert np.all(np.abs(got - T[:, None, None, :3, 3]).sum(-1) > 0)  # valid depth: points are not 0
    d_w = wp.array(depth, dtype=wp.float32, device=device)
    warp_out = unproject(d_w, wp.array(K, dtype=wp.mat33, device=device))
    assert isinstance(warp_out, wp.array) and warp_out.shape == (B, H, W)


def test_one_by_one_images_match_reference(device, rng):
    depth = np.array([[[2.0]], [[0.0]], [[np.nan]]], dtype=np.float32)
    K = random_intrinsics(3, 1, 1, rng)
    T = random_poses(3, rng)
    got = unproject(depth, K, T, device=device)
    np.testing.assert_allclose(got, unproject_reference(depth, K, T), rtol=0, atol=1e-5)
    assert np.any(got[0] != 0) and np.all(got[1:] == 0)


def test_invalid_depth_gives_zero_points(device, rng):
    depth = np.array([[[0.0, -2.0, np.nan], [np.inf, -np.inf, 3.0]]], dtype=np.float32)
    K = random_intrinsics(1, 2, 3, rng)
    got = unproject(depth, K, random_poses(1, rng), device=device)
    assert np.all(np.isfinite(got))
    assert np.all(got[0].reshape(-1, 3)[:5] == 0) and np.any(got[0, 1, 2] != 0)
    none_valid = unproject(np.zeros((2, 4, 4), np.float32), random_intrinsics(2, 4, 4, rng), device=device)
    assert np.all(none_valid == 0)


def test_degenerate_warp_camera_gives_zeros(device, rng):
    depth = np.ones((2, 3, 3), np.float32)
    K = random_intrinsics(2, 3, 3, rng)
    K[1, 0, 0] = 0.0  # NumPy callers get a ValueError; a Warp caller gets zeros, never inf/NaN
    out = unproject(wp.array(depth, device=device), wp.array(K, dtype=wp.mat33, device=device)).numpy()
    assert np.all(out[1] == 0) and np.all(out[0][..., 2] == 1)


def test_boundary_checks(rng):
    depth = np.ones((2, 4, 5), np.float32)
    K = random_intrinsics(2, 4, 5, rng)
    T = random_poses(2, rng)
    with pytest.raises(ValueError, match="depth"):
        unproject(np.ones((4, 5), np.float32), K, T, device="cpu")
    with pytest.raises(ValueError, match="K: dimension B=3"):
        unproject(depth, random_intrinsics(3, 4, 5, rng), T, device="cpu")
    with pytest.raises(ValueError, match="K"):
        unproject(depth, K[:, :2], T, device="cpu")
    with pytest.raises(ValueError, match="camera_pose"):
        unproject(depth, K, T[:, :3], device="cpu")
    bad = K.copy()
    bad[1, 1, 1] = -5.0
    with pytest.raises(ValueError, match="fx and fy"):
        unproject(depth, bad, T, device="cpu")
    bad = K.copy()
    bad[0, 0, 2] = np.nan
    with pytest.raises(ValueError, match="K: contains NaN"):
        unproject(depth, bad, T, device="cpu")
    badT = T.copy()
    badT[0, 1, 3] = np.inf
    with pytest.raises(ValueError, match="camera_pose: contains NaN"):
        unproject(depth, K, badT, device="cpu")
