"""Scatter per-subset view outputs into one batch of views on the device.

A pipeline call renders its views in subsets (exact homographies, rendered views, fallback
passes); each subset's outputs are copied here into their slots of one ``[V, H, W]`` array per
output, so that the whole batch leaves the device in a single copy per array.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from ._common import to_warp

wp.set_module_options({"enable_backward": False, "optimization_level": 3})


# One concrete kernel per dtype rather than a generic one: a generic kernel makes its overloads on
# first use, and two workers' threads doing that at once race inside Warp's module tables.
@wp.kernel
def _scatter_f32(src: wp.array3d(dtype=wp.float32), slots: wp.array(dtype=wp.int32), dst: wp.array3d(dtype=wp.float32)):
    v, y, x = wp.tid()
    s = slots[v]
    if s >= 0 and s < dst.shape[0]:  # a slot out of range writes nothing (Warp slots are not checked on the host)
        dst[s, y, x] = src[v, y, x]


@wp.kernel
def _scatter_bool(src: wp.array3d(dtype=wp.bool), slots: wp.array(dtype=wp.int32), dst: wp.array3d(dtype=wp.bool)):
    v, y, x = wp.tid()
    s = slots[v]
    if s >= 0 and s < dst.shape[0]:  # a slot out of range writes nothing (Warp slots are not checked on the host)
        dst[s, y, x] = src[v, y, x]


@wp.kernel
def _scatter_rgb(src: wp.array3d(dtype=wp.vec3ub), slots: wp.array(dtype=wp.int32), dst: wp.array3d(dtype=wp.vec3ub)):
    v, y, x = wp.tid()
    s = slots[v]
    if s >= 0 and s < dst.shape[0]:  # a slot out of range writes nothing (Warp slots are not checked on the host)
        dst[s, y, x] = src[v, y, x]


_KERNELS = {wp.float32: _scatter_f32, wp.bool: _scatter_bool, wp.vec3ub: _scatter_rgb}


def scatter_views(src: wp.array, slots: Any, dst: wp.array) -> None:
    """``dst[slots[i]] = src[i]`` for every view ``i``, on the device (in place).

    Args:
        src: ``[n, H, W]`` Warp array of float32, bool or vec3ub.
        slots: ``[n]`` int destination indices in ``[0, V)``, distinct.
        dst: ``[V, H, W]`` Warp array of the same dtype and device.
    """
    if not (isinstance(src, wp.array) and isinstance(dst, wp.array)):
        raise ValueError("scatter_views: src and dst must be Warp arrays")
    if src.dtype != dst.dtype or src.device != dst.device:
        raise ValueError("scatter_views: src and dst must share dtype and device")
    if src.dtype not in _KERNELS:
        raise ValueError(f"scatter_views: unsupported dtype {src.dtype.__name__}")
    if src.ndim != 3 or dst.ndim != 3 or tuple(src.shape[1:]) != tuple(dst.shape[1:]):
        raise ValueError(f"scatter_views: src {src.shape} and dst {dst.shape} must be [n, H, W] and [V, H, W]")
    n = src.shape[0]
    s = np.asarray(slots, dtype=np.int64) if not isinstance(slots, wp.array) else None
    if s is not None:
        if s.shape != (n,):
            raise ValueError(f"slots: expected shape ({n},), got {s.shape}")
        if s.size and (s.min() < 0 or s.max() >= dst.shape[0] or len(np.unique(s)) != s.size):
            raise ValueError("slots: indices must be distinct and within [0, V)")
    if src.size and dst.device.is_cpu and s is not None and src.is_contiguous and dst.is_contiguous:
        # On the CPU both arrays are host memory: one vectorised copy (memory bandwidth) beats a
        # launch that pays Warp's per-thread index arithmetic for every pixel (~8x slower).
        dst.numpy()[s] = src.numpy()
    elif src.size:
        wp.launch(_KERNELS[src.dtype], dim=src.shape, inputs=[src, to_warp(slots, wp.int32, dst.device, "slots"), dst],
                  device=dst.device)
