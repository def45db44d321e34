"""Reusable page-locked host memory for the pipeline's device-to-host copies.

A copy from a CUDA device into ordinary (pageable) memory goes through the driver's own staging
buffer at a fraction of the bus bandwidth, and a freshly allocated destination first takes a
page fault per 4 KiB. Allocating page-locked memory per call costs more than both, so a pool
keeps it: every host array it hands out is a NumPy view of a pooled buffer, and that buffer
returns to the pool only once no array refers to it any more (the buffer's owner is the NumPy
base object, so slices and views of views keep it alive). Nothing is ever overwritten while it
can still be read.
"""

from __future__ import annotations

import collections
import threading
from typing import Sequence

import numpy as np
import warp as wp

MIN_BLOCK = 1 << 20


def _bucket(nbytes: int) -> int:
    """Block size for a request, from 1 MiB: the next of 1, 1.25, 1.5, 1.75 times a power of two
    (at most 25 % over the request; batches of nearby sizes share a size)."""
    n = max(int(nbytes), MIN_BLOCK)
    p = 1 << (n - 1).bit_length()  # p / 2 < n <= p
    for size in (p // 8 * 5, p // 4 * 3, p // 8 * 7, p):
        if size >= n:
            return max(size, MIN_BLOCK)
    return p


class _Lease:
    """Owner of one pooled block while host arrays refer to it (their NumPy ``base``)."""

    __slots__ = ("__array_interface__", "_pool", "_block")

    def __init__(self, pool: "PinnedPool", block: wp.array, nbytes: int):
        self._pool = pool
        self._block = block
        self.__array_interface__ = {"data": (block.ptr, False), "shape": (nbytes,), "typestr": "|u1", "version": 3}

    def __del__(self):
        # Never blocks: __del__ may run inside the pool's own critical section (a garbage
        # collection triggered there), so the block only goes onto a lock-free queue.
        pool, self._pool = self._pool, None
        if pool is not None:
            pool._returned.append(self._block)


class PinnedPool:
    """Page-locked host blocks for device-to-host copies, reused once their arrays are gone.

    Args:
        max_idle_bytes: most bytes kept while unused; blocks beyond it are freed on return. A copy
            that needs a block larger than this is made into ordinary memory instead (a block
            that could not be kept would be page-locked anew every time, which costs more).
    """

    def __init__(self, max_idle_bytes: int = 1 << 30):
        self.max_idle_bytes = int(max_idle_bytes)
        # Without a CUDA driver there is nothing to lock pages for (and it cannot be done): the
        # pool then recycles ordinary memory, which is how the CPU tests exercise it.
        self.pinned = wp.is_cuda_available()
        self._idle: dict[int, list[wp.array]] = {}
        self._idle_bytes = 0
        self._lock = threading.Lock()
        self._returned: collections.deque[wp.array] = collections.deque()
        self.allocated = 0
        """Blocks allocated so far (a steady state allocates none)."""

    def _take(self, size: int) -> wp.array:
        with self._lock:
            self._drain()
            free = self._idle.get(size)
            if free:
                self._idle_bytes -= size
                return free.pop()
            self.allocated += 1
        return wp.empty(size, dtype=wp.uint8, device="cpu", pinned=self.pinned)

    def _drain(self) -> None:
        """Blocks whose arrays are gone: keep them (up to the idle cap) or free them. Holds the lock."""
        while self._returned:
            block = self._returned.popleft()
            size = block.shape[0]
            if self._idle_bytes + size <= self.max_idle_bytes:
                self._idle.setdefault(size, []).append(block)
                self._idle_bytes += size

    @property
    def idle_bytes(self) -> int:
        """Bytes of the blocks kept for reuse now."""
        with self._lock:
            self._drain()
            return self._idle_bytes

    def to_host(self, arrays: Sequence[wp.array]) -> list[np.ndarray]:
        """Copy contiguous device arrays into one pooled block; returns NumPy arrays of their
        shapes and dtypes (views of the block), after the copies completed."""
        if not arrays:
            return []
        if not all(a.is_contiguous for a in arrays):
            raise ValueError("to_host takes contiguous arrays")
        device = arrays[0].device
        sizes = [a.size * wp.types.type_size_in_bytes(a.dtype) for a in arrays]
        offsets = np.concatenate([[0], np.cumsum([(s + 255) // 256 * 256 for s in sizes])]).astype(int)
        size = _bucket(int(offsets[-1]))
        if size > self.max_idle_bytes:
            return [a.numpy() for a in arrays]
        block = self._take(size)
        lease = _Lease(self, block, int(offsets[-1]))
        base = np.asarray(lease)
        out = []
        try:
            for a, off, n in zip(arrays, offsets[:-1], sizes):
                np_dtype = np.dtype(wp.dtype_to_numpy(getattr(a.dtype, "_wp_scalar_type_", a.dtype)))
                shape = tuple(a.shape) + tuple(getattr(a.dtype, "_shape_", ()))
                if n:
                    dst = wp.array(ptr=block.ptr + int(off), dtype=a.dtype, shape=a.shape, device="cpu",
                                   pinned=self.pinned)
                    wp.copy(dst, a)
                out.append(base[int(off):int(off) + n].view(np_dtype).reshape(shape))
        finally:
            # Also when a copy failed: copies already queued must finish before the block can
            # go back to the pool.
            wp.synchronize_device(device)
        return out
