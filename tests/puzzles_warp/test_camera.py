"""Camera math (puzzles_warp.camera) against independent constructions.

References used here are computed without the module under test: OpenCV's Rodrigues, explicit
ray geometry written out in the test, and closed-form identities of rigid transforms.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from puzzles_warp.camera import (
    FOCAL_RANGE,
    MAX_PRINCIPAL,
    MAX_TRANSLATION,
    ORTHONORMAL_TOL,
    crop_intrinsics,
    homography,
    invert_pose,
    make_pose,
    nearest_rotation,
    pixel_rays,
    project,
    rodrigues,
    rotation_angle_deg,
    rotation_between,
    unproject_depth,
    validate_intrinsics,
    validate_pose,
)
from puzzles_warp.errors import InputError

# float64 algebra on O(1..1000) magnitudes: a few hundred ulps (~1e-13 relative) at most.
F64_TOL = 1e-9


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform random rotations via QR of Gaussian matrices (sign-fixed to det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def K_of(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------------
# crop_intrinsics
# --------------------------------------------------------------------------------------------------


def test_crop_intrinsics_pixel_centre_convention(rng):
    """Output pixel centre i sees the same ray as source position u1 + (i + 0.5) / s."""
    K = K_of(500.0, 480.0, 319.5, 239.5)
    boxes = np.array([[100.25, 50.5, 300.25, 200.5], [-0.5, -0.5, 639.5, 479.5], [10.0, 20.0, 74.0, 68.0]])
    out_hw = (48, 64)
    Kc = crop_intrinsics(K, boxes, out_hw)
    assert Kc.shape == (3, 3, 3)
    for b, Kb in zip(boxes, Kc):
        sx = out_hw[1] / (b[2] - b[0])
        sy = out_hw[0] / (b[3] - b[1])
        i = rng.integers(0, out_hw[1], 50).astype(np.float64)
        j = rng.integers(0, out_hw[0], 50).astype(np.float64)
        # Ray of the output pixel centre (i, j) under Kc, projected into the source with K.
        x = (i - Kb[0, 2]) / Kb[0, 0]
        y = (j - Kb[1, 2]) / Kb[1, 1]
        u_src = K[0, 0] * x + K[0, 2]
        v_src = K[1, 1] * y + K[1, 2]
        np.testing.assert_allclose(u_src, b[0] + (i + 0.5) / sx, atol=F64_TOL)
        np.testing.assert_allclose(v_src, b[1] + (j + 0.5) / sy, atol=F64_TOL)
        # Output edges -0.5 and W' - 0.5 map to the box edges.
        for edge, src in ((-0.5, b[0]), (out_hw[1] - 0.5, b[2])):
            assert K[0, 0] * (edge - Kb[0, 2]) / Kb[0, 0] + K[0, 2] == pytest.approx(src, abs=F64_TOL)
        # Paper eq. 2 up to the half-pixel term, zero skew, last row 0 0 1.
        assert Kb[0, 0] == pytest.approx(K[0, 0] * sx)
        assert Kb[1, 1] == pytest.approx(K[1, 1] * sy)
        assert Kb[0, 2] == pytest.approx((K[0, 2] - b[0]) * sx - 0.5)
        assert Kb[1, 2] == pytest.approx((K[1, 2] - b[1]) * sy - 0.5)
        assert Kb[0, 1] == 0 and Kb[1, 0] == 0
        np.testing.assert_array_equal(Kb[2], [0, 0, 1])


def test_crop_intrinsics_full_frame_is_identity():
    """The box of the whole frame resized to the frame's own size keeps K exactly."""
    K = K_of(525.0, 525.0, 319.5, 239.5)
    Kc = crop_intrinsics(K, np.array([-0.5, -0.5, 639.5, 479.5]), (480, 640))
    np.testing.assert_allclose(Kc, K, atol=F64_TOL)


# --------------------------------------------------------------------------------------------------
# homography of a pure rotation
# --------------------------------------------------------------------------------------------------


def test_homography_of_rotation_maps_rays_and_depth_ratio(rng):
    K_src = K_of(520.0, 515.0, 320.3, 241.7)
    K_out = K_of(300.0, 300.0, 111.5, 95.5)
    R_src, R_rel = random_rotations(rng, 2)
    # A nearby output orientation (30 degrees at most) so that output rays stay in front of the source.
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_out = R_src @ cv2.Rodrigues(axis * np.radians(25.0))[0]
    Hm = homography(K_src, R_src, K_out, R_out)
    n = 200
    xo = np.stack([rng.uniform(0, 224, n), rng.uniform(0, 192, n), np.ones(n)], -1)
    lam = rng.uniform(0.5, 8.0, n)  # output z-depths
    # World point on the output pixel's ray at output depth lam (both cameras at the origin).
    ray_out = np.linalg.solve(K_out, xo.T).T  # unit z in the output camera
    X_world = (R_out @ (ray_out * lam[:, None]).T).T
    X_src = (R_src.T @ X_world.T).T
    assert np.all(X_src[:, 2] > 0)
    src_uv = np.stack([K_src[0, 0] * X_src[:, 0] / X_src[:, 2] + K_src[0, 2],
                       K_src[1, 1] * X_src[:, 1] / X_src[:, 2] + K_src[1, 2]], -1)
    h = xo @ Hm.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:], src_uv, atol=1e-8)
    # h[2] is the ratio source depth / output depth.
    np.testing.assert_allclose(h[:, 2], X_src[:, 2] / lam, rtol=1e-10)


def test_homography_identity_for_same_camera():
    K = K_of(400.0, 410.0, 100.0, 80.0)
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    np.testing.assert_allclose(homography(K, R, K, R), np.eye(3), atol=1e-12)


# --------------------------------------------------------------------------------------------------
# poses
# --------------------------------------------------------------------------------------------------


def test_make_pose_invert_pose_round_trip(rng):
    R = random_rotations(rng, 10).reshape(2, 5, 3, 3)
    t = rng.normal(size=(2, 5, 3)) * 3
    T = make_pose(R, t)
    assert T.shape == (2, 5, 4, 4)
    np.testing.assert_array_equal(T[..., 3, :], np.broadcast_to([0, 0, 0, 1], (2, 5, 4)))
    np.testing.assert_array_equal(T[..., :3, :3], R)
    np.testing.assert_array_equal(T[..., :3, 3], t)
    Ti = invert_pose(T)
    eye = np.broadcast_to(np.eye(4), T.shape)
    np.testing.assert_allclose(T @ Ti, eye, atol=1e-12)
    np.testing.assert_allclose(Ti @ T, eye, atol=1e-12)
    np.testing.assert_allclose(invert_pose(Ti), T, atol=1e-12)
    # Same as the general inverse.
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-12)


def test_pose_is_camera_to_world(rng):
    """project() uses the camera-to-world pose: the camera centre is T[:3, 3], its axis T[:3, 2]."""
    R = random_rotations(rng, 1)[0]
    c = np.array([1.0, -2.0, 0.5])
    T = make_pose(R, c)
    K = K_of(100.0, 100.0, 50.0, 40.0)
    X = c + 3.0 * R[:, 2]  # 3 m along the optical axis
    uv, z = project(X, K, T)
    np.testing.assert_allclose(uv, [50.0, 40.0], atol=1e-9)
    assert z == pytest.approx(3.0)


def test_unproject_project_and_invalid_depth(rng):
    K = K_of(60.0, 55.0, 15.2, 11.7)
    T = make_pose(random_rotations(rng, 1)[0], rng.normal(size=3))
    depth = rng.uniform(0.5, 4.0, (24, 32))
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = -1.0
    depth[3, 3] = np.inf
    X = unproject_depth(depth, K, T)
    bad = ~(np.isfinite(depth) & (depth > 0))
    assert np.all(X[bad] == 0)
    # Independent formula x = (u - cx) / fx * z.
    v, u = np.mgrid[0:24, 0:32]
    d = np.where(bad, 1.0, depth)
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    world = cam @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(X[~bad], world[~bad], atol=1e-9)
    uv, z = project(X[~bad], K, T)
    np.testing.assert_allclose(uv, np.stack([u[~bad], v[~bad]], -1), atol=1e-8)
    np.testing.assert_allclose(z, depth[~bad], rtol=1e-12)
    r = pixel_rays(K, u.astype(float), v.astype(float))
    np.testing.assert_array_equal(r[..., 2], 1.0)


def test_project_behind_camera_is_finite():
    uv, z = project(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, -2.0]]), K_of(10, 10, 5, 5))
    assert np.all(np.isfinite(uv)) and z[0] == 0 and z[1] == -2


# --------------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------------


def test_rodrigues_matches_opencv(rng):
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(-np.pi, np.pi, 64)
    angles[:3] = [0.0, np.pi, 1e-9]
    R = rodrigues(axes, angles)
    assert R.shape == (64, 3, 3)
    for a, th, Rm in zip(axes, angles, R):
        ref, _ = cv2.Rodrigues(a * th)
        np.testing.assert_allclose(Rm, ref, atol=1e-12)
    np.testing.assert_allclose(rotation_angle_deg(R[3:]), np.degrees(np.abs(angles[3:])), atol=1e-6)


def test_rotation_between(rng):
    a = rng.normal(size=(100, 3))
    b = rng.normal(size=(100, 3))
    R = rotation_between(a, b)
    an = a / np.linalg.norm(a, axis=1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, an), bn, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # Smallest rotation: about a x b (the axis is fixed) by the angle between them.
    ax = np.cross(an, bn)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, ax), ax, atol=1e-12)
    ang = np.degrees(np.arccos(np.clip(np.sum(an * bn, 1), -1, 1)))
    np.testing.assert_allclose(rotation_angle_deg(R), ang, atol=1e-6)


def test_rotation_between_parallel_and_antiparallel():
    z = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotation_between(z, 2 * z), np.eye(3), atol=1e-12)
    for a in (z, np.array([1.0, 0.0, 0.0]), np.array([0.6, 0.8, 0.0])):
        R = rotation_between(a, -a)
        np.testing.assert_allclose(R @ a, -a, atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.all(np.isfinite(R))


def test_nearest_rotation_projects_onto_so3(rng):
    R = random_rotations(rng, 5)
    M = R + rng.normal(scale=1e-3, size=R.shape)
    P = nearest_rotation(M)
    np.testing.assert_allclose(P @ np.swapaxes(P, 1, 2), np.broadcast_to(np.eye(3), P.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-12)
    assert np.max(np.abs(P - R)) < 5e-3
    # A rotation is its own projection.
    np.testing.assert_allclose(nearest_rotation(R), R, atol=1e-12)


# --------------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------------


def stretched(R: np.ndarray, dev: float) -> np.ndarray:
    """R times diag(1 + e, 1, 1), with e chosen so that max |M^T M - I| = dev exactly: 2e + e^2 = dev."""
    e = -1.0 + np.sqrt(1.0 + dev)
    return R @ np.diag([1.0 + e, 1.0, 1.0])


def test_validate_pose_accepts_and_projects_small_deviation(rng):
    R = random_rotations(rng, 1)[0]
    T = make_pose(stretched(R, 0.5 * ORTHONORMAL_TOL), np.array([0.1, 0.2, 0.3]))
    out = validate_pose(T)
    assert out.dtype == np.float32
    Ro = out[:3, :3].astype(np.float64)
    # float32 rounding of an exact rotation: entries within 2**-24, so R^T R within ~1e-7.
    assert np.max(np.abs(Ro.T @ Ro - np.eye(3))) < 1e-6
    assert np.linalg.det(Ro) == pytest.approx(1.0, abs=1e-6)
    assert np.max(np.abs(Ro - R)) < ORTHONORMAL_TOL
    np.testing.assert_allclose(out[:3, 3], [0.1, 0.2, 0.3], rtol=1e-7)
    np.testing.assert_array_equal(out[3], [0, 0, 0, 1])


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda R: make_pose(stretched(R, 2 * ORTHONORMAL_TOL), np.zeros(3)), "orthonormal"),
        (lambda R: make_pose(R * 1.01, np.zeros(3)), "orthonormal"),
        (lambda R: make_pose(R @ np.diag([1.0, 1.0, -1.0]), np.zeros(3)), "reflection"),
        (lambda R: make_pose(R, np.array([np.nan, 0.0, 0.0])), "NaN"),
        (lambda R: make_pose(R, np.array([np.inf, 0.0, 0.0])), "NaN or inf"),
        (lambda R: np.vstack([make_pose(R, np.zeros(3))[:3], [0.0, 0.0, 0.1, 1.0]]), "last row"),
        (lambda R: make_pose(R, np.zeros(3))[:3], "shape"),
        (lambda R: np.array([["a"] * 4] * 4), "numeric"),
        # Finite in float64 but inf as float32, and merely absurd: both beyond MAX_TRANSLATION.
        (lambda R: make_pose(R, np.array([1e39, 0.0, 0.0])), "translation"),
        (lambda R: make_pose(R, np.array([0.0, -2e6, 0.0])), "translation"),
    ],
)
def test_validate_pose_rejects(rng, make, words):
    R = random_rotations(rng, 1)[0]
    with pytest.raises(InputError) as ei:
        validate_pose(make(R), field="frames[3].camera_pose")
    assert words in ei.value.message
    assert ei.value.field == "frames[3].camera_pose"


def test_camera_bounds_are_inclusive_and_survive_float32():
    """The extremes accepted stay finite and non-zero as float32, so the stored camera is the
    validated one."""
    lo, hi = FOCAL_RANGE
    for f in (lo, hi):
        K = validate_intrinsics([[f, 0, MAX_PRINCIPAL], [0, f, -MAX_PRINCIPAL], [0, 0, 1]])
        assert np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
    T = validate_pose(make_pose(np.eye(3), np.array([MAX_TRANSLATION, -MAX_TRANSLATION, 0.0])))
    assert np.isfinite(T).all()


def test_validate_pose_threshold_is_1e3():
    """Just inside ORTHONORMAL_TOL passes, just outside fails."""
    assert ORTHONORMAL_TOL == 1e-3
    validate_pose(make_pose(stretched(np.eye(3), 0.99e-3), np.zeros(3)))
    with pytest.raises(InputError):
        validate_pose(make_pose(stretched(np.eye(3), 1.01e-3), np.zeros(3)))


def test_validate_intrinsics_accepts_pinhole():
    K = [[500, 0, 320], [0, 505, 240], [0, 0, 1]]
    out = validate_intrinsics(K)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, np.array(K, np.float32))


@pytest.mark.parametrize(
    "K, words",
    [
        ([[500, 1.0, 320], [0, 500, 240], [0, 0, 1]], "zero-skew"),
        ([[500, 0, 320], [0.5, 500, 240], [0, 0, 1]], "zero-skew"),
        ([[500, 0, 320], [0, 500, 240], [0, 0, 2]], "zero-skew"),
        ([[500, 0, 320], [0, 500, 240], [0.1, 0, 1]], "zero-skew"),
        ([[0, 0, 320], [0, 500, 240], [0, 0, 1]], "positive focal"),
        ([[500, 0, 320], [0, -1, 240], [0, 0, 1]], "positive focal"),
        ([[np.nan, 0, 320], [0, 500, 240], [0, 0, 1]], "NaN"),
        ([[500, 0, np.inf], [0, 500, 240], [0, 0, 1]], "NaN or inf"),
        ([[500, 0, 320], [0, 500, 240]], "shape"),
        (np.array([["a", "b", "c"]] * 3), "numeric"),
        # Finite in float64 but not as float32 (inf, zero), and beyond the focal range.
        ([[1e39, 0, 320], [0, 1e39, 240], [0, 0, 1]], "focal lengths must lie"),
        ([[1e-320, 0, 320], [0, 1e-320, 240], [0, 0, 1]], "focal lengths must lie"),
        ([[3e38, 0, 320], [0, 3e38, 240], [0, 0, 1]], "focal lengths must lie"),
        ([[500, 0, 320], [0, 2e-4, 240], [0, 0, 1]], "focal lengths must lie"),
        ([[500, 0, 1e39], [0, 500, 240], [0, 0, 1]], "principal point"),
    ],
)
def test_validate_intrinsics_rejects(K, words):
    with pytest.raises(InputError) as ei:
        validate_intrinsics(np.asarray(K), field="frames[0].K")
    assert words in ei.value.message
    assert ei.value.field == "frames[0].K"


def test_complex_cameras_are_refused_and_a_pose_last_row_is_made_exact():
    # Complex values would lose their imaginary part to float without an error.
    K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    with pytest.raises(InputError, match="numeric"):
        validate_intrinsics(K.astype(np.complex128))
    with pytest.raises(InputError, match="numeric"):
        validate_pose(np.eye(4, dtype=np.complex64))
    T = np.eye(4)
    T[3] = [9e-7, 0, 0, 1 + 5e-7]
    assert validate_pose(T)[3].tolist() == [0.0, 0.0, 0.0, 1.0]
