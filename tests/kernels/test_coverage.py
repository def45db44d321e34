"""coverage: Warp kernel vs NumPy twin, analytic cases of FrontCov / ImgCov, edge cases, checks.

Exactness: the kernel module is compiled without FMA contraction and evaluates the same float32
expressions in the same order as the twin (IEEE-rounded +, *, /, sqrt and floor on CPU and CUDA),
so every per-point decision is the same; the counts are integers (order-free atomic sums) and the
final division is one float32 division in both. The comparisons with the twin are therefore exact.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from puzzles_warp.kernels.coverage import coverage, coverage_pairs, coverage_reference


def rotation(axis, deg: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = np.deg2rad(deg)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def pose(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T.astype(np.float32)


def intrinsics(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float32)


H, W = 40, 60
K0 = intrinsics(50, 50, (W - 1) / 2, (H - 1) / 2)


def plane(n_side=20, z=2.0, half_width=None):
    """Grid of points on the plane z = const of the identity camera, inside its image (the
    frustum half-width at depth z is z * W / (2 fx) = 0.6 z), with normals towards the camera."""
    hw = 0.9 * z * (W / 2) / 50 if half_width is None else half_width
    hh = 0.9 * z * (H / 2) / 50
    xs, ys = np.meshgrid(np.linspace(-hw, hw, n_side), np.linspace(-hh, hh, n_side))
    pts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1).astype(np.float32)
    normals = np.tile(np.float32([0, 0, -1]), (len(pts), 1))
    return pts, normals


def score(pts, normals, poses, theta=100.0, K=K0, **kw):
    poses = np.asarray(poses, dtype=np.float32).reshape(-1, 4, 4)
    Ks = np.tile(K, (len(poses), 1, 1))
    return coverage(pts, normals, Ks, poses, H, W, theta, **kw)


def test_analytic_cases(device):
    pts, normals = plane()
    facing = pose()
    behind = pose(rotation([0, 1, 0], 180.0), (0.0, 0.0, 4.0))  # at z = 4 looking back at the plane
    away = pose(rotation([0, 1, 0], 180.0))  # at the origin looking along -z
    front, img = score(pts, normals, [facing, behind, away], device=device)
    # Counts divided by 400 points: exact fractions 1 and 0 in float32.
    np.testing.assert_array_equal(front, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(img, [1.0, 1.0, 0.0])

    # About twice as wide as the frustum (|x| < 1.2 at z = 2): columns at x = -2.28 + 0.24 k, of
    # which k = 5..14 (|x| <= 1.08, 3 pixels clear of the edge) are inside: exactly half.
    wide, wide_n = plane(half_width=2.28)
    assert (np.abs(wide[:, 0]) < 1.2).mean() == 0.5
    front, img = score(wide, wide_n, [facing], device=device)
    np.testing.assert_array_equal(img, [0.5])
    np.testing.assert_array_equal(front, [1.0])  # front-facing is not limited to the frustum


def test_theta_threshold(device):
    # One point on the optical axis whose normal is 60 deg off the direction to the camera.
    pts = np.float32([[0, 0, 2]])
    normals = np.float32([[np.sin(np.pi / 3), 0, -np.cos(np.pi / 3)]]) * 3.0  # length is ignored
    for theta, expect in ((50.0, 0.0), (70.0, 1.0), (100.0, 1.0), (180.0, 1.0), (0.0, 0.0)):
        front, img = score(pts, normals, [pose()], theta=theta, device=device)
        assert front[0] == expect and img[0] == 1.0, theta
    # Facing exactly away is front-facing for no theta below 180 deg.
    front, _ = score(pts, np.float32([[0, 0, 1]]), [pose()], theta=179.0, device=device)
    assert front[0] == 0.0


def test_zero_normals_and_points_behind(device):
    pts, normals = plane(n_side=10)
    normals[::2] = 0.0  # invalid for FrontCov: out of numerator and denominator
    normals[1] = np.nan
    front, img = score(pts, normals, [pose()], device=device)
    assert front[0] == 1.0 and img[0] == 1.0
    front, img = score(pts, np.zeros_like(normals), [pose()], device=device)
    assert front[0] == 0.0 and img[0] == 1.0
    # Camera between two planes, both with normals pointing at it: the 100 points behind it are
    # neither front-facing (whatever their normal says) nor in the image, but count as points.
    back = pts.copy()
    back[:, 2] = -2.0
    both = np.concatenate([pts, back])
    both_n = np.concatenate(
        [np.tile(np.float32([0, 0, -1]), (100, 1)), np.tile(np.float32([0, 0, 1]), (100, 1))]
    )
    front, img = score(both, both_n, [pose()], device=device)
    assert front[0] == 0.5 and img[0] == 0.5


@pytest.fixture(params=[None, True], ids=["default", "packed"])
def packing(request, monkeypatch):
    """Host inputs as the device's default takes them (CUDA: packed into one upload), then packed on
    any device (so that the CPU runs CUDA's upload path too)."""
    import importlib

    # (the package's ``coverage`` is the function; its module holds the switch)
    monkeypatch.setattr(importlib.import_module("puzzles_warp.kernels.coverage"), "PACK_UPLOADS", request.param)
    return request.param


def test_batched_candidates_with_ranges(device, rng, packing):
    """Many candidates with ranges of various lengths (0, 1, across the 32-point chunk size and
    beyond 32 * 256 points, where chunks grow) in one launch vs the twin and vs one-by-one calls."""
    P = 12000
    pts = rng.normal(loc=(0, 0, 3), scale=(1.5, 1.0, 1.0), size=(P, 3)).astype(np.float32)
    normals = rng.normal(size=(P, 3)).astype(np.float32)
    normals[rng.random(P) < 0.1] = 0.0
    pts[rng.choice(P, 4, replace=False)] = [[np.nan, 0, 1], [0, np.inf, 2], [0, 0, 0], [0, 0, -1]]
    lengths = [0, 1, 31, 32, 33, 64, 255, 1000, 9000, P]
    starts = [min(int(rng.integers(0, P - n + 1)), P - n) for n in lengths]
    ranges = np.array([[s, s + n] for s, n in zip(starts, lengths)], dtype=np.int64)
    C = len(lengths)
    poses = np.stack(
        [pose(rotation(rng.normal(size=3), rng.uniform(0, 60)), rng.normal(size=3) * 0.5) for _ in range(C)]
    )
    Ks = np.stack(
        [
            intrinsics(rng.uniform(30, 80), rng.uniform(30, 80), rng.uniform(20, 40), rng.uniform(10, 30))
            for _ in range(C)
        ]
    )
    front, img = coverage(pts, normals, Ks, poses, H, W, 100.0, point_ranges=ranges, device=device)
    ref_front, ref_img = coverage_reference(pts, normals, Ks, poses, H, W, 100.0, point_ranges=ranges)
    assert front.dtype == img.dtype == np.float32 and front.shape == img.shape == (C,)
    np.testing.assert_array_equal(front, ref_front)
    np.testing.assert_array_equal(img, ref_img)
    assert front[0] == img[0] == 0.0  # empty range
    assert 0.0 < img[-1] < 1.0 and 0.0 < front[-1] < 1.0  # the case is not degenerate
    for c in (2, 7, 8):
        one = coverage(
            pts[ranges[c, 0] : ranges[c, 1]],
            normals[ranges[c, 0] : ranges[c, 1]],
            Ks[c : c + 1],
            poses[c : c + 1],
            H,
            W,
            device=device,
        )
        assert one[0][0] == front[c] and one[1][0] == img[c]
    # Without ranges every candidate scores all P points.
    got = coverage(pts, normals, Ks, poses, H, W, 80.0, device=device)
    ref = coverage_reference(pts, normals, Ks, poses, H, W, 80.0)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])


def test_pairs_take_starts_and_lengths_as_the_kernel_takes_ranges(device, rng):
    """coverage_pairs (the pipeline's host path: starts and lengths, no checks) against the kernel
    with the same ranges: exact, as the twin is (same float32 expressions)."""
    P = 5000
    pts = rng.normal(loc=(0, 0, 3), scale=(1.5, 1.0, 1.0), size=(P, 3)).astype(np.float32)
    normals = rng.normal(size=(P, 3)).astype(np.float32)
    normals[rng.random(P) < 0.1] = 0.0
    normals[7] = [np.nan, 0, 1]
    pts[rng.choice(P, 4, replace=False)] = [[np.nan, 0, 1], [0, np.inf, 2], [0, 0, 0], [0, 0, -1]]
    lengths = np.array([0, 1, 31, 144, 144, 1000, P])
    starts = np.array([min(int(rng.integers(0, P - n + 1)), P - n) for n in lengths])
    C = len(lengths)
    poses = np.stack([pose(rotation(rng.normal(size=3), rng.uniform(0, 60)), rng.normal(size=3) * 0.5)
                      for _ in range(C)])
    Ks = np.stack([intrinsics(rng.uniform(30, 80), rng.uniform(30, 80), rng.uniform(20, 40), rng.uniform(10, 30))
                   for _ in range(C)])
    got = coverage_pairs(pts, normals, Ks, poses, starts, lengths, H, W, 100.0)
    dev = coverage(pts, normals, Ks, poses, H, W, 100.0, point_ranges=np.stack([starts, starts + lengths], 1),
                   device=device)
    for g, d in zip(got, dev):
        assert g.dtype == np.float32 and g.shape == (C,)
        np.testing.assert_array_equal(g, d)
    assert got[0][0] == got[1][0] == 0.0 and 0.0 < got[1][-1] < 1.0 and 0.0 < got[0][-1] < 1.0
    e = coverage_pairs(pts[:0], normals[:0], Ks, poses, np.zeros(C, np.int64), np.zeros(C, np.int64), H, W, 100.0)
    assert e[0].shape == (C,) and not e[0].any() and not e[1].any()


def point_map_normals(pts: np.ndarray) -> np.ndarray:
    """Normals of an HxWx3 point map by central differences, oriented towards the camera at the
    origin; zero where a neighbour is invalid (NaN) or at the border."""
    n = np.zeros_like(pts)
    du = pts[1:-1, 2:] - pts[1:-1, :-2]
    dv = pts[2:, 1:-1] - pts[:-2, 1:-1]
    c = np.cross(du, dv)
    c *= -np.sign(np.sum(c * pts[1:-1, 1:-1], axis=-1, keepdims=True))
    n[1:-1, 1:-1] = np.nan_to_num(c, nan=0.0)
    return n


def test_real_frame(device, tum_frame):
    depth, K = tum_frame["depth"], tum_frame["K"]
    Hf, Wf = depth.shape
    v, u = np.mgrid[0:Hf, 0:Wf]
    ok = depth > 0
    z = np.where(ok, depth, np.nan).astype(np.float64)
    pmap = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1).astype(np.float32)
    nmap = point_map_normals(pmap)
    pts, normals = pmap[ok], nmap[ok]
    centroid = pts.astype(np.float64).mean(axis=0)
    poses = [pose()]
    for axis, deg in (([0, 1, 0], 30.0), ([1, 0, 0], -45.0), ([0, 1, 0], 90.0), ([0, 1, 0], 180.0)):
        R = rotation(axis, deg)  # candidate rotations about the centroid, as in paper eqs. 4-6
        poses.append(pose(R, centroid - R @ centroid))
    poses = np.stack(poses)
    Ks = np.tile(K, (len(poses), 1, 1))
    front, img = coverage(pts, normals, Ks, poses, Hf, Wf, 100.0, device=device)
    ref_front, ref_img = coverage_reference(pts, normals, Ks, poses, Hf, Wf, 100.0)
    np.testing.assert_array_equal(front, ref_front)
    np.testing.assert_array_equal(img, ref_img)
    # The source camera sees every point at its own pixel, and (normals oriented towards it) as
    # front-facing wherever the normal is valid.
    assert img[0] == 1.0 and front[0] == 1.0
    # Orbiting the centroid keeps the scene in view (measured: ImgCov 0.90..0.97) but turns its
    # surfaces away: FrontCov falls with the angle about y (measured 1, 0.98, 0.76, 0.30 at 0, 30,
    # 90, 180 deg).
    assert np.all(img[1:] > 0.8) and front[0] > front[1] > front[3] > front[4]


@pytest.mark.parametrize("P,C,h,w", [(0, 3, H, W), (10, 0, H, W), (10, 2, 1, 1), (10, 2, 0, W)])
def test_empty_sizes(device, rng, P, C, h, w, packing):
    pts = rng.uniform((-0.1, -0.1, 1), (0.1, 0.1, 2), size=(P, 3)).astype(np.float32)
    normals = np.tile(np.float32([0, 0, -1]), (P, 1))
    Ks = np.tile(intrinsics(1, 1, (w - 1) / 2, (h - 1) / 2), (C, 1, 1))
    poses = np.tile(np.eye(4, dtype=np.float32), (C, 1, 1))
    front, img = coverage(pts, normals, Ks, poses, h, w, device=device)
    assert front.shape == img.shape == (C,)
    ref = coverage_reference(pts, normals, Ks, poses, h, w)
    np.testing.assert_array_equal(front, ref[0])
    np.testing.assert_array_equal(img, ref[1])
    if P and C:
        # 1x1 image: |x / z| < 0.5 puts every point in the single pixel; h = 0: nothing inside.
        assert np.all(front == 1.0) and np.all(img == (1.0 if h else 0.0))
    else:
        assert np.all(front == 0.0) and np.all(img == 0.0)
    # Warp callers get Warp arrays of the same values, empty ones included.
    wf, wi = coverage(wp.array(pts, dtype=wp.vec3, device=device), normals, Ks, poses, h, w, device=device)
    assert isinstance(wf, wp.array) and isinstance(wi, wp.array) and wf.shape == wi.shape == (C,)
    np.testing.assert_array_equal(wf.numpy(), front)
    np.testing.assert_array_equal(wi.numpy(), img)


def test_warp_inputs_give_warp_outputs(device):
    pts, normals = plane()
    poses = np.stack([pose(), pose(rotation([0, 1, 0], 180.0))])
    ranges = np.array([[0, 400], [0, 200]], dtype=np.int32)
    got = coverage(
        wp.array(pts, dtype=wp.vec3, device=device),
        wp.array(normals, dtype=wp.float32, device=device),  # float32 [P, 3] layout is accepted
        wp.array(np.tile(K0, (2, 1, 1)), dtype=wp.mat33, device=device),
        wp.array(poses, dtype=wp.mat44, device=device),
        H,
        W,
        point_ranges=wp.array(ranges, dtype=wp.int32, device=device),
    )
    assert all(isinstance(g, wp.array) for g in got)
    np.testing.assert_array_equal(got[0].numpy(), [1.0, 0.0])
    np.testing.assert_array_equal(got[1].numpy(), [1.0, 0.0])


def test_rejects_bad_input():
    pts, normals = plane(n_side=2)
    ok = dict(points=pts, normals=normals, K=K0[None], camera_pose=pose()[None], height=H, width=W)
    cases = [
        (dict(normals=normals[:3]), "normals"),
        (dict(points=pts[:, :2]), "points"),
        (dict(K=np.stack([K0, K0])), "camera_pose"),
        (dict(height=-2), "height"),
        (dict(K=intrinsics(-50, 50, 1, 1)[None]), "K"),
        (dict(camera_pose=np.full((1, 4, 4), np.nan, np.float32)), "camera_pose"),
        (dict(camera_pose=pose(rotation([1, 0, 0], 10) * 1.1)[None]), "camera_pose"),
        (dict(theta_valid_deg=-1.0), "theta_valid_deg"),
        (dict(theta_valid_deg=181.0), "theta_valid_deg"),
        (dict(point_ranges=np.array([[0, 5]])), "point_ranges"),
        (dict(point_ranges=np.array([[2, 1]])), "point_ranges"),
        (dict(point_ranges=np.array([0, 4])), "point_ranges"),
    ]
    for change, field in cases:
        with pytest.raises(ValueError, match=field):
            coverage(**{**ok, **change}, device="cpu")
