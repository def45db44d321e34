"""The built-in procedural scene: exact depth, view-independent colour, trajectories, holes, Frames.

The scene is the ground truth of the augmentation's consistency tests, so these tests check it
against independent computations: the ray-cast depth against the signed-distance formulas of
``surface_distance`` (and those against ray casting from the query point), colours of the same
world point seen from different cameras, and overlap by reprojection.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from puzzles_warp import samples
from puzzles_warp.samples import SampleScene, intrinsics, sample_arrays, sample_frames, trajectory

KINDS = ("orbit", "loop", "line", "cut")

# Relative tolerance of "this unprojected point lies on a surface". Depth is computed in float64
# and rounded once to float32 (relative error <= 2**-24 ~ 6e-8); the unprojected point moves by
# that fraction of the ray length, |ray| <= 1.6 depth for a 60 degree field of view. 1e-6 is
# ~10x that bound and still 100x tighter than the 1e-4 that the augmentation's checks rely on.
ON_SURFACE_REL = 1e-6


# --------------------------------------------------------------------------------------------------
# Helpers (plain float64 NumPy, independent of the module under test)
# --------------------------------------------------------------------------------------------------


def unproject(depth, K, pose):
    """World points [H, W, 3] of pixel centres at their depth."""
    d = np.asarray(depth, np.float64)
    K = np.asarray(K, np.float64)
    T = np.asarray(pose, np.float64)
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    return cam @ T[:3, :3].T + T[:3, 3]


def project(X, K, pose):
    """Continuous pixel position (u, v) and camera z of world points."""
    K = np.asarray(K, np.float64)
    T = np.asarray(pose, np.float64)
    cam = (np.asarray(X, np.float64) - T[:3, 3]) @ T[:3, :3]
    z = cam[..., 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    return K[0, 0] * cam[..., 0] / safe + K[0, 2], K[1, 1] * cam[..., 1] / safe + K[1, 2], z


def reproject(a, i, j, rel=0.02):
    """Valid pixels of frame i seen by frame j (nearest pixel, depth within ``rel``).

    Returns (mask over i's valid pixels, their nearest pixel (v, u) in j)."""
    valid = a["depth"][i] > 0
    X = unproject(a["depth"][i], a["K"][i], a["camera_pose"][i])[valid]
    u, v, z = project(X, a["K"][j], a["camera_pose"][j])
    H, W = a["depth"].shape[1:]
    ui = np.floor(u + 0.5).astype(np.int64)
    vi = np.floor(v + 0.5).astype(np.int64)
    inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    ok = np.zeros(len(X), bool)
    dj = a["depth"][j][vi[inside], ui[inside]]
    ok[inside] = (dj > 0) & (np.abs(dj - z[inside]) < rel * z[inside])
    return ok, vi, ui


def overlap(a, i, j):
    return float(reproject(a, i, j)[0].mean())


def look_at(eye, target):
    """Float32 camera-to-world pose at ``eye`` whose optical axis passes through ``target``."""
    f = np.asarray(target, np.float64) - eye
    f /= np.linalg.norm(f)
    right = np.cross([0.0, 1.0, 0.0], f)
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, np.cross(f, right), f, eye
    return T.astype(np.float32)


@pytest.fixture(scope="module")
def scene() -> SampleScene:
    return SampleScene(0)


# --------------------------------------------------------------------------------------------------
# Intrinsics and exact depth
# --------------------------------------------------------------------------------------------------


def test_intrinsics_values_and_checks():
    K = intrinsics(480, 640)
    assert K.dtype == np.float32 and K.shape == (3, 3)
    f = 640 / (2 * np.tan(np.radians(30.0)))
    np.testing.assert_allclose(K, [[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]], rtol=1e-7)
    np.testing.assert_allclose(intrinsics(3, 5, fov_deg=90.0), [[2.5, 0, 2], [0, 2.5, 1], [0, 0, 1]], rtol=1e-6)
    for bad in [(0, 5), (5, -1), (2.5, 4)]:
        with pytest.raises(ValueError):
            intrinsics(*bad)
    with pytest.raises(ValueError):
        intrinsics(4, 4, fov_deg=180.0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 7])
def test_depth_points_lie_on_surfaces(kind, seed):
    a = sample_arrays(4, 48, 64, kind=kind, seed=seed)
    sc = SampleScene(seed)
    for n in range(4):
        d = a["depth"][n]
        assert np.all(d > 0), "a camera inside the room sees a surface through every pixel"
        X = unproject(d, a["K"][n], a["camera_pose"][n])
        dist = sc.surface_distance(X.reshape(-1, 3)).reshape(d.shape)
        assert np.all(dist <= ON_SURFACE_REL * d), float((dist / d).max())


def test_depth_points_lie_on_surfaces_full_size(scene):
    K = intrinsics(480, 640)
    pose = trajectory(5, "orbit")[2]
    _, d = scene.render(pose, K, 480, 640)
    X = unproject(d, K, pose)
    dist = scene.surface_distance(X.reshape(-1, 3)).reshape(d.shape)
    assert np.all(dist <= ON_SURFACE_REL * d)


def test_depth_is_the_first_hit_by_sphere_tracing(scene):
    """Sphere tracing with the distance function never passes the first surface along a ray, so it
    checks the ray caster's choice of the *nearest* hit with an independent computation."""
    H, W = 24, 32
    K = intrinsics(H, W)
    for pose in trajectory(3, "orbit")[[0, 2]]:
        _, d = scene.render(pose, K, H, W)
        T = pose.astype(np.float64)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ T[:3, :3].T
        ray = ray.reshape(-1, 3)
        ray_len = np.linalg.norm(ray, axis=1)
        t = np.zeros(len(ray))
        for _ in range(400):
            step = scene.surface_distance(T[:3, 3] + t[:, None] * ray).astype(np.float64)
            # Stop at 1e-6 of the distance travelled: a float32 distance (rounded by up to 6e-8
            # relative) can overshoot a surface by that much, and past it the unsigned distance
            # would push the march on.
            t += np.where(step > 1e-6 * t * ray_len, step, 0.0) / ray_len
        depth = d.reshape(-1).astype(np.float64)
        # The march never passes the first surface (up to that float32 overshoot).
        assert np.all(t <= depth * (1 + 1e-6))
        # Rays that do not graze a surface converge to it within a few steps.
        assert np.mean(np.abs(t - depth) < 1e-4 * depth) > 0.95


def test_axis_parallel_rays_and_degenerate_cameras(scene):
    # Identity pose at the room centre, odd size: the centre ray is exactly (0, 0, 1) (exact zeros
    # in the slab divisions) and meets the z = +3 wall in front, with nothing in between.
    K = intrinsics(3, 3)
    rgb, d = scene.render(np.eye(4, dtype=np.float32), K, 3, 3)
    assert d[1, 1] == np.float32(3.0)
    assert np.all(np.isfinite(d)) and np.all(d > 0)
    # A camera exactly on a box's face plane (the first box is axis-aligned): still exact and finite.
    c, h = scene._centre[1], scene._half[1]
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = [c[0] + h[0], 0.0, -2.0]
    K = intrinsics(16, 16)
    _, d = scene.render(pose, K, 16, 16)
    assert np.all(np.isfinite(d)) and np.all(d > 0)
    X = unproject(d, K, pose)
    assert np.all(scene.surface_distance(X.reshape(-1, 3)) <= ON_SURFACE_REL * d.reshape(-1))
    # A camera inside a box sees the box's inner faces.
    inside = np.eye(4, dtype=np.float32)
    inside[:3, 3] = scene._centre[1]
    _, d = scene.render(inside, K, 16, 16)
    X = unproject(d, K, inside)
    assert np.all(d > 0) and np.all(scene.surface_distance(X.reshape(-1, 3)) <= ON_SURFACE_REL * d.reshape(-1))
    assert d.max() < 2 * np.linalg.norm(h)


def test_camera_outside_the_room_sees_nothing_behind_it(scene):
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = [0.0, 0.0, 5.0]  # behind the z = +3 wall, looking away from the room
    rgb, d = scene.render(pose, intrinsics(8, 8), 8, 8)
    assert np.all(d == 0) and np.all(rgb == 0)
    pose[2, 2] = pose[0, 0] = -1.0  # turned around: now it sees the outside of that wall
    _, d = scene.render(pose, intrinsics(8, 8), 8, 8)
    assert np.all(d > 0) and np.all(np.isfinite(d))


def test_render_rejects_bad_input(scene):
    K = intrinsics(4, 4)
    pose = np.eye(4, dtype=np.float32)
    with pytest.raises(ValueError):
        scene.render(pose[:3], K, 4, 4)
    with pytest.raises(ValueError):
        scene.render(pose, K[:2], 4, 4)
    bad = K.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError):
        scene.render(pose, bad, 4, 4)
    bad[0, 0] = -1.0
    with pytest.raises(ValueError):
        scene.render(pose, bad, 4, 4)
    with pytest.raises(ValueError):
        scene.render(pose, K, 0, 4)
    with pytest.raises(ValueError):
        SampleScene(-1)


# --------------------------------------------------------------------------------------------------
# surface_distance
# --------------------------------------------------------------------------------------------------


def test_surface_distance_known_values(scene):
    pts = np.array(
        [
            [2.9, 1.4, 2.9],  # 10 cm inside a room corner: 10 cm from three faces
            [0.0, -1.0, 0.0],  # 50 cm below the ceiling, far from every box
            [3.2, 0.0, 0.0],  # outside the room: 20 cm from the x = +3 wall
            [-2.0, 1.5, -2.5],  # on the floor
        ]
    )
    np.testing.assert_allclose(scene.surface_distance(pts), [0.1, 0.5, 0.2, 0.0], atol=1e-6)
    # The first box is axis-aligned: 10 cm diagonally off one of its top edges, and its centre.
    c, h = scene._centre[1], scene._half[1]
    edge = c + np.array([h[0] + 0.1, -h[1] - 0.1, 0.0])
    inner = c
    np.testing.assert_allclose(
        scene.surface_distance(np.stack([edge, inner])), [np.sqrt(0.02), h.min()], atol=1e-6
    )
    assert scene.surface_distance(np.zeros((2, 2, 3))).shape == (2, 2)
    assert scene.surface_distance(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError):
        scene.surface_distance(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        scene.surface_distance(np.array([[np.nan, 0.0, 0.0]]))


def test_surface_distance_matches_ray_casting_from_the_point(rng):
    """From a point p, every ray's first hit is >= surface_distance(p) away, and the closest hit
    over a dense set of directions (a cube map) is that distance, up to the angular sampling."""
    sc = SampleScene(3)
    lo, hi = sc.bounds.astype(np.float64)
    pts = rng.uniform(lo + 0.05, hi - 0.05, size=(12, 3))
    n = 40
    K = intrinsics(n, n, fov_deg=90.0)
    v, u = np.mgrid[0:n, 0:n].astype(np.float64)
    ray_len = np.sqrt(((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    # Six 90-degree views along +-x, +-y, +-z: a cube map covering every direction.
    rots = []
    for fwd in np.concatenate([np.eye(3), -np.eye(3)]):
        down = np.array([0.0, 0.0, 1.0]) if abs(fwd[1]) > 0.5 else np.array([0.0, 1.0, 0.0])
        right = np.cross(down, fwd)
        rots.append(np.stack([right, np.cross(fwd, right), fwd], 1))
    for p in pts:
        d = float(sc.surface_distance(p[None])[0])
        hits = []
        for R in rots:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
            _, depth = sc.render(T.astype(np.float32), K, n, n)
            hits.append((depth * ray_len)[depth > 0])
        nearest = np.concatenate(hits).min()
        assert nearest >= d * (1 - 1e-5) - 1e-6
        # Cube-map pixels are <= ~1.6 degrees apart, so the closest ray is within ~1e-3 relative.
        assert nearest <= d * 1.01 + 1e-6


# --------------------------------------------------------------------------------------------------
# Colour
# --------------------------------------------------------------------------------------------------


def test_colour_is_a_function_of_the_world_point(scene, rng):
    """Points seen by one frame, looked at exactly (1x1 image, optical axis through the point) from
    the centres of other trajectories' cameras: where the point is visible there, the colour is the
    same up to one level of uint8 rounding (the hit points agree to ~1e-6 m)."""
    H, W = 60, 80
    K = intrinsics(H, W)
    pose_a = trajectory(5, "orbit")[0]
    rgb_a, d_a = scene.render(pose_a, K, H, W)
    X = unproject(d_a, K, pose_a)
    pick = rng.choice(H * W, size=120, replace=False)
    eyes = np.concatenate(
        [trajectory(5, "orbit")[4:, :3, 3], trajectory(6, "loop")[[1, 5], :3, 3], trajectory(4, "line")[3:, :3, 3]]
    )
    K1 = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 1]], np.float32)
    seen = same = 0
    for idx in pick:
        P = X.reshape(-1, 3)[idx]
        want = rgb_a.reshape(-1, 3)[idx].astype(int)
        for eye in eyes:
            pose_b = look_at(eye.astype(np.float64), P)
            rgb_b, d_b = scene.render(pose_b, K1, 1, 1)
            expected = float((P - pose_b[:3, 3]) @ pose_b[:3, 2].astype(np.float64))
            if abs(float(d_b[0, 0]) - expected) > 1e-5 * expected:
                continue  # occluded from there
            seen += 1
            diff = np.abs(rgb_b[0, 0].astype(int) - want)
            assert diff.max() <= 1, (P, eye, rgb_b[0, 0], want)
            same += int(diff.max() == 0)
    assert seen >= 150
    assert same >= 0.95 * seen


def test_reprojected_colours_agree_up_to_nearest_pixel_sampling():
    """Neighbouring orbit frames: a valid pixel's nearest pixel in the other frame shows nearly the
    same colour (the texture is smooth at the pixel scale; only pattern edges differ by a lot)."""
    a = sample_arrays(2, 120, 160)
    ok, vi, ui = reproject(a, 0, 1)
    assert ok.mean() > 0.7
    ca = a["rgb"][0][a["depth"][0] > 0][ok].astype(int)
    cb = a["rgb"][1][vi[ok], ui[ok]].astype(int)
    diff = np.abs(ca - cb)
    assert np.median(diff) <= 3
    assert diff.mean() <= 15


# --------------------------------------------------------------------------------------------------
# Determinism, seeds, sizes
# --------------------------------------------------------------------------------------------------


def test_determinism_and_seeds():
    a = sample_arrays(3, 40, 56, kind="loop", seed=0)
    b = sample_arrays(3, 40, 56, kind="loop", seed=0)
    for key in a:
        assert a[key].tobytes() == b[key].tobytes(), key
    pose = trajectory(3, "orbit")[1]
    K = intrinsics(40, 56)
    r0, d0 = SampleScene(0).render(pose, K, 40, 56)
    r1, d1 = SampleScene(1).render(pose, K, 40, 56)
    r0b, d0b = SampleScene(0).render(pose, K, 40, 56)
    assert r0.tobytes() == r0b.tobytes() and d0.tobytes() == d0b.tobytes()
    assert not np.array_equal(d0, d1), "another seed places the boxes elsewhere"
    assert np.mean(np.abs(r0.astype(int) - r1.astype(int))) > 10, "another seed changes the colours"
    assert not np.array_equal(trajectory(4, "orbit", seed=0), trajectory(4, "orbit", seed=2))


@pytest.mark.parametrize("seed", range(6))
def test_scene_layout(seed):
    """Boxes stand on the floor or on a box, inside the annulus the cameras avoid; some are rotated."""
    sc = SampleScene(seed)
    assert sc.num_boxes >= 5
    np.testing.assert_array_equal(sc.bounds, [[-3, -1.5, -3], [3, 1.5, 3]])
    c, h, R = sc._centre[1:], sc._half[1:], sc._rot[1:]
    r = np.hypot(c[:, 0], c[:, 2])
    footprint = np.hypot(h[:, 0], h[:, 2])
    assert np.all(r - footprint >= 0.55 - 1e-9) and np.all(r + footprint <= 1.65 + 1e-9)
    bottoms = c[:, 1] + h[:, 1]
    tops = c[:, 1] - h[:, 1]
    on_floor = np.isclose(bottoms, 1.5)
    on_box = np.array([np.any(np.isclose(b, tops)) for b in bottoms])
    assert np.all(on_floor | on_box) and np.any(~on_floor)
    yaw = np.degrees(np.arctan2(R[:, 0, 2], R[:, 0, 0]))
    assert np.any(np.abs(yaw) < 1e-9) and np.any(np.abs(yaw) > 10)
    np.testing.assert_allclose(R[:, 1], np.tile([0.0, 1.0, 0.0], (len(R), 1)), atol=1e-12)


@pytest.mark.parametrize("hw", [(1, 1), (2, 3), (3, 2), (1, 7)])
def test_tiny_images(hw):
    H, W = hw
    for kind in KINDS:
        a = sample_arrays(2, H, W, kind=kind, holes=True)
        assert a["rgb"].shape == (2, H, W, 3) and a["rgb"].dtype == np.uint8
        assert a["depth"].shape == (2, H, W) and a["depth"].dtype == np.float32
        assert np.all(np.isfinite(a["depth"])) and np.all(a["depth"] >= 0)
        b = sample_arrays(2, H, W, kind=kind)
        assert np.all(b["depth"] > 0)


def test_timing_640x480_and_960x1280(scene):
    """Timings are printed (run with -s to see them), not asserted: the machine varies."""
    for H, W in [(480, 640), (960, 1280)]:
        K = intrinsics(H, W)
        pose = trajectory(3, "orbit")[1]
        t0 = time.perf_counter()
        rgb, d = scene.render(pose, K, H, W, holes=True)
        elapsed = time.perf_counter() - t0
        print(f"SampleScene.render {H}x{W} holes=True: {elapsed * 1000:.0f} ms")
        assert rgb.shape == (H, W, 3) and d.shape == (H, W)
        assert np.all(np.isfinite(d))


# --------------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [1, 2, 5, 37])
@pytest.mark.parametrize("seed", [0, 3])
def test_trajectory_poses_are_rigid_and_in_free_space(kind, n, seed):
    T = trajectory(n, kind, seed=seed)
    assert T.shape == (n, 4, 4) and T.dtype == np.float32
    assert np.all(np.isfinite(T))
    R = T[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1], (n, 1)))
    # No roll: the camera x axis is horizontal.
    np.testing.assert_allclose(R[:, 1, 0], 0.0, atol=1e-6)
    eye = T[:, :3, 3].astype(np.float64)
    assert np.all(np.abs(eye) < np.array([3.0, 1.5, 3.0]) - 0.3), "inside the room, off the walls"
    r = np.hypot(eye[:, 0], eye[:, 2])
    assert np.all((r < 0.55) | (r > 1.65)), "outside the box annulus (so never inside a box)"
    for s in (0, 1, 5):
        assert np.all(SampleScene(s).surface_distance(eye) > 0.2)
    # Cameras look somewhat down or level, never up at the ceiling.
    assert np.all(R[:, 1, 2] >= 0.0)


def test_trajectory_rejects_bad_input():
    with pytest.raises(ValueError):
        trajectory(0)
    with pytest.raises(ValueError):
        trajectory(3, "spiral")
    with pytest.raises(ValueError):
        trajectory(3, seed=-2)


@pytest.mark.parametrize("seed", [0, 3])
def test_orbit_overlaps_strongly(seed):
    n = 7
    a = sample_arrays(n, 60, 80, kind="orbit", seed=seed)
    assert min(overlap(a, k, k + 1) for k in range(n - 1)) > 0.6
    # An arc around the room centre: constant distance to the vertical axis, every camera aimed
    # at the same point above the floor.
    eye = a["camera_pose"][:, :3, 3].astype(np.float64)
    r = np.hypot(eye[:, 0], eye[:, 2])
    np.testing.assert_allclose(r, r[0], rtol=1e-5)
    fwd = a["camera_pose"][:, :3, 2].astype(np.float64)
    to_target = np.array([0.0, 0.75, 0.0]) - eye
    cross = np.cross(fwd, to_target / np.linalg.norm(to_target, axis=1, keepdims=True))
    assert np.abs(cross).max() < 1e-5


@pytest.mark.parametrize("n", [2, 12, 36])
def test_loop_closes(n):
    a = sample_arrays(n, 60, 80, kind="loop")
    assert overlap(a, 0, n - 1) > 0.5 and overlap(a, n - 1, 0) > 0.5
    eye = a["camera_pose"][:, :3, 3].astype(np.float64)
    step = np.linalg.norm(np.diff(eye, axis=0), axis=1)
    assert np.linalg.norm(eye[-1] - eye[0]) <= step.max() + 1e-6, "the last frame is one step from the first"
    if n >= 12:
        # A full turn: the cameras go round the room centre.
        ang = np.unwrap(np.arctan2(eye[:, 0], -eye[:, 2]))
        assert ang[-1] - ang[0] > np.radians(330)
        assert min(overlap(a, k, k + 1) for k in range(n - 1)) > 0.2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_line_is_a_lateral_dolly_along_a_wall(seed):
    T = trajectory(6, "line", seed=seed).astype(np.float64)
    np.testing.assert_allclose(T[:, :3, :3], np.broadcast_to(T[0, :3, :3], (6, 3, 3)), atol=1e-7)
    eye = T[:, :3, 3]
    step = np.diff(eye, axis=0)
    np.testing.assert_allclose(step, np.broadcast_to(step[0], step.shape), atol=1e-6)
    move = step[0] / np.linalg.norm(step[0])
    assert np.isclose(np.abs(move).max(), 1.0, atol=1e-6) and abs(move[1]) < 1e-6, "parallel to a wall"
    assert abs(move @ T[0, :3, 2]) < 1e-6, "lateral: perpendicular to the optical axis"
    axis = int(np.argmax(np.abs(T[0, :3, 2] * [1, 0, 1])))
    assert np.all(3.0 - np.abs(eye[:, axis]) < 0.6), "close to the wall behind the camera"
    a = sample_arrays(6, 48, 64, kind="line", seed=seed)
    assert min(overlap(a, k, k + 1) for k in range(5)) > 0.7


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("n", [2, 6, 7])
def test_cut_groups_see_disjoint_regions(seed, n):
    a = sample_arrays(n, 48, 64, kind="cut", seed=seed)
    n_a = (n + 1) // 2
    group_a, group_b = range(n_a), range(n_a, n)
    for i in group_a:
        for j in group_b:
            assert not reproject(a, i, j)[0].any() and not reproject(a, j, i)[0].any()
    # Stronger: the two groups' surface points lie on opposite sides of the plane between them.
    normal = a["camera_pose"][0, :3, 2].astype(np.float64) * [1, 0, 1]
    normal /= np.linalg.norm(normal)
    sides = []
    for group in (group_a, group_b):
        X = np.concatenate([unproject(a["depth"][k], a["K"][k], a["camera_pose"][k]).reshape(-1, 3) for k in group])
        sides.append(X @ normal)
    assert sides[0].min() > 0.05 - 1e-6 and sides[1].max() < -0.05 + 1e-6
    # Within a group, frames overlap strongly.
    for group in (group_a, group_b):
        for i, j in zip(list(group)[:-1], list(group)[1:]):
            assert overlap(a, i, j) > 0.6


def test_cut_stays_disjoint_with_a_wider_field_of_view(scene):
    T = trajectory(4, "cut")
    K = intrinsics(90, 90, fov_deg=100.0)
    X = [unproject(scene.render(p, K, 90, 90)[1], K, p).reshape(-1, 3) for p in T]
    assert min(x[:, 2].min() for x in X[:2]) > 0 and max(x[:, 2].max() for x in X[2:]) < 0


# --------------------------------------------------------------------------------------------------
# Holes, finiteness, room-likeness
# --------------------------------------------------------------------------------------------------


def test_holes_remove_some_depth_and_keep_colour():
    plain = sample_arrays(5, 120, 160, kind="orbit")
    holes = sample_arrays(5, 120, 160, kind="orbit", holes=True)
    np.testing.assert_array_equal(holes["rgb"], plain["rgb"])
    invalid = holes["depth"] == 0
    assert 0.005 < invalid.mean() < 0.5
    for n in range(5):
        assert 0 < invalid[n].mean() < 1
    valid = ~invalid
    np.testing.assert_array_equal(holes["depth"][valid], plain["depth"][valid])
    assert holes["depth"].max() <= samples.MAX_RANGE
    again = sample_arrays(5, 120, 160, kind="orbit", holes=True)
    assert again["depth"].tobytes() == holes["depth"].tobytes()


def test_holes_cover_the_window_glass(scene):
    # Look straight at the window of the z = +3 wall (x 0.9..2.3 m, y -1.0..0.2 m).
    pose = look_at(np.array([1.6, -0.4, 1.0]), np.array([1.6, -0.4, 3.0]))
    K = intrinsics(32, 32, fov_deg=20.0)
    rgb, d = scene.render(pose, K, 32, 32, holes=True)
    _, d_plain = scene.render(pose, K, 32, 32)
    assert np.all(np.isclose(d_plain, 2.0, rtol=1e-4)), "the view is filled by the wall"
    assert np.mean(d == 0) > 0.5, "most of it is glass"
    assert rgb[..., 2].mean() > rgb[..., 0].mean(), "and the glass shows a blue sky"


@pytest.mark.parametrize("holes", [False, True])
def test_no_nan_or_inf(holes):
    for kind in KINDS:
        a = sample_arrays(3, 30, 40, kind=kind, seed=4, holes=holes)
        for key in ("depth", "K", "camera_pose"):
            assert np.all(np.isfinite(a[key])), (kind, key)
        assert a["depth"].dtype == np.float32 and a["rgb"].dtype == np.uint8


def test_frames_look_like_a_room(scene):
    a = sample_arrays(3, 120, 160, kind="orbit")
    for n in range(3):
        d = a["depth"][n].astype(np.float64)
        rgb = a["rgb"][n]
        X = unproject(d, a["K"][n], a["camera_pose"][n])
        # Depth edges between neighbours (> 10 % jump): present, not everywhere.
        jump_h = np.abs(np.diff(d, axis=1)) > 0.1 * np.minimum(d[:, 1:], d[:, :-1])
        jump_v = np.abs(np.diff(d, axis=0)) > 0.1 * np.minimum(d[1:], d[:-1])
        frac = (jump_h.sum() + jump_v.sum()) / (jump_h.size + jump_v.size)
        assert 0.002 < frac < 0.1
        # The room is convex from inside, so the near side of every depth edge is a box: a point
        # that is on no room plane.
        near_h = np.where(d[:, 1:] < d[:, :-1], 1, 0)
        cols = np.arange(d.shape[1] - 1)[None, :] + near_h
        rows = np.broadcast_to(np.arange(d.shape[0])[:, None], cols.shape)
        near = X[rows[jump_h], cols[jump_h]]
        on_room = np.any(np.abs(np.abs(near) - [3.0, 1.5, 3.0]) < 1e-4, axis=1)
        assert not np.any(on_room)
        # Colour varies: many distinct colours and a wide spread in every channel.
        assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 2000
        assert np.all(rgb.reshape(-1, 3).std(axis=0) > 25)


# --------------------------------------------------------------------------------------------------
# Frames (puzzles_warp.types.Frame)
# --------------------------------------------------------------------------------------------------


def test_sample_arrays_layout():
    a = sample_arrays(3, 20, 30, kind="line", seed=2)
    assert set(a) == {"rgb", "depth", "K", "camera_pose"}
    assert a["rgb"].shape == (3, 20, 30, 3) and a["depth"].shape == (3, 20, 30)
    assert a["K"].shape == (3, 3, 3) and a["K"].dtype == np.float32
    assert a["camera_pose"].shape == (3, 4, 4) and a["camera_pose"].dtype == np.float32
    np.testing.assert_array_equal(a["K"], np.broadcast_to(intrinsics(20, 30), (3, 3, 3)))
    np.testing.assert_array_equal(a["camera_pose"], trajectory(3, "line", seed=2))


def test_sample_frames_build_frames():
    from puzzles_warp.types import Frame

    frames = sample_frames(3, 24, 32, kind="cut", seed=1, holes=True)
    a = sample_arrays(3, 24, 32, kind="cut", seed=1, holes=True)
    assert len(frames) == 3
    for n, f in enumerate(frames):
        assert isinstance(f, Frame)
        np.testing.assert_array_equal(f.rgb, a["rgb"][n])
        np.testing.assert_array_equal(f.depth, a["depth"][n])
        np.testing.assert_array_equal(f.K, a["K"][n])
        np.testing.assert_allclose(f.camera_pose, a["camera_pose"][n], atol=1e-6)
