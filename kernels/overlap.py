"""Pairwise geometric overlap of posed depth frames (paper eq. 9), all ordered pairs in one launch."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import warp as wp

from ._common import any_warp, call_device, check_cameras, check_shape, to_output, to_warp
from .unproject import depth_is_valid, intrinsics_are_valid, unproject_pixel

# Forward kernels only (no adjoints: faster builds), optimised like CUDA builds on the CPU too.
wp.set_module_options({"enable_backward": False, "optimization_level": 3})

# Below this |det R| a camera-to-world rotation block cannot be inverted in float32 to useful
# accuracy (a rigid pose has det 1); such a frame is treated as degenerate.
_MIN_ABS_DET = 1e-6
_MIN_ABS_DET_W = wp.constant(_MIN_ABS_DET)

# Enough threads to fill an H100 about once (132 SMs x 2048 resident threads); below that, rows
# are split into chunks so that small N still spreads over the GPU.
_TARGET_THREADS = 1 << 18
# A chunk keeps at least this many samples, so that each thread's single atomic stays amortised.
_MIN_CHUNK = 64


@wp.func
def _pose_is_valid(T: wp.mat44) -> bool:
    ok = True
    for r in range(3):
        for c in range(4):
            ok = ok and wp.isfinite(T[r, c])
    R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
    return ok and wp.abs(wp.determinant(R)) > _MIN_ABS_DET_W


@wp.kernel
def _pair_transform_kernel(
    K: wp.array(dtype=wp.mat33),
    pose: wp.array(dtype=wp.mat44),
    rot: wp.array2d(dtype=wp.mat33),
    trans: wp.array2d(dtype=wp.vec3),
    ok: wp.array2d(dtype=wp.int32),
):
    # Camera i to camera j: X_j = inv(R_j) (R_i X_i + t_i - t_j). Composing per pair keeps large
    # world translations out of the per-pixel arithmetic (t_i - t_j is formed once, here).
    i, j = wp.tid()
    Ti = pose[i]
    Tj = pose[j]
    Ri = wp.mat33(Ti[0, 0], Ti[0, 1], Ti[0, 2], Ti[1, 0], Ti[1, 1], Ti[1, 2], Ti[2, 0], Ti[2, 1], Ti[2, 2])
    Rj = wp.mat33(Tj[0, 0], Tj[0, 1], Tj[0, 2], Tj[1, 0], Tj[1, 1], Tj[1, 2], Tj[2, 0], Tj[2, 1], Tj[2, 2])
    good = intrinsics_are_valid(K[i]) and intrinsics_are_valid(K[j])
    good = good and _pose_is_valid(Ti) and _pose_is_valid(Tj)
    A = wp.identity(n=3, dtype=float)
    b = wp.vec3(0.0)
    if good:
        Rj_inv = wp.inverse(Rj)
        A = Rj_inv * Ri
        b = Rj_inv * wp.vec3(Ti[0, 3] - Tj[0, 3], Ti[1, 3] - Tj[1, 3], Ti[2, 3] - Tj[2, 3])
    rot[i, j] = A
    trans[i, j] = b
    flag = int(0)
    if good:
        flag = 1
    ok[i, j] = flag


@wp.kernel
def _overlap_count_kernel(
    depth: wp.array3d(dtype=float),
    K: wp.array(dtype=wp.mat33),
    rot: wp.array2d(dtype=wp.mat33),
    trans: wp.array2d(dtype=wp.vec3),
    ok: wp.array2d(dtype=wp.int32),
    stride: int,
    n_cols: int,
    chunk: int,
    use_threshold: int,
    threshold: float,
    counts: wp.array2d(dtype=wp.int32),
):
    # j varies fastest, so the threads of a warp share the source pixel they read (a broadcast)
    # and each walks the same source row chunk left to right (contiguous reads).
    i, r, c, j = wp.tid()
    if ok[i, j] == 0:
        return
    H = depth.shape[1]
    W = depth.shape[2]
    v = r * stride
    k0 = c * chunk
    k1 = wp.min(k0 + chunk, n_cols)
    Ki = K[i]
    n = int(0)
    if i == j:
        # The diagonal pair's thread counts the valid samples instead: the denominator of row i.
        for k in range(k0, k1):
            if depth_is_valid(depth[i, v, k * stride]):
                n += 1
    else:
        A = rot[i, j]
        b = trans[i, j]
        Kj = K[j]
        fx = Kj[0, 0]
        fy = Kj[1, 1]
        cx = Kj[0, 2]
        cy = Kj[1, 2]
        Wf = float(W)
        Hf = float(H)
        for k in range(k0, k1):
            u = k * stride
            z = depth[i, v, u]
            if depth_is_valid(z):
                q = A * unproject_pixel(float(u), float(v), z, Ki) + b
                if q[2] > 0.0:
                    # One IEEE division per sample instead of two (it dominates the loop body);
                    # the reciprocal differs from the twin's quotients by an ulp at most.
                    # Bounds are tested on the float position before any int conversion, so
                    # far-off projections (q[2] -> 0+) cannot overflow; NaN fails both tests.
                    inv_z = 1.0 / q[2]
                    uu = fx * (q[0] * inv_z) + cx + 0.5
                    vv = fy * (q[1] * inv_z) + cy + 0.5
                    if uu >= 0.0 and uu < Wf and vv >= 0.0 and vv < Hf:
                        if use_threshold == 0:
                            n += 1
                        else:
                            d = depth[j, int(wp.floor(vv)), int(wp.floor(uu))]
                            if depth_is_valid(d) and wp.abs(q[2] - d) < threshold:
                                n += 1
    if n > 0:
        wp.atomic_add(counts, i, j, n)


@wp.kernel
def _overlap_normalise_kernel(counts: wp.array2d(dtype=wp.int32), out: wp.array2d(dtype=float)):
    i, j = wp.tid()
    total = counts[i, i]
    o = float(0.0)
    if i == j:
        o = 1.0
    elif total > 0:
        o = float(counts[i, j]) / float(total)
    out[i, j] = o


def _chunking(n: int, n_rows: int, n_cols: int) -> tuple[int, int]:
    """(samples per chunk, chunks per row): one chunk per row unless the grid would underfill."""
    if n_cols == 0:
        return 1, 0
    pairs_rows = max(1, n * n * n_rows)
    want = min(math.ceil(n_cols / _MIN_CHUNK), math.ceil(_TARGET_THREADS / pairs_rows))
    n_chunks = max(1, want)
    chunk = math.ceil(n_cols / n_chunks)
    return chunk, math.ceil(n_cols / chunk)


def overlap_matrix(
    depth: Any,
    K: Any,
    camera_pose: Any,
    depth_threshold: float | None = None,
    *,
    stride: int = 1,
    device: Any = None,
) -> Any:
    """Overlap matrix of N posed depth frames (paper eq. 9).

    ``O[i, j]`` is the fraction of the valid sampled pixels of frame ``i`` whose world point is
    seen by frame ``j``: it projects in front of camera ``j`` (``z_j > 0``) with its nearest pixel
    ``(floor(u_j + 0.5), floor(v_j + 0.5))`` inside frame ``j`` and, only when
    ``depth_threshold`` is given, frame ``j``'s depth ``D_j`` at that pixel is valid and
    ``|z_j - D_j| < depth_threshold``. The samples of frame ``i`` are the pixels of every
    ``stride``-th row and column starting at 0. ``O[i, i] = 1``; a frame without valid samples has
    a zero row (1 on the diagonal).

    Convention:
        Pinhole cameras with OpenCV axes; pixel ``(u, v)`` centred at ``(u, v)``, unprojected as
        ``((u - cx) / fx * z, (v - cy) / fy * z, z)``; ``camera_pose`` camera-to-world
        (``X_world = R X_cam + t``, bottom row not read); depth is z-depth with ``<= 0``, NaN and
        inf invalid; ``depth_threshold`` is absolute, in depth units (metres).

    Args:
        depth: ``[N, H, W]`` float z-depth.
        K: ``[N, 3, 3]`` intrinsics (zero skew; ``fx, fy > 0``).
        camera_pose: ``[N, 4, 4]`` camera-to-world poses (invertible rotation block).
        depth_threshold: ``tau`` of eq. 9 (> 0), or ``None`` for the visibility-only overlap.
        stride: sampling step (>= 1) over source rows and columns; 1 uses every pixel.
        device: Warp device (``None``: that of a Warp input, else first CUDA device, else CPU).

    Returns:
        ``[N, N]`` float32 overlap matrix (NumPy for NumPy inputs, else a Warp array).

    Raises:
        ValueError: on mismatched shapes, a bad ``stride`` or ``depth_threshold``, and (NumPy
            inputs) NaN/inf in ``K``/``camera_pose``, ``fx``/``fy`` <= 0 or a singular rotation.
            A degenerate camera given as a Warp array gets zero overlap with every other frame.
    """
    dims: dict[str, int] = {}
    check_shape("depth", depth, ["N", "H", "W"], dims)
    check_shape("K", K, ["N", 3, 3], dims)
    check_shape("camera_pose", camera_pose, ["N", 4, 4], dims)
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride!r}")
    if depth_threshold is not None:
        depth_threshold = float(depth_threshold)
        if not (math.isfinite(depth_threshold) and depth_threshold > 0):
            raise ValueError(f"depth_threshold: expected a finite value > 0 or None, got {depth_threshold!r}")
    check_cameras(K, camera_pose)
    if not any_warp(camera_pose):
        R = np.asarray(camera_pose, dtype=np.float64)[:, :3, :3]
        bad = np.flatnonzero(~(np.abs(np.linalg.det(R)) > _MIN_ABS_DET)) if len(R) else []
        if len(bad):
            raise ValueError(f"camera_pose: rotation block is singular (batch index {int(bad[0])})")
    dev = call_device(device, depth, K, camera_pose)
    as_warp = any_warp(depth, K, camera_pose)

    N, H, W = dims["N"], dims["H"], dims["W"]
    stride = int(stride)
    out = wp.zeros((N, N), dtype=float, device=dev)
    if N == 0:
        return to_output(out, as_warp)
    depth_w = to_warp(depth, wp.float32, dev, "depth")
    K_w = to_warp(K, wp.mat33, dev, "K")
    pose_w = to_warp(camera_pose, wp.mat44, dev, "camera_pose")

    rot = wp.empty((N, N), dtype=wp.mat33, device=dev)
    trans = wp.empty((N, N), dtype=wp.vec3, device=dev)
    ok = wp.empty((N, N), dtype=wp.int32, device=dev)
    wp.launch(_pair_transform_kernel, dim=(N, N), inputs=[K_w, pose_w], outputs=[rot, trans, ok], device=dev)

    counts = wp.zeros((N, N), dtype=wp.int32, device=dev)
    n_rows = (H + stride - 1) // stride
    n_cols = (W + stride - 1) // stride
    chunk, n_chunks = _chunking(N, n_rows, n_cols)
    if n_rows > 0 and n_chunks > 0:
        wp.launch(
            _overlap_count_kernel,
            dim=(N, n_rows, n_chunks, N),
            inputs=[
                depth_w,
                K_w,
                rot,
                trans,
                ok,
                stride,
                n_cols,
                chunk,
                0 if depth_threshold is None else 1,
                0.0 if depth_threshold is None else depth_threshold,
            ],
            outputs=[counts],
            device=dev,
        )
    wp.launch(_overlap_normalise_kernel, dim=(N, N), inputs=[counts], outputs=[out], device=dev)
    return to_output(out, as_warp)


def overlap_matrix_reference(
    depth: np.ndarray,
    K: np.ndarray,
    camera_pose: np.ndarray,
    depth_threshold: float | None = None,
    *,
    stride: int = 1,
) -> np.ndarray:
    """NumPy twin of :func:`overlap_matrix` (float64 arithmetic, loop over pairs, float32 result)."""
    D = np.asarray(depth, dtype=np.float32).astype(np.float64)
    Ks = np.asarray(K, dtype=np.float32).astype(np.float64)
    T = np.asarray(camera_pose, dtype=np.float32).astype(np.float64)
    N, H, W = D.shape
    O = np.eye(N, dtype=np.float32)
    sub = D[:, ::stride, ::stride]
    v, u = np.meshgrid(
        np.arange(0, H, stride, dtype=np.float64), np.arange(0, W, stride, dtype=np.float64), indexing="ij"
    )
    for i in range(N):
        z = sub[i]
        m = (z > 0) & np.isfinite(z)
        total = int(m.sum())
        if total == 0:
            continue
        zi, ui, vi = z[m], u[m], v[m]
        xi = (ui - Ks[i, 0, 2]) / Ks[i, 0, 0] * zi
        yi = (vi - Ks[i, 1, 2]) / Ks[i, 1, 1] * zi
        Xc = np.stack([xi, yi, zi], axis=-1)
        Xw = Xc @ T[i, :3, :3].T + T[i, :3, 3]
        for j in range(N):
            if j == i:
                continue
            Rj_inv = np.linalg.inv(T[j, :3, :3])
            q = (Xw - T[j, :3, 3]) @ Rj_inv.T
            with np.errstate(all="ignore"):
                uu = np.floor(Ks[j, 0, 0] * (q[:, 0] / q[:, 2]) + Ks[j, 0, 2] + 0.5)
                vv = np.floor(Ks[j, 1, 1] * (q[:, 1] / q[:, 2]) + Ks[j, 1, 2] + 0.5)
                hit = (q[:, 2] > 0) & (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            if depth_threshold is not None:
                dj = np.zeros(len(q))
                dj[hit] = D[j, vv[hit].astype(np.int64), uu[hit].astype(np.int64)]
                hit &= (dj > 0) & np.isfinite(dj) & (np.abs(q[:, 2] - dj) < depth_threshold)
            O[i, j] = np.float32(hit.sum() / total)
    return O
