"""The pinned staging pool: copies are exact, and a block is reused only once nothing refers to it."""

from __future__ import annotations

import gc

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


def test_block_reused_only_after_release(arrays):
    host, dev = arrays
    pool = PinnedPool()
    first = pool.to_host(dev)
    keep = first[0][1:2]  # a view of a view keeps the block leased
    del first
    gc.collect()
    second = pool.to_host(dev)
    assert pool.allocated == 2
    np.testing.assert_array_equal(keep, host[0][1:2])
    del keep, second
    gc.collect()
    for _ in range(3):
        again = pool.to_host(dev)
        np.testing.assert_array_equal(again[1], host[1])
        del again
    assert pool.allocated == 2


def test_idle_limit(arrays):
    _, dev = arrays
    pool = PinnedPool(max_idle_bytes=0)
    for _ in range(3):
        pool.to_host(dev)
    assert pool.allocated == 3


def test_non_contiguous_rejected(device):
    a = wp.zeros((4, 4), dtype=wp.float32, device=device)[:, 1]
    with pytest.raises(ValueError, match="contiguous"):
        PinnedPool().to_host([a])
