"""Keyframe selection (puzzles_warp.keyframes) on hand-built overlap matrices: one test per step of
the paper (3.2), the paper's figure, the documented edge cases, the order, and the view split."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from puzzles_warp.errors import InputError
from puzzles_warp.keyframes import order_keyframes, select_keyframes, split_views, subsample_keys


def matrix(n: int, entries: dict[tuple[int, int], float], symmetric: bool = True) -> np.ndarray:
    O = np.eye(n)
    for (i, j), val in entries.items():
        O[i, j] = val
        if symmetric:
            O[j, i] = val
    return O


def consecutive_overlap(O, keys, eta=0.1) -> bool:
    return all(max(O[a, b], O[b, a]) > eta for a, b in zip(keys[:-1], keys[1:]))


# --------------------------------------------------------------------------------------------------
# the paper's figure (keyframe selection): gray discarded, purple seeds, pink pruned
# --------------------------------------------------------------------------------------------------

GRAY, PURPLE, PINK = 0, 1, 2
FIGURE = np.array([
    # gray  purple pink  3     4     5
    [1.00, 0.10, 0.05, 0.00, 0.00, 0.00],  # gray: best overlap 0.1, not > eta
    [0.05, 1.00, 0.80, 0.50, 0.30, 0.05],  # purple: covers pink, 3, 4 (three neighbours >= tau)
    [0.05, 0.80, 1.00, 0.30, 0.10, 0.05],  # pink: covers purple, 3 (two neighbours)
    [0.00, 0.50, 0.30, 1.00, 0.15, 0.00],  # 3: covers purple, pink
    [0.00, 0.30, 0.10, 0.15, 1.00, 0.25],  # 4: covers purple, 5
    [0.00, 0.05, 0.05, 0.00, 0.25, 1.00],  # 5: covers 4
])


def test_paper_figure():
    keys = select_keyframes(FIGURE, eta=0.1, tau=0.2, rho=0.7)
    assert GRAY not in keys  # (A) validity: overlap 0.1 is not above eta
    assert PURPLE in keys  # (B) purple (3 neighbours) seeds, not pink (2)
    assert PINK not in keys  # (C) pink overlaps purple by 0.8 >= rho
    assert 5 not in keys  # not in purple's cover set
    assert keys == [1, 3, 4]
    assert consecutive_overlap(FIGURE, keys)


# --------------------------------------------------------------------------------------------------
# step 1: validity filtering
# --------------------------------------------------------------------------------------------------


def test_step1_validity_is_strict_and_uses_the_row():
    """Frame 3's own row never exceeds eta, so it is dropped although the seed sees it well
    (O[0, 3] = 0.5 would put it in the cover set); frame 2 at 0.1 + 1e-9 is kept."""
    O = np.eye(4)
    O[0, 1], O[1, 0] = 0.5, 0.5
    O[0, 2], O[2, 0] = 0.3, 0.1 + 1e-9
    O[0, 3], O[3, 0] = 0.5, 0.1
    keys = select_keyframes(O, eta=0.1, tau=0.2, rho=0.7)
    assert 3 not in keys
    assert sorted(keys) == [0, 1, 2]


# --------------------------------------------------------------------------------------------------
# step 2: longest cover set
# --------------------------------------------------------------------------------------------------


def test_step2_seed_with_most_neighbours():
    # Frame 3 covers 0, 1, 2 (count 4 with itself); frames 0, 1, 2 cover only 3 and themselves.
    O = matrix(5, {(3, 0): 0.3, (3, 1): 0.3, (3, 2): 0.3, (4, 2): 0.15})
    keys = select_keyframes(O)
    assert sorted(keys) == [0, 1, 2, 3]
    assert 4 not in keys  # valid (0.15 > eta) but outside the seed's cover set (0.15 < tau)


def test_step2_cover_threshold_inclusive_and_directional():
    # O[i, j] >= tau counts from i's row: frame 0 sees 1 and 2 at exactly tau, they see 0 at 0.15.
    O = np.eye(3)
    O[0, 1] = O[0, 2] = 0.2
    O[1, 0] = O[2, 0] = 0.15
    O[1, 2] = O[2, 1] = 0.12
    keys = select_keyframes(O, eta=0.1, tau=0.2, rho=0.7)
    assert sorted(keys) == [0, 1, 2]


def test_step2_ties_summed_overlap_then_lowest_index():
    # Frames 0 and 2 both cover {0, 1, 2}... (count 3); frame 2's summed overlap is larger -> seed 2,
    # whose cover set includes 3 (>= tau) while frame 0's would not.
    O = np.eye(4)
    O[0, 1], O[0, 2] = 0.3, 0.3
    O[2, 1], O[2, 3], O[2, 0] = 0.6, 0.6, 0.1
    O[1, 0], O[1, 2], O[3, 2] = 0.3, 0.3, 0.3
    # counts: 0 -> {0,1,2}=3, 1 -> {1,0,2}=3, 2 -> {2,1,3}=3, 3 -> {3,2}=2; sums: 1.6, 1.6, 2.2
    keys = select_keyframes(O, eta=0.1, tau=0.2, rho=0.7)
    assert sorted(keys) == [1, 2, 3]
    # Equal counts and sums: the lowest index seeds (frame 0 covers {0, 1}, frame 2 covers {2, 3}).
    O2 = matrix(4, {(0, 1): 0.5, (2, 3): 0.5})
    assert select_keyframes(O2) == [0, 1]


# --------------------------------------------------------------------------------------------------
# step 3: redundancy pruning
# --------------------------------------------------------------------------------------------------


def test_step3_pruning_in_frame_order_against_kept_frames():
    # Seed 0 covers everything. 1 is redundant with 0 (0.7 >= rho, one direction suffices); 2 is
    # redundant only with 1, which was pruned, so 2 stays; 3 is redundant with 2.
    O = np.eye(4)
    O[0, 1:] = 0.5
    O[1:, 0] = 0.5
    O[1, 0] = 0.7
    O[1, 2] = O[2, 1] = 0.9
    O[2, 3], O[3, 2] = 0.2, 0.75
    keys = select_keyframes(O, eta=0.1, tau=0.2, rho=0.7)
    assert sorted(keys) == [0, 2]
    # Just below rho is kept.
    O[3, 2] = 0.7 - 1e-9
    assert sorted(select_keyframes(O, eta=0.1, tau=0.2, rho=0.7)) == [0, 2, 3]


# --------------------------------------------------------------------------------------------------
# documented edge cases
# --------------------------------------------------------------------------------------------------


def test_single_frame():
    assert select_keyframes(np.ones((1, 1))) == [0]


def test_all_redundant_keeps_lowest_index():
    assert select_keyframes(np.full((5, 5), 0.9)) == [0]


def test_all_isolated():
    assert select_keyframes(np.eye(6)) == [0]
    # Nothing above eta: the frame with the largest overlap with another one (ties: lowest index).
    O = matrix(4, {(0, 1): 0.02, (2, 3): 0.08}, symmetric=False)
    O[3, 2] = 0.09
    assert select_keyframes(O) == [3]
    assert select_keyframes(matrix(3, {(1, 2): 0.05, (2, 1): 0.05}, symmetric=False)) == [1]


@pytest.mark.parametrize(
    "O",
    [np.ones((2, 3)), np.ones(3), np.zeros((0, 0)), np.array([[1.0, np.nan], [0.0, 1.0]]),
     np.array([[1.0, -0.1], [0.0, 1.0]]), np.array([[1.0, 1.5], [0.0, 1.0]])],
)
def test_invalid_matrix(O):
    with pytest.raises(InputError) as ei:
        select_keyframes(O)
    assert ei.value.field == "overlap"


# --------------------------------------------------------------------------------------------------
# order
# --------------------------------------------------------------------------------------------------


def test_order_is_frame_order_when_connected():
    O = matrix(4, {(0, 1): 0.3, (1, 2): 0.3, (2, 3): 0.3, (0, 3): 0.3})
    assert order_keyframes(O, [3, 1, 0, 2]) == [0, 1, 2, 3]


def test_order_greedy_chain_when_frame_order_breaks():
    # Frames 0 and 1 do not overlap; 2 overlaps both: the chain is 0 -> 2 -> 1.
    O = matrix(3, {(0, 2): 0.4, (1, 2): 0.3})
    assert order_keyframes(O, [0, 1, 2]) == [0, 2, 1]
    # Through select_keyframes: seed 2 covers 0 and 1, none redundant.
    keys = select_keyframes(O)
    assert keys == [0, 2, 1] and consecutive_overlap(O, keys)


def test_order_maximises_weakest_link_ties_lexicographic():
    O = matrix(4, {(0, 1): 0.05, (0, 2): 0.3, (0, 3): 0.3, (2, 1): 0.2, (3, 1): 0.5})
    # Frame order breaks at 0-1. Best weakest link is 0.3 (1-3-0-2 and its reverse 2-0-3-1, both
    # with sum 1.1); the lexicographically smaller one wins.
    assert order_keyframes(O, [0, 1, 2, 3]) == [1, 3, 0, 2]
    assert order_keyframes(O, [2]) == [2] and order_keyframes(O, []) == []


def test_order_connected_where_greedy_from_lowest_dead_ends():
    """A greedy chain from frame 0 (0 -> 3 -> 1 -> 2) would end on a pair without overlap; a connected
    order (0-1-3-2) exists and is returned."""
    O = matrix(4, {(0, 1): 0.5, (0, 3): 0.65, (1, 3): 0.5, (2, 3): 0.3})
    keys = select_keyframes(O)
    assert sorted(keys) == [0, 1, 2, 3]  # seed 3 covers all, none redundant (all < 0.7)
    assert consecutive_overlap(O, keys)


def brute_best_weakest_link(O, keys) -> float:
    sym = np.maximum(O, O.T)
    return max(min(sym[a, b] for a, b in zip(p[:-1], p[1:])) for p in itertools.permutations(keys))


@pytest.mark.parametrize("n", [3, 5, 7])
def test_order_weakest_link_is_optimal_up_to_seven(n):
    """Exhaustive range: the returned order's weakest consecutive overlap is the best possible."""
    g = np.random.default_rng(n)
    for _ in range(20):
        O = np.eye(n)
        mask = g.random((n, n)) < 0.35
        O[mask] = g.uniform(0.0, 0.6, mask.sum())
        np.fill_diagonal(O, 1.0)
        keys = list(range(n))
        out = order_keyframes(O, keys)
        assert sorted(out) == keys
        sym = np.maximum(O, O.T)
        if consecutive_overlap(O, keys):
            assert out == keys
        else:
            got = min(sym[a, b] for a, b in zip(out[:-1], out[1:]))
            assert got == pytest.approx(brute_best_weakest_link(O, keys))


def test_order_many_keyframes_finds_hidden_path():
    """Nine keyframes (beyond the exhaustive range) that overlap only along a hidden path: the greedy
    chains from every start include one from an end of the path, which follows it."""
    path = [0, 5, 2, 7, 1, 8, 3, 6, 4]
    O = matrix(9, {(a, b): 0.5 for a, b in zip(path[:-1], path[1:])})
    out = order_keyframes(O, list(range(9)))
    assert out in (path, path[::-1])
    assert consecutive_overlap(O, out)


# --------------------------------------------------------------------------------------------------
# split_views, subsample_keys
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_views, num_keys", [(8, 1), (8, 3), (8, 8), (13, 5), (7, 2), (1, 1)])
def test_split_views(num_views, num_keys, rng):
    u = rng.random(num_keys)
    sizes = split_views(num_views, num_keys, u)
    assert len(sizes) == num_keys and sum(sizes) == num_views
    assert min(sizes) >= 1 and max(sizes) - min(sizes) <= 1
    # The extra views go to the keys with the smallest draws.
    extra = num_views % num_keys
    big = {i for i, s in enumerate(sizes) if s > num_views // num_keys}
    assert big == set(np.argsort(u, kind="stable")[:extra].tolist())
    assert split_views(num_views, num_keys, u) == sizes


@pytest.mark.parametrize("length", range(1, 12))
@pytest.mark.parametrize("num_views", [1, 2, 3, 5, 8])
def test_subsample_keys(length, num_views):
    keys = [10 * k + 3 for k in range(length)]
    starts = set()
    for u in (0.0, 0.3, 0.5, 0.999999):
        out = subsample_keys(keys, num_views, u)
        assert len(out) == min(length, num_views)
        pos = [keys.index(k) for k in out]
        # A run of consecutive keyframes of the order (consecutive ones overlap; every n-th need not).
        assert pos == list(range(pos[0], pos[0] + len(out)))
        starts.add(pos[0])
    assert subsample_keys(keys, num_views) == keys[:num_views]
    # The draw moves the run over the whole chain: first and last runs both reachable.
    assert min(starts) == 0 and max(starts) == max(0, length - num_views)


def test_never_empty_and_thresholds_checked():
    # A hand-made matrix whose diagonal is below tau: the seed still covers itself.
    assert select_keyframes(np.full((3, 3), 0.15)) == [0]
    for name, bad in (("eta", np.nan), ("tau", 5.0), ("rho", -0.1), ("eta", "0.1"), ("tau", True)):
        with pytest.raises(InputError) as e:
            select_keyframes(np.eye(2), **{name: bad})
        assert e.value.field == name
    with pytest.raises(InputError) as e:
        select_keyframes(np.array([["a", "b"], ["c", "d"]]))
    assert e.value.field == "overlap"


def test_fallback_skips_frames_without_depth():
    O = np.eye(3)
    assert select_keyframes(O) == [0]
    assert select_keyframes(O, empty=[True, False, False]) == [1]
    assert select_keyframes(O, empty=[True, True, True]) == [0]
    with pytest.raises(InputError):
        select_keyframes(O, empty=[True, False])
