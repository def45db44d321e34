"""kernels.choose_boxes (one CPU thread per clip) against its NumPy twin, and the conventions of
the boxes it returns."""

from __future__ import annotations

import numpy as np
import pytest

from puzzles_warp.kernels import boxes as kb
from puzzles_warp.patches import valid_sat


def _inputs(rng, B, M, K, masks, aspect=1.0, box_scale=(0.3, 0.9), min_valid=0.5, iou=((0.5, 0.8), (0.15, 0.4))):
    """Random uniforms for B clips x M views x K candidates over frames with valid ``masks``."""
    H, W = masks[0].shape
    sats = np.stack([valid_sat(m) for m in masks])
    schedule = np.ones((M, 2))
    for m in range(1, M):
        t = 0.0 if M <= 2 else (m - 1) / (M - 2)
        schedule[m] = (1 - t) * np.array(iou[0]) + t * np.array(iou[1])
    u = [rng.random((B, M, K)) for _ in range(4)]
    frame = rng.integers(0, len(masks), B)
    hw = np.tile([H, W], (B, 1)).astype(np.float64)
    kw = dict(aspect=aspect, box_scale=box_scale, min_valid_fraction=min_valid)
    return (*u, hw, sats, frame, schedule), kw


def _assert_same(got, want):
    g_boxes, g_ref, g_iou, g_ok, g_vf = got
    w_boxes, w_ref, w_iou, w_ok, w_vf = want
    # The kernel and NumPy compute the same float64 expressions in the same order; only exp and
    # log may round differently (an ulp), so boxes agree to ~1e-13 px and every discrete choice
    # (reference view, schedule met, the counted pixels) is the same.
    np.testing.assert_allclose(g_boxes, w_boxes, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(g_ref, w_ref)
    np.testing.assert_array_equal(g_ok, w_ok)
    np.testing.assert_allclose(g_iou, w_iou, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(g_vf, w_vf)


@pytest.mark.parametrize("B,M,K,aspect", [(5, 8, 64, 1.0), (3, 17, 7, 16 / 9), (4, 2, 1, 0.75), (2, 1, 16, 1.0)])
def test_matches_the_twin_on_random_masks(rng, B, M, K, aspect):
    masks = [rng.random((60, 80)) > p for p in (0.2, 0.7, 0.95)]
    args, kw = _inputs(rng, B, M, K, masks, aspect=aspect)
    _assert_same(kb.choose_boxes(*args, **kw), kb.choose_boxes_reference(*args, **kw))


def test_matches_the_twin_on_the_real_frame(rng, tum_frame):
    # ~19 % invalid Kinect depth in large blobs: the valid-fraction preference decides often.
    args, kw = _inputs(rng, 16, 8, 64, [tum_frame["depth"] > 0], aspect=224 / 224, min_valid=0.9)
    got = kb.choose_boxes(*args, **kw)
    _assert_same(got, kb.choose_boxes_reference(*args, **kw))
    assert got[4].min() < 1.0  # some chosen box does hold invalid pixels: the fraction is exercised


@pytest.mark.parametrize("choose", [kb.choose_boxes, kb.choose_boxes_reference], ids=["kernel", "twin"])
def test_acceptable_boxes_keep_their_drawn_sizes(tum_frame, choose):
    # Every candidate that meets min_valid_fraction ranks the same, so view 0 keeps the first one
    # drawn. Ranking them by valid depth as well picked the smallest box on the real frame (its
    # invalid Kinect depth gathers at the borders): median view-0 scale 0.31 where the log-uniform
    # draw over (0.3, 0.9) has 0.52, and almost no box above 0.6.
    mask = tum_frame["depth"] > 0
    H, W = mask.shape
    for min_valid in (0.5, 0.9):
        args, kw = _inputs(np.random.default_rng(7), 400, 3, 64, [mask], aspect=W / H, min_valid=min_valid)
        u_scale, u_x, u_y, sats = args[0][:, 0], args[1][:, 0], args[2][:, 0], args[5]
        w = np.exp(np.log(0.3) + np.log(3.0) * u_scale) * W
        h = w * H / W
        u1, v1 = -0.5 + u_x * (W - w), -0.5 + u_y * (H - h)
        cand = np.stack([u1, v1, u1 + w, v1 + h], -1)
        passes = kb.box_valid_fraction_reference(sats[0], cand) >= min_valid
        assert passes.any(axis=1).all()
        first = cand[np.arange(len(cand)), np.argmax(passes, axis=1)]
        boxes = choose(*args, **kw)[0]
        np.testing.assert_allclose(boxes[:, 0], first, rtol=0, atol=1e-9)
        if min_valid == 0.5:  # every first candidate passes: the chosen sizes are the drawn ones
            assert passes[:, 0].all()
            assert np.median((boxes[:, 0, 2] - boxes[:, 0, 0]) / W) == pytest.approx(np.sqrt(0.3 * 0.9), rel=0.1)
        else:
            assert not passes[:, 0].all()  # some first candidate fails: the fallback is exercised


def test_box_conventions(rng):
    H, W, aspect = 48, 64, 1.5
    args, kw = _inputs(rng, 6, 8, 32, [np.ones((H, W), bool)], aspect=aspect, box_scale=(0.2, 1.0))
    boxes, ref, iou, ok, vf = kb.choose_boxes(*args, **kw)
    assert boxes.shape == (6, 8, 4) and ref.dtype == np.int64 and ok.dtype == bool
    eps = 1e-9
    assert (boxes[..., 0] >= -0.5 - eps).all() and (boxes[..., 2] <= W - 0.5 + eps).all()
    assert (boxes[..., 1] >= -0.5 - eps).all() and (boxes[..., 3] <= H - 0.5 + eps).all()
    np.testing.assert_allclose((boxes[..., 2] - boxes[..., 0]) / (boxes[..., 3] - boxes[..., 1]), aspect, rtol=1e-12)
    assert (ref[:, 0] == -1).all() and (iou[:, 0] == 1).all() and ok[:, 0].all()
    assert ((ref[:, 1:] >= 0) & (ref[:, 1:] < np.arange(1, 8))).all()  # an earlier view
    np.testing.assert_array_equal(vf, 1.0)
    # The reported IoU is the IoU with the reported reference box.
    b = np.arange(6)[:, None]
    r = np.maximum(ref[:, 1:], 0)
    np.testing.assert_allclose(kb.box_iou_reference(boxes[:, 1:], boxes[b, r]), iou[:, 1:], rtol=0, atol=1e-12)


def test_empty_and_degenerate_inputs(rng):
    mask = np.zeros((1, 1), bool)  # a one-pixel frame with no valid depth
    for B, M, K in ((0, 4, 8), (3, 0, 8), (2, 3, 0)):
        args, kw = _inputs(rng, B, M, K, [mask])
        got = kb.choose_boxes(*args, **kw)
        want = kb.choose_boxes_reference(*args, **kw)
        assert got[0].shape == (B, M, 4) and got[1].shape == (B, M)
        _assert_same(got, want)
    args, kw = _inputs(rng, 3, 4, 8, [mask])
    boxes, ref, iou, ok, vf = kb.choose_boxes(*args, **kw)
    _assert_same((boxes, ref, iou, ok, vf), kb.choose_boxes_reference(*args, **kw))
    np.testing.assert_array_equal(vf, 0.0)  # nothing valid: boxes are still chosen, by the schedule
    assert np.isfinite(boxes).all()


def test_refuses_bad_inputs(rng):
    args, kw = _inputs(rng, 2, 3, 4, [np.ones((8, 8), bool)])
    bad_frame = list(args)
    bad_frame[6] = np.array([0, 1])  # one frame only
    with pytest.raises(ValueError, match="frame_of_clip"):
        kb.choose_boxes(*bad_frame, **kw)
    bad_shape = list(args)
    bad_shape[1] = args[1][:, :2]
    with pytest.raises(ValueError, match="u_x"):
        kb.choose_boxes(*bad_shape, **kw)
    with pytest.raises(ValueError, match="box_scale"):
        kb.choose_boxes(*args, **{**kw, "box_scale": (0.9, 0.3)})
