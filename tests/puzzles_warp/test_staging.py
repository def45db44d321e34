"""The pinned staging pool: copies are exact, and a block is reused only once nothing refers to it."""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest
import warp as wp

from puzzles_warp.staging import PinnedPool


@pytest.fixture
def arrays(device, rng):
    f = rng.normal(size=(3, 5, 7)).astype(np.float32)
    c = rng.integers(0, 255, size=(3, 5, 7, 3), dtype=np.uint8)
    b = rng.random((3, 5, 7)) > 0.5
    return (f, c, b), [
        wp.array(f, device=device),
        wp.array(c, dtype=wp.vec3ub, device=device),
        wp.array(b, dtype=wp.bool, device=device),
    ]


def test_round_trip_exact(arrays):
    host, dev = arrays
    out = PinnedPool().to_host(dev)
    for want, got in zip(host, out):
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)


def test_empty_and_no_arrays(device):
    pool = PinnedPool()
    assert pool.to_host([]) == []
    (e,) = pool.to_host([wp.empty((0, 4), dtype=wp.float32, device=device)])
    assert e.shape == (0, 4) and e.dtype == np.float32


def test_block_reused_only_after_release(arrays, device):
    host, dev = arrays
    pool = PinnedPool()
    first = pool.to_host(dev)
    keep = first[0][1:2]  # a view of a view keeps the block leased
    del first
    gc.collect()
    other = [wp.array(h[::-1].copy(), dtype=d.dtype, device=device) for h, d in zip(host, dev)]
    second = pool.to_host(other)  # different data: a reused block would overwrite `keep`
    assert pool.allocated == 2
    np.testing.assert_array_equal(keep, host[0][1:2])
    np.testing.assert_array_equal(second[0], host[0][::-1])
    del keep, second
    gc.collect()
    for _ in range(3):
        again = pool.to_host(dev)
        np.testing.assert_array_equal(again[1], host[1])
        del again
    assert pool.allocated == 2 and pool.idle_bytes > 0


def test_over_the_idle_cap_copies_into_ordinary_memory(arrays):
    host, dev = arrays
    pool = PinnedPool(max_idle_bytes=0)
    for _ in range(3):
        out = pool.to_host(dev)
        for want, got in zip(host, out):
            np.testing.assert_array_equal(got, want)
    assert pool.allocated == 0 and pool.idle_bytes == 0


def test_release_never_blocks(arrays):
    """A lease may be freed while the pool's lock is held (a garbage collection run inside the
    pool's critical section): the release must not wait for the lock."""
    _, dev = arrays
    pool = PinnedPool()
    out = pool.to_host(dev)
    done = threading.Event()

    def release_under_lock():
        with pool._lock:
            out.clear()  # drops the last references: the lease's __del__ runs here
            done.set()

    t = threading.Thread(target=release_under_lock, daemon=True)
    t.start()
    t.join(timeout=10)
    assert done.is_set(), "releasing a lease under the pool's lock deadlocked"
    assert pool.idle_bytes > 0  # the block came back on the next use of the pool


def test_non_contiguous_rejected(device):
    a = wp.zeros((4, 4), dtype=wp.float32, device=device)[:, 1]
    with pytest.raises(ValueError, match="contiguous"):
        PinnedPool().to_host([a])
