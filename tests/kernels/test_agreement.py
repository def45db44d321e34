"""agreement vs its NumPy twin, and the consistency claims of DESIGN.md section 1 on real data.

Tolerances used throughout:
* rel_tol = 1e-4 (the DESIGN figure for crops and homographies). Why it is enough for float32:
  a view made exactly (resample) and measured here carries only rounding error, a few float32
  ulps (6e-8 each) through ~20 operations of unproject / transform / project and the resampler's
  division by h2: worst seen ~3e-7, so 1e-4 leaves a margin of >100x, while a real geometric
  error (1 mm at 1 m, a 5 cm pose error) is 1e-3 and up.
* the exact claims assert worst rel_err <= 1e-5, a tenth of the tolerance, so that a creeping
  precision loss shows long before it would flip a pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import warp as wp

from puzzles_warp import camera
from puzzles_warp.kernels.agreement import NEAREST_TIE_PX, NOT_SEEN, agreement, agreement_reference
from puzzles_warp.kernels.resample import resample, resample_reference

REL_TOL = 1e-4


def rodrigues(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    return camera.rodrigues(a / np.linalg.norm(a), angle)


def make_pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T.astype(np.float32)


def crop_intrinsics(K, box, size) -> np.ndarray:
    """K of the box (u1, v1, u2, v2) (continuous edges, pixel centres at integers) resized to (W', H')."""
    W, H = size
    return camera.crop_intrinsics(K, np.asarray(box, np.float64), (H, W)).astype(np.float32)


def rotation_homography(Ks, Rs, Ko, Ro) -> np.ndarray:
    """Hm = Ks Rs^T Ro Ko^-1 in float64 from the float32 cameras, then float32 (not rescaled)."""
    f = lambda a: np.asarray(a, dtype=np.float32).astype(np.float64)  # noqa: E731
    return camera.homography(f(Ks), f(Rs), f(Ko), f(Ro)).astype(np.float32)


def source_positions(depth, K, pose, s, src_K, src_pose):
    """Float64 p_s of every view pixel (for masking the few where float32 may pick differently)."""
    V, H, W = depth.shape
    s = np.broadcast_to(np.asarray(s)[:, None, None] if np.ndim(s) == 1 else s, (V, H, W))
    sc = np.clip(s, 0, len(src_K) - 1)
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    K, T, Ks, Ts = (np.asarray(a, np.float64) for a in (K, pose, src_K, src_pose))
    with np.errstate(all="ignore"):
        z = np.where(np.isfinite(depth) & (depth > 0), depth, 1.0)
        Xv = np.stack([(cols - K[:, None, None, 0, 2]) / K[:, None, None, 0, 0] * z,
                       (rows - K[:, None, None, 1, 2]) / K[:, None, None, 1, 1] * z, z], axis=-1)
        Xw = np.einsum("vij,vhwj->vhwi", T[:, :3, :3], Xv) + T[:, None, None, :3, 3]
        Xs = np.einsum("vhwji,vhwj->vhwi", Ts[sc, :3, :3], Xw - Ts[sc, :3, 3])
        px = Ks[sc, 0, 0] * Xs[..., 0] / Xs[..., 2] + Ks[sc, 0, 2]
        py = Ks[sc, 1, 1] * Xs[..., 1] / Xs[..., 2] + Ks[sc, 1, 2]
    return px, py


def float_safe(px, py, rel_err_ref) -> np.ndarray:
    """Pixels whose outcome cannot flip between the kernel's float32 and the twin's float64.

    Flips need p_s within ~1e-4 px of a decision edge (nearest-pixel border = image edge, tie-band
    edge, 2x2-neighbourhood edge at integers) or rel_err within float32 noise of rel_tol; we stay
    1e-3 px / 1e-6 away from them.
    """
    def near(x, edges):
        with np.errstate(invalid="ignore"):
            f = np.mod(x, 1.0)
            return np.any([np.abs(f - e) < 1e-3 for e in edges], axis=0)

    ties = (0.0, 1.0, NEAREST_TIE_PX, 1.0 - NEAREST_TIE_PX)
    bad = near(px + 0.5, ties) | near(py + 0.5, ties) | near(px, (0.0, 1.0)) | near(py, (0.0, 1.0))
    bad |= np.abs(rel_err_ref - REL_TOL) < 1e-6
    return ~bad & np.isfinite(px) & np.isfinite(py)


def assert_matches_twin(out, ref, safe) -> None:
    agree, rel_err, stats = out
    agree_r, rel_err_r, stats_r = ref
    assert agree.dtype == np.bool_ and rel_err.dtype == np.float32 and stats.dtype == np.float32
    assert agree.shape == agree_r.shape and rel_err.shape == rel_err_r.shape and stats.shape == stats_r.shape
    assert np.all(np.isfinite(rel_err)) and np.all(rel_err >= 0)
    np.testing.assert_array_equal(agree[safe], agree_r[safe])
    # float32 z_s is good to ~3e-7 relative, so rel_err to ~3e-7 * (1 + rel_err).
    np.testing.assert_allclose(rel_err[safe], rel_err_r[safe], rtol=1e-5, atol=1e-6)
    # Validity does not depend on float arithmetic: counts of valid pixels are exact.
    np.testing.assert_array_equal(stats[:, 0], stats_r[:, 0])
    unsafe = (~safe).sum(axis=(1, 2))
    assert np.all(np.abs(stats[:, 1] - stats_r[:, 1]) <= unsafe)


def assert_stats_consistent(depth, agree, rel_err, stats) -> None:
    """Stats from the same launch equal the per-pixel outputs exactly (counts, float32 max)."""
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(stats[:, 0], valid.sum(axis=(1, 2)))
    np.testing.assert_array_equal(stats[:, 1], agree.sum(axis=(1, 2)))
    np.testing.assert_array_equal(stats[:, 2], np.where(valid, rel_err, 0).max(axis=(1, 2), initial=0))
    np.testing.assert_array_equal(stats[:, 3], np.where(valid & agree, rel_err, 0).max(axis=(1, 2), initial=0))
    assert not np.any(agree & ~valid) and not np.any(rel_err[~valid])


def random_scene(rng, F=3, Hs=12, Ws=16, V=6, H=10, W=14):
    """Sources with random cameras; views resampled from them, then partly corrupted."""
    src_depth = rng.uniform(0.5, 4.0, (F, Hs, Ws)).astype(np.float32)
    src_depth[rng.random(src_depth.shape) < 0.1] = 0.0
    src_K = np.stack([np.array([[f, 0, (Ws - 1) / 2 + d], [0, f, (Hs - 1) / 2 - d], [0, 0, 1]])
                      for f, d in zip(rng.uniform(10, 20, F), rng.uniform(-1, 1, F))]).astype(np.float32)
    src_pose = np.stack([make_pose(rodrigues(rng.normal(size=3), rng.uniform(0, 3)), rng.uniform(-5, 5, 3))
                         for _ in range(F)])
    fi = rng.integers(0, F, V)
    K = np.stack([np.array([[f, 0, (W - 1) / 2 + 0.3], [0, f, (H - 1) / 2], [0, 0, 1]])
                  for f in rng.uniform(8, 25, V)]).astype(np.float32)
    pose = np.stack([make_pose(src_pose[f, :3, :3].astype(np.float64) @ rodrigues(rng.normal(size=3), 0.3),
                               src_pose[f, :3, 3]) for f in fi])
    Hm = np.stack([rotation_homography(src_K[f], src_pose[f, :3, :3], K[v], pose[v, :3, :3])
                   for v, f in enumerate(fi)])
    rgb = np.zeros((F, Hs, Ws, 3), np.uint8)
    _, depth, _ = resample_reference(rgb, src_depth, Hm, fi, H, W)
    r = rng.random(depth.shape)
    depth = np.where(r < 0.15, depth * rng.uniform(0.99, 1.01, depth.shape), depth)
    depth = np.where((r >= 0.15) & (r < 0.25), rng.uniform(0.5, 4.0, depth.shape), depth)
    depth[(r >= 0.25) & (r < 0.28)] = np.nan
    depth[(r >= 0.28) & (r < 0.30)] = np.inf
    depth[(r >= 0.30) & (r < 0.32)] = -1.0
    pose[1, :3, 3] += [0.03, 0.0, 0.04]  # one view with a 5 cm pose error
    return depth.astype(np.float32), K, pose, fi, src_depth, src_K, src_pose


def test_matches_reference_random(device, rng):
    depth, K, pose, fi, src_depth, src_K, src_pose = random_scene(rng)
    nb = np.array([False, True, False, True, True, False])
    out = agreement(depth, K, pose, fi, src_depth, src_K, src_pose, neighbourhood=nb, device=device)
    ref = agreement_reference(depth, K, pose, fi, src_depth, src_K, src_pose, neighbourhood=nb)
    px, py = source_positions(depth, K, pose, fi, src_K, src_pose)
    safe = float_safe(px, py, ref[1])
    assert safe.mean() > 0.95
    assert_matches_twin(out, ref, safe)
    assert_stats_consistent(depth, *out)
    # The random scene must exercise agree, disagree and not-seen.
    agree, rel_err, _ = out
    assert agree.any() and ((rel_err > REL_TOL) & (rel_err < NOT_SEEN)).any() and (rel_err == NOT_SEEN).any()


def test_matches_reference_per_pixel_source(device, rng):
    depth, K, pose, fi, src_depth, src_K, src_pose = random_scene(rng)
    s = np.broadcast_to(fi[:, None, None], depth.shape).copy()
    pick = rng.random(depth.shape)
    s[pick < 0.1] = -1
    s[(pick >= 0.1) & (pick < 0.2)] = rng.integers(0, len(src_K), ((pick >= 0.1) & (pick < 0.2)).sum())
    out = agreement(depth, K, pose, s, src_depth, src_K, src_pose, neighbourhood=True, device=device)
    ref = agreement_reference(depth, K, pose, s, src_depth, src_K, src_pose, neighbourhood=True)
    px, py = source_positions(depth, K, pose, s, src_K, src_pose)
    assert_matches_twin(out, ref, float_safe(px, py, ref[1]))
    assert_stats_consistent(depth, *out)
    valid = np.isfinite(depth) & (depth > 0)
    assert np.all(out[1][(s == -1) & valid] == NOT_SEEN)


def real_source(tum_frame):
    """The TUM frame with a non-trivial pose (metres from the origin, turned)."""
    Ts = make_pose(rodrigues([0.3, -1.0, 0.2], 0.9), [1.3, -0.4, 2.1])
    return tum_frame["rgb"], tum_frame["depth"], tum_frame["K"], Ts


def rotated_views(tum_frame, rng, V, max_deg=20.0):
    """Views rotated about the source camera centre by up to max_deg, resampled exactly."""
    rgb, depth, K, Ts = real_source(tum_frame)
    Rs = Ts[:3, :3].astype(np.float64)
    poses = np.stack([make_pose(Rs @ rodrigues(rng.normal(size=3), np.deg2rad(rng.uniform(0.3, 1.0) * max_deg)),
                                Ts[:3, 3]) for _ in range(V)])
    Hm = np.stack([rotation_homography(K, Ts[:3, :3], K, P[:3, :3]) for P in poses])
    _, o_depth, _ = resample(rgb[None], depth[None], Hm, np.zeros(V, int), *depth.shape, device="cpu")
    return o_depth, np.repeat(K[None], V, 0), poses, (depth[None], K[None], Ts[None])


def test_matches_reference_real_frame(device, tum_frame, rng):
    o_depth, K, poses, (sd, sK, sT) = rotated_views(tum_frame, rng, 2)
    o_depth = o_depth * np.float32(1.0005)  # half a millimetre per metre: mostly off in nearest mode
    o_depth[1, ::2] = o_depth[1, ::2] / np.float32(1.0005)
    nb = np.array([True, False])
    out = agreement(o_depth, K, poses, [0, 0], sd, sK, sT, neighbourhood=nb, device=device)
    ref = agreement_reference(o_depth, K, poses, [0, 0], sd, sK, sT, neighbourhood=nb)
    px, py = source_positions(o_depth, K, poses, np.zeros(2, int), sK, sT)
    assert_matches_twin(out, ref, float_safe(px, py, ref[1]))
    assert_stats_consistent(o_depth, *out)


def test_crop_views_agree_everywhere(device, tum_frame):
    """Crop + scale (varying intrinsics, pose unchanged) is exact: every valid pixel agrees."""
    rgb, depth, K, Ts = real_source(tum_frame)
    W, H = 160, 120
    boxes = [
        (99.5, 59.5, 419.5, 299.5),   # 2x down: every source position on a pixel border (tie rule)
        (-0.5, -0.5, 639.5, 479.5),   # the whole frame, 4x down
        (150.5, 100.5, 378.5, 271.5),  # 228 x 171 -> 0.70x
        (300.5, 200.5, 400.5, 275.5),  # 100 x 75 -> 1.6x up (zoom in)
    ]
    Kc = np.stack([crop_intrinsics(K, b, (W, H)) for b in boxes])
    Hm = np.stack([rotation_homography(K, np.eye(3), k, np.eye(3)) for k in Kc])
    V = len(boxes)
    _, o_depth, o_valid = resample(rgb[None], depth[None], Hm, np.zeros(V, int), H, W, taps=2, device=device)
    poses = np.repeat(Ts[None], V, 0)
    agree, rel_err, stats = agreement(o_depth, Kc, poses, np.zeros(V, int), depth[None], K[None], Ts[None],
                                      rel_tol=REL_TOL, device=device)
    assert np.all(stats[:, 0] > 0.5 * H * W)
    np.testing.assert_array_equal(agree, o_valid)
    np.testing.assert_array_equal(stats[:, 1], stats[:, 0])
    assert stats[:, 2].max() <= 1e-5


def test_rotation_views_agree_everywhere(device, tum_frame, rng):
    """The central claim: a camera rotation about the centre, resampled, agrees on every valid pixel."""
    o_depth, K, poses, (sd, sK, sT) = rotated_views(tum_frame, rng, 4)
    agree, rel_err, stats = agreement(o_depth, K, poses, np.zeros(4, int), sd, sK, sT, rel_tol=REL_TOL,
                                      device=device)
    assert np.all(stats[:, 0] > 0.3 * o_depth[0].size)
    np.testing.assert_array_equal(agree, o_depth > 0)
    np.testing.assert_array_equal(stats[:, 1], stats[:, 0])
    assert stats[:, 2].max() <= 1e-5


def test_inconsistent_cameras_disagree(device, tum_frame, rng):
    o_depth, K, poses, (sd, sK, sT) = rotated_views(tum_frame, rng, 2)
    # A 5 cm translation error (what PnP calibration leaves); 3 cm sideways + 4 cm forward so that
    # no fronto-parallel wall can hide it (a pure sideways shift keeps z on such a wall).
    moved = poses.copy()
    moved[:, :3, 3] += moved[:, :3, :3] @ np.array([0.03, 0.0, 0.04], np.float32)
    _, _, stats = agreement(o_depth, K, moved, [0, 0], sd, sK, sT, device=device)
    assert np.all(stats[:, 1] / stats[:, 0] < 0.2)
    # The paper's 2D augmentation: image warped, camera left as it was (the source pose).
    _, _, stats = agreement(o_depth, K, np.repeat(sT, 2, 0), [0, 0], sd, sK, sT, device=device)
    assert np.all(stats[:, 1] / stats[:, 0] < 0.2)


def slanted_plane(H=24, W=32):
    """Source camera at the origin looking at the plane z = 2 + 0.3 x + 0.2 y (metres)."""
    K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]], np.float32)

    def plane_depth(Kc, h, w):
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        x = (cols - np.float64(Kc[0, 2])) / np.float64(Kc[0, 0])
        y = (rows - np.float64(Kc[1, 2])) / np.float64(Kc[1, 1])
        return 2.0 / (1.0 - 0.3 * x - 0.2 * y)

    return K, plane_depth(K, H, W).astype(np.float32), plane_depth


def test_neighbourhood_mode_on_a_slanted_plane(device):
    K, src, plane_depth = slanted_plane()
    H, W = src.shape
    # A view whose pixel centres sit between the source's: same pose, principal point moved by a
    # fraction of a pixel, so view pixel (u, v) looks at source position (u + 0.37, v + 0.61).
    Ko = K.copy()
    Ko[0, 2] -= 0.37
    Ko[1, 2] -= 0.61
    h, w = H - 1, W - 1  # every position keeps its full 2x2 neighbourhood inside the source
    on_plane = plane_depth(Ko, h, w)
    rows, cols = np.meshgrid(np.arange(h) + 0.61, np.arange(w) + 0.37, indexing="ij")
    interpolated = cv2.remap(src, cols.astype(np.float32), rows.astype(np.float32), cv2.INTER_LINEAR)
    views = np.stack([on_plane, interpolated, on_plane + 0.1, on_plane - 0.1]).astype(np.float32)
    V = len(views)
    eye = np.repeat(np.eye(4, dtype=np.float32)[None], V, 0)
    Kv = np.repeat(Ko[None], V, 0)
    args = (views, Kv, eye, np.zeros(V, int), src[None], K[None], np.eye(4, dtype=np.float32)[None])

    agree, rel_err, stats = agreement(*args, neighbourhood=True, device=device)
    # The plane's depth at a position lies between its 2x2 corner depths (1/z is linear in u, v,
    # so z is monotonic along each axis), and so does a bilinear interpolation: both pass with the
    # float32 rounding well inside rel_tol. 10 cm is over 10x the plane's depth step between
    # neighbouring pixels, so it must fail.
    step = max(np.abs(np.diff(src, axis=0)).max(), np.abs(np.diff(src, axis=1)).max())
    assert step < 0.01
    assert agree[0].all() and agree[1].all()
    assert not agree[2].any() and not agree[3].any()
    assert rel_err[2].min() > 0.02 and rel_err[3].min() > 0.02
    # Nearest mode rejects the in-between points: the plane moves ~1e-3 relative per 0.4 px.
    agree_n, _, _ = agreement(*args, neighbourhood=False, device=device)
    assert agree_n[0].mean() < 0.2
    # Per-view mode selection in one launch.
    mixed, _, _ = agreement(*args, neighbourhood=np.array([True, False, True, False]), device=device)
    np.testing.assert_array_equal(mixed[0], agree[0])
    np.testing.assert_array_equal(mixed[1], agree_n[1])


def test_not_seen_pixels_get_the_sentinel(device):
    K, src, _ = slanted_plane(8, 8)
    I4 = np.eye(4, dtype=np.float32)
    behind = make_pose(rodrigues([0, 1, 0], np.pi), [0, 0, 0])  # looks away from the source
    aside = make_pose(np.eye(3), [50.0, 0, 0])  # projects far outside the source image
    poses = np.stack([behind, aside, I4, I4])
    views = np.repeat(src[None], 4, 0)
    src_depth = np.stack([src, np.zeros_like(src)])  # frame 1: no valid depth anywhere
    agree, rel_err, stats = agreement(views, np.repeat(K[None], 4, 0), poses, [0, 0, 1, -1], src_depth,
                                      np.repeat(K[None], 2, 0), np.stack([I4, I4]), device=device)
    assert not agree.any() and np.all(rel_err == NOT_SEEN)
    np.testing.assert_array_equal(stats, np.tile([64.0, 0.0, NOT_SEEN, 0.0], (4, 1)).astype(np.float32))


def test_invalid_view_pixels_are_not_counted(device):
    K, src, _ = slanted_plane(6, 7)
    view = src.copy()
    view[0, :4] = [0.0, np.nan, np.inf, -2.0]
    agree, rel_err, stats = agreement(view[None], K[None], np.eye(4)[None], [0], src[None], K[None],
                                      np.eye(4)[None], device=device)
    assert not agree[0, 0, :4].any() and not rel_err[0, 0, :4].any()
    np.testing.assert_array_equal(agree[0].sum(), 42 - 4)
    assert stats[0, 0] == 42 - 4 and stats[0, 1] == 42 - 4 and stats[0, 2] == 0.0
    # No valid pixel at all: zeros.
    _, _, stats = agreement(np.zeros((1, 6, 7)), K[None], np.eye(4)[None], [0], src[None], K[None],
                            np.eye(4)[None], device=device)
    np.testing.assert_array_equal(stats, np.zeros((1, 4), np.float32))


def test_per_pixel_source_frames(device, tum_frame):
    """A view assembled from two source frames with per-pixel provenance (as a render gives)."""
    rgb, depth, K, Ts = real_source(tum_frame)
    small = cv2.resize(depth, (160, 120), interpolation=cv2.INTER_NEAREST)
    Ks = crop_intrinsics(K, (-0.5, -0.5, 639.5, 479.5), (160, 120))
    # Two sources at one centre looking 10 deg apart, seeing different scenes (depth x 1.5).
    Rs = np.stack([Ts[:3, :3], (Ts[:3, :3].astype(np.float64) @ rodrigues([0, 1, 0], np.deg2rad(10)))])
    src_pose = np.stack([make_pose(R, Ts[:3, 3]) for R in Rs])
    src_depth = np.stack([small, small * np.float32(1.5)])
    view_pose = make_pose(Ts[:3, :3].astype(np.float64) @ rodrigues([0, 1, 0], np.deg2rad(5)), Ts[:3, 3])
    Hm = np.stack([rotation_homography(Ks, R, Ks, view_pose[:3, :3]) for R in Rs])
    _, d, _ = resample(np.zeros((2, 120, 160, 3), np.uint8), src_depth, Hm, [0, 1], 120, 160, device=device)
    view = np.where(np.arange(160) < 80, d[0], d[1])[None]
    s = np.where(np.arange(160) < 80, 0, 1) * np.ones((1, 120, 1), int)
    args = (view, Ks[None], view_pose[None])
    agree, _, stats = agreement(*args, s, src_depth, np.stack([Ks, Ks]), src_pose, device=device)
    assert stats[0, 0] > 0.5 * view.size and stats[0, 1] == stats[0, 0] and stats[0, 2] <= 1e-5
    _, _, stats = agreement(*args, 1 - s, src_depth, np.stack([Ks, Ks]), src_pose, device=device)
    assert stats[0, 1] < 0.1 * stats[0, 0]


def test_empty_and_tiny(device):
    I4 = np.eye(4, dtype=np.float32)[None]
    K1 = np.eye(3, dtype=np.float32)[None]
    out = agreement(np.zeros((0, 3, 4)), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), np.zeros(0, int),
                    np.ones((2, 5, 5)), np.repeat(K1, 2, 0), np.repeat(I4, 2, 0), device=device)
    assert [a.shape for a in out] == [(0, 3, 4), (0, 3, 4), (0, 4)]
    nothing = (np.zeros((0, 3, 4)), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), np.zeros(0, int),
               np.zeros((0, 5, 5)), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)))
    out = agreement(*nothing, device=device)
    assert [a.shape for a in out] == [(0, 3, 4), (0, 3, 4), (0, 4)]
    assert [a.shape for a in agreement_reference(*nothing)] == [a.shape for a in out]
    # No source frames at all: every valid pixel is unseen.
    no_source = (np.ones((1, 2, 2)), K1, I4, [-1], np.zeros((0, 5, 5)), np.zeros((0, 3, 3)), np.zeros((0, 4, 4)))
    agree, rel_err, stats = agreement(*no_source, device=device)
    assert not agree.any() and np.all(rel_err == NOT_SEEN) and stats.tolist() == [[4.0, 0.0, 1.0, 0.0]]
    for a, b in zip(agreement_reference(*no_source), (agree, rel_err, stats)):
        np.testing.assert_array_equal(a, b)
    # 1x1 view of a 1x1 source, both modes.
    for nb in (False, True):
        agree, rel_err, stats = agreement(np.full((1, 1, 1), 2.0), K1, I4, [0], np.full((1, 1, 1), 2.0), K1, I4,
                                          neighbourhood=nb, device=device)
        assert agree.tolist() == [[[True]]] and rel_err.tolist() == [[[0.0]]] and stats.tolist() == [[1, 1, 0, 0]]
        ref = agreement_reference(np.full((1, 1, 1), 2.0), K1, I4, [0], np.full((1, 1, 1), 2.0), K1, I4,
                                  neighbourhood=nb)
        assert ref[0].tolist() == [[[True]]] and ref[2].tolist() == [[1, 1, 0, 0]]


def test_warp_inputs_give_warp_outputs(device, rng):
    depth, K, pose, fi, src_depth, src_K, src_pose = random_scene(rng)
    nb = np.array([True, False] * 3)
    ref = agreement(depth, K, pose, fi, src_depth, src_K, src_pose, neighbourhood=nb, device=device)
    w = lambda a, dt: wp.array(a, dtype=dt, device=device)  # noqa: E731
    out = agreement(w(depth, wp.float32), w(K, wp.mat33), w(pose, wp.float32), w(fi.astype(np.int32), wp.int32),
                    w(src_depth, wp.float32), w(src_K, wp.float32), w(src_pose, wp.mat44), neighbourhood=w(nb, wp.bool))
    assert all(isinstance(a, wp.array) for a in out)
    for a, b in zip(out, ref):
        np.testing.assert_array_equal(a.numpy(), b)


def _good_args():
    K = np.array([[10.0, 0, 2], [0, 10.0, 2], [0, 0, 1]], np.float32)
    return dict(
        depth=np.ones((2, 4, 5)), K=np.stack([K, K]), camera_pose=np.repeat(np.eye(4)[None], 2, 0),
        source_index=np.array([0, 0]), src_depth=np.ones((1, 4, 4)), src_K=K[None], src_pose=np.eye(4)[None],
    )


@pytest.mark.parametrize(
    "change, kw, message",
    [
        (dict(source_index=np.array([0, 1])), {}, "source_index"),
        (dict(source_index=np.array([0, -2])), {}, "source_index"),
        (dict(source_index=np.array([0.0, 0.0])), {}, "source_index"),
        (dict(source_index=np.zeros((2, 4))), {}, "source_index"),
        (dict(source_index=np.zeros((2, 4, 6), int)), {}, "W"),
        (dict(K=np.full((2, 3, 3), np.nan)), {}, "K"),
        (dict(K=np.zeros((2, 3, 3))), {}, "K"),
        (dict(camera_pose=np.full((2, 4, 4), np.inf)), {}, "camera_pose"),
        (dict(src_K=np.full((1, 3, 3), np.nan)), {}, "src_K"),
        (dict(src_pose=np.full((1, 4, 4), np.nan)), {}, "src_pose"),
        (dict(src_pose=np.eye(4)[None].repeat(2, 0)), {}, "src_pose"),
        (dict(K=np.eye(3)[None]), {}, "K"),
        ({}, dict(rel_tol=-1.0), "rel_tol"),
        ({}, dict(rel_tol=float("nan")), "rel_tol"),
        ({}, dict(neighbourhood=np.array([True])), "neighbourhood"),
        ({}, dict(neighbourhood=np.array([1, 0])), "neighbourhood"),
    ],
)
def test_rejects_bad_input(change, kw, message):
    args = _good_args()
    args.update(change)
    with pytest.raises(ValueError, match=message):
        agreement(*args.values(), device="cpu", **kw)
