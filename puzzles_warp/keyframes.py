"""Keyframe selection from an overlap matrix (paper 3.2, three steps), then a connected order.

Steps, with ``O[i, j]`` the fraction of frame i's valid pixels seen by frame j (diagonal 1):

1. Validity: ``V = {i : max_{j != i} O[i, j] > eta}``.
2. Longest cover set: the seed ``S = argmax_{i in V} |{j in V : O[i, j] >= tau}|`` and its cover set
   ``C = {j in V : O[S, j] >= tau}`` (S included, since ``O[S, S] = 1``).
3. Redundancy pruning in frame order: walk ``C`` by increasing index and keep ``j`` only when
   ``max(O[j, k], O[k, j]) < rho`` for every already kept ``k``.

Documented behaviour where the paper is silent (the reference crashes on some of these):

* one frame: ``[0]``;
* no valid frame (all isolated, or N >= 2 with nothing above eta): the single frame with the largest
  overlap with any other frame (ties: lowest index), i.e. ``[0]`` when all overlaps are 0; frames
  named ``empty`` (no valid depth) only when every frame is;
* the seed is in its own cover set whatever the diagonal holds;
* seed ties: the candidate with the largest summed overlap over its cover set, then the lowest index;
* all frames redundant: only the lowest-index frame of the cover set survives pruning;
* order: frame order when every consecutive pair of kept frames overlaps (``max(O_ij, O_ji) > eta``),
  else the order whose weakest consecutive overlap is largest (see :func:`order_keyframes`).
"""

from __future__ import annotations

import itertools

import numpy as np

from .errors import InputError, real_number


def _check(O: np.ndarray) -> np.ndarray:
    try:
        O = np.asarray(O, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("overlap matrix must be a numeric [N, N] array", "overlap") from None
    if O.ndim != 2 or O.shape[0] != O.shape[1]:
        raise InputError(f"overlap matrix must be square [N, N], got shape {O.shape}", "overlap")
    if O.shape[0] == 0:
        raise InputError("overlap matrix is empty: at least one frame is needed", "overlap")
    if not np.all(np.isfinite(O)) or np.any(O < 0) or np.any(O > 1 + 1e-6):
        raise InputError("overlap matrix entries must be finite and within [0, 1]", "overlap")
    return O


def _threshold(value, name: str) -> float:
    value = real_number(value, name)
    if not 0.0 <= value <= 1.0:
        raise InputError(f"{name} must lie within [0, 1], got {value}", name)
    return value


def select_keyframes(O: np.ndarray, eta: float = 0.1, tau: float = 0.2, rho: float = 0.7,
                     empty: np.ndarray | None = None) -> list[int]:
    """Keyframes of a clip, ordered so that consecutive keyframes overlap (see module docstring).

    Args:
        O: ``[N, N]`` overlap matrix (``O[i, j]``: fraction of frame i seen by frame j).
        eta: validity threshold (paper: 0.1).
        tau: cover-set threshold (paper: 0.2).
        rho: redundancy threshold (paper: 0.7).
        empty: ``[N]`` bool, frames without valid depth: the fallback for a matrix without valid
            frames picks one of them only when all are empty.

    Returns:
        Ordered frame indices, never empty.

    Raises:
        InputError: a matrix that is not square, empty, or has entries outside [0, 1]; thresholds
            that are not numbers in [0, 1].
    """
    O = _check(O)
    eta, tau, rho = _threshold(eta, "eta"), _threshold(tau, "tau"), _threshold(rho, "rho")
    N = O.shape[0]
    if empty is not None:
        empty = np.asarray(empty, dtype=bool)
        if empty.shape != (N,):
            raise InputError(f"empty must have shape ({N},), got {empty.shape}", "empty")
    if N == 1:
        return [0]
    off = O.copy()
    np.fill_diagonal(off, -np.inf)
    best_other = off.max(axis=1)
    valid = np.flatnonzero(best_other > eta)
    if len(valid) == 0:
        if empty is not None and not empty.all():
            best_other = np.where(empty, -np.inf, best_other)
        return [int(np.argmax(best_other))]
    sub = O[np.ix_(valid, valid)]
    cover = sub >= tau
    np.fill_diagonal(cover, True)  # (O[S, S] is 1 in an overlap matrix; a hand-made one may differ)
    counts = cover.sum(axis=1)
    sums = np.where(cover, sub, 0.0).sum(axis=1)
    # Lexicographic argmax over (count, summed overlap, -index): np.lexsort sorts ascending by the
    # last key first, so the winner is the last element.
    order = np.lexsort((-valid, sums, counts))
    seed_pos = order[-1]
    members = valid[cover[seed_pos]]
    kept: list[int] = []
    for j in sorted(int(m) for m in members):
        if all(max(O[j, k], O[k, j]) < rho for k in kept):
            kept.append(j)
    return order_keyframes(O, kept, eta)


def order_keyframes(O: np.ndarray, keys: list[int], eta: float = 0.1) -> list[int]:
    """Order keyframes so that consecutive ones overlap.

    Frame order when every consecutive pair overlaps (``max(O_ij, O_ji) > eta``); otherwise the
    order that maximises the weakest consecutive overlap, then their sum (exhaustive for up to 7
    keyframes, else the best greedy chain over all starting frames); ties go to the
    lexicographically smallest order. Members of a cover set all overlap the seed, so a connected
    order exists for three of them; for more it may not, and the weakest link is then as strong as
    it can be.
    """
    if len(keys) <= 1:
        return list(keys)
    sym = np.maximum(O, O.T)
    keys = sorted(keys)
    if all(sym[a, b] > eta for a, b in zip(keys[:-1], keys[1:])):
        return keys

    def score(order) -> tuple:
        links = [sym[a, b] for a, b in zip(order[:-1], order[1:])]
        return (min(links), sum(links))

    if len(keys) <= 7:
        candidates = itertools.permutations(keys)
    else:
        candidates = []
        for start in keys:
            chain, rest = [start], [k for k in keys if k != start]
            while rest:
                nxt = max(rest, key=lambda k: (sym[chain[-1], k], -k))
                chain.append(nxt)
                rest.remove(nxt)
            candidates.append(tuple(chain))
    best = None
    for order in candidates:
        sc = score(order)
        if best is None or sc > best[0] or (sc == best[0] and order < best[1]):
            best = (sc, order)
    return list(best[1])


def split_views(num_views: int, num_keys: int, u: np.ndarray) -> list[int]:
    """Views per keyframe group: each >= 1, sizes differing by at most one, extra views placed by
    the uniform draws ``u [num_keys]`` (seeded). Requires ``num_views >= num_keys``."""
    base, extra = divmod(num_views, num_keys)
    sizes = [base] * num_keys
    for k in np.argsort(u, kind="stable")[:extra]:
        sizes[int(k)] += 1
    return sizes


def subsample_keys(keys: list[int], num_views: int, u: float = 0.0) -> list[int]:
    """At most ``num_views`` keyframes: a run of consecutive ones of the order, starting at the
    position the uniform draw ``u`` in [0, 1) picks (seeded per clip, so clips cover the chain).

    Consecutive keyframes of the order overlap (:func:`order_keyframes`); keyframes taken every
    n-th along it need not: evenly spaced, the first and last of a 16-frame loop for 2 views
    overlapped 0.05 (below eta), and the clip's two views shared no point.
    """
    if len(keys) <= num_views:
        return list(keys)
    start = min(int(u * (len(keys) - num_views + 1)), len(keys) - num_views)
    return list(keys[start:start + num_views])
