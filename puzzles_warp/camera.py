"""Camera math in NumPy, batched over leading dimensions.

Convention:
    Pinhole camera, OpenCV axes (x right, y down, z forward). Pixel ``(u, v)`` (column, row) has its
    centre at ``(u, v)``, so an image of width W spans ``[-0.5, W - 0.5)``. ``K`` is 3x3 with zero
    skew. Poses are 4x4 **camera-to-world** (``X_world = R @ X_cam + t``). Depth is z in the camera
    frame, in the input's units (metres by default).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

ORTHONORMAL_TOL = 1e-3
"""Largest deviation of ``R^T R`` from the identity accepted for a rotation (then projected onto SO(3))."""

FLOAT32_ORTHONORMAL = 1e-6
"""Deviation of ``R^T R`` from the identity that float32 rounding of an exact rotation can leave
(a few ulps of 1): below it a rotation is kept bit for bit."""

FOCAL_RANGE = (1.0e-3, 1.0e7)
"""Accepted focal lengths ``fx, fy`` of an input camera, pixels. Validation is in float64 and the
cameras are stored as float32: the bounds keep every stored value finite and non-zero (1e39 would
become inf, 1e-320 zero), and keep the cameras the pipeline derives from them (crops magnify the
focal by up to the output size over the smallest box, ~1e6) far from float32 overflow."""

MAX_PRINCIPAL = 1.0e7
"""Largest ``|cx|, |cy|`` of an input camera, pixels (the principal point may lie off the image)."""

MAX_TRANSLATION = 1.0e6
"""Largest ``|t|`` entry of an input camera pose, in depth units (1,000 km in metres). With depth at
most :data:`puzzles_warp.types.MAX_DEPTH`, world points stay within ~2e6, whose squared products
in the kernels' float32 plane tests stay finite."""


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms ``[..., 4, 4]`` (world-to-camera from camera-to-world)."""
    T = np.asarray(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1
    return out


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations ``[..., 3, 3]`` and translations ``[..., 3]`` into 4x4 transforms."""
    R = np.asarray(R)
    t = np.asarray(t)
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.result_type(R, t))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame rays with unit z through pixel positions ``(u, v)``: ``[..., 3]``.

    ``K`` broadcasts against ``u``/``v`` as ``K[..., 3, 3]``.
    """
    K = np.asarray(K)
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    x = (u - cx) / fx
    y = (v - cy) / fy
    if np.shape(x) != np.shape(y):
        return np.stack([x, y, np.ones_like(x)], axis=-1)  # (raises, as stacking unequal shapes does)
    # np.stack's result, filled in place (np.stack's wrapper costs more than the arithmetic here).
    out = np.empty(np.shape(x) + (3,), np.result_type(x, y))
    out[..., 0] = x
    out[..., 1] = y
    out[..., 2] = 1
    return out


def unproject_depth(depth: np.ndarray, K: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
    """World points ``[H, W, 3]`` of a depth map (invalid depth gives 0, as the kernel does)."""
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ok = np.isfinite(depth) & (depth > 0)
    z = np.where(ok, depth, 0.0)
    X = pixel_rays(np.asarray(K, np.float64), u, v) * z[..., None]
    if pose is not None:
        pose = np.asarray(pose, np.float64)
        X = X @ pose[:3, :3].T + pose[:3, 3]
        X[~ok] = 0
    return X


def project(points: np.ndarray, K: np.ndarray, pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Project world points ``[..., 3]`` into a camera: ``(uv [..., 2], z [...])``.

    Points with ``z <= 0`` get ``uv`` computed anyway (callers mask by ``z > 0``); the division is
    guarded so that no warning or inf appears.
    """
    X = np.asarray(points, np.float64)
    if pose is not None:
        Tinv = invert_pose(np.asarray(pose, np.float64))
        X = X @ Tinv[:3, :3].T + Tinv[:3, 3]
    z = X[..., 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    K = np.asarray(K, np.float64)
    u = K[0, 0] * X[..., 0] / safe + K[0, 2]
    v = K[1, 1] * X[..., 1] / safe + K[1, 2]
    return np.stack([u, v], axis=-1), z


def readonly(a: np.ndarray) -> np.ndarray:
    """``a``, made read-only: module constants and per-size caches are shared by every call."""
    a.flags.writeable = False
    return a


Z_AXIS = readonly(np.array([0.0, 0.0, 1.0]))
"""The optical axis (read-only): rotation_between and rodrigues broadcast it against many views."""
_EYE3 = readonly(np.eye(3))
_ONE = readonly(np.array(1.0))
# The entries of skew(n) = [[0, -nz, ny], [nz, 0, -nx], [-ny, nx, 0]] as indices into (n, -n, 0).
_SKEW_IDX = readonly(np.array([6, 5, 1, 2, 6, 3, 4, 0, 6]))


def rodrigues(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` from unit axes ``[..., 3]`` and angles in radians (paper eq. 4)."""
    n = np.asarray(axis, np.float64)
    theta = np.asarray(angle, np.float64)[..., None, None]
    lead = n.shape[:-1]
    # The skew matrix gathered in one take (its zeros +0.0, its entries n's or their negations).
    skew = np.concatenate((n, -n, np.zeros(lead + (1,))), axis=-1).take(_SKEW_IDX, axis=-1).reshape(lead + (3, 3))
    outer = n[..., :, None] * n[..., None, :]
    ct = np.cos(theta)
    return ct * _EYE3 + np.sin(theta) * skew + (_ONE - ct) * outer


# Cyclic index shifts: cross(a, b)[k] = a[k + 1] b[k + 2] - a[k + 2] b[k + 1].
_NEXT1 = readonly(np.array([1, 2, 0]))
_NEXT2 = readonly(np.array([2, 0, 1]))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of float64 3-vectors (last axis), with its arithmetic (each component one
    difference of two products) and none of its wrapper's cost (~60 us a call on the dev box)."""
    return a.take(_NEXT1, axis=-1) * b.take(_NEXT2, axis=-1) - a.take(_NEXT2, axis=-1) * b.take(_NEXT1, axis=-1)


def _norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1, keepdims=keepdims)`` of a real float array, as it computes it."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=keepdims))


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vectors ``a`` to ``b`` (``[..., 3]`` each), about ``a x b``."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    a = a / _norm(a, keepdims=True)
    b = b / _norm(b, keepdims=True)
    axis = _cross(a, b)
    s = _norm(axis)
    c = np.add.reduce(a * b, axis=-1).clip(-1.0, 1.0)
    ok = s > 1e-12
    if ok.all():
        axis = axis / s[..., None]  # (s is the norm the general case below divides by)
    else:
        # Parallel vectors: any axis works (angle 0); antiparallel never occurs for our look-at use
        # (box centres are in front of the camera), but pick a perpendicular axis to stay defined.
        fallback = _cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
        axis = np.where(ok[..., None], axis, fallback)
        axis = axis / _norm(axis, keepdims=True)
    return rodrigues(axis, np.arctan2(s, c))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of rotation matrices ``[..., 3, 3]``."""
    tr = np.trace(np.asarray(R, np.float64), axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))


def masked_quantile(x: np.ndarray, mask: np.ndarray, q: float) -> np.ndarray:
    """Quantile ``q`` over the last axis of ``x`` where ``mask`` is True (NaN for rows without any),
    interpolated between order statistics like ``np.quantile``'s default.

    A sort with masked entries pushed to the end, then each row's own valid count: vectorised,
    unlike a masked array or ``nanquantile`` over rows.
    """
    x = np.asarray(x, np.float64)
    s = np.where(mask, x, np.inf)
    s.sort(axis=-1)
    n = mask.sum(axis=-1)
    last = np.maximum(n - 1, 0)  # (integers: np.clip(n - 1, 0, None), without its wrapper)
    pos = q * last
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, last)
    if s.ndim == 2:  # (rows of samples, the callers' case: plain indexing, no take_along_axis wrapper)
        rows = np.arange(len(s))
        a = s[rows, lo]
        b = s[rows, hi]
    else:
        a = np.take_along_axis(s, lo[..., None], -1)[..., 0]
        b = np.take_along_axis(s, hi[..., None], -1)[..., 0]
    with np.errstate(invalid="ignore"):
        val = a + (pos - lo) * (b - a)
    val = np.where(pos == lo, a, val)
    return np.where(n > 0, val, np.nan)


def masked_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over the last axis of ``x`` where ``mask`` is True (NaN for rows without any)."""
    return masked_quantile(x, mask, 0.5)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Project 3x3 matrices onto SO(3) (polar decomposition by SVD)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def crop_intrinsics(K: np.ndarray, boxes: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics of boxes resized to ``out_hw = (H', W')`` (paper eq. 2, pixel-centre exact).

    Convention:
        ``boxes[..., :] = (u1, v1, u2, v2)`` are box *edges* in continuous pixel coordinates (pixel
        ``j`` covers ``[j - 0.5, j + 0.5]``). Output pixel ``i`` samples source position
        ``u1 + (i + 0.5) / s``, hence ``fx' = fx s`` and ``cx' = (cx - u1) s - 0.5`` with
        ``s = W' / (u2 - u1)``. The paper's ``(cx - u1) s`` is the same up to this half-pixel term.
    """
    K = np.asarray(K, np.float64)
    boxes = np.asarray(boxes, np.float64)
    Hout, Wout = out_hw
    sx = Wout / (boxes[..., 2] - boxes[..., 0])
    sy = Hout / (boxes[..., 3] - boxes[..., 1])
    out = np.zeros(boxes.shape[:-1] + (3, 3))
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] - boxes[..., 0]) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] - boxes[..., 1]) * sy - 0.5
    out[..., 2, 2] = 1
    return out


def homography(K_src: np.ndarray, R_src: np.ndarray, K_out: np.ndarray, R_out: np.ndarray) -> np.ndarray:
    """Output-pixel to source-pixel homography of views sharing the source's camera centre.

    ``Hm = K_src R_src^T R_out K_out^-1``, unscaled: for output pixel ``x'``, ``h = Hm x'`` gives the
    source position ``h[:2] / h[2]`` and the output depth of a source depth ``lam`` is ``lam / h[2]``.
    """
    return (
        np.asarray(K_src, np.float64)
        @ np.swapaxes(np.asarray(R_src, np.float64), -1, -2)
        @ np.asarray(R_out, np.float64)
        @ np.linalg.inv(np.asarray(K_out, np.float64))
    )


def validate_intrinsics(K: np.ndarray, field: str = "K") -> np.ndarray:
    """Check a 3x3 pinhole ``K`` (finite, focal lengths in :data:`FOCAL_RANGE`, principal point within
    :data:`MAX_PRINCIPAL`, zero skew, last row 0 0 1) and return float32."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise InputError(f"K must have shape (3, 3), got {K.shape}", field)
    if not real_dtype(K.dtype):
        raise InputError(f"K must be numeric, got dtype {K.dtype}", field)
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise InputError("K contains NaN or inf", field)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}", field)
    lo, hi = FOCAL_RANGE
    if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
        raise InputError(f"K focal lengths must lie in [{lo:g}, {hi:g}] pixels, got fx={K[0, 0]:g}, fy={K[1, 1]:g}", field)
    if max(abs(K[0, 2]), abs(K[1, 2])) > MAX_PRINCIPAL:
        raise InputError(f"K principal point must lie within {MAX_PRINCIPAL:g} pixels of the origin, "
                         f"got cx={K[0, 2]:g}, cy={K[1, 2]:g}", field)
    if abs(K[0, 1]) > 1e-6 * K[0, 0] or abs(K[1, 0]) > 1e-9 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9):
        raise InputError("K must be a zero-skew pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]", field)
    return K.astype(np.float32)


def real_dtype(dtype: np.dtype) -> bool:
    """Integer or floating point (complex would lose its imaginary part, silently, to float)."""
    return np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)


def validate_pose(T: np.ndarray, field: str = "camera_pose") -> np.ndarray:
    """Check a rigid 4x4 camera-to-world pose and return it as float32 with an exact rotation.

    Rotations within ``ORTHONORMAL_TOL`` of orthonormal (``|R^T R - I|``, max abs entry) are projected
    onto SO(3), so that downstream inverses by transpose are exact (rotations already orthonormal to
    float32 precision are kept bit for bit: validation is idempotent); larger deviations, reflections
    (det < 0), non-finite values, translations beyond :data:`MAX_TRANSLATION` and a last row other
    than ``0 0 0 1`` are rejected.
    """
    T = np.asarray(T)
    if T.shape != (4, 4):
        raise InputError(f"camera_pose must have shape (4, 4), got {T.shape}", field)
    if not real_dtype(T.dtype):
        raise InputError(f"camera_pose must be numeric, got dtype {T.dtype}", field)
    T = T.astype(np.float64)
    if not np.all(np.isfinite(T)):
        raise InputError("camera_pose contains NaN or inf", field)
    if np.any(np.abs(T[3] - [0, 0, 0, 1]) > 1e-6):
        raise InputError("camera_pose last row must be [0, 0, 0, 1]", field)
    if np.max(np.abs(T[:3, 3])) > MAX_TRANSLATION:
        raise InputError(f"camera_pose translation must lie within {MAX_TRANSLATION:g} depth units of the origin, "
                         f"got {T[:3, 3].tolist()}", field)
    R = T[:3, :3]
    dev = np.max(np.abs(R.T @ R - np.eye(3)))
    if dev > ORTHONORMAL_TOL:
        raise InputError(
            f"camera_pose rotation is not orthonormal (max |R^T R - I| = {dev:.2e} > {ORTHONORMAL_TOL})", field
        )
    if np.linalg.det(R) < 0:
        raise InputError("camera_pose rotation is a reflection (det < 0)", field)
    out = T.copy()
    out[3] = (0.0, 0.0, 0.0, 1.0)  # (within 1e-6 of it: exactly it, so that inverses stay rigid)
    # Already orthonormal to float32 precision: keep the bits, so validation is idempotent (a
    # frame validated twice, e.g. after an encode/decode round trip, hashes and renders the same).
    if dev > FLOAT32_ORTHONORMAL:
        out[:3, :3] = nearest_rotation(R)
    return out.astype(np.float32)
