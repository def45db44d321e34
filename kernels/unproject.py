"""Depth maps to world-frame point maps (the ``pts3d`` of DESIGN.md section 1)."""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from ._common import any_warp, call_device, check_cameras, check_shape, to_output, to_warp

# Forward kernels only (no adjoints: faster builds), optimised like CUDA builds on the CPU too.
wp.set_module_options({"enable_backward": False, "optimization_level": 3})


@wp.func
def depth_is_valid(z: float) -> bool:
    # NaN fails ``z > 0``; +inf passes it, hence the explicit finiteness test.
    return z > 0.0 and wp.isfinite(z)


@wp.func
def intrinsics_are_valid(K: wp.mat33) -> bool:
    # Warp callers skip the host-side checks, so a degenerate camera must not produce NaN/inf.
    ok = K[0, 0] > 0.0 and K[1, 1] > 0.0
    for r in range(3):
        for c in range(3):
            ok = ok and wp.isfinite(K[r, c])
    return ok


@wp.func
def unproject_pixel(u: float, v: float, z: float, K: wp.mat33) -> wp.vec3:
    """Camera-frame point of pixel centre (u, v) at z-depth z (same operation order as the twin)."""
    return wp.vec3((u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z)


@wp.kernel
def _unproject_kernel(
    depth: wp.array3d(dtype=float),
    K: wp.array(dtype=wp.mat33),
    pose: wp.array(dtype=wp.mat44),
    use_pose: int,
    out: wp.array3d(dtype=wp.vec3),
):
    b, v, u = wp.tid()
    z = depth[b, v, u]
    Kb = K[b]
    p = wp.vec3(0.0)
    if depth_is_valid(z) and intrinsics_are_valid(Kb):
        p = unproject_pixel(float(u), float(v), z, Kb)
        if use_pose != 0:
            T = pose[b]
            p = wp.vec3(
                T[0, 0] * p[0] + T[0, 1] * p[1] + T[0, 2] * p[2] + T[0, 3],
                T[1, 0] * p[0] + T[1, 1] * p[1] + T[1, 2] * p[2] + T[1, 3],
                T[2, 0] * p[0] + T[2, 1] * p[1] + T[2, 2] * p[2] + T[2, 3],
            )
        # Overflow (absurd depth or pose) must not leak inf/NaN into the point map.
        if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
            p = wp.vec3(0.0)
    out[b, v, u] = p


def unproject(depth: Any, K: Any, camera_pose: Any | None = None, *, device: Any = None) -> Any:
    """Unproject a batch of depth maps into world-frame point maps.

    Convention:
        Pinhole camera with OpenCV axes (x right, y down, z forward). The pixel in row ``v``,
        column ``u`` has its centre at ``(u, v)``; its camera-frame point is
        ``((u - cx) / fx * z, (v - cy) / fy * z, z)`` with ``z`` the z-depth (metres, or the
        input's units). ``camera_pose`` is camera-to-world: ``X_world = R @ X_cam + t`` with
        ``R = pose[:3, :3]``, ``t = pose[:3, 3]`` (the bottom row is not read); ``None`` means the
        identity (world frame = camera frame). A pixel whose depth is ``<= 0``, NaN or inf is
        invalid and maps to ``(0, 0, 0)``; callers form the mask as ``depth > 0`` (finite).

    Args:
        depth: ``[B, H, W]`` float z-depth.
        K: ``[B, 3, 3]`` intrinsics (zero skew; ``fx, fy > 0``).
        camera_pose: ``[B, 4, 4]`` camera-to-world poses, or ``None``.
        device: Warp device (``None``: that of a Warp input, else first CUDA device, else CPU).

    Returns:
        ``[B, H, W, 3]`` float32 world points (NumPy for NumPy inputs, else a Warp ``vec3`` array
        of shape ``[B, H, W]`` on the device).

    Raises:
        ValueError: on mismatched shapes, NaN/inf in ``K`` or ``camera_pose``, or ``fx``/``fy`` <= 0
            (value checks apply to NumPy inputs; a Warp frame with a degenerate ``K`` gives zeros).
    """
    dims: dict[str, int] = {}
    check_shape("depth", depth, ["B", "H", "W"], dims)
    check_shape("K", K, ["B", 3, 3], dims)
    if camera_pose is not None:
        check_shape("camera_pose", camera_pose, ["B", 4, 4], dims)
    check_cameras(K, camera_pose)
    dev = call_device(device, depth, K, camera_pose)
    as_warp = any_warp(depth, K, camera_pose)

    depth_w = to_warp(depth, wp.float32, dev, "depth")
    K_w = to_warp(K, wp.mat33, dev, "K")
    pose_w = to_warp(camera_pose, wp.mat44, dev, "camera_pose") if camera_pose is not None else None
    B, H, W = dims["B"], dims["H"], dims["W"]
    out = wp.zeros((B, H, W), dtype=wp.vec3, device=dev)
    if B * H * W > 0:
        wp.launch(
            _unproject_kernel,
            dim=(B, H, W),
            inputs=[depth_w, K_w, pose_w, 0 if pose_w is None else 1],
            outputs=[out],
            device=dev,
        )
    return to_output(out, as_warp)


def unproject_reference(
    depth: np.ndarray, K: np.ndarray, camera_pose: np.ndarray | None = None
) -> np.ndarray:
    """NumPy twin of :func:`unproject` (float64 arithmetic, float32 result); same conventions."""
    depth = np.asarray(depth, dtype=np.float32).astype(np.float64)
    K = np.asarray(K, dtype=np.float32).astype(np.float64)
    B, H, W = depth.shape
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    with np.errstate(all="ignore"):
        z = depth
        p = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
        if camera_pose is not None:
            T = np.asarray(camera_pose, dtype=np.float32).astype(np.float64)
            p = np.einsum("bij,bhwj->bhwi", T[:, :3, :3], p) + T[:, None, None, :3, 3]
    cam_ok = (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & np.all(np.isfinite(K), axis=(1, 2))
    ok = (depth > 0) & np.isfinite(depth) & cam_ok[:, None, None]
    p32 = np.where(ok[..., None], p, 0.0).astype(np.float32)
    p32[~np.all(np.isfinite(p32), axis=-1)] = 0.0
    return p32
