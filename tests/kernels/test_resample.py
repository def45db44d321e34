"""resample vs its NumPy twin, geometry pins (identity, crops vs OpenCV, rotations), edge cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import warp as wp

from puzzles_warp import camera
from puzzles_warp.kernels.resample import MAX_TAPS, resample, resample_reference


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return camera.rodrigues(a / np.linalg.norm(a), angle)


def crop_intrinsics(K, box, size) -> np.ndarray:
    """K of the box (u1, v1, u2, v2) (continuous edges, pixel centres at integers) resized to (W', H')."""
    W, H = size
    return camera.crop_intrinsics(K, np.asarray(box, np.float64), (H, W)).astype(np.float32)


def rotation_homography(Ks, Rs, Ko, Ro) -> np.ndarray:
    """Hm = Ks Rs^T Ro Ko^-1 in float64 from the float32 cameras, then float32 (not rescaled)."""
    f = lambda a: np.asarray(a, dtype=np.float32).astype(np.float64)  # noqa: E731
    return camera.homography(f(Ks), f(Rs), f(Ko), f(Ro)).astype(np.float32)


def source_position(Hm: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Float64 pixel-centre source positions (px, py, h2) of [V] homographies on an H x W grid."""
    rows, cols = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    pts = np.stack([cols, rows, np.ones_like(cols)], axis=-1)
    h = np.einsum("vij,hwj->vhwi", np.asarray(Hm, dtype=np.float64), pts)
    with np.errstate(all="ignore"):
        return h[..., 0] / h[..., 2], h[..., 1] / h[..., 2], h[..., 2]


def rounding_safe(Hm: np.ndarray, H: int, W: int) -> np.ndarray:
    """Pixels whose nearest-pixel choice and inside test cannot flip between float32 and float64.

    The kernel works in float32 and the twin in float64; their source positions differ by ~1e-4
    px, so where p lies within 1e-3 px of a nearest-pixel border (which includes the image edges
    at -0.5 and W - 0.5) or h2 is near 0, the two may legitimately pick different pixels.
    """
    px, py, h2 = source_position(Hm, H, W)
    with np.errstate(invalid="ignore"):
        fx = np.abs((px + 0.5) - np.round(px + 0.5))
        fy = np.abs((py + 0.5) - np.round(py + 0.5))
        return np.isfinite(px) & np.isfinite(py) & (fx > 1e-3) & (fy > 1e-3) & (np.abs(h2) > 1e-6)


def assert_matches_twin(out, ref, safe: np.ndarray) -> None:
    rgb, depth, valid = out
    rgb_r, depth_r, valid_r = ref
    assert rgb.dtype == np.uint8 and depth.dtype == np.float32 and valid.dtype == np.bool_
    assert rgb.shape == rgb_r.shape and depth.shape == depth_r.shape and valid.shape == valid_r.shape
    # Colour: float32 bilinear weights vs float64 change a rounded level only when the mean sits
    # within ~1e-4 of .5, so at most 1 level, and on a tiny fraction of pixels (or where the
    # float32/float64 inside test itself flips at an image edge: excluded via `safe`).
    diff = np.abs(rgb.astype(np.int16) - rgb_r.astype(np.int16))
    assert diff[safe].max(initial=0) <= 1
    assert np.mean(diff[safe] > 0) < 1e-3
    # Depth: same nearest pixel away from borders, then one float32 division vs a float64 one
    # rounded to float32: relative 2 ulp (1.2e-7) covers it.
    np.testing.assert_array_equal(valid[safe], valid_r[safe])
    np.testing.assert_allclose(depth[safe], depth_r[safe], rtol=2.4e-7, atol=0)
    np.testing.assert_array_equal(valid, depth > 0)
    assert np.all(np.isfinite(depth))


def random_homographies(rng: np.random.Generator, V: int, Hs: int, Ws: int) -> np.ndarray:
    """Camera rotations, zooms, shifts and a mildly projective part, some looking partly away."""
    K = np.array([[Ws * 0.9, 0, (Ws - 1) / 2], [0, Ws * 0.9, (Hs - 1) / 2], [0, 0, 1]])
    out = []
    for v in range(V):
        R = rodrigues(rng.normal(size=3), rng.uniform(0, 0.6 if v % 3 else 1.8))
        Ko = K.copy()
        Ko[:2, :2] *= rng.uniform(0.5, 2.0)
        Ko[:2, 2] += rng.uniform(-4, 4, size=2)
        out.append(K @ R @ np.linalg.inv(Ko) * rng.uniform(0.5, 2.0))
    return np.array(out, dtype=np.float32)


def random_sources(rng: np.random.Generator, F: int, Hs: int, Ws: int):
    rgb = rng.integers(0, 256, (F, Hs, Ws, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 5.0, (F, Hs, Ws)).astype(np.float32)
    holes = rng.random(depth.shape)
    depth[holes < 0.1] = 0.0
    depth[(holes >= 0.1) & (holes < 0.13)] = np.nan
    depth[(holes >= 0.13) & (holes < 0.15)] = np.inf
    depth[(holes >= 0.15) & (holes < 0.17)] = -1.0
    return rgb, depth


def test_matches_reference_random(device, rng):
    F, Hs, Ws, V, H, W = 3, 17, 23, 7, 13, 19
    rgb, depth = random_sources(rng, F, Hs, Ws)
    Hm = random_homographies(rng, V, Hs, Ws)
    fi = rng.integers(0, F, V)
    taps = np.array([1, 2, 3, 1, 4, 2, 1])
    fill = (10, 200, 30)
    out = resample(rgb, depth, Hm, fi, H, W, taps=taps, fill=fill, device=device)
    ref = resample_reference(rgb, depth, Hm, fi, H, W, taps=taps, fill=fill)
    safe = rounding_safe(Hm, H, W)
    assert safe.mean() > 0.95
    assert_matches_twin(out, ref, safe)
    # The random set must exercise every branch: filled, valid, inside-but-invalid-depth.
    outside = np.all(out[0] == np.array(fill, dtype=np.uint8), axis=-1) & ~out[2]
    assert outside.any() and out[2].any() and (~out[2] & ~outside).any()


def test_matches_reference_real_frame(device, tum_frame):
    rgb, depth, K = tum_frame["rgb"][None], tum_frame["depth"][None], tum_frame["K"]
    H, W = 240, 320
    R = np.eye(3, dtype=np.float32)
    Kc = crop_intrinsics(K, (79.5, 59.5, 559.5, 419.5), (W, H))  # 1.5x downscale
    roll = rodrigues([0, 0, 1], np.deg2rad(25)).astype(np.float32)  # in-plane roll + zoom
    Kz = crop_intrinsics(K, (159.5, 119.5, 479.5, 359.5), (W, H))
    tilt = rodrigues([1, 2, 0], np.deg2rad(15)).astype(np.float32)
    Hm = np.stack(
        [
            rotation_homography(K, R, Kc, R),
            rotation_homography(K, R, Kz, roll),
            rotation_homography(K, R, Kc, tilt),
        ]
    )
    taps = np.array([2, 1, 2])
    out = resample(rgb, depth, Hm, np.zeros(3, int), H, W, taps=taps, device=device)
    ref = resample_reference(rgb, depth, Hm, np.zeros(3, int), H, W, taps=taps)
    assert_matches_twin(out, ref, rounding_safe(Hm, H, W))
    assert out[2].mean() > 0.5


def test_identity_is_exact(device, tum_frame):
    rgb, depth = tum_frame["rgb"], tum_frame["depth"]
    H, W = depth.shape
    o_rgb, o_depth, o_valid = resample(rgb[None], depth[None], np.eye(3)[None], [0], H, W, device=device)
    # Bit-exact: p = (u, v) exactly, bilinear weights are exactly 1 and 0, depth / 1.0.
    np.testing.assert_array_equal(o_rgb[0], rgb)
    np.testing.assert_array_equal(o_depth[0], depth)
    np.testing.assert_array_equal(o_valid[0], depth > 0)


def test_crop_matches_cv2_resize(device, tum_frame):
    rgb, depth, K = tum_frame["rgb"], tum_frame["depth"], tum_frame["K"]
    top, left, h, w = 60, 100, 240, 320
    box = (left - 0.5, top - 0.5, left + w - 0.5, top + h - 0.5)  # edges of pixels [100, 420) x [60, 300)
    patch = rgb[top : top + h, left : left + w]

    # Exact 2x: cv2's INTER_LINEAR (half-pixel mapping, 11-bit weights, round half up) gives the
    # same 4-pixel means, and taps=2 samples exactly the 2x2 block that INTER_AREA averages. A
    # tolerance of 1 level allows for cv2's fixed-point weights; equality is what we see.
    Kc = crop_intrinsics(K, box, (160, 120))
    Hm = rotation_homography(K, np.eye(3), Kc, np.eye(3))[None]
    o_rgb, o_depth, _ = resample(rgb[None], depth[None], Hm, [0], 120, 160, device=device)
    lin = cv2.resize(patch, (160, 120), interpolation=cv2.INTER_LINEAR)
    assert np.abs(o_rgb[0].astype(int) - lin).max() <= 1
    o_rgb2, _, _ = resample(rgb[None], depth[None], Hm, [0], 120, 160, taps=2, device=device)
    area = cv2.resize(patch, (160, 120), interpolation=cv2.INTER_AREA)
    assert np.abs(o_rgb2[0].astype(int) - area).max() <= 1
    # Depth is the source pixel nearest to p = (left + 2u' + 0.5, top + 2v' + 0.5): a border
    # position, which floor(p + 0.5) resolves to the lower-right pixel.
    np.testing.assert_array_equal(o_depth[0], depth[top + 1 : top + h : 2, left + 1 : left + w : 2])

    # Non-integer scale 320 -> 224: cv2 clamps at the patch edge where we read the real pixel
    # beyond it, so the outermost output row/column is compared only in the interior.
    Kc = crop_intrinsics(K, box, (224, 168))
    Hm = rotation_homography(K, np.eye(3), Kc, np.eye(3))[None]
    o_rgb, _, _ = resample(rgb[None], depth[None], Hm, [0], 168, 224, device=device)
    lin = cv2.resize(patch, (224, 168), interpolation=cv2.INTER_LINEAR)
    assert np.abs(o_rgb[0, 1:-1, 1:-1].astype(int) - lin[1:-1, 1:-1]).max() <= 1


def test_rotation_matches_cv2_warp_perspective(device, tum_frame, rng):
    rgb, K = tum_frame["rgb"], tum_frame["K"]
    Rs = rodrigues(rng.normal(size=3), 0.8).astype(np.float32)
    Ro = (Rs.astype(np.float64) @ rodrigues(rng.normal(size=3), np.deg2rad(18))).astype(np.float32)
    Hm = rotation_homography(K, Rs, K, Ro)
    o_rgb, _, _ = resample(rgb[None], np.ones((1, 480, 640), np.float32), Hm[None], [0], 480, 640, device=device)
    # WARP_INVERSE_MAP: dst(x) = src(Hm x) with integer coordinates at pixel centres, as here.
    cv = cv2.warpPerspective(rgb, Hm.astype(np.float64), (640, 480),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    # Compared where all four taps are inside (edge handling differs in the last half pixel).
    # cv2 rounds positions to 1/32 px (error <= 1/64 px, i.e. <= 4 levels across a full-contrast
    # step) and weights to 15 bits: at most 4 levels, and more than 1 level almost nowhere.
    px, py, h2 = source_position(Hm[None], 480, 640)
    inner = (h2[0] > 0) & (px[0] >= 0.5) & (px[0] < 638.5) & (py[0] >= 0.5) & (py[0] < 478.5)
    assert inner.mean() > 0.5
    diff = np.abs(o_rgb[0].astype(int) - cv)[inner]
    assert diff.max() <= 4 and np.mean(diff > 1) < 1e-3


def test_rotation_depth_is_the_source_depth_along_the_ray(device, tum_frame, rng):
    """Independent of the twin: each valid output pixel's 3D point has the source's nearest depth."""
    rgb, depth, K = tum_frame["rgb"], tum_frame["depth"], tum_frame["K"]
    Rs = rodrigues(rng.normal(size=3), 0.8).astype(np.float32)
    Rrel = rodrigues(rng.normal(size=3), np.deg2rad(18))
    Ro = (Rs.astype(np.float64) @ Rrel).astype(np.float32)
    Hm = rotation_homography(K, Rs, K, Ro)[None]
    _, o_depth, o_valid = resample(rgb[None], depth[None], Hm, [0], 480, 640, device=device)
    v, u = np.nonzero(o_valid[0])
    d = o_depth[0, v, u].astype(np.float64)
    X = np.linalg.inv(K.astype(np.float64)) @ np.stack([u, v, np.ones_like(u)]) * d
    Xs = Rs.T.astype(np.float64) @ Ro.astype(np.float64) @ X
    p = K.astype(np.float64) @ (Xs / Xs[2])
    qx, qy = np.floor(p[0] + 0.5).astype(int), np.floor(p[1] + 0.5).astype(int)
    # Away from pixel borders (float32 vs float64 choice, 1e-3 px) the nearest pixel is the same;
    # d' = lam / h2 in float32 makes z_s match to a few ulp: 1e-6 relative.
    far = (np.abs(p[0] + 0.5 - np.round(p[0] + 0.5)) > 1e-3) & (np.abs(p[1] + 0.5 - np.round(p[1] + 0.5)) > 1e-3)
    assert far.mean() > 0.99 and v.size > 0.4 * 480 * 640
    np.testing.assert_allclose(Xs[2][far], depth[qy[far], qx[far]], rtol=1e-6)


def test_behind_the_camera_and_scale_sign(device, rng):
    rgb, depth = random_sources(rng, 1, 5, 6)
    # -I maps every pixel onto itself but with h2 = -1 (the ray points away from the source):
    # the sign of the homography is geometry, not a free scale.
    o_rgb, o_depth, o_valid = resample(rgb, depth, -np.eye(3)[None], [0], 5, 6, device=device)
    assert not o_valid.any() and not o_depth.any() and np.all(o_rgb == 255)
    # A positive scale s keeps positions and divides depth by s (h2 = s).
    _, d2, _ = resample(rgb, depth, 2 * np.eye(3)[None], [0], 5, 6, device=device)
    ok = (depth[0] > 0) & np.isfinite(depth[0])
    np.testing.assert_array_equal(d2[0][ok], depth[0][ok] / 2)


def test_overflowing_depth_is_invalid_not_inf(device):
    rgb = np.zeros((1, 2, 2, 3), np.uint8)
    depth = np.full((1, 2, 2), 5.0, np.float32)
    # h2 = 1e-38: p is still (u, v), but 5 / 1e-38 overflows float32.
    _, o_depth, o_valid = resample(rgb, depth, np.eye(3)[None] * 1e-38, [0], 2, 2, device=device)
    assert np.all(o_depth == 0) and not o_valid.any()


def test_outside_source_gets_fill(device, rng):
    rgb, depth = random_sources(rng, 1, 4, 4)
    shift = np.array([[1, 0, 2.5], [0, 1, 0], [0, 0, 1]], np.float32)[None]  # p = u + 2.5
    o_rgb, o_depth, o_valid = resample(rgb, depth, shift, [0], 4, 4, fill=(1, 2, 3), device=device)
    # u' = 0 -> p = 2.5 (nearest 3, inside); u' = 1 -> 3.5 is the right edge (outside, half-open).
    assert np.all(o_rgb[0, :, 1:] == [1, 2, 3]) and not o_valid[0, :, 1:].any()
    ok = (depth[0, :, 3] > 0) & np.isfinite(depth[0, :, 3])
    np.testing.assert_array_equal(o_depth[0, :, 0][ok], depth[0, :, 3][ok])


def test_one_pixel_images(device):
    rgb = np.array([[[[7, 8, 9]]]], np.uint8)
    depth = np.array([[[2.0]]], np.float32)
    o_rgb, o_depth, o_valid = resample(rgb, depth, np.eye(3)[None], [0], 1, 1, taps=3, device=device)
    assert o_rgb.tolist() == [[[[7, 8, 9]]]] and o_depth.tolist() == [[[2.0]]] and o_valid.all()
    # Upscale a 1x1 source to 3x2: only the output pixels whose centre falls in [-0.5, 0.5) see it.
    K1 = crop_intrinsics(np.eye(3), (-0.5, -0.5, 0.5, 0.5), (2, 3))
    Hm = rotation_homography(np.eye(3), np.eye(3), K1, np.eye(3))[None]
    o_rgb, o_depth, o_valid = resample(rgb, depth, Hm, [0], 3, 2, device=device)
    assert o_valid.all() and np.all(o_rgb == [7, 8, 9]) and np.all(o_depth == 2.0)


def test_empty_batches(device):
    rgb = np.zeros((2, 4, 5, 3), np.uint8)
    depth = np.ones((2, 4, 5), np.float32)
    o = resample(rgb, depth, np.zeros((0, 3, 3)), np.zeros(0, int), 3, 6, device=device)
    assert [a.shape for a in o] == [(0, 3, 6, 3), (0, 3, 6), (0, 3, 6)]
    empty_src = (np.zeros((0, 4, 5, 3), np.uint8), np.zeros((0, 4, 5)), np.zeros((0, 3, 3)), [], 3, 6)
    o = resample(*empty_src, device=device)
    assert [a.shape for a in o] == [(0, 3, 6, 3), (0, 3, 6), (0, 3, 6)]
    assert [a.shape for a in resample_reference(*empty_src)] == [a.shape for a in o]
    o = resample(rgb, depth, np.eye(3)[None], [1], 0, 6, device=device)
    assert [a.shape for a in o] == [(1, 0, 6, 3), (1, 0, 6), (1, 0, 6)]


def test_warp_inputs_give_warp_outputs(device, rng):
    rgb, depth = random_sources(rng, 2, 6, 7)
    Hm = random_homographies(rng, 3, 6, 7)
    fi = np.array([1, 0, 1])
    ref = resample(rgb, depth, Hm, fi, 5, 4, taps=2, device=device)
    w = resample(
        wp.array(rgb, dtype=wp.uint8, device=device),  # float32-layout input, viewed as vec3ub
        wp.array(depth, dtype=wp.float32, device=device),
        wp.array(Hm, dtype=wp.mat33, device=device),
        wp.array(fi.astype(np.int32), dtype=wp.int32, device=device),
        5,
        4,
        taps=2,
    )
    assert all(isinstance(a, wp.array) for a in w)
    assert str(w[0].device) == str(wp.get_device(device))
    for a, b in zip(w, ref):
        np.testing.assert_array_equal(a.numpy(), b)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(frame_index=np.array([2])), "frame_index"),
        (dict(frame_index=np.array([-1])), "frame_index"),
        (dict(frame_index=np.array([0.0])), "frame_index"),
        (dict(homography=np.full((1, 3, 3), np.nan)), "homography"),
        (dict(homography=np.eye(3)), "homography"),
        (dict(rgb=np.zeros((2, 4, 5, 3), np.float32)), "rgb"),
        (dict(rgb=np.zeros((2, 4, 6, 3), np.uint8)), "Ws"),
        (dict(taps=0), "taps"),
        (dict(taps=MAX_TAPS + 1), "taps"),
        (dict(taps=np.array([1, 2])), "taps"),
        (dict(fill=(0, 0)), "fill"),
        (dict(fill=(0, 0, 256)), "fill"),
        (dict(height=-1), "height"),
        (dict(width=2.5), "width"),
    ],
)
def test_rejects_bad_input(change, message):
    args = dict(
        rgb=np.zeros((2, 4, 5, 3), np.uint8),
        depth=np.ones((2, 4, 5), np.float32),
        homography=np.eye(3)[None],
        frame_index=np.array([1]),
        height=3,
        width=3,
        taps=1,
        fill=(255, 255, 255),
    )
    args.update(change)
    with pytest.raises(ValueError, match=message):
        resample(
            args["rgb"], args["depth"], args["homography"], args["frame_index"], args["height"], args["width"],
            taps=args["taps"], fill=args["fill"], device="cpu",
        )
