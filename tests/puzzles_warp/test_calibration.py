"""Patch calibration (puzzles_warp.calibration): fixed intrinsics, the turned and dollied pose, and
OpenCV's PnP as an oracle on clips made by the pipeline."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from puzzles_warp.calibration import fixed_intrinsics, fixed_pose, focal_scale
from puzzles_warp.camera import crop_intrinsics, invert_pose, make_pose, pixel_rays, project, rotation_angle_deg
from puzzles_warp.params import ClipParams

OUT_HW = (48, 64)
K_SRC = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


def src_pose() -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([0.2, -0.4, 0.1]))
    return make_pose(R, np.array([0.5, -0.3, 1.2]))


def box_at(uc, vc, w) -> np.ndarray:
    """Box of the output aspect (4:3 here) centred at (uc, vc), width w."""
    h = w * OUT_HW[0] / OUT_HW[1]
    return np.array([uc - w / 2, vc - h / 2, uc + w / 2, vc + h / 2])


def plane_samples(box, depth_of_ray, n=8):
    """Rays (unit z) of an n x n grid inside the box and their depths."""
    g = (np.arange(n) + 0.5) / n
    u = box[0] + g[None, :] * (box[2] - box[0])
    v = box[1] + g[:, None] * (box[3] - box[1])
    u, v = np.broadcast_arrays(u, v)
    rays = pixel_rays(K_SRC, u.ravel(), v.ravel())
    return rays, depth_of_ray(rays)


def solve(box, kappa, depth_of_ray, valid=None):
    rays, depth = plane_samples(box, depth_of_ray)
    valid = np.ones(len(depth), bool) if valid is None else valid
    K_fix = fixed_intrinsics(K_SRC[None], np.array([kappa]), OUT_HW)
    pose, dolly = fixed_pose(K_SRC[None], src_pose()[None], box[None], K_fix, rays[None], depth[None], valid[None], OUT_HW)
    return K_fix[0], pose[0], float(dolly[0])


# --------------------------------------------------------------------------------------------------
# fixed intrinsics and focal scale
# --------------------------------------------------------------------------------------------------


def test_fixed_intrinsics_principal_point_at_image_centre():
    K = fixed_intrinsics(np.stack([K_SRC, K_SRC * [[1.0], [1.1], [1.0]]]), np.array([0.5, 2.0]), OUT_HW)
    assert K.shape == (2, 3, 3)
    np.testing.assert_allclose(K[:, 0, 2], (OUT_HW[1] - 1) / 2)
    np.testing.assert_allclose(K[:, 1, 2], (OUT_HW[0] - 1) / 2)
    np.testing.assert_allclose(K[:, 0, 0], [150.0, 600.0])
    np.testing.assert_allclose(K[:, 1, 1], [150.0, 660.0])
    assert np.all(K[:, 0, 1] == 0) and np.all(K[:, 1, 0] == 0)
    np.testing.assert_array_equal(K[:, 2], [[0, 0, 1]] * 2)


def test_focal_scale():
    auto = focal_scale(ClipParams(resolution=OUT_HW), np.array([32.0, 128.0]))
    np.testing.assert_allclose(auto, [2.0, 0.5])  # W' / width of the clip's first box
    fixed = focal_scale(ClipParams(resolution=OUT_HW, fixed_focal_scale=1.0), np.array([32.0, 128.0]))
    np.testing.assert_array_equal(fixed, [1.0, 1.0])


# --------------------------------------------------------------------------------------------------
# fixed pose
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("uc, vc", [(159.5, 119.5), (60.0, 50.0), (280.0, 200.0)])
@pytest.mark.parametrize("kappa", [0.15, 0.4])
def test_optical_axis_through_box_centre(uc, vc, kappa):
    box = box_at(uc, vc, 96.0)
    K_fix, pose, dolly = solve(box, kappa, lambda r: np.full(len(r), 2.5))
    T0 = src_pose()
    # The new optical axis is the world direction of the box centre's ray.
    ray = T0[:3, :3] @ pixel_rays(K_SRC, uc, vc)
    ray /= np.linalg.norm(ray)
    np.testing.assert_allclose(pose[:3, 2], ray, atol=1e-12)
    # The centre moved along that axis by the dolly.
    np.testing.assert_allclose(pose[:3, 3], T0[:3, 3] + dolly * ray, atol=1e-12)
    # Any point on the box centre's ray projects to the fixed view's centre pixel.
    for dist in (0.7, 2.5, 9.0):
        X = T0[:3, 3] + dist * ray
        uv, z = project(X, K_fix, pose)
        np.testing.assert_allclose(uv, [(OUT_HW[1] - 1) / 2, (OUT_HW[0] - 1) / 2], atol=1e-9)
    # Rigid, no roll beyond what facing the box needs: the rotation is the smallest one.
    R = pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    rel = T0[:3, :3].T @ R
    ang = np.degrees(np.arccos(np.clip(pixel_rays(K_SRC, uc, vc)[2] / np.linalg.norm(pixel_rays(K_SRC, uc, vc)), -1, 1)))
    assert rotation_angle_deg(rel) == pytest.approx(ang, abs=1e-9)


def test_zero_dolly_when_fixed_focal_equals_crop_focal():
    box = box_at(90.0, 70.0, 128.0)
    kappa = OUT_HW[1] / 128.0  # crop scale s = W' / w: fixed focal = crop focal
    K_fix, pose, dolly = solve(box, kappa, lambda r: np.linspace(1.0, 4.0, len(r)))
    Kc = crop_intrinsics(K_SRC, box, OUT_HW)
    assert K_fix[0, 0] == pytest.approx(Kc[0, 0])
    assert dolly == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(pose[:3, 3], src_pose()[:3, 3], atol=1e-12)


def test_dolly_keeps_plane_scale_centred_box():
    """Box centred on the principal point, plane fronto-parallel at z0: the fixed camera (focal f_k,
    moved by z0 (1 - f_k / f_c)) sees the plane exactly as the crop camera does."""
    z0 = 3.0
    box = box_at(K_SRC[0, 2], K_SRC[1, 2], 80.0)
    Kc = crop_intrinsics(K_SRC, box, OUT_HW)
    assert Kc[0, 0] == pytest.approx(240.0)  # 300 * 64 / 80
    for kappa in (0.4, 0.8, 1.2):  # f_k = 120 < f_c (moves forward), 240 = f_c (stays), 360 > f_c (back)
        K_fix, pose, dolly = solve(box, kappa, lambda r: np.full(len(r), z0))
        assert dolly == pytest.approx(z0 * (1 - K_fix[0, 0] / Kc[0, 0]), rel=1e-12)
        assert np.sign(round(dolly, 12)) == np.sign(round(Kc[0, 0] - K_fix[0, 0], 9))
        # A patch of the plane, somewhat wider than the box's field of view.
        rng = np.random.default_rng(1)
        xy = rng.uniform(-0.5, 0.5, (100, 2))
        X_cam = np.concatenate([xy, np.full((100, 1), z0)], 1)
        T0 = src_pose()
        X = X_cam @ T0[:3, :3].T + T0[:3, 3]
        uv_crop, _ = project(X, Kc, T0)
        uv_fix, _ = project(X, K_fix, pose)
        np.testing.assert_allclose(uv_fix, uv_crop, atol=1e-8)


def test_dolly_keeps_scale_at_patch_centre_off_axis():
    """Off-axis box, plane perpendicular to the new axis at distance D: the fixed view magnifies it by
    f_c / D, the crop focal over the distance along the axis (what the crop shows on its axis).

    The crop itself sees an off-axis plane obliquely (extra 1 / cos(phi) across, 1 / cos^2(phi)
    along the tilt), which no pinhole at the image centre can reproduce; the dolly matches the
    on-axis scale."""
    box = box_at(40.0, 200.0, 64.0)
    Kc = crop_intrinsics(K_SRC, box, OUT_HW)
    T0 = src_pose()
    a = pixel_rays(K_SRC, 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]))
    a /= np.linalg.norm(a)
    D = 2.2
    # Depth of each ray where it meets the plane {X : X . a = D}: z = D / (r . a) for unit-z rays.
    K_fix, pose, dolly = solve(box, 0.3, lambda r: D / (r @ a))
    assert dolly == pytest.approx(D * (1 - K_fix[0, 0] / Kc[0, 0]), rel=1e-9)
    e1 = np.cross(a, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    L = 1e-3
    P = np.stack([D * a, D * a + L * e1, D * a + L * e2])
    Xw = P @ T0[:3, :3].T + T0[:3, 3]
    uv, _ = project(Xw, K_fix, pose)
    # Linearisation error of a 1 mm step at 2.2 m: O(L / D) ~ 5e-4 relative.
    for k in (1, 2):
        assert np.linalg.norm(uv[k] - uv[0]) == pytest.approx(Kc[0, 0] * L / D, rel=1e-3)


def test_invalid_samples_do_not_move_the_dolly():
    box = box_at(100.0, 100.0, 80.0)
    n = 64
    valid = np.ones(n, bool)
    valid[::3] = False
    _, _, d_ref = solve(box, 0.3, lambda r: np.full(len(r), 2.0))
    _, _, d_bad = solve(box, 0.3, lambda r: np.where(np.arange(len(r)) % 3 == 0, 500.0, 2.0), valid=valid)
    assert d_bad == pytest.approx(d_ref, rel=1e-12)


# --------------------------------------------------------------------------------------------------
# PnP oracle on pipeline clips
# --------------------------------------------------------------------------------------------------

PNP_PARAMS = dict(num_views=6, resolution=(128, 128), fixed_intrinsics_prob=1.0, rotation_prob=0.0,
                  affine_prob=0.0, perspective_prob=0.0)


@pytest.fixture(scope="module")
def pnp_clips():
    from puzzles_warp.pipeline import Augmentor
    from puzzles_warp.samples import sample_frames

    frame = sample_frames(1, 240, 320)[0]
    aug = Augmentor(device="cpu")
    clips = [aug.image_to_clip(frame, ClipParams(**PNP_PARAMS), seed) for seed in range(5)]
    return frame, clips


def pnp_pose(X, x, K, reproj=2.0) -> tuple[np.ndarray, int]:
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        X.astype(np.float64), x.astype(np.float64), K.astype(np.float64), None,
        iterationsCount=500, reprojectionError=reproj, flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return None, 0
    w2c = make_pose(cv2.Rodrigues(rvec)[0], tvec[:, 0])
    return invert_pose(w2c), len(inliers)


def pose_error(T_est, T_view) -> tuple[float, float]:
    R = T_view[:3, :3].astype(np.float64)
    return float(rotation_angle_deg(T_est[:3, :3].T @ R)), float(np.linalg.norm(T_est[:3, 3] - T_view[:3, 3]))


def test_pnp_on_view_points_recovers_view_pose(pnp_clips):
    """Convention oracle: OpenCV (world-to-camera, its own projection) solving PnP on the view's
    world points and their pixel centres, with the view's K, returns the view's camera-to-world pose.
    The points are float32 (~2e-7 relative of ~3 m), so the pose comes back to far better than the
    0.5 degree / 1 mm asked here; any convention slip (pose direction, half-pixel shift, axes) is
    off by degrees or centimetres."""
    _, clips = pnp_clips
    views = [v for c in clips for v in c.views]
    # fixed_intrinsics_prob = 1: every view is fixed unless its render had too many holes (measured: all).
    assert sum(v.meta["calibration"] == "fixed" for v in views) >= 0.9 * len(views)
    for clip in clips:
        for v in clip.views:
            m = v.valid.copy()
            m[1::2] = False
            m[:, 1::2] = False  # every other row and column: ~4000 points
            rows, cols = np.nonzero(m)
            T, _ = pnp_pose(v.pts3d[m], np.stack([cols, rows], -1), v.K, reproj=1.0)
            rot, centre = pose_error(T, v.camera_pose)
            assert rot < 0.5 and centre < 1e-3, (v.meta["index"], rot, centre)


def test_pnp_on_source_matches_recovers_view_pose(pnp_clips):
    """Independent oracle: SIFT matches between the view and its source frame, world points from the
    source's depth (not from the view), PnP-RANSAC with the view's K.

    Tolerances: 0.5 degree (the brief's); centre within 5 cm. The matches are localised to ~0.5 px
    and their world points come from the source's nearest-pixel depth; at 2-4 m with a 20-40 degree
    field of view the distance along the optical axis is the weakly determined direction, and the
    measured errors are 1-14 mm with >= 30 inliers. 5 cm is ~4x that and ~2 % of the distance, while
    the views' dollies are 0.1-3 m, so a pose built without (or with a wrong) dolly fails. Views with
    fewer than 30 RANSAC inliers (strong zoom into weak texture) are skipped; at least a third must
    qualify. The rotation: median within 0.5 degree (the brief's), every view within 1 degree, since
    on these 64-pixel views SIFT localisation alone moves single estimates by up to ~0.6 degree (the
    exact oracle on the view's own pixels, above, holds every view to 0.5)."""
    frame, clips = pnp_clips
    sift = cv2.SIFT_create()
    k0, d0 = sift.detectAndCompute(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY), None)
    K = frame.K.astype(np.float64)
    T0 = frame.pose.astype(np.float64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    checked, dollied = 0, 0
    total = 0
    rots = []
    for clip in clips:
        for v in clip.views:
            total += 1
            k1, d1 = sift.detectAndCompute(cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY), None)
            if d1 is None or len(k1) < 8:
                continue
            good = [m for m, n in matcher.knnMatch(d1, d0, k=2) if m.distance < 0.75 * n.distance]
            if len(good) < 8:
                continue
            x_view = np.array([k1[m.queryIdx].pt for m in good])
            x_src = np.array([k0[m.trainIdx].pt for m in good])
            q = np.floor(x_src + 0.5).astype(int)
            z = frame.depth[q[:, 1], q[:, 0]].astype(np.float64)
            ok = z > 0
            cam = np.stack([(x_src[:, 0] - K[0, 2]) / K[0, 0] * z, (x_src[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
            X = cam @ T0[:3, :3].T + T0[:3, 3]
            T, inliers = pnp_pose(X[ok], x_view[ok], v.K)
            if inliers < 30:
                continue
            rot, centre = pose_error(T, v.camera_pose)
            rots.append(rot)
            assert rot < 1.0, (clip.meta["seed"], v.meta["index"], rot)
            assert centre < 0.05, (clip.meta["seed"], v.meta["index"], centre)
            checked += 1
            dollied += abs(v.meta["dolly"]) > 0.1
    print(f"PnP oracle: {checked} of {total} views checked, {dollied} of them dollied")
    assert checked >= total // 3
    assert np.median(rots) < 0.5
    assert dollied >= 5  # the oracle covered rendered (dollied) views, not only exact crops
