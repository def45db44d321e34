"""Counter-based random numbers: one seed in, per-clip and per-view streams out, all vectorised.

A value is a pure function of ``(seed, view, stream, counter)`` (splitmix64 mixing), so a clip does
not depend on what else shares its batch, on the batch order or on how many numbers another view
drew; and the numbers of B clips x M views are drawn with a handful of NumPy calls, not B*M
generator objects.
"""

from __future__ import annotations

import numpy as np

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


def _const(v: int) -> np.uint64:
    return np.uint64(v & _MASK64)


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64)
    shape = x.shape
    # On arrays of one dimension or more NumPy's integer arithmetic wraps silently; only 0-d
    # arrays, which compute as scalars, would warn. No np.errstate (its cost dominates here).
    x = x.reshape(-1)
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return (x ^ (x >> _S31)).reshape(shape)


def clip_keys(seeds) -> np.ndarray:
    """Keys ``[B]`` of clips from integer seeds in ``[0, SEED_MAX]``."""
    s = np.asarray(seeds, dtype=np.int64)
    if np.any(s < 0):
        raise ValueError("seeds must be non-negative")
    with np.errstate(over="ignore"):
        return mix64(s.astype(np.uint64) * _GOLDEN + np.uint64(1))


def view_keys(clip_key: np.ndarray, num_views: int) -> np.ndarray:
    """Keys ``[B, M]`` of the views of each clip."""
    m = np.arange(num_views, dtype=np.uint64) + np.uint64(1)
    return mix64(np.asarray(clip_key, np.uint64)[..., None] ^ (m * _GOLDEN))


def uniform(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Uniform floats in ``[0, 1)``: shape ``keys.shape`` (n None) or ``keys.shape + (n,)``."""
    return uniforms(keys, (stream,), n)[0]


def uniforms(keys: np.ndarray, streams, n: int | None = None) -> np.ndarray:
    """``uniform(keys, s, n)`` for every stream ``s`` of ``streams``, stacked on a leading axis
    (``[S, *keys.shape(, n)]``): the same numbers, drawn with the NumPy calls of one stream."""
    keys = np.asarray(keys, np.uint64)
    consts = np.array([_const(int(s) * int(_M2)) for s in streams], np.uint64).reshape((-1,) + (1,) * keys.ndim)
    k = mix64(keys[None] ^ consts)
    if n is None:
        h = mix64(k + _GOLDEN)
    else:
        c = (np.arange(n, dtype=np.uint64) + np.uint64(1)) * _GOLDEN
        h = mix64(k[..., None] + c)
    return (h >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def _box_muller(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)


def normal(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Standard normal floats (Box-Muller on two streams derived from ``stream``)."""
    u1, u2 = uniforms(keys, (stream * 2 + 1000, stream * 2 + 1001), n)
    return _box_muller(u1, u2)


def unit_vectors(keys: np.ndarray, stream: int, n: int | None = None) -> np.ndarray:
    """Uniform random unit 3-vectors (normalised Gaussian, paper: n ~ N(0, I), |n| = 1)."""
    # Coordinate k is normal(keys, 3 * stream + k, n); its six uniform streams drawn at once.
    u = uniforms(keys, [(stream * 3 + k) * 2 + 1000 + j for k in range(3) for j in (0, 1)], n)
    g = np.stack([_box_muller(u[2 * k], u[2 * k + 1]) for k in range(3)], axis=-1)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    # A zero-length Gaussian draw has probability 0 but would give NaN; map it to +z.
    return np.where(norm > 1e-12, g / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))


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
