"""Ordered overlapping patches (puzzles_warp.patches): geometry of the boxes, the IoU schedule,
the valid-depth preference and the size distribution, over many seeds at once."""

from __future__ import annotations

import math

import numpy as np
import pytest

from puzzles_warp import rng as prng
from puzzles_warp.params import ClipParams
from puzzles_warp.patches import box_valid_fraction, iou, iou_schedule, sample_boxes, valid_sat

# Box edges are sums of a few float64 products of O(1000) magnitudes: 1e-9 px covers the rounding.
EDGE_TOL = 1e-9
CLIPS = 1000


def draw(params: ClipParams, hw, valid=None, clips=CLIPS, first_seed=0):
    valid = np.ones(hw, bool) if valid is None else valid
    keys = prng.view_keys(prng.clip_keys(np.arange(first_seed, first_seed + clips)), params.num_views)
    return sample_boxes(keys, np.tile(np.array(hw), (clips, 1)), [valid_sat(valid)], np.zeros(clips, np.int64), params)


def brute_valid_fraction(valid: np.ndarray, box) -> float:
    """Fraction of valid pixels among those whose centres (j, i) satisfy u1 <= j < u2, v1 <= i < v2."""
    H, W = valid.shape
    v, u = np.mgrid[0:H, 0:W]
    inside = (u >= box[0]) & (u < box[2]) & (v >= box[1]) & (v < box[3])
    if not inside.any():
        return np.nan
    return valid[inside].mean()


# --------------------------------------------------------------------------------------------------
# helpers: IoU, summed-area tables
# --------------------------------------------------------------------------------------------------


def test_iou_known_values():
    a = np.array([0.0, 0.0, 2.0, 2.0])
    assert iou(a, a) == pytest.approx(1.0)
    assert iou(a, np.array([1.0, 0.0, 3.0, 2.0])) == pytest.approx(2.0 / 6.0)
    assert iou(a, np.array([5.0, 5.0, 6.0, 6.0])) == 0.0
    assert iou(a, np.array([0.5, 0.5, 1.5, 1.5])) == pytest.approx(0.25)
    # Broadcasting.
    out = iou(a[None, None], np.stack([a, a + 1])[None])
    assert out.shape == (1, 2)


def test_box_valid_fraction_matches_brute_force(rng):
    valid = rng.random((23, 31)) < 0.6
    sat = valid_sat(valid)
    assert sat.shape == (24, 32) and sat[-1, -1] == valid.sum()
    boxes = []
    for _ in range(300):
        w = rng.uniform(0.6, 31)
        h = rng.uniform(0.6, 23)
        u1 = rng.uniform(-0.5, 30.5 - w)
        v1 = rng.uniform(-0.5, 22.5 - h)
        boxes.append([u1, v1, u1 + w, v1 + h])
    boxes = np.array(boxes)
    got = box_valid_fraction(sat, boxes)
    for b, g in zip(boxes, got):
        ref = brute_valid_fraction(valid, b)
        if np.isnan(ref):
            # A box between pixel centres counts its nearest pixel: the result is 0 or 1.
            assert g in (0.0, 1.0)
        else:
            assert g == pytest.approx(ref, abs=1e-12)


# --------------------------------------------------------------------------------------------------
# geometry of the boxes
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "resolution, hw",
    [((64, 64), (120, 160)), ((48, 96), (120, 160)), ((96, 32), (120, 160)), ((224, 224), (60, 80)),
     ((64, 64), (2, 3)), ((30, 20), (3, 2)), ((10, 10), (1, 1))],
)
def test_boxes_have_output_aspect_and_lie_inside(resolution, hw):
    p = ClipParams(num_views=6, resolution=resolution)
    bx = draw(p, hw, clips=300)
    b = bx.boxes
    H, W = hw
    w = b[..., 2] - b[..., 0]
    h = b[..., 3] - b[..., 1]
    assert np.all(w > 0) and np.all(h > 0)
    np.testing.assert_allclose(w / h, resolution[1] / resolution[0], rtol=1e-12)
    assert np.all(b[..., 0] >= -0.5 - EDGE_TOL) and np.all(b[..., 1] >= -0.5 - EDGE_TOL)
    assert np.all(b[..., 2] <= W - 0.5 + EDGE_TOL) and np.all(b[..., 3] <= H - 0.5 + EDGE_TOL)
    # Within the box_scale range of the largest box of this aspect that fits.
    w_max = min(W, H * resolution[1] / resolution[0])
    assert np.all(w >= p.box_scale[0] * w_max * (1 - 1e-12))
    assert np.all(w <= p.box_scale[1] * w_max * (1 + 1e-12))
    assert bx.ref[:, 0].tolist() == [-1] * 300
    assert np.all((bx.ref[:, 1:] >= 0) & (bx.ref[:, 1:] < np.arange(1, 6)))


def test_recorded_iou_and_reference_are_consistent():
    p = ClipParams(num_views=8, resolution=(64, 64))
    bx = draw(p, (120, 160), clips=300)
    rows = np.arange(300)
    for m in range(1, 8):
        ref_box = bx.boxes[rows, bx.ref[:, m]]
        np.testing.assert_allclose(iou(bx.boxes[:, m], ref_box), bx.iou[:, m], atol=1e-12)
        lo, hi = bx.iou_range[m]
        np.testing.assert_array_equal(bx.iou_ok[:, m], (bx.iou[:, m] >= lo) & (bx.iou[:, m] <= hi))


def test_iou_schedule_linear_from_first_to_last():
    p = ClipParams(iou_first=(0.5, 0.8), iou_last=(0.1, 0.3))
    s = iou_schedule(p, 6)
    np.testing.assert_allclose(s[1], [0.5, 0.8])
    np.testing.assert_allclose(s[5], [0.1, 0.3])
    np.testing.assert_allclose(s[3], [0.3, 0.55])
    np.testing.assert_allclose(np.diff(s[1:, 0]), -0.1)
    # Two views: the only scheduled view uses iou_first.
    np.testing.assert_allclose(iou_schedule(p, 2)[1], [0.5, 0.8])
    assert iou_schedule(p, 1).shape == (1, 2)


@pytest.mark.parametrize("resolution, hw", [((64, 64), (120, 160)), ((48, 96), (120, 160)), ((224, 224), (48, 64))])
def test_iou_schedule_achieved(resolution, hw):
    """Across 1000 clips, view m's IoU with its reference lies in its scheduled range for >= 95 % of
    the clips at every view and >= 99 % overall.

    Why not 100 %: candidates are drawn blindly (64 per view) and a clip keeps the closest miss when
    none lands in range. View 1 is the hardest (one earlier box, the highest IoU target): its hit
    rate per candidate is a few percent, so about 2 % of clips miss there (measured 2.0-2.7 %);
    later views have several earlier boxes to match and miss < 0.1 %. 95 % / 99 % leave room for
    that and still fail if the schedule is ignored (uniform placements hit [0.5, 0.8] far less often).
    """
    p = ClipParams(num_views=8, resolution=resolution)
    bx = draw(p, hw)
    lo, hi = bx.iou_range[1:, 0], bx.iou_range[1:, 1]
    inr = (bx.iou[:, 1:] >= lo) & (bx.iou[:, 1:] <= hi)
    assert inr.mean(axis=0).min() >= 0.95, inr.mean(axis=0)
    assert inr.mean() >= 0.99
    # High overlap first, then diversity: the mean IoU decreases along the clip. Consecutive
    # scheduled midpoints differ by 0.054; the standard error of a mean over 1000 clips is < 0.01.
    mean_iou = bx.iou[:, 1:].mean(axis=0)
    assert np.all(np.diff(mean_iou) < -0.02), mean_iou


def test_schedule_is_not_satisfied_by_chance():
    """Control for the test above: random boxes of the same sizes rarely reach [0.5, 0.8] with
    view 0, so the schedule's hit rate is the sampler's doing."""
    p = ClipParams(num_views=2, resolution=(64, 64), iou_first=(0.0, 1.0), iou_last=(0.0, 1.0))
    bx = draw(p, (120, 160))
    frac = np.mean((bx.iou[:, 1] >= 0.5) & (bx.iou[:, 1] <= 0.8))
    assert frac < 0.35  # measured 0.18


def test_boxes_prefer_valid_depth():
    """Left half of the frame without depth: boxes (>= 50 % valid preferred) stay right."""
    hw = (120, 160)
    valid = np.ones(hw, bool)
    valid[:, :80] = False
    p = ClipParams(num_views=8, resolution=(64, 64))
    bx = draw(p, hw, valid)
    centre_u = 0.5 * (bx.boxes[..., 0] + bx.boxes[..., 2])
    # Every box here can reach 50 % (widths 36..108 px on an 80 px valid half); the IoU schedule
    # ranks first, so allow 1 % of boxes to trade depth for the schedule (measured 0).
    assert np.mean(bx.valid_fraction >= p.min_valid_fraction) >= 0.99
    assert np.mean(centre_u > 79.5) >= 0.95
    # The recorded fraction is the box's.
    sat = valid_sat(valid)
    np.testing.assert_allclose(bx.valid_fraction, box_valid_fraction(sat, bx.boxes))
    # Control: with all depth valid the same seeds put about half of the centres on the left.
    full = draw(p, hw)
    assert 0.3 < np.mean(0.5 * (full.boxes[..., 0] + full.boxes[..., 2]) > 79.5) < 0.7


def test_box_valid_fraction_fallback_when_nothing_valid():
    """No depth at all: boxes are still produced (the best candidate), valid fraction 0."""
    hw = (60, 80)
    p = ClipParams(num_views=4, resolution=(32, 32))
    bx = draw(p, hw, np.zeros(hw, bool), clips=50)
    assert np.all(bx.valid_fraction == 0)
    assert np.all(np.isfinite(bx.boxes))


def test_first_box_size_log_uniform():
    """View 0's size s = w / w_max is log-uniform on box_scale: log s uniform, KS at alpha = 0.001."""
    p = ClipParams(num_views=1, resolution=(64, 64), box_scale=(0.3, 0.9))
    n = 4000
    bx = draw(p, (120, 160), clips=n)
    s = (bx.boxes[:, 0, 2] - bx.boxes[:, 0, 0]) / 120.0
    t = (np.log(s) - math.log(0.3)) / (math.log(0.9) - math.log(0.3))
    x = np.sort(t)
    i = np.arange(1, n + 1)
    D = max(np.max(i / n - x), np.max(x - (i - 1) / n))
    assert D < 1.95 / math.sqrt(n)
    # Log-uniform, not uniform: the median size is the geometric mean sqrt(0.3 * 0.9) = 0.52.
    assert np.median(s) == pytest.approx(math.sqrt(0.27), abs=0.02)


def test_same_seed_same_boxes_and_batch_independence():
    p = ClipParams(num_views=5, resolution=(64, 64))
    a = draw(p, (120, 160), clips=10, first_seed=100)
    b = draw(p, (120, 160), clips=30, first_seed=90)
    np.testing.assert_array_equal(a.boxes, b.boxes[10:20])
