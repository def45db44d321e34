"""Ordered overlapping patches (paper 3.1, "Patch generation"), vectorised over clips.

Convention:
    Boxes are ``(u1, v1, u2, v2)`` edges in continuous pixel coordinates of the source frame (pixel
    ``j`` covers ``[j - 0.5, j + 0.5]``, so a frame of width W spans ``[-0.5, W - 0.5]``). Every box
    has the output aspect ratio ``W' / H'`` and lies inside its frame.

View 0 is placed freely; view m >= 1 must overlap at least one earlier box with an IoU in a range
that moves linearly from ``iou_first`` (m = 1) to ``iou_last`` (m = M - 1). Candidates of all clips
are drawn at once (``box_candidates`` per view) and scored by IoU and by their fraction of valid
depth (summed-area tables), so the only loop is over the M views, each step vectorised over the B
clips and their candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rng
from .params import ClipParams


@dataclass
class Boxes:
    """Boxes of B clips x M views and how they were chosen.

    Attributes:
        boxes: ``[B, M, 4]`` float64 ``(u1, v1, u2, v2)``.
        ref: ``[B, M]`` int, the earlier view whose IoU satisfied the schedule (-1 for view 0).
        iou: ``[B, M]`` IoU with ``ref`` (1 for view 0 by definition).
        iou_range: ``[M, 2]`` the scheduled IoU range of each view.
        iou_ok: ``[B, M]`` bool, whether the IoU lies in the scheduled range.
        valid_fraction: ``[B, M]`` fraction of pixels with valid depth inside the box.
    """

    boxes: np.ndarray
    ref: np.ndarray
    iou: np.ndarray
    iou_range: np.ndarray
    iou_ok: np.ndarray
    valid_fraction: np.ndarray


def valid_sat(valid: np.ndarray) -> np.ndarray:
    """Summed-area table ``[H + 1, W + 1]`` (int64) of a valid mask ``[H, W]``."""
    sat = np.zeros((valid.shape[0] + 1, valid.shape[1] + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(valid.astype(np.int64), axis=0), axis=1)
    return sat


def box_valid_fraction(sat: np.ndarray, boxes: np.ndarray, frame: np.ndarray | None = None) -> np.ndarray:
    """Fraction of valid pixels whose centres lie inside ``boxes [..., 4]`` (at least the nearest one).

    ``sat`` is one table ``[H + 1, W + 1]``, or the tables of frames of one size stacked
    ``[N, H + 1, W + 1]`` with ``frame`` (broadcast against ``boxes[..., 0]``) naming each box's.
    """
    H, W = sat.shape[-2] - 1, sat.shape[-1] - 1
    # np.minimum/np.maximum rather than np.clip: same values, a fraction of the call overhead
    # (planning calls these per view on small arrays).
    c = np.ceil(boxes)
    j0 = np.minimum(np.maximum(c[..., 0], 0), W - 1).astype(np.int64)
    i0 = np.minimum(np.maximum(c[..., 1], 0), H - 1).astype(np.int64)
    j1 = np.minimum(np.maximum(c[..., 2], 0), W).astype(np.int64)
    i1 = np.minimum(np.maximum(c[..., 3], 0), H).astype(np.int64)
    j1 = np.maximum(j1, j0 + 1)
    i1 = np.maximum(i1, i0 + 1)
    flat = sat.ravel()
    stride = W + 1
    base = 0 if frame is None else np.asarray(frame, np.int64) * ((H + 1) * stride)
    r0, r1 = i0 * stride + base, i1 * stride + base
    count = flat[r1 + j1] - flat[r0 + j1] - flat[r1 + j0] + flat[r0 + j0]
    return count / ((i1 - i0) * (j1 - j0))


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes broadcast over leading dims (``[..., 4]``)."""
    iw = np.maximum(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0)
    ih = np.maximum(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


def iou_schedule(params: ClipParams, num_views: int) -> np.ndarray:
    """Scheduled IoU range ``[M, 2]`` per view (row 0 unused: view 0 has no earlier box)."""
    out = np.zeros((num_views, 2))
    lo = np.array(params.iou_first, dtype=np.float64)
    hi = np.array(params.iou_last, dtype=np.float64)
    for m in range(1, num_views):
        t = 0.0 if num_views <= 2 else (m - 1) / (num_views - 2)
        out[m] = (1 - t) * lo + t * hi
    out[0] = (1.0, 1.0)
    return out


def sample_boxes(
    view_keys: np.ndarray,
    frame_hw: np.ndarray,
    sats: np.ndarray | list[np.ndarray],
    frame_of_clip: np.ndarray,
    params: ClipParams,
) -> Boxes:
    """Draw the ordered boxes of B clips.

    Args:
        view_keys: ``[B, M]`` uint64 random keys (``rng.view_keys``).
        frame_hw: ``[B, 2]`` source height and width of each clip's frame.
        sats: summed-area tables of the valid masks of the frames, ``[N, H + 1, W + 1]`` (frames of
            one size; a list of such tables is stacked).
        frame_of_clip: ``[B]`` index into ``sats`` of each clip's frame.
        params: clip parameters (``resolution``, ``box_scale``, IoU schedule, candidates).
    """
    B, M = view_keys.shape
    K = params.box_candidates
    Hout, Wout = params.resolution
    aspect = Wout / Hout
    Hs = frame_hw[:, 0].astype(np.float64)
    Ws = frame_hw[:, 1].astype(np.float64)
    # Largest box of the output aspect ratio that fits the frame.
    w_max = np.minimum(Ws, Hs * aspect)
    h_max = w_max / aspect
    log_lo, log_hi = np.log(params.box_scale[0]), np.log(params.box_scale[1])
    schedule = iou_schedule(params, M)

    boxes = np.zeros((B, M, 4))
    ref = np.full((B, M), -1, dtype=np.int64)
    ious = np.ones((B, M))
    ok = np.ones((B, M), dtype=bool)
    vfrac = np.zeros((B, M))

    # Every random number of every view at once ([B, M, K] each): the loop below only does geometry.
    U_scale = rng.uniform(view_keys, rng.BOX_SCALE, K)
    U_x = rng.uniform(view_keys, rng.BOX_POS_X, K)
    U_y = rng.uniform(view_keys, rng.BOX_POS_Y, K)
    U_ref = rng.uniform(view_keys, rng.BOX_REF, K)
    sats = np.asarray(sats)
    frame_of_clip = np.asarray(frame_of_clip, np.int64)
    rows = np.arange(B)
    even = np.arange(K) % 2 == 0
    cand = np.empty((B, K, 4))
    for m in range(M):
        u_scale, u_x, u_y = U_scale[:, m], U_x[:, m], U_y[:, m]
        if m == 0:
            scale = np.exp(log_lo + (log_hi - log_lo) * u_scale)
            w = scale * w_max[:, None]
            h = scale * h_max[:, None]
            u1 = -0.5 + u_x * (Ws[:, None] - w)
            v1 = -0.5 + u_y * (Hs[:, None] - h)
            cand[..., 0], cand[..., 1], cand[..., 2], cand[..., 3] = u1, v1, u1 + w, v1 + h
            cand_ref = np.full((B, K), -1)
            cand_iou = np.ones((B, K))
            cand_ok = np.ones((B, K), dtype=bool)
        else:
            # Reference: the previous box for 3 candidates in 4 (smooth, video-like motion), any
            # earlier box otherwise (clips may come back to an earlier place).
            u_ref = U_ref[:, m]
            r = np.where(u_ref < 0.75, m - 1, np.minimum((u_ref - 0.75) / 0.25 * m, m - 1).astype(np.int64))
            rbox = boxes[rows[:, None], r.astype(np.int64)]  # [B, K, 4]
            rw = rbox[..., 2] - rbox[..., 0]
            # Scale near the reference's (large IoUs need similar sizes: IoU <= area ratio), half of
            # the candidates anywhere in the range so that zoom can still change along the clip.
            ref_log = np.log(np.minimum(np.maximum(rw / w_max[:, None], params.box_scale[0]), params.box_scale[1]))
            near = np.minimum(np.maximum(ref_log + (u_scale * 2 - 1) * 0.35, log_lo), log_hi)
            wide = log_lo + (log_hi - log_lo) * u_scale
            log_s = np.where(even, near, wide)
            scale = np.exp(log_s)
            w = scale * w_max[:, None]
            h = scale * h_max[:, None]
            rcx = 0.5 * (rbox[..., 0] + rbox[..., 2])
            rcy = 0.5 * (rbox[..., 1] + rbox[..., 3])
            rh = rbox[..., 3] - rbox[..., 1]
            # Centre offsets spanning every intersecting placement, then clamped into the frame.
            cx = rcx + (u_x * 2 - 1) * 0.5 * (rw + w)
            cy = rcy + (u_y * 2 - 1) * 0.5 * (rh + h)
            cx = np.minimum(np.maximum(cx, -0.5 + w / 2), Ws[:, None] - 0.5 - w / 2)
            cy = np.minimum(np.maximum(cy, -0.5 + h / 2), Hs[:, None] - 0.5 - h / 2)
            cand[..., 0], cand[..., 1], cand[..., 2], cand[..., 3] = cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2
            all_iou = iou(cand[:, :, None, :], boxes[:, None, :m, :])  # [B, K, m]
            lo, hi = schedule[m]
            in_range = (all_iou >= lo) & (all_iou <= hi)
            cand_ok = in_range.any(axis=-1)
            # The earlier box that satisfies the schedule (or, failing that, the closest miss).
            miss = np.where(in_range, 0.0, np.minimum(np.abs(all_iou - lo), np.abs(all_iou - hi)))
            cand_ref = np.argmin(miss, axis=-1)
            cand_iou = all_iou[rows[:, None], np.arange(K)[None, :], cand_ref]
            cand_miss = np.min(miss, axis=-1)

        cand_vf = box_valid_fraction(sats, cand, frame_of_clip[:, None])
        good_depth = cand_vf >= params.min_valid_fraction
        # Lexicographic choice: schedule satisfied, then enough valid depth, then (for misses)
        # the smallest IoU miss, then the most valid depth; ties go to the earliest candidate.
        if m == 0:
            score = good_depth * 2.0 + cand_vf
        else:
            score = cand_ok * 4.0 + good_depth * 2.0 + np.where(cand_ok, cand_vf, -cand_miss)
        pick = np.argmax(score, axis=-1)
        boxes[:, m] = cand[rows, pick]
        ref[:, m] = cand_ref[rows, pick]
        ious[:, m] = cand_iou[rows, pick]
        ok[:, m] = cand_ok[rows, pick]
        vfrac[:, m] = cand_vf[rows, pick]
    return Boxes(boxes=boxes, ref=ref, iou=ious, iou_range=schedule, iou_ok=ok, valid_fraction=vfrac)
