"""Counter-based random numbers: one seed in, per-clip and per-view streams out, all vectorised.

A value is a pure function of ``(seed, view, stream, counter)`` (splitmix64 mixing), so a clip does
not depend on what else shares its batch, on the batch order or on how many numbers another view
drew; and the numbers of B clips x M views are drawn with a handful of NumPy calls, not B*M
generator objects.
"""

from __future__ import annotations

import operator

import numpy as np

from .camera import readonly

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)

SEED_MAX = 2**63 - 1
"""Largest accepted seed (JSON-safe as a signed 64-bit integer)."""

# Stream ids: one per independent random decision, so adding a decision never shifts another's numbers.
BOX_SCALE, BOX_POS_X, BOX_POS_Y, BOX_REF, BOX_IOU = 1, 2, 3, 4, 5
CALIB_MODE = 10
ROT_GATE, ROT_ANGLE_U, ROT_ANGLE_N1, ROT_ANGLE_N2, ROT_AXIS = 20, 21, 22, 23, 24
AFF_GATE, AFF_ROT, AFF_SHIFT, AFF_SCALE, PERSP_GATE, PERSP = 30, 31, 32, 33, 34, 35
GROUP_SPLIT, KEY_WINDOW = 40, 41


_MASK64 = (1 << 64) - 1

# 0-d array twins of the constants, for the array arithmetic: NumPy dispatches a ufunc with a 0-d
# array operand in about half the time it takes with a NumPy scalar (~1 us against ~2 us a call on
# the dev box), and drawing a batch's numbers is mostly such calls on arrays of tens of entries.
_A_GOLDEN, _A_M1, _A_M2 = np.array(_GOLDEN), np.array(_M1), np.array(_M2)
_A_S30, _A_S27, _A_S31, _A_S11 = np.array(_S30), np.array(_S27), np.array(_S31), np.array(_S11)
_A_ONE = np.array(np.uint64(1))
_A_2_53 = np.array(1.0 / 9007199254740992.0)


def _const(v: int) -> np.uint64:
    return np.uint64(v & _MASK64)


def _mix(x: np.ndarray) -> np.ndarray:
    """:func:`mix64` of a uint64 array of one dimension or more (no checks, no reshapes)."""
    x = (x ^ (x >> _A_S30)) * _A_M1
    x = (x ^ (x >> _A_S27)) * _A_M2
    return x ^ (x >> _A_S31)


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64)
    if x.ndim:
        return _mix(x)
    # On arrays of one dimension or more NumPy's integer arithmetic wraps silently; only 0-d
    # arrays, which compute as scalars, would warn. No np.errstate (its cost dominates here).
    return _mix(x.reshape(1)).reshape(())


# Per-call constants, built once (read-only: shared by every call).
_STREAM_CONSTS: dict[tuple, np.ndarray] = {}
_COUNTER_CONSTS: dict[int, np.ndarray] = {}


def _stream_consts(streams, ndim: int) -> np.ndarray:
    """The streams' key offsets ``[S, 1 (x ndim)]``."""
    key = (tuple(streams), ndim)
    c = _STREAM_CONSTS.get(key)
    if c is None:
        c = np.array([_const(int(s) * int(_M2)) for s in key[0]], np.uint64).reshape((-1,) + (1,) * ndim)
        if len(_STREAM_CONSTS) < 1024:  # (the stream tuples in use are few; never grow unbounded)
            _STREAM_CONSTS[key] = readonly(c)
    return c


def _counter_consts(n: int) -> np.ndarray:
    """``(arange(n) + 1) * golden`` (uint64, wrapping)."""
    n = operator.index(n)  # (a 0-d array too, as np.arange takes it; a hashable key)
    c = _COUNTER_CONSTS.get(n)
    if c is None:
        c = (np.arange(n, dtype=np.uint64) + np.uint64(1)) * _GOLDEN
        if len(_COUNTER_CONSTS) < 1024:
            _COUNTER_CONSTS[n] = readonly(c)
    return c


def clip_keys(seeds) -> np.ndarray:
    """Keys ``[B]`` of clips from integer seeds in ``[0, SEED_MAX]``."""
    s = np.asarray(seeds, dtype=np.int64)
    if (s < 0).any():
        raise ValueError("seeds must be non-negative")
    # (On one dimension or more the uint64 arithmetic wraps without a warning: see mix64.)
    return _mix(s.reshape(-1).astype(np.uint64) * _A_GOLDEN + _A_ONE).reshape(s.shape)


def view_keys(clip_key: np.ndarray, num_views: int) -> np.ndarray:
    """Keys ``[B, M]`` of the views of each clip."""
    return _mix(np.asarray(clip_key, np.uint64)[..., None] ^ _counter_consts(num_views))


def uniform(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Uniform floats in ``[0, 1)``: shape ``keys.shape`` (n None) or ``keys.shape + (n,)``."""
    return uniforms(keys, (stream,), n)[0]


def uniforms(keys: np.ndarray, streams, n: int | None = None) -> np.ndarray:
    """``uniform(keys, s, n)`` for every stream ``s`` of ``streams``, stacked on a leading axis
    (``[S, *keys.shape(, n)]``): the same numbers, drawn with the NumPy calls of one stream."""
    keys = np.asarray(keys, np.uint64)
    k = _mix(keys[None] ^ _stream_consts(streams, keys.ndim))
    if n is None:
        h = _mix(k + _A_GOLDEN)
    else:
        h = _mix(k[..., None] + _counter_consts(n))
    return (h >> _A_S11).astype(np.float64) * _A_2_53


_A_MINUS_2 = np.array(-2.0)
_A_2_PI = np.array(2.0 * np.pi)


# The pieces of normal() and unit_vectors(), for callers that draw their streams together with
# others in one uniforms() call (motion.sample_rotations): the same numbers as the two functions.
def box_muller(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Standard normal floats from two uniform draws in [0, 1)."""
    return np.sqrt(_A_MINUS_2 * np.log1p(-u1)) * np.cos(_A_2_PI * u2)


def normal_streams(stream: int) -> tuple[int, int]:
    """The two uniform streams of ``normal(keys, stream)`` (its Box-Muller's ``u1``, ``u2``)."""
    return (stream * 2 + 1000, stream * 2 + 1001)


def normal(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Standard normal floats (Box-Muller on two streams derived from ``stream``)."""
    u1, u2 = uniforms(keys, normal_streams(stream), n)
    return box_muller(u1, u2)


def unit_vector_streams(stream: int) -> tuple[int, ...]:
    """The six uniform streams of ``unit_vectors(keys, stream)``, in the order of
    :func:`unit_vectors_from`: the ``u1`` of its three coordinates, then their ``u2``."""
    # Coordinate k is normal(keys, 3 * stream + k, n).
    base = stream * 6 + 1000
    return (base, base + 2, base + 4, base + 1, base + 3, base + 5)


_A_TINY = np.array(1e-12)
_A_ZERO = np.array(0.0)
_A_ONE_F = np.array(1.0)


def unit_vectors(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Uniform random unit 3-vectors (normalised Gaussian, paper: n ~ N(0, I), |n| = 1)."""
    # The six uniform streams drawn at once, then one Box-Muller for the three coordinates.
    return unit_vectors_from(uniforms(keys, unit_vector_streams(stream), n))


def unit_vectors_from(u: np.ndarray) -> np.ndarray:
    """:func:`unit_vectors` from its uniforms ``u [6, ...]`` (streams :func:`unit_vector_streams`)."""
    g = box_muller(u[:3], u[3:])  # [3, *shape]
    g0, g1, g2 = g
    # |g| as np.linalg.norm sums it (in order, over 3 entries), per coordinate plane.
    norm = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    scaled = g / np.maximum(norm, _A_TINY)
    # A zero-length Gaussian draw has probability 0 but would give NaN; map it to +z.
    ok = norm > _A_TINY
    out = np.empty(norm.shape + (3,))
    out[..., 0] = np.where(ok, scaled[0], _A_ZERO)
    out[..., 1] = np.where(ok, scaled[1], _A_ZERO)
    out[..., 2] = np.where(ok, scaled[2], _A_ONE_F)
    return out


_M63 = SEED_MAX  # (2**63 - 1: the mask of a 63-bit seed)


def stream_seed(base: int, counter: int) -> int:
    """Seed number ``counter`` of the stream of base seed ``base``, both in ``[0, SEED_MAX]``.

    For a fixed base this is a bijection of ``[0, SEED_MAX]`` (additions, odd multiplications and
    right xor-shifts modulo 2**63 are each invertible), so distinct counters never share a seed;
    streams of different bases are unrelated permutations, so ``base`` and ``base + 1`` do not
    overlap as shifted counters would (they meet only by chance, ~n**2 / 2**64 for n seeds).
    """
    if not (0 <= base <= SEED_MAX and 0 <= counter <= SEED_MAX):
        raise ValueError(f"base and counter must be within [0, {SEED_MAX}]")
    k1, k2 = (int(k) & _M63 for k in mix64(np.array([base, base ^ 0x5851F42D4C957F2D], dtype=np.uint64)))
    x = (counter + k1) & _M63
    x = ((x ^ (x >> 31)) * 0xBF58476D1CE4E5B9) & _M63
    x = (((x ^ (x >> 27)) + k2) * 0x94D049BB133111EB) & _M63
    return x ^ (x >> 31)
