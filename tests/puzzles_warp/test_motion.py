"""Camera motion (puzzles_warp.motion): the sampled angles and axes, the centroid rotation, and the
candidate choice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from puzzles_warp import rng as prng
from puzzles_warp.camera import make_pose, project, rotation_angle_deg
from puzzles_warp.motion import centroid_rotation, choose_candidate, sample_rotations
from puzzles_warp.params import ClipParams

VIEWS = 20_000


@pytest.fixture(scope="module")
def view_keys():
    return prng.view_keys(prng.clip_keys(np.arange(VIEWS // 8)), 8).reshape(-1)


@pytest.mark.parametrize("lo, hi, sigma", [(30.0, 90.0, 5.0), (10.0, 20.0, 0.0), (45.0, 45.0, 3.0)])
def test_angles_are_uniform_plus_gaussian(view_keys, lo, hi, sigma):
    """theta ~ U(lo, hi) + N(0, sigma^2): mean (lo + hi) / 2, variance (hi - lo)^2 / 12 + sigma^2.

    Tolerances: 5 standard errors of the sample mean (sqrt(var / n)) and of the sample variance
    (sqrt((mu4 - var^2) / n), mu4 the fourth central moment of the sum: (hi-lo)^4 / 80 + 6
    (hi-lo)^2 sigma^2 / 12 + 3 sigma^4), n = 20 000 views x 8 candidates.
    """
    p = ClipParams(theta_range_deg=(lo, hi), theta_sigma_deg=sigma, rotation_candidates=8)
    axes, angles = sample_rotations(view_keys, p)
    assert axes.shape == (VIEWS, 8, 3) and angles.shape == (VIEWS, 8)
    theta = np.degrees(angles).ravel()
    n = theta.size
    var = (hi - lo) ** 2 / 12 + sigma**2
    mu4 = (hi - lo) ** 4 / 80 + 6 * (hi - lo) ** 2 / 12 * sigma**2 + 3 * sigma**4
    assert abs(theta.mean() - (lo + hi) / 2) < 5 * math.sqrt(var / n)
    assert abs(theta.var() - var) < 5 * math.sqrt(max(mu4 - var**2, 1e-30) / n) + 1e-9
    if sigma == 0:
        assert theta.min() >= lo and theta.max() <= hi


def test_axes_uniform_on_sphere(view_keys):
    axes, _ = sample_rotations(view_keys, ClipParams(rotation_candidates=4))
    a = axes.reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-12)
    n = len(a)
    # Coordinates of a uniform unit vector: mean 0, variance 1/3 -> 5 standard errors sqrt(1 / (3n)).
    assert np.max(np.abs(a.mean(axis=0))) < 5 * math.sqrt(1 / (3 * n))
    np.testing.assert_allclose((a**2).mean(axis=0), 1 / 3, atol=5 * math.sqrt(4 / 45 / n))


def test_candidates_differ_and_are_deterministic(view_keys):
    p = ClipParams(rotation_candidates=8)
    a1, t1 = sample_rotations(view_keys[:10], p)
    a2, t2 = sample_rotations(view_keys[:10], p)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(t1, t2)
    assert len(np.unique(t1)) == t1.size


def random_pose(g: np.random.Generator) -> np.ndarray:
    axis = g.normal(size=3)
    axis /= np.linalg.norm(axis)
    from puzzles_warp.camera import rodrigues

    return make_pose(rodrigues(axis, g.uniform(0, np.pi)), g.normal(size=3))


def test_centroid_rotation_keeps_centroid_pixel_and_is_rigid(rng):
    V, C = 4, 6
    poses = np.stack([random_pose(rng) for _ in range(V)])
    K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])
    # Centroids in front of each camera.
    cam_pts = np.stack([rng.uniform(-0.5, 0.5, V), rng.uniform(-0.5, 0.5, V), rng.uniform(1.0, 4.0, V)], -1)
    centroid = np.einsum("vij,vj->vi", poses[:, :3, :3], cam_pts) + poses[:, :3, 3]
    axes = rng.normal(size=(V, C, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.radians(rng.uniform(30, 90, (V, C)))
    out = centroid_rotation(poses, centroid, axes, angles)
    assert out.shape == (V, C, 4, 4)
    for v in range(V):
        uv0, z0 = project(centroid[v], K, poses[v])
        for c in range(C):
            T = out[v, c]
            R = T[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
            np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
            # The centroid keeps its camera coordinates: same pixel, same depth.
            uv, z = project(centroid[v], K, T)
            np.testing.assert_allclose(uv, uv0, atol=1e-9)
            assert z == pytest.approx(z0, rel=1e-12)
            # The camera orbits the centroid: same distance, turned by the sampled angle.
            c0 = poses[v, :3, 3]
            assert np.linalg.norm(T[:3, 3] - centroid[v]) == pytest.approx(np.linalg.norm(c0 - centroid[v]))
            assert rotation_angle_deg(R @ poses[v, :3, :3].T) == pytest.approx(np.degrees(angles[v, c]), abs=1e-6)
            # Paper eq. 5: T_rot = [[R_n, c - R_n c], [0, 1]] applied on the left of the camera-to-world pose.
            Rn = R @ poses[v, :3, :3].T
            np.testing.assert_allclose(Rn @ axes[v, c], axes[v, c], atol=1e-12)  # about the sampled axis
            np.testing.assert_allclose(T[:3, 3], Rn @ c0 + centroid[v] - Rn @ centroid[v], atol=1e-12)


def test_zero_angle_is_identity(rng):
    pose = random_pose(rng)
    out = centroid_rotation(pose[None], np.array([[1.0, 2.0, 3.0]]), np.array([[[0.0, 0.0, 1.0]]]), np.zeros((1, 1)))
    np.testing.assert_allclose(out[0, 0], pose, atol=1e-12)


def test_choose_candidate():
    p = ClipParams(min_front_cov=0.5, min_img_cov=0.6)
    front = np.array([
        [0.9, 0.7, 0.95, 0.2],   # 2 fails ImgCov (0.5), 3 fails FrontCov (0.2)
        [0.4, 0.3, 0.1, 0.45],   # nothing passes front
        [0.8, 0.8, 0.8, 0.8],    # ties: earliest
        [0.5, 0.99, 0.6, 0.7],   # threshold is inclusive
    ])
    img = np.array([
        [0.6, 0.9, 0.5, 1.0],
        [1.0, 1.0, 1.0, 1.0],
        [0.7, 0.7, 0.7, 0.7],
        [0.6, 0.59, 0.6, 0.65],
    ])
    best, passes = choose_candidate(front, img, p)
    np.testing.assert_array_equal(passes, [[1, 1, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1], [1, 0, 1, 1]])
    # Row 0: min(front, img) = 0.6, 0.7 -> candidate 1. Row 3: 0.5, -, 0.6, 0.65 -> 3.
    assert best.tolist() == [1, -1, 0, 3]
    # Batched leading dimensions.
    b2, _ = choose_candidate(front.reshape(2, 2, 4), img.reshape(2, 2, 4), p)
    assert b2.tolist() == [[1, -1], [0, 3]]
