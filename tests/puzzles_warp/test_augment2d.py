"""Pose-consistent 2D augmentation (puzzles_warp.augment2d): the camera change reproduces the
paper's image warp, perspective keeps the image centre, gates follow their probabilities."""

from __future__ import annotations

import math

import numpy as np
import pytest

from puzzles_warp import augment2d
from puzzles_warp import rng as prng
from puzzles_warp.augment2d import Aug2D
from puzzles_warp.camera import make_pose, project, rodrigues
from puzzles_warp.params import ClipParams

OUT_HW = (48, 64)
C0 = np.array([(OUT_HW[1] - 1) / 2, (OUT_HW[0] - 1) / 2])


def cameras(g: np.random.Generator, V: int, square=True):
    f = g.uniform(40, 120, V)
    fy = f if square else f * g.uniform(0.8, 1.2, V)
    K = np.zeros((V, 3, 3))
    K[:, 0, 0], K[:, 1, 1] = f, fy
    K[:, 0, 2] = g.uniform(20, 44, V)
    K[:, 1, 2] = g.uniform(15, 33, V)
    K[:, 2, 2] = 1
    axes = g.normal(size=(V, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    poses = make_pose(rodrigues(axes, g.uniform(0, np.pi, V)), g.normal(size=(V, 3)))
    return K, poses


def points_in_front(g, K, pose, n=50):
    """World points that the camera sees at depths 1..5 m."""
    u = g.uniform(0, OUT_HW[1], n)
    v = g.uniform(0, OUT_HW[0], n)
    z = g.uniform(1, 5, n)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def aug_of(roll_deg, scale, shift, persp=None) -> Aug2D:
    V = len(roll_deg)
    persp_axis = np.tile([1.0, 0.0, 0.0], (V, 1)) if persp is None else persp[0]
    persp_deg = np.zeros(V) if persp is None else persp[1]
    return Aug2D(
        affine=np.ones(V, bool), roll_deg=np.asarray(roll_deg, float), scale=np.asarray(scale, float),
        shift=np.asarray(shift, float), perspective=persp_deg != 0, persp_axis=persp_axis, persp_deg=persp_deg,
        persp_target=np.zeros(V),
    )


def test_affine_camera_reproduces_similarity_about_centre(rng):
    """fx = fy: x' = s R(-alpha) (x - c0) + c0 + t for every world point, with R(a) the 2D rotation
    [[cos a, -sin a], [sin a, cos a]] in image coordinates. float64 throughout: 1e-8 px."""
    V = 16
    K, poses = cameras(rng, V)
    roll = rng.uniform(-45, 45, V)
    roll[0] = 0.0
    scale = rng.uniform(0.8, 1.0, V)
    shift = rng.uniform(-0.2, 0.2, (V, 2)) * [OUT_HW[1], OUT_HW[0]]
    K2, P2 = augment2d.apply(K, poses, aug_of(roll, scale, shift), OUT_HW)
    for v in range(V):
        X = points_in_front(rng, K[v], poses[v])
        x, _ = project(X, K[v], poses[v])
        x2, z2 = project(X, K2[v], P2[v])
        a = np.radians(roll[v])
        Rm = np.array([[np.cos(-a), -np.sin(-a)], [np.sin(-a), np.cos(-a)]])
        expected = scale[v] * (x - C0) @ Rm.T + C0 + shift[v]
        np.testing.assert_allclose(x2, expected, atol=1e-8)
        assert np.all(z2 > 0)
        # A roll and a zoom: the camera centre stays, and the rotation is about the optical axis.
        np.testing.assert_allclose(P2[v, :3, 3], poses[v, :3, 3], atol=1e-12)
        np.testing.assert_allclose(P2[v, :3, 2], poses[v, :3, 2], atol=1e-12)
        np.testing.assert_allclose(K2[v, 0, 0], scale[v] * K[v, 0, 0])


def test_affine_camera_is_rigid_and_zero_skew_for_non_square_pixels(rng):
    V = 8
    K, poses = cameras(rng, V, square=False)
    K2, P2 = augment2d.apply(K, poses, aug_of(rng.uniform(-45, 45, V), rng.uniform(0.8, 1, V),
                                              rng.uniform(-5, 5, (V, 2))), OUT_HW)
    R = P2[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.all(K2[:, 0, 1] == 0) and np.all(K2[:, 1, 0] == 0)
    np.testing.assert_array_equal(K2[:, 2], np.tile([0, 0, 1], (V, 1)))


def test_perspective_keeps_image_centre(rng):
    """The world point that the pre-perspective camera sees at the image centre stays there."""
    V = 12
    K, poses = cameras(rng, V)
    beta = rng.uniform(0, 2 * np.pi, V)
    axis = np.stack([np.cos(beta), np.sin(beta), np.zeros(V)], -1)
    phi = rng.uniform(1, 20, V)
    roll = rng.uniform(-45, 45, V)
    scale = rng.uniform(0.8, 1.0, V)
    shift = rng.uniform(-8, 8, (V, 2))
    K_aff, P_aff = augment2d.apply(K, poses, aug_of(roll, scale, shift), OUT_HW)
    K2, P2 = augment2d.apply(K, poses, aug_of(roll, scale, shift, (axis, phi)), OUT_HW)
    for v in range(V):
        ray = np.array([(C0[0] - K_aff[v, 0, 2]) / K_aff[v, 0, 0], (C0[1] - K_aff[v, 1, 2]) / K_aff[v, 1, 1], 1.0])
        for z in (0.5, 2.0, 10.0):
            X = P_aff[v, :3, :3] @ (ray * z) + P_aff[v, :3, 3]
            uv, _ = project(X, K2[v], P2[v])
            np.testing.assert_allclose(uv, C0, atol=1e-8)
        # The extra rotation is phi about the in-plane axis (camera frame), centre unchanged.
        Rrel = P_aff[v, :3, :3].T @ P2[v, :3, :3]
        np.testing.assert_allclose(Rrel @ axis[v], axis[v], atol=1e-12)
        assert np.degrees(np.arccos((np.trace(Rrel) - 1) / 2)) == pytest.approx(phi[v], abs=1e-6)
        np.testing.assert_allclose(P2[v, :3, 3], poses[v, :3, 3], atol=1e-12)
        # Not the identity warp: other pixels move.
        X = points_in_front(rng, K_aff[v], P_aff[v], 10)
        assert np.max(np.abs(project(X, K2[v], P2[v])[0] - project(X, K_aff[v], P_aff[v])[0])) > 0.1


def test_gates_follow_probabilities():
    """Binomial fractions within 5 standard errors, sqrt(p (1 - p) / n), n = 20 000 views."""
    n = 20_000
    keys = prng.view_keys(prng.clip_keys(np.arange(n // 8)), 8).reshape(-1)
    K = np.tile(np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]), (n, 1, 1))
    for pa, pp in ((0.3, 0.1), (0.75, 0.5)):
        a = augment2d.sample(keys, ClipParams(resolution=OUT_HW, affine_prob=pa, perspective_prob=pp), K)
        for frac, p in ((a.affine.mean(), pa), (a.perspective.mean(), pp)):
            assert abs(frac - p) < 5 * math.sqrt(p * (1 - p) / n)
        # The two gates are drawn independently.
        both = np.mean(a.affine & a.perspective)
        assert abs(both - pa * pp) < 5 * math.sqrt(pa * pp * (1 - pa * pp) / n)
        # Off-gate views carry the identity; on-gate values lie in their paper ranges.
        assert np.all(a.roll_deg[~a.affine] == 0) and np.all(a.scale[~a.affine] == 1)
        assert np.all(a.shift[~a.affine] == 0) and np.all(a.persp_deg[~a.perspective] == 0)
        assert np.all(np.abs(a.roll_deg) <= 45) and np.all((a.scale >= 0.8) & (a.scale <= 1.0))
        assert np.all(np.abs(a.shift) <= 0.2 * np.array([OUT_HW[1], OUT_HW[0]]) + 1e-12)
        assert np.all((a.persp_deg >= 0) & (a.persp_deg <= np.degrees(np.arctan(0.5)) + 1e-12))
        np.testing.assert_allclose(a.persp_axis[:, 2], 0)
        np.testing.assert_allclose(np.linalg.norm(a.persp_axis, axis=1), 1.0)
        # Roll uniform on [-45, 45]: mean 0 (standard error 45 / sqrt(3 n_on)).
        on = a.roll_deg[a.affine]
        assert abs(on.mean()) < 5 * 45 / math.sqrt(3 * len(on))


def test_zero_probabilities_give_identity(rng):
    n = 200
    keys = prng.view_keys(prng.clip_keys(np.arange(n)), 1)[:, 0]
    K, poses = cameras(rng, n)
    p = ClipParams(resolution=OUT_HW, affine_prob=0.0, perspective_prob=0.0)
    a = augment2d.sample(keys, p, K)
    assert not a.affine.any() and not a.perspective.any()
    assert all(a.meta(i) is None for i in range(n))
    K2, P2 = augment2d.apply(K, poses, a, OUT_HW)
    # (c - c0) + c0 and the perspective re-centring round in float64: a few ulps of ~50 px.
    np.testing.assert_allclose(K2, K, rtol=0, atol=1e-11)
    np.testing.assert_allclose(P2, poses, rtol=0, atol=1e-12)


def test_meta_describes_applied_augmentation():
    a = aug_of([10.0, 0.0], [0.9, 1.0], [[1.0, 2.0], [0.0, 0.0]],
               (np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), np.array([3.0, 0.0])))
    m = a.meta(0)
    assert m == {"roll_deg": 10.0, "scale": 0.9, "shift_px": [1.0, 2.0],
                 "perspective_axis": [0.0, 1.0, 0.0], "perspective_deg": 3.0}
    a.affine[1] = False
    assert a.meta(1) is None


@pytest.mark.parametrize("focal", [150.0, 817.0, 3000.0])
@pytest.mark.parametrize("hw", [(224, 224), (160, 288)])
def test_perspective_moves_corners_as_far_as_its_distortion(focal, hw, rng):
    """torchvision's RandomPerspective(d) moves each corner at most d * W/2 in x and d * H/2 in y
    (paper appendix: d = 0.1). The tilt is solved for that bound, measured here on the realised
    warp: the first-order tilt moved corners 1.4-2.7x as far, and further the longer the focal."""
    H, W = hw
    V = 400
    keys = prng.view_keys(prng.clip_keys(np.arange(V)), 1)[:, 0]
    params = ClipParams(resolution=hw, affine_prob=0.5, perspective_prob=1.0, perspective_distortion=0.1)
    K = np.tile(np.array([[focal, 0, (W - 1) / 2 + 7], [0, focal * 1.05, (H - 1) / 2 - 5], [0, 0, 1]]), (V, 1, 1))
    aug = augment2d.sample(keys, params, K)
    before = Aug2D(**{**vars(aug), "perspective": np.zeros(V, bool), "persp_deg": np.zeros(V)})
    K0, P0 = augment2d.apply(K, np.tile(np.eye(4), (V, 1, 1)), before, hw)
    K1, P1 = augment2d.apply(K, np.tile(np.eye(4), (V, 1, 1)), aug, hw)
    # Output pixel -> the same view before its perspective stage.
    Hm = K0 @ np.swapaxes(P0[:, :3, :3], 1, 2) @ P1[:, :3, :3] @ np.linalg.inv(K1)
    corners = np.array([[-0.5, W - 0.5, -0.5, W - 0.5], [-0.5, -0.5, H - 0.5, H - 0.5], [1.0] * 4])
    h = Hm @ corners
    dx = np.abs(h[:, 0] / h[:, 2] - corners[0]) / (W / 2)
    dy = np.abs(h[:, 1] / h[:, 2] - corners[1]) / (H / 2)
    realised = np.maximum(dx, dy).max(axis=1)
    u = prng.uniform(keys, prng.PERSP, 2)[:, 1]
    # The tilt is interpolated on a grid of 64 tilts: a few hundredths of a pixel.
    np.testing.assert_allclose(realised, 0.1 * u, rtol=0, atol=0.05 / (min(H, W) / 2))
    assert realised.max() <= 0.1 + 1e-3
