"""Surface normals of point maps by central differences, oriented towards the observing camera."""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from ._common import any_warp, call_device, check_finite, check_shape, to_output, to_warp

# Forward kernels only (no adjoints: faster builds), optimised like CUDA builds on the CPU too.
wp.set_module_options({"enable_backward": False, "optimization_level": 3})

# A normal is kept only where |dx x dy| > NORMAL_SINE_EPS * |dx| * |dy|, i.e. where the horizontal
# and vertical differences are at least ~1e-3 rad from parallel. Why this size: float32 rounding
# perturbs each difference by about 2^-24 * |p| per coordinate, so the direction of dx (or dy)
# moves by about 1e-7 * |p| / |dx|; on a 640-px image the pixel spacing at depth z is ~z / 500
# (central differences span two pixels), so |p| / |dx| reaches ~250 on fronto-parallel surfaces and
# a few thousand at grazing incidence, i.e. direction noise of ~1e-4. Below 1e-3 the cross product
# is dominated by that noise (or the two differences are truly parallel: a line, a fold, a
# duplicated point), and its direction is meaningless. The test is scale-free, so it behaves the
# same for millimetre and kilometre scenes.
NORMAL_SINE_EPS = 1e-3
# Absolute floor on |dx x dy| (units^2): keeps the normalisation away from float32 subnormals
# (~1e-38), far below any physical patch (1e-30 m^2 is a 1e-15 m square).
NORMAL_AREA_FLOOR = 1e-30


@wp.func
def _finite3(p: wp.vec3) -> bool:
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.kernel
def _normals_kernel(
    pts: wp.array3d(dtype=wp.vec3),
    valid: wp.array3d(dtype=wp.bool),
    center: wp.array(dtype=wp.vec3),
    use_center: int,
    sine_eps: float,
    area_floor: float,
    out: wp.array3d(dtype=wp.vec3),
):
    b, v, u = wp.tid()
    H = pts.shape[1]
    W = pts.shape[2]
    n = wp.vec3(0.0)
    if u >= 1 and v >= 1 and u + 1 < W and v + 1 < H:
        stencil_valid = valid[b, v, u] and valid[b, v, u - 1] and valid[b, v, u + 1]
        stencil_valid = stencil_valid and valid[b, v - 1, u] and valid[b, v + 1, u]
        if stencil_valid:
            p = pts[b, v, u]
            dx = pts[b, v, u + 1] - pts[b, v, u - 1]
            dy = pts[b, v + 1, u] - pts[b, v - 1, u]
            c = wp.cross(dx, dy)
            area = wp.length(c)
            # NaN in a difference makes the comparisons false and inf makes area/limit NaN, so
            # non-finite neighbours give a zero normal; a non-finite centre would poison the
            # orientation test.
            if area > sine_eps * wp.length(dx) * wp.length(dy) and area > area_floor and _finite3(p):
                n = c / area
                eye = wp.vec3(0.0)
                if use_center != 0:
                    eye = center[b]
                if wp.dot(n, eye - p) < 0.0:
                    n = -n
                if not _finite3(n):
                    n = wp.vec3(0.0)
    out[b, v, u] = n


def normals(pts3d: Any, valid: Any, camera_center: Any | None = None, *, device: Any = None) -> Any:
    """Unit surface normals of a batch of point maps.

    Convention:
        The normal of pixel ``(u, v)`` (row ``v``, column ``u``) is
        ``cross(P[v, u+1] - P[v, u-1], P[v+1, u] - P[v-1, u])`` normalised, then flipped so that it
        faces the observing camera: ``n . (c - P[v, u]) >= 0`` with ``c = camera_center[b]`` (the
        origin when ``None``; the pipeline passes the camera centre, i.e. the translation of the
        camera-to-world pose, in the frame of ``pts3d``). It is ``(0, 0, 0)`` on the 1-pixel
        border, where the pixel or any of its 4 neighbours is invalid, and where the two
        differences are degenerate (``|dx x dy| <= NORMAL_SINE_EPS * |dx| * |dy|``, i.e. nearly
        parallel or zero, or non-finite). Units are those of ``pts3d``; the result is unitless.

    Args:
        pts3d: ``[B, H, W, 3]`` float point maps (any frame; world frame in the pipeline).
        valid: ``[B, H, W]`` bool validity mask.
        camera_center: ``[B, 3]`` float camera centres in the frame of ``pts3d``, or ``None``.
        device: Warp device (``None``: that of a Warp input, else first CUDA device, else CPU).

    Returns:
        ``[B, H, W, 3]`` float32 unit normals or zeros (NumPy for NumPy inputs, else a Warp
        ``vec3`` array of shape ``[B, H, W]`` on the device).

    Raises:
        ValueError: on mismatched shapes, a non-bool ``valid`` or NaN/inf in a NumPy
            ``camera_center``.
    """
    dims: dict[str, int] = {}
    check_shape("pts3d", pts3d, ["B", "H", "W", 3], dims)
    check_shape("valid", valid, ["B", "H", "W"], dims)
    if camera_center is not None:
        check_shape("camera_center", camera_center, ["B", 3], dims)
        check_finite("camera_center", camera_center)
    valid_dtype = valid.dtype if any_warp(valid) else np.asarray(valid).dtype
    if valid_dtype not in (wp.bool, np.bool_):
        name = getattr(valid_dtype, "__name__", valid_dtype)
        raise ValueError(f"valid: expected a bool mask, got dtype {name}")
    dev = call_device(device, pts3d, valid, camera_center)
    as_warp = any_warp(pts3d, valid, camera_center)

    pts_w = to_warp(pts3d, wp.vec3, dev, "pts3d")
    valid_w = to_warp(valid, wp.bool, dev, "valid")
    center_w = to_warp(camera_center, wp.vec3, dev, "camera_center") if camera_center is not None else None
    B, H, W = dims["B"], dims["H"], dims["W"]
    out = wp.zeros((B, H, W), dtype=wp.vec3, device=dev)
    if B * H * W > 0:
        wp.launch(
            _normals_kernel,
            dim=(B, H, W),
            inputs=[
                pts_w,
                valid_w,
                center_w,
                0 if center_w is None else 1,
                NORMAL_SINE_EPS,
                NORMAL_AREA_FLOOR,
            ],
            outputs=[out],
            device=dev,
        )
    return to_output(out, as_warp)


def normals_reference(
    pts3d: np.ndarray, valid: np.ndarray, camera_center: np.ndarray | None = None
) -> np.ndarray:
    """NumPy twin of :func:`normals` (float64 arithmetic on the float32 points, float32 result)."""
    P = np.asarray(pts3d, dtype=np.float32).astype(np.float64)
    m = np.asarray(valid, dtype=bool)
    B, H, W, _ = P.shape
    out = np.zeros((B, H, W, 3), dtype=np.float32)
    if H < 3 or W < 3:
        return out
    c = P[:, 1:-1, 1:-1]
    dx = P[:, 1:-1, 2:] - P[:, 1:-1, :-2]
    dy = P[:, 2:, 1:-1] - P[:, :-2, 1:-1]
    ok = m[:, 1:-1, 1:-1] & m[:, 1:-1, 2:] & m[:, 1:-1, :-2] & m[:, 2:, 1:-1] & m[:, :-2, 1:-1]
    with np.errstate(all="ignore"):
        n = np.cross(dx, dy)
        area = np.linalg.norm(n, axis=-1)
        lim = NORMAL_SINE_EPS * np.linalg.norm(dx, axis=-1) * np.linalg.norm(dy, axis=-1)
        ok &= (area > lim) & (area > NORMAL_AREA_FLOOR) & np.all(np.isfinite(c), axis=-1)
        n = n / area[..., None]
        eye = np.zeros((B, 3))
        if camera_center is not None:
            eye = np.asarray(camera_center, np.float32).astype(np.float64)
        facing = np.einsum("bhwk,bhwk->bhw", n, eye[:, None, None, :] - c)
        n = np.where((facing < 0)[..., None], -n, n)
    ok &= np.all(np.isfinite(n), axis=-1)
    out[:, 1:-1, 1:-1] = np.where(ok[..., None], n, 0.0)
    return out
