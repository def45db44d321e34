"""normals: Warp kernel vs NumPy twin, analytic plane, orientation, zero cases, boundary checks."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from puzzles_warp.kernels.normals import NORMAL_SINE_EPS, normals, normals_reference
from puzzles_warp.kernels.unproject import unproject

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform random proper rotations (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def error_budget(pts: np.ndarray, valid: np.ndarray, centre: np.ndarray | None):
    """Per-pixel float32 error bound on the kernel's normal, and where its outcome is ambiguous.

    The kernel differences float32 points in float32: each difference is off by up to ~1 ulp of
    the largest coordinate involved (2^-23 * |p|max per component), so the direction of the
    cross product moves by about |p|max * (1/|dx| + 1/|dy|) * 2^-23 / sin(dx, dy); we allow 8x
    that for the normalisation and orientation steps. A pixel is ambiguous (its outcome may
    legitimately differ from the twin's) when that bound could cross the degeneracy threshold
    (sine within the bound of NORMAL_SINE_EPS) or flip the orientation (|n . (c - p)| / |c - p|
    within the bound of 0). Pixels whose 5-point stencil is not all valid are never ambiguous:
    both sides must give exactly zero there.
    """
    P = pts.astype(np.float64)
    B, H, W, _ = P.shape
    bound = np.zeros((B, H, W))
    ambiguous = np.zeros((B, H, W), dtype=bool)
    if H < 3 or W < 3:
        return bound, ambiguous
    c = P[:, 1:-1, 1:-1]
    dx = P[:, 1:-1, 2:] - P[:, 1:-1, :-2]
    dy = P[:, 2:, 1:-1] - P[:, :-2, 1:-1]
    stencil = np.stack([P[:, 1:-1, 2:], P[:, 1:-1, :-2], P[:, 2:, 1:-1], P[:, :-2, 1:-1], c])
    big = np.max(np.abs(stencil), axis=(0, -1))
    with np.errstate(all="ignore"):
        ldx, ldy = np.linalg.norm(dx, axis=-1), np.linalg.norm(dy, axis=-1)
        n = np.cross(dx, dy)
        sine = np.linalg.norm(n, axis=-1) / (ldx * ldy)
        b = 8 * EPS32 * big * (1 / ldx + 1 / ldy) / sine
        eye = np.zeros((B, 3)) if centre is None else centre.astype(np.float64)
        view = eye[:, None, None, :] - c
        facing = np.abs(np.einsum("bhwk,bhwk->bhw", n / np.linalg.norm(n, axis=-1)[..., None], view))
        facing /= np.linalg.norm(view, axis=-1)
        amb = (np.abs(sine - NORMAL_SINE_EPS) <= b * (1 + sine)) | (facing <= b) | ~np.isfinite(b)
    # A zero difference (repeated points) is exact in float32: both sides give exactly zero.
    amb &= (ldx > 0) & (ldy > 0)
    m = np.asarray(valid, bool)
    amb &= m[:, 1:-1, 1:-1] & m[:, 1:-1, 2:] & m[:, 1:-1, :-2] & m[:, 2:, 1:-1] & m[:, :-2, 1:-1]
    bound[:, 1:-1, 1:-1] = np.where(np.isfinite(b), b, 0)
    ambiguous[:, 1:-1, 1:-1] = amb
    return bound, ambiguous


def assert_matches_reference(got, ref, pts, valid, centre, max_ambiguous: float):
    bound, amb = error_budget(pts, valid, centre)
    err = np.abs(got - ref).max(axis=-1)
    assert np.all(err[~amb] <= bound[~amb] + 1e-6), f"max excess {np.max(err[~amb] - bound[~amb])}"
    # Where the outcome is ambiguous the kernel still gives zero or a unit normal equal to +-ref.
    lens = np.linalg.norm(got[amb], axis=-1)
    assert np.all((lens == 0) | (np.abs(lens - 1) < 1e-5))
    assert amb.mean() <= max_ambiguous, f"{amb.mean():.4f} of the pixels are ambiguous"


def test_matches_reference_random_points(device, rng):
    # Unstructured points: every sine between 0 and 1 occurs, so the degeneracy test is exercised.
    B, H, W = 3, 19, 23
    pts = rng.normal(size=(B, H, W, 3)).astype(np.float32)
    pts[0, 4:9, 5:10] = pts[0, 4, 5]  # a block of identical points: zero differences
    valid = rng.random((B, H, W)) >= 0.2
    centre = rng.normal(size=(B, 3)).astype(np.float32) * 3
    got = normals(pts, valid, centre, device=device)
    ref = normals_reference(pts, valid, centre)
    assert got.shape == (B, H, W, 3) and got.dtype == np.float32 and np.all(np.isfinite(got))
    assert_matches_reference(got, ref, pts, valid, centre, max_ambiguous=0.01)
    assert np.count_nonzero(np.linalg.norm(ref, axis=-1)) > 0.2 * B * H * W  # the comparison is not vacuous


def test_matches_reference_smooth_surface(device, rng):
    B, H, W = 2, 24, 32
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    depth = np.stack([2.0 + 0.3 * np.sin(u / 5.0 + k) * np.cos(v / 7.0) for k in range(B)]).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    K = np.tile(np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]], np.float32), (B, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (B, 1, 1))
    T[:, :3, :3] = random_rotations(B, rng)
    T[:, :3, 3] = rng.uniform(-3, 3, size=(B, 3))
    pts = unproject(depth, K, T, device=device)
    centre = T[:, :3, 3].copy()
    got = normals(pts, depth > 0, centre, device=device)
    ref = normals_reference(pts, depth > 0, centre)
    assert_matches_reference(got, ref, pts, depth > 0, centre, max_ambiguous=0.001)
    lens = np.linalg.norm(got, axis=-1)
    assert np.all((lens == 0) | (np.abs(lens - 1) < 1e-5))


def test_real_frame(device, tum_frame):
    depth = tum_frame["depth"][None]
    pts = unproject(depth, tum_frame["K"][None], device=device)
    valid = depth > 0
    got = normals(pts, valid, device=device)
    ref = normals_reference(pts, valid)
    # Kinect depth is quantised and noisy, so grazing, nearly degenerate pixels exist; they are
    # those the error budget marks ambiguous (a small share of the frame).
    assert_matches_reference(got, ref, pts, valid, None, max_ambiguous=0.01)
    nonzero = np.linalg.norm(got, axis=-1) > 0
    assert nonzero.mean() > 0.5
    # Facing the camera at the origin: n . (0 - p) >= 0 everywhere, up to the float32 rounding of
    # the kernel's own sign test (~4 ulps of |p| < 10 m: 4e-6).
    facing = np.einsum("bhwk,bhwk->bhw", got.astype(np.float64), -pts.astype(np.float64))
    assert np.all(facing[nonzero] >= -4e-6)


def plane_depth(n_cam: np.ndarray, dist: float, K: np.ndarray, H: int, W: int) -> np.ndarray:
    """z-depth of the plane {X : n_cam . X = dist} seen by a camera at the origin (float64 math)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return (dist / (rays @ n_cam)).astype(np.float32)


@pytest.mark.parametrize("with_pose", [False, True])
def test_analytic_plane(device, with_pose):
    H, W = 48, 64
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], dtype=np.float32)
    # A plane tilted 30 degrees about x and 20 about y, 2 m from the camera along its normal.
    a, b = np.radians(30.0), np.radians(20.0)
    n_cam = np.array([np.sin(b) * np.cos(a), np.sin(a), np.cos(b) * np.cos(a)])
    depth = plane_depth(n_cam, 2.0, K, H, W)
    assert np.all(depth > 0)
    T = np.eye(4, dtype=np.float32)
    if with_pose:
        T[:3, :3] = random_rotations(1, np.random.default_rng(5))[0]
        T[:3, 3] = [1.0, -2.0, 0.5]
    pts = unproject(depth[None], K[None], T[None], device=device)
    got = normals(pts, np.ones((1, H, W), bool), T[None, :3, 3], device=device)[0]
    # The camera is on the side the plane normal points away from (n_cam . X = 2 > 0 on the
    # plane), so the camera-facing normal is -n_cam, rotated into the world.
    expected = (T[:3, :3].astype(np.float64) @ -n_cam).astype(np.float32)
    inner = got[1:-1, 1:-1]
    # Error budget: depth rounded to float32 (2^-24 relative) and 2 to 4 float32 roundings in
    # unproject and the pose, i.e. ~1e-6 m on points 2-4 m away, against central differences of
    # 2 px * z / fx >= 0.06 m (the plane is foreshortened by cos <= 1 only): normal direction error
    # ~ 2 * 1e-6 / 0.06 ~ 3e-5 per component; 2e-4 leaves room for the pose's extra roundings.
    np.testing.assert_allclose(inner, np.broadcast_to(expected, inner.shape), rtol=0, atol=2e-4)
    assert np.all(got[0] == 0) and np.all(got[-1] == 0) and np.all(got[:, 0] == 0) and np.all(got[:, -1] == 0)


def test_orientation_follows_camera_center(device, rng):
    # A fronto-parallel plane z = 3: seen from the origin the facing normal is -z; from a centre
    # behind the plane (z = 10) it is +z.
    H, W = 6, 7
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    pts = np.stack([u * 0.1, v * 0.1, np.full_like(u, 3.0)], axis=-1)[None]
    valid = np.ones((1, H, W), bool)
    front = normals(pts, valid, device=device)[0, 1:-1, 1:-1]
    back = normals(pts, valid, np.array([[0.2, 0.3, 10.0]], np.float32), device=device)[0, 1:-1, 1:-1]
    np.testing.assert_array_equal(front, np.broadcast_to([0, 0, -1], front.shape))
    np.testing.assert_array_equal(back, np.broadcast_to([0, 0, 1], back.shape))
    # On random points with random centres, every non-zero normal faces its centre.
    B = 4
    pts = rng.normal(size=(B, 12, 13, 3)).astype(np.float32)
    centre = rng.normal(size=(B, 3)).astype(np.float32) * 5
    n = normals(pts, np.ones((B, 12, 13), bool), centre, device=device)
    facing = np.einsum("bhwk,bhwk->bhw", n.astype(np.float64), centre[:, None, None, :] - pts)
    # n . (c - p) is evaluated in float64 here; the kernel decided the sign in float32 with an
    # error of ~1e-6 * |c - p| (|c - p| < 25), so a value below -3e-5 would be a wrong flip.
    assert np.all(facing >= -3e-5)
    assert np.count_nonzero(np.linalg.norm(n, axis=-1)) > 0.5 * B * 10 * 11


def test_zero_where_invalid_border_or_degenerate(device, rng):
    H, W = 9, 10
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)
    pts = np.stack([u * 0.01, v * 0.01, 1.0 + 0.05 * u + 0.02 * v], axis=-1)[None]
    valid = np.ones((1, H, W), bool)
    valid[0, 4, 5] = False
    n = normals(pts, valid, device=device)[0]
    nonzero = np.linalg.norm(n, axis=-1) > 0
    expected = np.zeros((H, W), bool)
    expected[1:-1, 1:-1] = True
    for dv, du in [(0, 0), (0, 1), (0, -1), (1, 0), (-1, 0)]:  # the invalid pixel and its 4-neighbours
        expected[4 + dv, 5 + du] = False
    np.testing.assert_array_equal(nonzero, expected)
    # Degenerate: all points on a line (dy parallel to dx), or all identical (zero differences).
    line = np.stack([u + v, 2 * (u + v), 3 * (u + v)], axis=-1)[None]
    assert np.all(normals(line, valid | True, device=device) == 0)
    same = np.ones((1, H, W, 3), np.float32)
    assert np.all(normals(same, valid | True, device=device) == 0)
    # Non-finite points at valid pixels give zeros (and never NaN) around them.
    bad = pts.copy()
    bad[0, 2, 2] = [np.nan, 0, 1]
    bad[0, 6, 7] = [np.inf, 0, 1]
    nb = normals(bad, valid | True, device=device)[0]
    assert np.all(np.isfinite(nb))
    for r, c in [(2, 2), (6, 7)]:
        for dv, du in [(0, 0), (0, 1), (0, -1), (1, 0), (-1, 0)]:
            assert np.all(nb[r + dv, c + du] == 0)
    np.testing.assert_allclose(nb, normals_reference(bad, valid | True)[0], rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "shape", [(0, 5, 5), (2, 0, 4), (2, 4, 0), (1, 1, 1), (2, 2, 2), (1, 2, 9), (1, 9, 2)]
)
def test_empty_and_tiny_shapes(device, rng, shape):
    pts = rng.normal(size=shape + (3,)).astype(np.float32)
    n = normals(pts, np.ones(shape, bool), device=device)
    assert n.shape == shape + (3,) and n.dtype == np.float32
    assert np.all(n == 0)  # no pixel has all four neighbours inside the image
    np.testing.assert_array_equal(n, normals_reference(pts, np.ones(shape, bool)))


def test_no_valid_pixels(device, rng):
    pts = rng.normal(size=(2, 8, 8, 3)).astype(np.float32)
    assert np.all(normals(pts, np.zeros((2, 8, 8), bool), device=device) == 0)


def test_warp_inputs_give_warp_output(device, rng):
    B, H, W = 2, 10, 12
    pts = rng.normal(size=(B, H, W, 3)).astype(np.float32)
    valid = rng.random((B, H, W)) > 0.2
    centre = rng.normal(size=(B, 3)).astype(np.float32)
    as_np = normals(pts, valid, centre, device=device)
    for p_w in (wp.array(pts, dtype=wp.vec3, device=device), wp.array(pts, dtype=wp.float32, device=device)):
        v_w = wp.array(valid, dtype=wp.bool, device=device)
        out = normals(p_w, v_w, wp.array(centre, dtype=wp.vec3, device=device))
        assert isinstance(out, wp.array) and out.dtype == wp.vec3 and out.shape == (B, H, W)
        np.testing.assert_array_equal(out.numpy(), as_np)


def test_boundary_checks(rng):
    pts = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
    valid = np.ones((2, 5, 6), bool)
    with pytest.raises(ValueError, match="pts3d"):
        normals(pts[..., :2], valid, device="cpu")
    with pytest.raises(ValueError, match="valid: dimension W"):
        normals(pts, valid[:, :, :5], device="cpu")
    with pytest.raises(ValueError, match="bool"):
        normals(pts, valid.astype(np.float32), device="cpu")
    with pytest.raises(ValueError, match="camera_center"):
        normals(pts, valid, np.zeros((3, 3), np.float32), device="cpu")
    with pytest.raises(ValueError, match="camera_center: contains NaN"):
        normals(pts, valid, np.array([[0, 0, np.nan], [0, 0, 0]], np.float32), device="cpu")
