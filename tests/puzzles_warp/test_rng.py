"""Counter-based random numbers (puzzles_warp.rng): determinism, independence, distributions.

Statistical thresholds: the streams are deterministic, so a test either always passes or always
fails; the thresholds are set so that a correct generator passes with probability >= 0.999
(Kolmogorov-Smirnov critical value 1.95 / sqrt(n) at alpha = 0.001; moments within 5 standard
errors, two-sided p ~ 6e-7), while a real defect (a bias, a stuck bit, a correlation) of the size
that would matter for sampling shows up far beyond them at these sample sizes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from puzzles_warp import rng
from puzzles_warp.errors import InputError

N = 200_000
KS_CRIT = 1.95 / math.sqrt(N)  # alpha = 0.001


def ks_statistic(samples: np.ndarray, cdf) -> float:
    x = np.sort(samples)
    n = len(x)
    F = cdf(x)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - F), np.max(F - (i - 1) / n)))


def normal_cdf(x: np.ndarray) -> np.ndarray:
    erf = np.vectorize(math.erf)
    return 0.5 * (1.0 + erf(x / math.sqrt(2.0)))


@pytest.fixture(scope="module")
def keys() -> np.ndarray:
    """N view keys: 25 000 clips x 8 views."""
    return rng.view_keys(rng.clip_keys(np.arange(N // 8)), 8).reshape(-1)


def test_splitmix64_reference_vector():
    """mix64 is the splitmix64 finaliser: the generator seeded with 0 outputs these first two values."""
    g = np.uint64(0x9E3779B97F4A7C15)
    assert int(rng.mix64(g)) == 0xE220A8397B1DCDAF
    with np.errstate(over="ignore"):
        assert int(rng.mix64(g * np.uint64(2))) == 0x6E789E6AA1B965F4


def test_deterministic():
    a = rng.uniform(rng.view_keys(rng.clip_keys([3, 99]), 5), rng.BOX_SCALE, 7)
    b = rng.uniform(rng.view_keys(rng.clip_keys([3, 99]), 5), rng.BOX_SCALE, 7)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (2, 5, 7)
    n1 = rng.normal(rng.clip_keys([5]), rng.ROT_ANGLE_N1, 4)
    np.testing.assert_array_equal(n1, rng.normal(rng.clip_keys([5]), rng.ROT_ANGLE_N1, 4))


def test_clip_does_not_depend_on_its_batch_or_clip_length():
    alone = rng.view_keys(rng.clip_keys([42]), 4)[0]
    batched = rng.view_keys(rng.clip_keys([7, 42, 1000]), 8)[1]
    np.testing.assert_array_equal(alone, batched[:4])  # view m's key depends on (seed, m) only
    # Counter-based: the first n numbers of a stream do not depend on how many are drawn.
    k = rng.clip_keys([42])
    np.testing.assert_array_equal(rng.uniform(k, 3, 5), rng.uniform(k, 3, 64)[:, :5])
    np.testing.assert_array_equal(rng.uniform(k, 3), rng.uniform(k, 3, 1)[:, 0])


def test_keys_distinct():
    ck = rng.clip_keys(np.arange(100_000))
    assert len(np.unique(ck)) == len(ck)
    vk = rng.view_keys(ck[:1000], 64)
    assert len(np.unique(vk)) == vk.size


def test_uniform_range_and_ks(keys):
    u = rng.uniform(keys, rng.BOX_POS_X)
    assert u.min() >= 0.0 and u.max() < 1.0
    assert ks_statistic(u, lambda x: x) < KS_CRIT
    # Chi-square over 50 equal bins: 49 degrees of freedom, the 0.999 quantile is 85.4.
    counts = np.bincount((u * 50).astype(int), minlength=50)
    expected = len(u) / 50
    assert np.sum((counts - expected) ** 2 / expected) < 85.4


def test_uniform_counter_draws_ks(keys):
    u = rng.uniform(keys[:N // 64], rng.BOX_SCALE, 64).reshape(-1)
    assert ks_statistic(u, lambda x: x) < 1.95 / math.sqrt(len(u))


def test_uniform_maximum_below_one():
    """The largest possible draw is (2**53 - 1) / 2**53 < 1: the 53 top bits of a uint64."""
    assert (np.uint64(2**64 - 1) >> np.uint64(11)).astype(np.float64) / 2.0**53 < 1.0


def test_normal_moments_and_ks(keys):
    g = rng.normal(keys, rng.ROT_ANGLE_N1)
    assert np.all(np.isfinite(g))
    se = 1.0 / math.sqrt(N)
    assert abs(g.mean()) < 5 * se
    # The sample variance of a normal has standard error sqrt(2 / n).
    assert abs(g.var() - 1.0) < 5 * math.sqrt(2.0 / N)
    # Fourth moment 3 (standard error sqrt(96 / n)).
    assert abs(np.mean(g**4) - 3.0) < 5 * math.sqrt(96.0 / N)
    assert ks_statistic(g, normal_cdf) < KS_CRIT


def test_streams_independent(keys):
    """Pairwise correlation of different streams (and of different views) within 5 standard errors
    (1 / sqrt(n) for independent variables)."""
    lim = 5.0 / math.sqrt(N)
    streams = [rng.BOX_SCALE, rng.BOX_POS_X, rng.BOX_POS_Y, rng.CALIB_MODE, rng.ROT_GATE, rng.AFF_GATE]
    U = np.stack([rng.uniform(keys, s) for s in streams])
    C = np.corrcoef(U)
    off = C[~np.eye(len(streams), dtype=bool)]
    assert np.max(np.abs(off)) < lim
    # Normal and uniform of related stream ids.
    g = rng.normal(keys, rng.BOX_SCALE)
    assert abs(np.corrcoef(g, U[0])[0, 1]) < lim
    # Consecutive views of the same clip (keys are clip-major: view m and m + 1 are neighbours).
    v = rng.uniform(keys, rng.BOX_SCALE).reshape(-1, 8)
    for m in range(7):
        assert abs(np.corrcoef(v[:, m], v[:, m + 1])[0, 1]) < 5.0 / math.sqrt(v.shape[0])
    # Neighbouring seeds.
    s = rng.uniform(rng.clip_keys(np.arange(N)), rng.BOX_SCALE)
    assert abs(np.corrcoef(s[:-1], s[1:])[0, 1]) < lim


def test_unit_vectors_uniform_on_sphere(keys):
    n = rng.unit_vectors(keys, rng.ROT_AXIS)
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-12)
    # Each coordinate of a uniform unit vector has mean 0 and variance 1/3, so the mean's standard
    # error is sqrt(1 / (3 n)); the second-moment matrix is I / 3 (entry standard error ~ sqrt(4/45/n)).
    assert np.max(np.abs(n.mean(axis=0))) < 5 * math.sqrt(1.0 / (3 * N))
    M = n.T @ n / N
    assert np.max(np.abs(M - np.eye(3) / 3)) < 5 * math.sqrt(4.0 / 45.0 / N)
    # A coordinate of a uniform point on the sphere is uniform on [-1, 1] (Archimedes).
    assert ks_statistic(n[:, 2], lambda x: (x + 1) / 2) < KS_CRIT


def test_seed_range():
    with pytest.raises(ValueError):
        rng.clip_keys([-1])
    k = rng.clip_keys([0, rng.SEED_MAX])
    assert k.dtype == np.uint64 and k[0] != k[1]
    assert rng.SEED_MAX == 2**63 - 1


@pytest.mark.parametrize("seed", [-1, 2**63, 1.5, True, "3", None])
def test_augmentor_rejects_bad_seeds(seed):
    from puzzles_warp.pipeline import Augmentor
    from puzzles_warp.types import Frame

    f = Frame(rgb=np.zeros((4, 4, 3), np.uint8), depth=np.ones((4, 4), np.float32), K=np.eye(3))
    with pytest.raises(InputError) as ei:
        Augmentor("cpu").image_to_clips([f], None, [0, seed])
    assert ei.value.field == "seeds[1]"
